"""A study's unit of work: :class:`Job`, one call ``fn(**params, seed=seed)`` with a stable key.

A job is immutable and knows nothing about where it runs. Its ``key`` is derived from the job's
``name``, its ``params`` and its ``seed`` only (never from the function object or the machine),
so the same job gets the same key in every process and on every rerun; it names the job's result
file. ``params`` are JSON scalars (``bool``, ``int``, ``float``, ``str``, ``None``) or flat
tuples of them: they go into the key, into the result file and into the result table as they
are. ``1`` and ``1.0`` are different params (their JSON differs), so use one type per axis.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drake_pigp.studies.seeds import _as_seed

__all__ = ["Job", "job_grid"]

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
_SCALARS = (bool, int, float, str, type(None))


def _as_param(value, name, nested_ok=True):
    """A JSON scalar or a flat tuple of them; NumPy scalars become Python ones."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, (list, tuple)) and nested_ok:
        return tuple(_as_param(v, name, nested_ok=False) for v in value)
    if not isinstance(value, _SCALARS):
        raise TypeError(
            f"params[{name!r}]: expected a bool, int, float, str, None or a flat tuple of them, "
            f"found {type(value).__name__} {value!r}"
        )
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"params[{name!r}]: expected a finite number, found {value}")
    return value


@dataclass(frozen=True)
class Job:
    """One independent, seeded call ``fn(**params, seed=seed)`` of a study.

    Args:
        fn: the job function, a top-level (module-level) function so that a worker process can
            import it by name; it builds its own models and diagrams and returns a flat mapping
            of result names to numbers (or strings / bools).
        params: keyword arguments of ``fn`` other than ``seed`` (JSON scalars or flat tuples).
        seed: the job's integer seed, passed to ``fn`` as ``seed=``.
        name: a filename-safe label (letters, digits, ``_ . -``); ``fn.__name__`` by default.

    Attributes:
        params: after construction, the ``(name, value)`` pairs sorted by name (immutable);
            :attr:`kwargs` gives them back as a dict with the seed.
        key: ``"<name>-s<seed>-<hash>"``, the first 16 hex digits of SHA-256 of the canonical JSON
            of ``(name, params, seed)``: stable across processes, machines and Python versions.
    """

    fn: Callable[..., Mapping[str, Any]]
    params: Mapping[str, Any]
    seed: int
    name: str | None = None
    key: str = field(init=False, compare=False)

    def __post_init__(self):
        if not callable(self.fn):
            raise TypeError(f"fn: expected a callable, found {type(self.fn).__name__}")
        if not isinstance(self.params, Mapping):
            raise TypeError(f"params: expected a mapping of keyword arguments, found {type(self.params).__name__}")
        name = self.fn.__name__ if self.name is None else self.name
        if not isinstance(name, str) or not _NAME.match(name):
            raise ValueError(f"name: expected letters, digits, '_', '.' or '-', found {name!r}")
        params = {}
        for param, value in self.params.items():
            if not isinstance(param, str) or not param.isidentifier():
                raise TypeError(f"params: expected keyword names, found {param!r}")
            if param in ("seed", "key", "name"):
                raise ValueError(f"params: {param!r} is a field of the job and its table row, found it among the params")
            params[param] = _as_param(value, param)
        seed = _as_seed(self.seed, "seed")
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "params", tuple(sorted(params.items())))
        object.__setattr__(self, "seed", seed)
        text = json.dumps({"name": name, "params": dict(self.params), "seed": seed},
                          sort_keys=True, separators=(",", ":"), allow_nan=False)
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        object.__setattr__(self, "key", f"{name}-s{seed}-{digest}")

    @property
    def kwargs(self) -> dict[str, Any]:
        """The job's keyword arguments, ``dict(params, seed=seed)``."""
        return {**dict(self.params), "seed": self.seed}

    def describe(self) -> dict[str, Any]:
        """``{"key", "name", "params", "seed"}``: what a result file records about its job."""
        return {"key": self.key, "name": self.name, "params": dict(self.params), "seed": self.seed}


def job_grid(fn, seeds, name=None, **axes) -> list[Job]:
    """The jobs of the Cartesian product of ``axes`` times ``seeds``, seeds varying fastest.

    Example::

        jobs = job_grid(closed_loop, seeds=range(20), omega=np.geomspace(0.1, 10, 20).tolist(),
                        controller=["pdp_param", "pdp_lgp"])   # 20 × 2 × 20 jobs
    """
    seeds = list(seeds)
    if not seeds:
        raise ValueError("seeds: expected at least one seed, found none")
    for axis, values in axes.items():
        if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
            raise TypeError(f"{axis}: expected a sequence of values for this axis, found {values!r}")
    names = list(axes)
    jobs = []
    for values in itertools.product(*(list(axes[a]) for a in names)):
        for seed in seeds:
            jobs.append(Job(fn, dict(zip(names, values)), seed, name=name))
    return jobs
