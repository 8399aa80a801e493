"""Efficiency at N = 7: training time, prediction time per state and peak memory against the data size.

    python -m benchmarks.efficiency --out out/efficiency            # n in (50, 100, 200, 500, 1000)
    python -m benchmarks.efficiency --quick --out out/eff_quick     # n in (20, 40), lgp and gp: a minute
    python -m benchmarks.efficiency --tiny --out out/eff_tiny       # seconds: the default test suite's version

Seed 001, "Efficiency comparison for N = 7": the L-GP against DeLaN (and the black-box GP) on the
project's 7-DoF arm (:func:`drake_pigp.plants.make_iiwa14_plant` without joint friction: the
conservative arm every model here can represent). Each model of :mod:`benchmarks._models` is
trained on ``n`` samples ``q, q̇, q̈ ~ U[−1, 1]^7`` (torques from ``MultibodyPlant``), the same
samples for every model (``derive_rng(seed, "data", n)``).

One job of :mod:`drake_pigp.studies` = one (model, n), each in a *fresh* spawned process
(``max_tasks_per_child=1``), run one at a time (``--workers 1`` by default, so that jobs do not
compete for the cores they are timed on):

* ``fit_s_<m>_n<n>``: wall time of ``fit`` in that fresh process, JIT compilation included (what
  a user pays once per data size; ``fit_cpu_s_*`` the same in process CPU time, less disturbed on
  a shared machine). The L-GP fits its hyperparameters on a seeded subsample of
  ``LGP_FIT_SAMPLES`` and conditions on all ``n``: :data:`FIT_OPTIONS` (the same for every ``n``).
* ``predict_us_<m>_n<n>``: median wall time of one single-state mean-torque query (after a
  warm-up), over ``NUM_QUERIES`` states: the deploy path of each model (the L-GP's compiled NumPy
  evaluator, the GP posterior mean, DeLaN's ``inverse_dynamics``).
* ``peak_mb_<m>_n<n>``: the rise of the process's resident-set high-water mark during fit and
  queries over its resident set at their start (after the imports and the data): Linux's
  ``VmHWM``, reset at the start (:class:`PeakMemory`); it counts JAX's CPU buffers and
  compilation, unlike ``tracemalloc``. ``peak_total_mb_<m>_n<n>`` is the high-water mark itself.
* ``test_rms_<m>_n<n>``: torque RMS on 1000 held-out states of the same distribution.

``--tiny`` (the default suite's run, never reported): ``n = 8``, every model with a token budget
(:data:`TINY_OPTIONS`: a DeLaN of one hidden layer of 8 for 5 epochs, 3 optimiser iterations for
the GPs), 50 test states and 20 queries; still one fresh process per job.

``crossover_<x>_<m1>_<m2>``: the data size where the log-log interpolated curves of figure ``x``
of ``m1`` and ``m2`` cross (only when they do inside the measured range). Plot:
``efficiency.png`` (three log-log panels).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing
import os
import pathlib
import resource
import sys
import time

import numpy as np

from drake_pigp.studies import collect, derive_rng, job_grid, run_study

SIZES = (50, 100, 200, 500, 1000)
MODELS = ("lgp", "delan", "gp")
LGP_FIT_SAMPLES = 100
FIT_OPTIONS = {"lgp": {"restarts": 1, "maxiter": 60, "max_fit_samples": LGP_FIT_SAMPLES},
               "gp": {"restarts": 1, "maxiter": 200}}
NUM_QUERIES = 200
NUM_TEST = 1000
SEED = 0
TINY_OPTIONS = {"lgp": {"restarts": 1, "maxiter": 3, "max_fit_samples": 8}, "gp": {"restarts": 1, "maxiter": 3},
                "delan": {"width": 8, "depth": 1, "epochs": 5, "minibatch": 8}}
TINY_SIZES, TINY_TEST, TINY_QUERIES = (8,), 50, 20


def _status_mb(field):
    """``VmRSS`` / ``VmHWM`` of ``/proc/self/status`` in MB (Linux); None elsewhere."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 2**10  # kB
    except OSError:
        pass
    return None


def _maxrss_mb():
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10  # bytes on macOS, KiB on Linux


class PeakMemory:
    """``with PeakMemory() as peak: ...`` then ``peak.rise_mb``, the rise of the resident set's
    high-water mark over the resident set at entry, and ``peak.total_mb``, the high-water mark.

    On Linux the mark is ``VmHWM`` of ``/proc/self/status``, reset to the current resident set at
    entry by writing ``5`` to ``/proc/self/clear_refs``: ``getrusage``'s ``ru_maxrss`` cannot be
    reset and, in a process started by fork + exec (``spawn``), also carries the parent's size at
    the fork. Elsewhere ``ru_maxrss`` (then only meaningful in a fresh, small process). Resident
    memory counts JAX's CPU buffers and compilation, which ``tracemalloc`` does not see."""

    def __enter__(self):
        self._linux = _status_mb("VmHWM") is not None
        if self._linux:
            try:
                pathlib.Path("/proc/self/clear_refs").write_text("5")
            except OSError:
                self._linux = False
        self.start_mb = _status_mb("VmRSS") if self._linux else _maxrss_mb()
        return self

    def __exit__(self, *exc):
        self.total_mb = _status_mb("VmHWM") if self._linux else _maxrss_mb()
        self.rise_mb = max(self.total_mb - self.start_mb, 0.0)
        return False


def arm_samples(n, rng):
    """``(q, q̇, q̈, τ)`` of ``n`` uniform states of the friction-free iiwa (``MultibodyPlant`` torques)."""
    from drake_pigp.plants import MultibodyModel, make_iiwa14_plant

    true = MultibodyModel(make_iiwa14_plant(friction=False))
    q, v, vdot = (rng.uniform(-1.0, 1.0, (n, true.num_dof)) for _ in range(3))
    return q, v, vdot, np.asarray(true.inverse_dynamics(q, v, vdot)[0])


def efficiency_job(model, n, quick, seed, tiny=False):
    """Fit ``model`` on ``n`` arm samples in this (fresh) process; time it, a query, and the memory.

    ``tiny`` (passed only by ``--tiny``, so the other runs' job keys stay as they were):
    :data:`TINY_OPTIONS`, ``TINY_TEST`` test states and ``TINY_QUERIES`` queries."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks._models import fit_model

    q, v, vdot, tau = arm_samples(n, derive_rng(seed, "data", n))
    test = arm_samples(TINY_TEST if tiny else NUM_TEST, derive_rng(seed, "test"))
    num_queries = TINY_QUERIES if tiny else NUM_QUERIES
    options = dict(FIT_OPTIONS.get(model, {}))
    if quick and model == "lgp":
        options.update(maxiter=10, max_fit_samples=min(n, 30))
    if quick and model == "gp":
        options.update(maxiter=20)
    if tiny:
        options.update(TINY_OPTIONS.get(model, {}))
    with PeakMemory() as peak:
        t0, c0 = time.perf_counter(), time.process_time()
        predictor = fit_model(model, q, v, vdot, tau, seed=seed, **options)
        fit_s, fit_cpu_s = time.perf_counter() - t0, time.process_time() - c0

        rms = float(np.sqrt(np.mean((predictor.torque(*test[:3]) - test[3]) ** 2)))
        states = [x[:, None, :] for x in test[:3]]  # (NUM_TEST, 1, N): one state per query
        predictor.torque(states[0][0], states[1][0], states[2][0])  # warm-up (JIT, caches)
        times = np.empty(num_queries)
        for i in range(num_queries):
            t0 = time.perf_counter()
            predictor.torque(states[0][i], states[1][i], states[2][i])
            times[i] = time.perf_counter() - t0
    return {"fit_s": fit_s, "fit_cpu_s": fit_cpu_s, "predict_us": 1e6 * float(np.median(times)),
            "predict_mean_us": 1e6 * float(np.mean(times)), "peak_mb": peak.rise_mb, "peak_total_mb": peak.total_mb,
            "test_rms": rms, "test_tau_std": float(np.std(test[3]))}


def fresh_process_pool(max_workers=1):
    """Spawned workers that each run one job and exit: every job starts from a fresh process."""
    return cf.ProcessPoolExecutor(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"),
                                  max_tasks_per_child=1)


def crossover(sizes, y1, y2):
    """The ``n`` where log-log linear interpolants of ``y1(n)`` and ``y2(n)`` cross first (None if never)."""
    x = np.log(np.asarray(sizes, dtype=float))
    d = np.log(np.asarray(y1, dtype=float)) - np.log(np.asarray(y2, dtype=float))
    for i in range(len(x) - 1):
        if d[i] == 0:
            return float(sizes[i])
        if d[i] * d[i + 1] < 0:
            t = d[i] / (d[i] - d[i + 1])
            return float(np.exp(x[i] + t * (x[i + 1] - x[i])))
    return None


def figures_from_rows(rows, models, sizes):
    figures = {"num_dof": 7, "lgp_fit_samples": LGP_FIT_SAMPLES, "models": ",".join(models),
               "test_tau_std": rows[0]["test_tau_std"] if rows else None}
    for r in rows:
        for name in ("fit_s", "fit_cpu_s", "predict_us", "predict_mean_us", "peak_mb", "peak_total_mb", "test_rms"):
            figures[f"{name}_{r['model']}_n{r['n']}"] = r[name]
    for name in ("fit_s", "fit_cpu_s", "predict_us", "peak_mb"):
        for i, m1 in enumerate(models):
            for m2 in models[i + 1:]:
                ns = [n for n in sizes if f"{name}_{m1}_n{n}" in figures and f"{name}_{m2}_n{n}" in figures]
                if len(ns) < 2:
                    continue
                y1 = [max(figures[f"{name}_{m1}_n{n}"], 1e-9) for n in ns]
                y2 = [max(figures[f"{name}_{m2}_n{n}"], 1e-9) for n in ns]
                x = crossover(ns, y1, y2)
                if x is not None:
                    figures[f"crossover_{name}_{m1}_{m2}"] = x
    return figures


def plot(figures, models, sizes, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from benchmarks._models import LABELS

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, (name, label) in zip(axes, [("fit_s", "training time [s]"), ("predict_us", "prediction per state [µs]"),
                                        ("peak_mb", "peak memory rise [MB] (VmHWM)")]):
        for i, m in enumerate(models):
            ns = [n for n in sizes if f"{name}_{m}_n{n}" in figures]
            if ns:
                ax.plot(ns, [max(figures[f"{name}_{m}_n{n}"], 1e-3) for n in ns], "o-", color=f"C{i}", label=LABELS[m])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training samples n")
        ax.set_title(label)
    axes[0].legend(fontsize=8)
    fig.suptitle("7-DoF arm (friction-free iiwa 14): cost against data size", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "efficiency.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    from benchmarks._models import LABELS, available

    parser = argparse.ArgumentParser(prog="python -m benchmarks.efficiency", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/efficiency"))
    parser.add_argument("--quick", action="store_true", help="n in (20, 40), lgp and gp, small optimiser budgets")
    parser.add_argument("--tiny", action="store_true",
                        help="seconds: n = 8, every model with a token budget (the default test suite's run)")
    parser.add_argument("--models", nargs="+", default=None, choices=list(MODELS))
    parser.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    parser.add_argument("--workers", type=int, default=1, help="simultaneous fresh processes (default 1)")
    parser.add_argument("--no-run", action="store_true", help="run nothing: gather the stored jobs (a partial study)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.quick and args.tiny:
        parser.error("--quick, --tiny: expected at most one of them")
    if args.quick:
        args.models = args.models or ["lgp", "gp"]
        args.sizes = [20, 40]
    if args.tiny:
        args.sizes = list(TINY_SIZES)
    models = []
    for m in args.models or list(MODELS):
        if available(m):
            models.append(m)
        else:
            print(f"[efficiency] skipping {m}: drake_pigp.models.delan is not importable here", file=sys.stderr)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    tiny = {"tiny": [True]} if args.tiny else {}  # absent otherwise: the stored runs' keys stay valid
    jobs = job_grid(efficiency_job, seeds=[SEED], name="efficiency", n=args.sizes, model=models, quick=[args.quick],
                    **tiny)  # small n first
    directory = args.out / "efficiency_jobs"
    report = None
    if not args.no_run:
        with fresh_process_pool(args.workers) as executor:
            report = run_study(jobs, directory, executor=executor, progress=not args.no_progress)
    rows = collect(jobs, directory, missing="skip" if args.no_run else "raise")
    figures = figures_from_rows(rows, models, args.sizes)
    figures.update(num_jobs=len(jobs), num_stored=len(rows), num_run=0 if report is None else report.num_run)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "efficiency.json").write_text(json.dumps(figures, indent=1, sort_keys=True))
    print("\nmodel            n    fit [s]   predict [µs]   peak [MB]   test RMS [N·m]")
    for m in models:
        for n in args.sizes:
            if f"fit_s_{m}_n{n}" not in figures:
                continue
            print(f"{LABELS[m]:14s} {n:5d} {figures[f'fit_s_{m}_n{n}']:9.3g} {figures[f'predict_us_{m}_n{n}']:13.3g} "
                  f"{figures[f'peak_mb_{m}_n{n}']:11.4g} {figures[f'test_rms_{m}_n{n}']:14.4g}")
    for name, value in figures.items():
        if name.startswith("crossover_"):
            print(f"{name}: n ≈ {value:.0f}")
    plot(figures, models, args.sizes, args.out)
    print(f"wrote {args.out / 'efficiency.json'} and efficiency.png ({figures['num_run']} of {len(jobs)} jobs run, "
          f"{len(rows)} stored)")
    return figures


if __name__ == "__main__":
    main()
