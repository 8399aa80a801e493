"""The Σ-adaptive observer's settings chosen on seeds that are never reported (issue 17, item 8).

    python -m diagrams.momentum_observer.tuning --out DIR                 # seeds 100-102, the grid below
    python -m diagrams.momentum_observer --seeds 3,4,5,6,7 --reference-std S --contact-gain K \\
        --acceleration-time-constant T --out DIR                           # the report, with the chosen S, K, T

For each tuning seed, one study run (:func:`.study.run`: the same simulated records, identification
and L-GP fit as the report's) replays one Σ-adaptive observer per point of the grid over
``σ_ref`` (N m), the contact gain ``K_c`` (1/s) and the time constant of the acceleration filter
(s) (:func:`grid_variants`, ``variants`` of :func:`.study.run`: they share the L-GP's memoized
evaluations). A setting's score on a seed is the sum over both validations of its estimation
error std relative to the static L-GP observer's on the same record,

    score = std_adaptive / std_static + std_adaptive_ext / std_static_ext,

(contact-free and with contact pulses weigh alike); :func:`select_settings` takes the lowest mean
over the seeds. The report's seeds (3-7) are never run here.
"""

from __future__ import annotations

import itertools
import json
import pathlib

import numpy as np

#: Seeds the settings are chosen on (never reported).
TUNING_SEEDS = (100, 101, 102)
#: The grid: σ_ref (N m), K_c (1/s), acceleration filter time constant (s).
GRID = {"reference_std": (0.02, 0.05, 0.1, 0.2), "contact_gain": (40.0, 80.0, 160.0),
        "acceleration_time_constant": (0.02, 0.05, 0.1)}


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
    ``(setting, table, per_seed_figures)`` (:func:`select_settings`)."""
    from .scenario import make_scenario
    from .study import report, run

    variants = grid_variants(grid)
    per_seed = []
    for seed in seeds:
        results = run(make_scenario(seed), duration=duration, train_duration=train_duration,
                      num_samples=num_samples, gain=gain, include_exact=False, median_gain_control=False,
                      variants=variants)
        per_seed.append(report(results))
    setting, table = select_settings(per_seed, variants)
    return setting, table, per_seed


def main(argv=None):
    import argparse

    import jax

    jax.config.update("jax_enable_x64", True)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/momentum_observer_tuning"))
    parser.add_argument("--seeds", default=",".join(map(str, TUNING_SEEDS)))
    parser.add_argument("--duration", type=float, default=8.0)
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    setting, table, _ = tune(seeds, duration=args.duration)
    args.out.mkdir(parents=True, exist_ok=True)
    out = {"tuning_seeds": seeds, **{f"chosen_{k}": v for k, v in setting.items()},
           **{f"score_{name}": row["mean"] for name, row in table.items()}}
    (args.out / "momentum_observer_tuning.json").write_text(json.dumps(out, indent=1, sort_keys=True))
    print(json.dumps({k: v for k, v in out.items() if k.startswith(("chosen", "tuning"))}, indent=1))
    return out


if __name__ == "__main__":
    main()
