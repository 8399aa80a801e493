"""The Σ-adaptive observer's settings chosen on seeds that are never reported (issue 17, item 8).

    python -m diagrams.momentum_observer.tuning --out DIR       # seeds 100-102, the grid below
    python -m diagrams.momentum_observer --settings DIR/momentum_observer_tuning.json \
        --seeds 3 4 5 6 7 --out OUT                             # the report, with the chosen settings

For each tuning seed, one study run (:func:`.study.run`: the same simulated records, identification
and L-GP fit as the report's) replays one Σ-adaptive observer per point of the grid over
``σ_ref`` (N m), the contact gain ``K_c`` (1/s) and the time constant of the acceleration filter
(s) (:func:`grid_variants`, ``variants`` of :func:`.study.run`: they share the L-GP's memoized
evaluations). A setting's score on a seed is the sum over both validations of its estimation
error std relative to the static L-GP observer's on the same record,

    score = std_adaptive / std_static + std_adaptive_ext / std_static_ext,

(contact-free and with contact pulses weigh alike); :func:`select_settings` takes the lowest mean
over the seeds. :func:`save_settings` writes the choice (``momentum_observer_tuning.json``: the
``chosen_*`` settings, the tuning seeds and the study's sizes, every grid point's score), which
``python -m diagrams.momentum_observer --settings FILE`` reads back (:func:`load_settings`). The
report's seeds (:data:`REPORTED_SEEDS`) are never run here: :func:`tune` refuses them, and the
report refuses to run a seed the settings were tuned on.
"""

from __future__ import annotations

import itertools
import json
import pathlib
import sys
import time

import numpy as np

#: Seeds the settings are chosen on (never reported).
TUNING_SEEDS = (100, 101, 102)
#: Seeds the study reports (never tuned on).
REPORTED_SEEDS = (3, 4, 5, 6, 7)
#: The settings a tuning file holds (``chosen_<key>``), as :func:`.study.run`'s keywords.
SETTING_KEYS = ("reference_std", "contact_gain", "acceleration_time_constant")
#: The study's sizes a tuning run used (``study_<key>``); the report should use the same.
STUDY_KEYS = ("duration", "train_duration", "num_samples", "gain")
#: The grid: σ_ref (N m), K_c (1/s), acceleration filter time constant (s).
GRID = {"reference_std": (0.02, 0.05, 0.1, 0.2), "contact_gain": (40.0, 80.0, 160.0),
        "acceleration_time_constant": (0.02, 0.05, 0.1)}
#: Two grid points: what one grid point costs (``--grid reduced``).
REDUCED_GRID = {"reference_std": (0.05,), "contact_gain": (80.0,), "acceleration_time_constant": (0.05, 0.1)}
GRIDS = {"full": GRID, "reduced": REDUCED_GRID}


def variant_name(setting):
    """Observer name of a grid point (a ``sweep``-style name, left out of the model-quality figures)."""
    return (f"lgp_adaptive_sigma{setting['reference_std']:g}_kc{setting['contact_gain']:g}"
            f"_tf{setting['acceleration_time_constant']:g}")


def grid_variants(grid=None):
    """``{name: setting}`` for every point of ``grid`` (default :data:`GRID`)."""
    grid = GRID if grid is None else grid
    keys = ("reference_std", "contact_gain", "acceleration_time_constant")
    missing = [k for k in keys if k not in grid]
    if missing:
        raise ValueError(f"grid: expected the keys {keys}, missing {missing}")
    points = [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))]
    return {variant_name(p): p for p in points}


def variant_scores(figures, variants):
    """``{name: score}`` of each variant in one seed's study ``figures`` (module docstring)."""
    return {name: figures[f"std_{name}"] / figures["std_lgp_static"]
            + figures[f"std_{name}_ext"] / figures["std_lgp_static_ext"] for name in variants}


def select_settings(per_seed_figures, variants):
    """``(setting, table)``: the variant with the lowest mean score over the seeds' figures, and
    ``{name: {"mean": ..., "per_seed": [...]}}``."""
    if not per_seed_figures:
        raise ValueError("per_seed_figures: expected the figures of at least one seed, found none")
    per_seed = [variant_scores(f, variants) for f in per_seed_figures]
    table = {name: {"mean": float(np.mean([s[name] for s in per_seed])), "per_seed": [s[name] for s in per_seed]}
             for name in variants}
    best = min(table, key=lambda name: table[name]["mean"])
    return dict(variants[best]), table


def tune(seeds=TUNING_SEEDS, grid=None, *, duration=8.0, train_duration=15.0, num_samples=300, gain=20.0):
    """Run the study on ``seeds`` with every grid point as an extra Σ-adaptive observer; returns
    ``(setting, table, per_seed_figures)`` (:func:`select_settings`). A seed of
    :data:`REPORTED_SEEDS` is a ``ValueError``."""
    from .scenario import make_scenario
    from .study import report, run

    reported = sorted(set(int(s) for s in seeds) & set(REPORTED_SEEDS))
    if reported:
        raise ValueError(f"seeds: expected seeds outside the reported ones {REPORTED_SEEDS}, found {reported}")
    variants = grid_variants(grid)
    per_seed = []
    for seed in seeds:
        results = run(make_scenario(seed), duration=duration, train_duration=train_duration,
                      num_samples=num_samples, gain=gain, include_exact=False, median_gain_control=False,
                      variants=variants)
        per_seed.append(report(results))
    setting, table = select_settings(per_seed, variants)
    return setting, table, per_seed


def save_settings(path, setting, table, seeds, study):
    """Write the tuning's choice to ``path`` (JSON, flat): ``chosen_<key>`` of :data:`SETTING_KEYS`,
    ``tuning_seeds``, ``study_<key>`` of :data:`STUDY_KEYS` and ``score_<variant>`` (mean over the
    seeds) with ``score_<variant>_per_seed``. Returns the dict written."""
    missing = [k for k in SETTING_KEYS if k not in setting] + [k for k in STUDY_KEYS if k not in study]
    if missing:
        raise ValueError(f"setting, study: expected the keys {SETTING_KEYS} and {STUDY_KEYS}, missing {missing}")
    out = {"tuning_seeds": [int(s) for s in seeds],
           **{f"chosen_{k}": float(setting[k]) for k in SETTING_KEYS},
           **{f"study_{k}": study[k] for k in STUDY_KEYS}}
    for name, row in table.items():
        out[f"score_{name}"] = row["mean"]
        out[f"score_{name}_per_seed"] = list(row["per_seed"])
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    return out


def load_settings(path):
    """``(setting, tuning_seeds, study)`` of a file written by :func:`save_settings`: ``setting``
    ``{key: value}`` of :data:`SETTING_KEYS` (:func:`.study.run`'s keywords), the seeds it was chosen
    on and the study's sizes (:data:`STUDY_KEYS`). A missing, unreadable or incomplete file is a
    ``ValueError`` naming it."""
    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"settings: expected a tuning file written by diagrams.momentum_observer.tuning, "
                         f"could not read {path} ({err})") from None
    keys = [f"chosen_{k}" for k in SETTING_KEYS] + ["tuning_seeds"] + [f"study_{k}" for k in STUDY_KEYS]
    missing = [k for k in keys if not isinstance(data, dict) or k not in data]
    if missing:
        raise ValueError(f"settings: {path} lacks {missing}; expected a file written by "
                         "diagrams.momentum_observer.tuning")
    setting = {k: float(data[f"chosen_{k}"]) for k in SETTING_KEYS}
    return setting, [int(s) for s in data["tuning_seeds"]], {k: data[f"study_{k}"] for k in STUDY_KEYS}


def main(argv=None):
    import argparse

    import jax

    jax.config.update("jax_enable_x64", True)
    parser = argparse.ArgumentParser(prog="python -m diagrams.momentum_observer.tuning",
                                     description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/momentum_observer_tuning"),
                        help="output folder of momentum_observer_tuning.json")
    parser.add_argument("--seeds", nargs="+", default=[str(s) for s in TUNING_SEEDS],
                        help=f"tuning seeds, space- or comma-separated (default {TUNING_SEEDS}; never "
                             f"{REPORTED_SEEDS})")
    parser.add_argument("--duration", type=float, default=8.0, help="validation length in s (default 8)")
    parser.add_argument("--train-duration", type=float, default=15.0, help="training excitation in s (default 15)")
    parser.add_argument("--samples", type=int, default=300, help="L-GP training samples (default 300)")
    parser.add_argument("--gain", type=float, default=20.0, help="observer gain K_O in 1/s (default 20)")
    parser.add_argument("--grid", choices=sorted(GRIDS), default="full",
                        help="the grid: 'full' (GRID) or 'reduced' (REDUCED_GRID, to measure the cost)")
    args = parser.parse_args(argv)
    seeds = parse_seeds(args.seeds)
    study = {"duration": args.duration, "train_duration": args.train_duration, "num_samples": args.samples,
             "gain": args.gain}
    t0, c0 = time.perf_counter(), time.process_time()
    grid = GRIDS[args.grid]
    setting, table, _ = tune(seeds, grid, **study)
    out = save_settings(args.out / "momentum_observer_tuning.json", setting, table, seeds, study)
    out["tuning_wall_time_s"] = time.perf_counter() - t0
    out["tuning_cpu_time_s"] = time.process_time() - c0
    out["grid"] = args.grid
    out["num_grid_points"] = len(table)
    edges = grid_edges(setting, grid)
    out["chosen_on_grid_edge"] = ",".join(edges)
    if edges:
        print(f"note: the choice lies on the grid's edge in {edges}: a wider grid might choose otherwise",
              file=sys.stderr)
    (args.out / "momentum_observer_tuning.json").write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(json.dumps({k: v for k, v in out.items() if not k.startswith("score")}, indent=1))
    return out


def grid_edges(setting, grid):
    """The keys of ``setting`` whose value is the smallest or largest of ``grid``'s (more than one) values."""
    return [k for k in SETTING_KEYS if len(grid[k]) > 1 and setting[k] in (min(grid[k]), max(grid[k]))]


def parse_seeds(values):
    """Seeds from ``--seeds`` values, each an int or a comma-separated list (``3 4 5`` or ``3,4,5``)."""
    seeds = []
    for value in values:
        for part in str(value).split(","):
            if part.strip():
                try:
                    seeds.append(int(part))
                except ValueError:
                    raise ValueError(f"seeds: expected integers, found {part!r}") from None
    if not seeds:
        raise ValueError(f"seeds: expected at least one seed, found {values!r}")
    return seeds


if __name__ == "__main__":
    main()
