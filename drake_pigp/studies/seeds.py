"""Seeds for studies: tuning seeds kept apart from reported seeds, and per-job random streams.

A study that chooses a gain, a filter or a hyperparameter on some seeds and then reports its
figures on the same seeds reports a tuned number, not a measured one (DESIGN.md: "seeds used for
tuning are never among those reported"). :class:`Seeds` holds the two sets and refuses to build
when they overlap.

:func:`derive_rng` gives each job (or each part of a job) its own NumPy ``Generator`` from a
study seed and a few labels, through :class:`numpy.random.SeedSequence`'s ``spawn_key``: streams
for different labels are statistically independent, and the same seed and labels give the same
stream on every machine and in every process (the labels are hashed with SHA-256, not with
Python's salted ``hash``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

__all__ = ["Seeds", "derive_rng", "derive_seed_sequence"]


def _as_seed(value, name):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected a non-negative integer seed, found {value!r}")
    if value < 0:
        raise ValueError(f"{name}: expected a non-negative integer seed, found {value}")
    return int(value)


def _as_seed_tuple(values, name):
    if isinstance(values, (int, np.integer)):
        raise TypeError(f"{name}: expected a sequence of seeds such as (0, 1, 2), found the int {values}")
    seeds = tuple(_as_seed(v, f"{name}[{i}]") for i, v in enumerate(values))
    if not seeds:
        raise ValueError(f"{name}: expected at least one seed, found none")
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise ValueError(f"{name}: expected distinct seeds, found {repeated} more than once")
    return seeds


@dataclass(frozen=True)
class Seeds:
    """The seeds of one study: ``tune`` for choosing settings, ``report`` for the published figures.

    Example::

        seeds = Seeds(tune=(100, 101, 102), report=(0, 1, 2, 3, 4))
        gains = tune_on(seeds.tune)
        jobs = job_grid(run_observer, seeds=seeds.report, gain=[gains])

    Raises ``ValueError`` when a seed appears in both sets (or twice in one).
    """

    tune: tuple[int, ...]
    report: tuple[int, ...]

    def __post_init__(self):
        tune = _as_seed_tuple(self.tune, "tune")
        report = _as_seed_tuple(self.report, "report")
        shared = sorted(set(tune) & set(report))
        if shared:
            raise ValueError(
                f"tune and report: expected disjoint seed sets, found {shared} in both "
                f"(tune={tune}, report={report}); a figure reported on a tuning seed is tuned, not measured"
            )
        object.__setattr__(self, "tune", tune)
        object.__setattr__(self, "report", report)


def _label_words(labels):
    """Canonical 32-bit words for ``labels`` (str / int / float / bool, or tuples of them)."""
    try:
        text = json.dumps(list(labels), separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as error:
        raise TypeError(f"labels: expected strings and numbers, found {labels!r} ({error})") from None
    digest = hashlib.sha256(text.encode()).digest()
    return tuple(int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4))


def derive_seed_sequence(seed, *labels) -> np.random.SeedSequence:
    """A :class:`numpy.random.SeedSequence` for ``(seed, labels)``: ``entropy=seed`` and a
    ``spawn_key`` of four 32-bit words of ``SHA-256(json(labels))``.

    With no labels it is ``SeedSequence(seed)`` itself, so ``derive_rng(seed)`` draws what
    ``np.random.default_rng(seed)`` draws.
    """
    seed = _as_seed(seed, "seed")
    if not labels:
        return np.random.SeedSequence(seed)
    return np.random.SeedSequence(seed, spawn_key=_label_words(labels))


def derive_rng(seed, *labels) -> np.random.Generator:
    """A NumPy ``Generator`` for the stream named by ``labels`` under the study seed ``seed``.

    ``derive_rng(seed, job.key)`` is a job's own stream; ``derive_rng(seed, "data", D)`` is a
    stream that every job with the same seed and ``D`` shares, e.g. so that every model of a
    comparison is trained on the same data set.
    """
    return np.random.default_rng(derive_seed_sequence(seed, *labels))
