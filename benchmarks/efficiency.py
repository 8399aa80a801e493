"""Efficiency at N = 7: training time, prediction time per state and peak memory against the data size.

    python -m benchmarks.efficiency --out out/efficiency            # the plan below (the lead's full run)
    python -m benchmarks.efficiency --quick --out out/eff_quick     # n in (20, 40) (+ 400 sparse): lgp, sparse, gp
    python -m benchmarks.efficiency --tiny --out out/eff_tiny       # seconds: the default test suite's version

Seed 001, "Efficiency comparison for N = 7": the L-GP against DeLaN (and the black-box GP) on the
project's 7-DoF arm (:func:`drake_pigp.plants.make_iiwa14_plant` without joint friction: the
conservative arm every model here can represent). Each model of :mod:`benchmarks._models` is
trained on ``n`` samples ``q, q̇, q̈ ~ U[−1, 1]^7`` (torques from ``MultibodyPlant``), the same
samples for every model (``derive_rng(seed, "data", n)``).

**Plan**: every model at :data:`SIZES` (50 … 1000); the models whose cost grows linearly in ``n``
(:data:`SCALING_MODELS`: the sparse L-GP, DeLaN) also at :data:`LARGE_SIZES` (10⁴, 10⁵). The exact
L-GP (an ``nN × nN`` torque Gram, cubic in ``n``) and the black-box GP stop at
:data:`EXACT_MAX_N` = 1000 (``--sizes`` / ``--large-sizes`` change the plan).

**Models and budgets** (:func:`job_options`; none chosen on the test states):

* ``lgp``: hyperparameters on a seeded subsample of ``LGP_FIT_SAMPLES``, conditioned on all ``n``.
* ``sparse``: :class:`drake_pigp.models.SparseLagrangianGP` with ``benchmarks.lgp_scale``'s options
  without its friction (the ``lgp`` row's structure: no prior, no dissipation; ``M = 256`` inducing
  states, at most ``n``, so for ``n ≤ 256`` it is the exact posterior).
* ``delan``: the published architecture and optimiser (:data:`drake_pigp.models.delan.DELAN_DEFAULTS`)
  with two changes, both chosen on a tuning data set (seed 100, never reported) against a
  validation draw of 500 states of the same distribution (:func:`tune_delan`, ``--tune-delan``;
  figures in the README): (1) the budget is :data:`DELAN_STEPS` optimiser *steps* at every ``n`` (epochs
  :func:`delan_epochs`), not 5000 epochs (5000 steps below n = 1024: too few to learn); (2) the loss
  weights the joints by the pooled torque variance (``torque_scale="pooled"``) instead of each
  joint's own: this arm's wrist torque is ~10⁴ times smaller than the shoulder's, so DeLaN's
  per-joint weights make the wrist's error the whole loss and no other joint is learned (with the
  published loss the validation RMS stayed within 1 % of the torque std in every setting tried:
  up to 20 000 steps, learning rates 1e-4 and 1e-3, ``diagonal_epsilon`` 0.1 and 0.01, shift 2 and −4).
* ``gp``: :class:`drake_pigp.models.BlackBoxGP`, hyperparameters on all ``n`` samples
  (``max_fit_samples = EXACT_MAX_N``; the class's default subsample of 500 left the n = 1000 fit with
  the hyperparameters of 500 samples and three times the error of a fit on all 1000, 0.55 against
  0.18 N·m), conditioned on all ``n``.

One job of :mod:`drake_pigp.studies` = one (model, n), each in a *fresh* spawned process
(``max_tasks_per_child=1``), run one at a time (``--workers 1`` by default, so that jobs do not
compete for the cores they are timed on):

* ``fit_s_<m>_n<n>``: wall time of ``fit`` in that fresh process, JIT compilation included (what
  a user pays once per data size; ``fit_cpu_s_*`` the same in process CPU time, less disturbed on
  a shared machine).
* ``predict_us_<m>_n<n>``: median wall time of one single-state mean-torque query (after a
  warm-up), over ``NUM_QUERIES`` states: the deploy path of each model (the L-GP's and the sparse
  L-GP's compiled NumPy evaluator, the black-box GP's mean-only NumPy evaluator
  :meth:`~drake_pigp.models.BlackBoxGP.compile`, DeLaN's jitted ``inverse_dynamics``).
* ``peak_mb_<m>_n<n>``: the rise of the process's resident-set high-water mark during fit and
  queries over its resident set at their start (after the imports and the data): Linux's
  ``VmHWM``, reset at the start (:class:`PeakMemory`); it counts JAX's CPU buffers and
  compilation, unlike ``tracemalloc``. ``peak_total_mb_<m>_n<n>`` is the high-water mark itself.
* ``test_rms_<m>_n<n>``: torque RMS on 1000 held-out states of the same distribution
  (``test_tau_std``: the zero predictor's).
* ``robot_log_<figure>_sparse_n<n>``: the log-scale sparse L-GP of issue 16, read from
  ``benchmarks/results/lgp_scale/lgp_scale.json`` when present (:func:`robot_log_figures`): *another
  data set* (the arm with drive friction, a 10-min 1 kHz log with estimated ``v``, ``vdot``), drawn
  as separate markers.

``--tiny`` (the default suite's run, never reported): ``n = 8``, every model with a token budget
(:data:`TINY_OPTIONS`), 50 test states and 20 queries; still one fresh process per job.

``crossover_<x>_<m1>_<m2>``: the first data size where the log-log interpolated curves of figure
``x`` of ``m1`` and ``m2`` cross (only when they do inside the sizes both measured);
``crossover_<x>_<m1>_<m2>_<k>``, ``k = 1, 2, …``: every crossing in order (``_1`` is the first).
Plot: ``efficiency.png`` (four log-log panels).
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

from drake_pigp.studies import Job, collect, derive_rng, run_study

SIZES = (50, 100, 200, 500, 1000)
#: the log-scale sizes, for the models whose cost grows linearly in n (:data:`SCALING_MODELS`).
LARGE_SIZES = (10_000, 100_000)
MODELS = ("lgp", "sparse", "delan", "gp")
#: linear in n (a fixed number of optimiser steps; a posterior on M inducing states): every size.
SCALING_MODELS = ("sparse", "delan")
#: the exact L-GP (an nN × nN torque Gram) and the black-box GP (N Grams of n × n) stop here.
EXACT_MAX_N = 1000
LGP_FIT_SAMPLES = 100
#: DeLaN's budget in optimiser steps, the same for every n (epochs = steps / minibatches per epoch,
#: :func:`delan_epochs`): see the module docstring for how it was chosen.
DELAN_STEPS = 10_000
FIT_OPTIONS = {"lgp": {"restarts": 1, "maxiter": 60, "max_fit_samples": LGP_FIT_SAMPLES},
               "gp": {"restarts": 1, "maxiter": 200, "max_fit_samples": EXACT_MAX_N}, "sparse": {},
               "delan": {"torque_scale": "pooled"}}
NUM_QUERIES = 200
NUM_TEST = 1000
SEED = 0
#: job revision: 2 = DeLaN's step budget, the GP's mean-only deploy path, the sparse row (jobs stored
#: by revision 1, without the key, are not reused for delan, gp and sparse).
REVISION = 2
TINY_OPTIONS = {"lgp": {"restarts": 1, "maxiter": 3, "max_fit_samples": 8}, "gp": {"restarts": 1, "maxiter": 3},
                "delan": {"width": 8, "depth": 1, "epochs": 5, "minibatch": 8},
                "sparse": {"maxiter": 3, "max_fit_samples": 8, "num_inducing": 8}}
TINY_SIZES, TINY_TEST, TINY_QUERIES = (8,), 50, 20
QUICK_SIZES, QUICK_LARGE_SIZES = (20, 40), (400,)
QUICK_OPTIONS = {"lgp": {"maxiter": 10, "max_fit_samples": 30}, "gp": {"maxiter": 20},
                 "sparse": {"maxiter": 10, "max_fit_samples": 30, "num_inducing": 20},
                 "delan": {"epochs": 200}}
#: the log-scale L-GP of issue 16, measured by ``benchmarks.lgp_scale`` on its own data set.
ROBOT_LOG_JSON = pathlib.Path(__file__).resolve().parent / "results" / "lgp_scale" / "lgp_scale.json"


def delan_epochs(n, minibatch=512, steps=DELAN_STEPS):
    """Epochs of ``steps`` AdamW steps on ``n`` samples: ``⌈steps / max(⌊n / minibatch⌋, 1)⌉`` (incomplete
    minibatches are dropped, fewer samples than ``minibatch`` are one batch)."""
    return -(-int(steps) // max(int(n) // int(minibatch), 1))


def sizes_of(model, sizes, large_sizes):
    """The study's sizes for ``model``: ``sizes`` for all, ``large_sizes`` too for :data:`SCALING_MODELS`."""
    return list(sizes) + (list(large_sizes) if model in SCALING_MODELS else [])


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


def job_options(model, n, quick=False, tiny=False):
    """The fit options of a job: :data:`FIT_OPTIONS`, DeLaN's :data:`DELAN_STEPS` as epochs at this
    ``n``, then :data:`QUICK_OPTIONS` or :data:`TINY_OPTIONS`."""
    options = dict(FIT_OPTIONS.get(model, {}))
    if model == "delan":
        options["epochs"] = delan_epochs(n, options.get("minibatch", 512))
    if quick:
        options.update(QUICK_OPTIONS.get(model, {}))
        if "max_fit_samples" in options:
            options["max_fit_samples"] = min(n, options["max_fit_samples"])
    if tiny:
        options.update(TINY_OPTIONS.get(model, {}))
    return options


def efficiency_job(model, n, quick, seed, tiny=False, revision=1):
    """Fit ``model`` on ``n`` arm samples in this (fresh) process; time it, a query, and the memory.

    ``tiny`` (passed only by ``--tiny``, so the other runs' job keys stay as they were):
    :data:`TINY_OPTIONS`, ``TINY_TEST`` test states and ``TINY_QUERIES`` queries. ``revision``:
    :data:`REVISION` for the jobs it changed (:func:`study_jobs`); the L-GP's jobs are unchanged."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks._models import fit_model

    q, v, vdot, tau = arm_samples(n, derive_rng(seed, "data", n))
    test = arm_samples(TINY_TEST if tiny else NUM_TEST, derive_rng(seed, "test"))
    num_queries = TINY_QUERIES if tiny else NUM_QUERIES
    options = job_options(model, n, quick, tiny)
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


TUNING_SEED, NUM_VALIDATION = 100, 500


def tune_delan(n, steps, torque_scale, learning_rate=1e-4, check_every=500, **options):
    """DeLaN's validation curve on the tuning data set: ``n`` samples of seed :data:`TUNING_SEED`
    (never reported), ``NUM_VALIDATION`` validation states of its own draw (not the test states).

    Returns ``{"val_rms": [...], "joint_rms_over_std": [...], ...}``: the validation torque RMS
    (N·m, all joints) every ``check_every`` steps and each joint's final RMS over its std."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from drake_pigp.models import DeepLagrangianNetwork
    from drake_pigp.models.delan import torque_loss_weights

    q, v, vdot, tau = arm_samples(n, derive_rng(TUNING_SEED, "data", n))
    val = arm_samples(NUM_VALIDATION, derive_rng(TUNING_SEED, "validation"))
    per_epoch = max(n // options.get("minibatch", 512), 1)
    c0 = time.process_time()
    model = DeepLagrangianNetwork.fit(q, v, vdot, tau, seed=TUNING_SEED, epochs=delan_epochs(n, steps=steps),
                                      validation=val, chunk=max(1, check_every // per_epoch), progress=False,
                                      torque_scale=torque_scale, learning_rate=learning_rate, **options)
    cpu_s = time.process_time() - c0
    # the validation loss is mean_b Σ_j err_j² w_j; with pooled weights (all equal) it is 7 w RMS²
    w = torque_loss_weights(tau, torque_scale)
    err = model.inverse_dynamics(*val[:3])[0] - val[3]
    out = {"n": n, "steps": steps, "torque_scale": torque_scale, "learning_rate": learning_rate, "fit_cpu_s": cpu_s,
           "val_tau_std": float(np.std(val[3])), "steps_per_check": max(1, check_every // per_epoch) * per_epoch,
           "best_step": model.info["best_epoch"] * per_epoch, "val_loss": model.info["validation_loss"],
           "best_val_rms": float(np.sqrt(np.mean(err**2))),
           "joint_rms_over_std": (np.sqrt(np.mean(err**2, axis=0)) / np.std(val[3], axis=0)).tolist()}
    if torque_scale == "pooled":
        out["val_rms"] = np.sqrt(np.asarray(out["val_loss"]) / (w[0] * tau.shape[1])).tolist()
    return out


def fresh_process_pool(max_workers=1):
    """Spawned workers that each run one job and exit: every job starts from a fresh process."""
    return cf.ProcessPoolExecutor(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"),
                                  max_tasks_per_child=1)


def crossovers(sizes, y1, y2):
    """Every ``n`` where the log-log linear interpolants of ``y1(n)`` and ``y2(n)`` cross, in order.

    A crossing is a sign change of ``log y1 − log y2`` inside an interval (at the log-linear root)
    or a measured size where they are equal."""
    x = np.log(np.asarray(sizes, dtype=float))
    d = np.log(np.asarray(y1, dtype=float)) - np.log(np.asarray(y2, dtype=float))
    found = []
    for i in range(len(x)):
        if d[i] == 0:
            found.append(float(sizes[i]))
        elif i + 1 < len(x) and d[i] * d[i + 1] < 0:
            t = d[i] / (d[i] - d[i + 1])
            found.append(float(np.exp(x[i] + t * (x[i + 1] - x[i]))))
    return found


def crossover(sizes, y1, y2):
    """The first of :func:`crossovers` (None if they never cross)."""
    found = crossovers(sizes, y1, y2)
    return found[0] if found else None


def figures_from_rows(rows, models, sizes):
    """The JSON figures of the stored rows: per (model, n) figures and every crossover of each pair."""
    figures = {"num_dof": 7, "lgp_fit_samples": LGP_FIT_SAMPLES, "models": ",".join(models),
               "test_tau_std": rows[0]["test_tau_std"] if rows else None, "delan_steps": DELAN_STEPS,
               "exact_max_n": EXACT_MAX_N}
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
                found = crossovers(ns, y1, y2)
                if found:
                    figures[f"crossover_{name}_{m1}_{m2}"] = found[0]  # the first (the key's meaning before)
                    for k, x in enumerate(found, start=1):
                        figures[f"crossover_{name}_{m1}_{m2}_{k}"] = x
    return figures


#: ``benchmarks.lgp_scale``'s keys of the log-scale sparse L-GP → this study's figure names.
ROBOT_LOG_KEYS = {"fit_s": "sparse_fit_s_n7_n{n}", "fit_cpu_s": "sparse_fit_cpu_s_n7_n{n}",
                  "predict_us": "sparse_query_us_n7_n{n}", "peak_mb": "sparse_peak_mb_n7_n{n}",
                  "test_rms": "sparse_rms_n7_n{n}"}


def robot_log_figures(path=ROBOT_LOG_JSON):
    """The sparse L-GP of issue 16 on its own data set (the 10-min 1 kHz log of the arm *with*
    drive friction, estimated ``v``, ``vdot``), read from ``benchmarks.lgp_scale``'s JSON:
    ``robot_log_<figure>_sparse_n<n>`` for each size it measured; ``{}`` when the file is absent.

    Its ``peak_mb`` is the fit's only (this study's also covers the queries) and its ``test_rms``
    is on that log's held-out true states, not on this study's uniform states."""
    path = pathlib.Path(path)
    if not path.exists():
        return {}
    stored = json.loads(path.read_text())
    sizes = sorted({int(k.rsplit("_n", 1)[1]) for k in stored if k.startswith("sparse_fit_s_n7_n")})
    out = {}
    for n in sizes:
        for name, key in ROBOT_LOG_KEYS.items():
            if key.format(n=n) in stored:
                out[f"robot_log_{name}_sparse_n{n}"] = stored[key.format(n=n)]
    if out:
        out["robot_log_source"] = str(path.name)
    return out


def study_jobs(models, sizes, large_sizes, quick=False, tiny=False):
    """One job per (model, n) of :func:`sizes_of`, small n first. The L-GP's jobs keep revision 1's
    keys (its job is unchanged); the others carry ``revision`` = :data:`REVISION`."""
    jobs = []
    for n in sorted(set(sizes) | set(large_sizes)):
        for m in models:
            if n not in sizes_of(m, sizes, large_sizes):
                continue
            params = {"n": n, "model": m, "quick": quick}
            if tiny:
                params["tiny"] = True  # absent otherwise: the stored runs' keys stay valid
            if m != "lgp":
                params["revision"] = REVISION
            jobs.append(Job(efficiency_job, params, SEED, name="efficiency"))
    return jobs


def plot(figures, models, sizes, out):
    """``efficiency.png``: fit time, prediction time and peak memory against n (log-log), one line per
    model, and the log-scale sparse L-GP of ``benchmarks.lgp_scale`` (another data set) as stars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from benchmarks._models import LABELS

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    panels = [("fit_s", "training time [s]"), ("predict_us", "prediction per state [µs]"),
              ("peak_mb", "peak memory rise [MB] (VmHWM)"), ("test_rms", "test torque RMS [N·m]")]
    for ax, (name, label) in zip(axes, panels):
        for i, m in enumerate(models):
            ns = [n for n in sizes if f"{name}_{m}_n{n}" in figures]
            if ns:
                ax.plot(ns, [max(figures[f"{name}_{m}_n{n}"], 1e-3) for n in ns], "o-", color=f"C{i}", label=LABELS[m])
        log_ns = sorted(int(k.rsplit("_n", 1)[1]) for k in figures if k.startswith(f"robot_log_{name}_sparse_n"))
        if log_ns:
            ax.plot(log_ns, [max(figures[f"robot_log_{name}_sparse_n{n}"], 1e-3) for n in log_ns], "*", ms=11,
                    color="k", label="sparse L-GP, robot log with friction\n(benchmarks.lgp_scale, other data)")
        if name == "test_rms" and figures.get("test_tau_std"):
            ax.axhline(figures["test_tau_std"], color="0.6", ls=":", lw=1, label="torque std (zero predictor)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training samples n")
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=7)
    axes[3].legend(fontsize=7)
    fig.suptitle("7-DoF arm (friction-free iiwa 14): cost against data size", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "efficiency.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    from benchmarks._models import LABELS, available

    parser = argparse.ArgumentParser(prog="python -m benchmarks.efficiency", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/efficiency"))
    parser.add_argument("--quick", action="store_true",
                        help=f"n in {QUICK_SIZES} (+ {QUICK_LARGE_SIZES} for the scaling models), lgp, sparse and "
                             "gp, small optimiser budgets")
    parser.add_argument("--tiny", action="store_true",
                        help="seconds: n = 8, every model with a token budget (the default test suite's run)")
    parser.add_argument("--models", nargs="+", default=None, choices=list(MODELS))
    parser.add_argument("--sizes", nargs="+", type=int, default=list(SIZES), help="sizes of every model")
    parser.add_argument("--large-sizes", nargs="*", type=int, default=list(LARGE_SIZES),
                        help=f"further sizes of the scaling models {SCALING_MODELS} only (none: '--large-sizes')")
    parser.add_argument("--robot-log", type=pathlib.Path, default=ROBOT_LOG_JSON,
                        help="benchmarks.lgp_scale's JSON, for the log-scale sparse L-GP's markers (if it exists)")
    parser.add_argument("--workers", type=int, default=1, help="simultaneous fresh processes (default 1)")
    parser.add_argument("--no-run", action="store_true", help="run nothing: gather the stored jobs (a partial study)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--tune-delan", nargs=3, metavar=("N", "STEPS", "SCALE"), default=None,
                        help="run only DeLaN's validation curve on the tuning set (SCALE per_joint or pooled) "
                             "into OUT/delan_tuning_n<N>_<SCALE>.json")
    args = parser.parse_args(argv)
    if args.tune_delan:
        n, steps, scale = int(args.tune_delan[0]), int(args.tune_delan[1]), args.tune_delan[2]
        result = tune_delan(n, steps, scale)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"delan_tuning_n{n}_{scale}.json").write_text(json.dumps(result, indent=1))
        print(json.dumps({k: v for k, v in result.items() if k not in ("val_loss", "val_rms")}))
        print("validation RMS every", result["steps_per_check"], "steps:", np.round(result.get("val_rms", []), 3).tolist())
        return result
    if args.quick and args.tiny:
        parser.error("--quick, --tiny: expected at most one of them")
    if args.quick:
        args.models = args.models or ["lgp", "sparse", "gp"]
        args.sizes, args.large_sizes = list(QUICK_SIZES), list(QUICK_LARGE_SIZES)
    if args.tiny:
        args.sizes, args.large_sizes = list(TINY_SIZES), []
    models = []
    for m in args.models or list(MODELS):
        if available(m):
            models.append(m)
        else:
            print(f"[efficiency] skipping {m}: its model is not importable here", file=sys.stderr)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    jobs = study_jobs(models, args.sizes, args.large_sizes, quick=args.quick, tiny=args.tiny)
    all_sizes = sorted(set(args.sizes) | set(args.large_sizes))
    directory = args.out / "efficiency_jobs"
    report = None
    if not args.no_run:
        with fresh_process_pool(args.workers) as executor:
            report = run_study(jobs, directory, executor=executor, progress=not args.no_progress)
    rows = collect(jobs, directory, missing="skip" if args.no_run else "raise")
    figures = figures_from_rows(rows, models, all_sizes)
    figures.update(num_jobs=len(jobs), num_stored=len(rows), num_run=0 if report is None else report.num_run)
    if not (args.quick or args.tiny):
        figures.update(robot_log_figures(args.robot_log))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "efficiency.json").write_text(json.dumps(figures, indent=1, sort_keys=True))
    print("\nmodel              n    fit [s]  fit CPU [s]  predict [µs]   peak [MB]   test RMS [N·m]")
    for m in models:
        for n in all_sizes:
            if f"fit_s_{m}_n{n}" not in figures:
                continue
            print(f"{LABELS[m]:14s} {n:7d} {figures[f'fit_s_{m}_n{n}']:9.3g} {figures[f'fit_cpu_s_{m}_n{n}']:11.3g} "
                  f"{figures[f'predict_us_{m}_n{n}']:13.3g} {figures[f'peak_mb_{m}_n{n}']:11.4g} "
                  f"{figures[f'test_rms_{m}_n{n}']:14.4g}")
    for n in sorted(int(k.rsplit("_n", 1)[1]) for k in figures if k.startswith("robot_log_fit_s_sparse_n")):
        get = lambda name: figures.get(f"robot_log_{name}_sparse_n{n}", float("nan"))  # noqa: E731
        print(f"{'sparse, log*':14s} {n:7d} {get('fit_s'):9.3g} {get('fit_cpu_s'):11.3g} {get('predict_us'):13.3g} "
              f"{get('peak_mb'):11.4g} {get('test_rms'):14.4g}")
    if any(k.startswith("robot_log_") for k in figures):
        print("* the sparse L-GP of benchmarks.lgp_scale on its own data (the robot log with friction): another "
              "data set; its peak is the fit's only")
    for name, value in figures.items():
        if name.startswith("crossover_"):
            print(f"{name}: n ≈ {value:.0f}")
    plot(figures, models, all_sizes, args.out)
    print(f"wrote {args.out / 'efficiency.json'} and efficiency.png ({figures['num_run']} of {len(jobs)} jobs run, "
          f"{len(rows)} stored)")
    return figures


if __name__ == "__main__":
    main()
