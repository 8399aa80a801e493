"""Monte-Carlo generalisation of the L-GP and its baselines on the conservative two-link (issue 12).

    python -m benchmarks.generalisation --out out/generalisation          # the study (see "Cost")
    python -m benchmarks.generalisation --out out/gen --all-cells          # the complete grid
    python -m benchmarks.generalisation --quick --out out/gen_quick        # seconds: the test suite's version
    python -m benchmarks.generalisation --out out/gen --dask 4             # the same jobs on a Dask local cluster

Seed 001, "Monte Carlo: Generalization Comparison": a conservative two-link pendulum; 8 random
data sets per data-set size ``D`` with ``q ∈ [−1, 1]^N``, ``q̇ = q̈ = 1``; evaluation on grids of
10⁶ points in ``(q, q̇, q̈) ∈ [−a, a]^{3N}``; metric the overall torque RMS error.

Setup (every choice here is fixed before any result is seen; nothing is tuned on a grid):

* Plant: the project's unit two-link (:func:`drake_pigp.plants.make_two_link_plant`) without
  damping: two uniform rods, ``m = 1 kg``, ``l = 1 m``, COM at ``l/2``, inertia ``m l²/12``,
  ``g = 10 m/s²``, ``q = 0`` hanging. The truth on the grids is the closed form
  :func:`two_link_inverse_dynamics` (checked against ``MultibodyPlant`` in the tests).
* Data families: ``"fixed"`` (the headline, the seed's reading) ``q ~ U[−1, 1]^2``,
  ``q̇ = q̈ = 1``; ``"uniform"``: ``q, q̇, q̈ ~ U[−1, 1]^2`` each. Data set ``i`` of size ``D`` is
  drawn from ``derive_rng(i, "data", family, D)``: every model and every noise level sees the
  same states.
* Torque noise ``s ∈ {0, 1, 10}`` % of the family's torque std per joint (:func:`torque_std`,
  10⁵ noise-free samples of the family): ``τ_meas = τ + (s/100) std_j ε``, one standard normal
  ``ε`` per data set shared by the noise levels (common random numbers).
* Grid: one seeded uniform sample ``u`` of ``num_grid_points`` points (10⁶ by default) in
  ``[−1, 1]^6``, the same for every job; the grid of extent ``a`` is ``a u`` (a random grid: a
  regular 10⁶-point lattice in 6-D has only 10 points per axis). Chunks of ``CHUNK`` points
  bound the memory.
* Scores per grid: torque RMS (every point); for models with a covariance (L-GP, ensemble, GP),
  the 95 % coverage of the noise-free torque by the latent marginal interval ``τ̂_j ± 1.96 σ_j``
  and the mean NLPD of a measurement with the data's noise variance ``σ² = ((s/100) std_j)²``
  (expected over the noise in closed form, :mod:`drake_pigp.metrics`; for ``s = 0`` the
  density of the noise-free torque) on the first ``num_uq_points`` grid points (10⁵ by default:
  the L-GP's covariance costs 10–25 times its batched mean per state).
* Models: :mod:`benchmarks._models` (``lgp``, ``delan``, ``ensemble``, ``mlp``, ``gp``); those
  that do not import here are skipped with a message.

One job of :mod:`drake_pigp.studies` = one (model, D, family, noise, data set): it draws its
data, trains, evaluates on every extent ``a`` and returns the scores (``rms_a1``, ...,
``coverage_a1``, ``nlpd_a1``, ``fit_s``, ``eval_s``). Results are kept per job in
``DIR/generalisation_jobs/``; rerunning the command computes only the missing jobs.

Figures (``DIR/generalisation.json``): ``num_datasets``, ``num_grid_points``, ``num_uq_points``;
``rms_<m>_D<D>_s<s>_a<a>`` (median over the data sets, headline family), with ``_mean``,
``_min``, ``_max`` variants and ``_uniform`` for the second family; ``coverage_<m>_...`` and
``nlpd_<m>_...`` likewise; ``rms_zero_a<a>`` (the RMS of the true torque: the zero predictor);
summaries ``lgp_over_delan_rms_a1``/``_a2`` (median over the data sets of the per-data-set ratio
at ``D = HEADLINE_D``, noise 0, headline family; only when DeLaN ran), ``coverage_lgp_a1``,
``coverage_ensemble_a1`` (same cell); ``fit_s_<m>_D<D>`` / ``eval_s_<m>_D<D>`` (median job
wall times) and ``fit_cpu_s_*`` / ``eval_cpu_s_*`` (the same in process CPU time, which a shared
machine disturbs less). Plots beside it: ``generalisation_rms_vs_a.png``, ``generalisation_rms_vs_D.png``,
``generalisation_coverage_vs_a.png``.

Cost: the default plan (:func:`study_jobs`) is the headline cell (family ``fixed``, noise 0) at
every ``D`` for every model but the ensemble; at ``HEADLINE_D`` only, the other noise levels and the
second family noise-free (:data:`SECOND_FAMILY_NOISES`); the ensemble at ``HEADLINE_D`` on the
headline family at :data:`ENSEMBLE_NOISES` only. ``--all-cells`` runs the full Cartesian grid.
The JSON states the measured cost: ``job_cpu_s_<m>_D<D>`` (median CPU seconds of one job),
``plan_cpu_s_estimate`` and ``full_grid_cpu_s_estimate`` (every job of the plan / of the full grid
at the median cost of its model and ``D``, or of the model's nearest measured ``D``; the
``*_jobs_without_estimate`` keys count jobs of models never measured), and
``full_grid_wall_h_w<W>``, that CPU time spread ideally over ``W`` workers (the jobs are
independent; no job is shorter than its own cost).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import pathlib
import sys
import time

import numpy as np

from drake_pigp.studies import Seeds, collect, derive_rng, job_grid, run_study

#: Two-link parameters (unit rods, no damping): masses, lengths, gravity.
MASSES, LENGTHS, GRAVITY = (1.0, 1.0), (1.0, 1.0), 10.0
NUM_DOF = 2
SEEDS = Seeds(tune=(100,), report=tuple(range(8)))  # nothing is tuned; the split is kept anyway
GRID_SEED = 1_000_003  # the evaluation grid's stream, apart from every data set's
SIZES = (10, 20, 50, 100, 200)
HEADLINE_D = 50
NOISES = (0, 1, 10)  # percent of the torque std
FAMILIES = ("fixed", "uniform")
EXTENTS = (1.0, 2.0, 3.0)
#: the default plan's cuts (``--all-cells`` lifts them): the ensemble (5 DeLaN trainings and
#: evaluations per job) on the headline family at these noise levels only; the second family
#: noise-free only. Both axes run at ``HEADLINE_D`` only.
ENSEMBLE_NOISES = (0, 10)
SECOND_FAMILY_NOISES = (0,)
#: worker counts for which the JSON states the full grid's ideal wall time (``full_grid_wall_h_w<W>``)
COST_WORKERS = (1, 2, 8, 32, 128)
NUM_GRID_POINTS = 1_000_000
NUM_UQ_POINTS = 100_000
CHUNK = 10_000
#: recorded in each job's result (not its key: the figures do not change): 2 = the L-GP's grid
#: mean through :class:`benchmarks._models.BatchedLagrangianGPMean` (1, absent: the per-state
#: NumPy loop, ~20x slower). Cost estimates use a cell's newest jobs only.
EVAL_VERSION = 2


# --- the truth ------------------------------------------------------------------------------------
def two_link_inverse_dynamics(q, v, vdot, masses=MASSES, lengths=LENGTHS, gravity=GRAVITY):
    """``τ = M(q) q̈ + C(q, q̇) q̇ + g(q)`` of the undamped rod two-link, batched: (b, 2) each.

    ``M`` and ``g`` as in :func:`drake_pigp.plants.two_link_closed_form`; with
    ``h = m2 l1 lc2 sin q2`` the Coriolis/centrifugal torque is
    ``C q̇ = (−h (2 q̇1 q̇2 + q̇2²), h q̇1²)``.
    """
    (m1, m2), (l1, l2) = masses, lengths
    q, v, vdot = (np.asarray(x, dtype=float) for x in (q, v, vdot))
    lc1, lc2 = 0.5 * l1, 0.5 * l2
    i1, i2 = m1 * l1**2 / 12.0, m2 * l2**2 / 12.0
    c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    m11 = m1 * lc1**2 + i1 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i2
    m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    m22 = m2 * lc2**2 + i2
    h = m2 * l1 * lc2 * s2
    s12 = np.sin(q[:, 0] + q[:, 1])
    g1 = (m1 * lc1 + m2 * l1) * gravity * np.sin(q[:, 0]) + m2 * lc2 * gravity * s12
    g2 = m2 * lc2 * gravity * s12
    tau1 = m11 * vdot[:, 0] + m12 * vdot[:, 1] - h * (2 * v[:, 0] * v[:, 1] + v[:, 1] ** 2) + g1
    tau2 = m12 * vdot[:, 0] + m22 * vdot[:, 1] + h * v[:, 0] ** 2 + g2
    return np.stack([tau1, tau2], axis=1)


# --- data and grid --------------------------------------------------------------------------------
def draw_states(rng, n, family):
    """``(q, q̇, q̈)`` of ``n`` samples of ``family`` (``"fixed"``: q̇ = q̈ = 1; ``"uniform"``)."""
    if family not in FAMILIES:
        raise ValueError(f"family: expected one of {FAMILIES}, found {family!r}")
    q = rng.uniform(-1.0, 1.0, (n, NUM_DOF))
    if family == "fixed":
        return q, np.ones((n, NUM_DOF)), np.ones((n, NUM_DOF))
    return q, rng.uniform(-1.0, 1.0, (n, NUM_DOF)), rng.uniform(-1.0, 1.0, (n, NUM_DOF))


def torque_std(family, num_samples=100_000):
    """Per-joint std (2,) of the noise-free torque over ``family``: the unit of the noise levels."""
    q, v, vdot = draw_states(derive_rng(GRID_SEED, "torque_std", family), num_samples, family)
    return two_link_inverse_dynamics(q, v, vdot).std(axis=0)


def make_dataset(seed, D, family, noise):
    """Data set ``seed`` of size ``D``: ``(q, q̇, q̈, τ_meas)`` and the noise std per joint (2,)."""
    q, v, vdot = draw_states(derive_rng(seed, "data", family, D), D, family)
    sigma = noise / 100.0 * torque_std(family)
    eps = derive_rng(seed, "noise", family, D).standard_normal((D, NUM_DOF))
    return q, v, vdot, two_link_inverse_dynamics(q, v, vdot) + sigma * eps, sigma


def grid_chunks(num_points, chunk=CHUNK):
    """The unit grid ``u ∈ [−1, 1]^6`` as ``(q, q̇, q̈)`` chunks; chunk ``k`` from its own stream."""
    for k, start in enumerate(range(0, num_points, chunk)):
        u = derive_rng(GRID_SEED, "grid", chunk, k).uniform(-1.0, 1.0, (min(chunk, num_points - start), 3 * NUM_DOF))
        yield u[:, :NUM_DOF], u[:, NUM_DOF:2 * NUM_DOF], u[:, 2 * NUM_DOF:]


def _a_key(a):
    return f"a{a:g}".replace(".", "p")


# --- one job --------------------------------------------------------------------------------------
#: smaller optimiser budgets of ``--quick`` (the test suite's run; never reported)
QUICK_OPTIONS = {"lgp": {"restarts": 1, "maxiter": 30}, "gp": {"restarts": 1, "maxiter": 50}}


def generalisation_job(model, D, family, noise, grid_points, uq_points, extents, quick, seed):
    """Train ``model`` on data set ``seed`` and score it on every grid ``a u``, ``a`` in ``extents``.

    ``quick``: the registry's models with :data:`QUICK_OPTIONS` (smaller budgets, for tests).
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks._models import fit_model
    from drake_pigp.metrics import gaussian_nlpd, interval_coverage

    q, v, vdot, tau, sigma = make_dataset(seed, D, family, noise)
    t0, c0 = time.perf_counter(), time.process_time()
    predictor = fit_model(model, q, v, vdot, tau, seed=seed, **(QUICK_OPTIONS.get(model, {}) if quick else {}))
    fit_s, fit_cpu_s = time.perf_counter() - t0, time.process_time() - c0

    t0, c0 = time.perf_counter(), time.process_time()
    sq_err = dict.fromkeys(extents, 0.0)
    sq_true = dict.fromkeys(extents, 0.0)
    covered = dict.fromkeys(extents, 0.0)
    nlpd = dict.fromkeys(extents, 0.0)
    uq_seen = 0
    for qu, vu, au in grid_chunks(grid_points):
        b = qu.shape[0]
        uq = predictor.has_covariance and uq_seen < uq_points
        for a in extents:
            qa, va, aa = a * qu, a * vu, a * au
            truth = two_link_inverse_dynamics(qa, va, aa)
            if uq:
                mean, cov = predictor.torque_and_cov(qa, va, aa)
                covered[a] += b * interval_coverage(mean, cov, truth)
                nlpd[a] += b * gaussian_nlpd(mean, cov, truth, noise_var=sigma**2)
            else:
                mean = predictor.torque(qa, va, aa)
            sq_err[a] += float(np.sum((mean - truth) ** 2))
            sq_true[a] += float(np.sum(truth**2))
        uq_seen += b if uq else 0
    out = {"fit_s": fit_s, "eval_s": time.perf_counter() - t0, "fit_cpu_s": fit_cpu_s,
           "eval_cpu_s": time.process_time() - c0, "num_uq_scored": uq_seen, "eval_version": EVAL_VERSION}
    n_entries = grid_points * NUM_DOF
    for a in extents:
        key = _a_key(a)
        out[f"rms_{key}"] = float(np.sqrt(sq_err[a] / n_entries))
        out[f"rms_zero_{key}"] = float(np.sqrt(sq_true[a] / n_entries))
        if predictor.has_covariance:
            out[f"coverage_{key}"] = covered[a] / uq_seen
            out[f"nlpd_{key}"] = nlpd[a] / uq_seen
    return out


# --- the plan -------------------------------------------------------------------------------------
def study_jobs(models, sizes=SIZES, noises=NOISES, families=FAMILIES, seeds=SEEDS.report,
               grid_points=NUM_GRID_POINTS, uq_points=NUM_UQ_POINTS, extents=EXTENTS, headline_D=HEADLINE_D,
               all_cells=False, quick=False):
    """The jobs (``all_cells``: the full Cartesian grid). The default plan:

    * the headline cell (``fixed``, noise 0) at every ``D`` for every model but the ensemble;
    * at ``headline_D`` only: the other noise levels of the headline family, and the second family
      at :data:`SECOND_FAMILY_NOISES`, for every model but the ensemble;
    * the ensemble at ``headline_D``, headline family, :data:`ENSEMBLE_NOISES` only.
    """
    common = dict(grid_points=[grid_points], uq_points=[uq_points], extents=[tuple(float(a) for a in extents)],
                  quick=[bool(quick)])
    jobs = []
    for model in models:
        cells = []
        for family in families:
            for noise in noises:
                for D in sizes:
                    if all_cells or in_default_plan(model, D, family, noise, headline_D):
                        cells.append((family, noise, D))
        for family, noise, D in cells:
            jobs += job_grid(generalisation_job, seeds=seeds, name="generalisation", model=[model], D=[D],
                             family=[family], noise=[noise], **common)
    return jobs


def in_default_plan(model, D, family, noise, headline_D=HEADLINE_D):
    """Whether the cell (model, D, family, noise) is in the default plan (:func:`study_jobs`)."""
    if model == "ensemble":
        return D == headline_D and family == FAMILIES[0] and noise in ENSEMBLE_NOISES
    if family == FAMILIES[0] and noise == 0:
        return True
    return D == headline_D and (family == FAMILIES[0] or noise in SECOND_FAMILY_NOISES)


def job_cost_s(rows):
    """``{(model, D): median CPU seconds of a job}`` (fit + evaluation) over the stored jobs of the
    newest :data:`EVAL_VERSION` present for that model and ``D``."""
    costs = {}
    for r in rows:
        costs.setdefault((r["model"], r["D"]), []).append((r.get("eval_version", 1), r["fit_cpu_s"] + r["eval_cpu_s"]))
    newest = {cell: max(v for v, _ in c) for cell, c in costs.items()}
    return {cell: float(np.median([x for v, x in c if v == newest[cell]])) for cell, c in costs.items()}


def estimate_cpu_s(jobs, costs):
    """``(estimated CPU seconds of jobs, number of jobs without an estimate)``: each job costs the
    median measured job of its model and ``D``, or of the model's nearest measured ``D`` (log scale)."""
    total, unknown = 0.0, 0
    for job in jobs:
        model, D = job.kwargs["model"], job.kwargs["D"]
        measured = [d for (m, d) in costs if m == model]
        if not measured:
            unknown += 1
            continue
        nearest = min(measured, key=lambda d: (abs(np.log(d / D)), -d))
        total += costs[(model, nearest)]
    return total, unknown


# --- figures --------------------------------------------------------------------------------------
def _cell(rows, model, D, family, noise):
    return [r for r in rows if r["model"] == model and r["D"] == D and r["family"] == family and r["noise"] == noise]


def figures_from_rows(rows, models, sizes, noises, families, extents, headline_D, num_datasets):
    """The flat JSON of the study from its job table (medians over the data sets, module docstring)."""
    figures = {"num_datasets": num_datasets, "num_grid_points": rows[0]["grid_points"] if rows else 0,
               "num_uq_points": rows[0]["uq_points"] if rows else 0, "headline_D": headline_D,
               "headline_family": FAMILIES[0], "models": ",".join(models)}
    for a in extents:
        zero = [r[f"rms_zero_{_a_key(a)}"] for r in rows if r["family"] == FAMILIES[0]]
        if zero:
            figures[f"rms_zero_{_a_key(a)}"] = float(np.median(zero))
    for model in models:
        for D in sizes:
            cost = _cell(rows, model, D, FAMILIES[0], 0) or [r for r in rows if r["model"] == model and r["D"] == D]
            if cost:
                figures[f"fit_s_{model}_D{D}"] = float(np.median([r["fit_s"] for r in cost]))
                figures[f"eval_s_{model}_D{D}"] = float(np.median([r["eval_s"] for r in cost]))
                figures[f"fit_cpu_s_{model}_D{D}"] = float(np.median([r["fit_cpu_s"] for r in cost]))
                figures[f"eval_cpu_s_{model}_D{D}"] = float(np.median([r["eval_cpu_s"] for r in cost]))
            for family in families:
                suffix = "" if family == FAMILIES[0] else f"_{family}"
                for noise in noises:
                    cell = _cell(rows, model, D, family, noise)
                    if not cell:
                        continue
                    figures[f"num_datasets_{model}_D{D}_s{noise}{suffix}"] = len(cell)  # < num_datasets: partial
                    for a in extents:
                        for metric in ("rms", "coverage", "nlpd"):
                            values = [r.get(f"{metric}_{_a_key(a)}") for r in cell]
                            if any(x is None for x in values):
                                continue
                            name = f"{metric}_{model}_D{D}_s{noise}_{_a_key(a)}"
                            figures[name + suffix] = float(np.median(values))
                            figures[name + "_mean" + suffix] = float(np.mean(values))
                            figures[name + "_min" + suffix] = float(np.min(values))
                            figures[name + "_max" + suffix] = float(np.max(values))
    # summaries at the headline cell
    for a in extents[:2]:
        lgp = {r["seed"]: r[f"rms_{_a_key(a)}"] for r in _cell(rows, "lgp", headline_D, FAMILIES[0], 0)}
        delan = {r["seed"]: r[f"rms_{_a_key(a)}"] for r in _cell(rows, "delan", headline_D, FAMILIES[0], 0)}
        paired = sorted(set(lgp) & set(delan))
        if paired:
            figures[f"lgp_over_delan_rms_{_a_key(a)}"] = float(np.median([lgp[s] / delan[s] for s in paired]))
    a1 = _a_key(extents[0])
    for model in ("lgp", "ensemble", "gp"):
        cell = _cell(rows, model, headline_D, FAMILIES[0], 0)
        if cell and f"coverage_{a1}" in cell[0]:
            figures[f"coverage_{model}_{a1}"] = float(np.median([r[f"coverage_{a1}"] for r in cell]))
    return figures


def print_table(figures, models, sizes, noises, families, extents, headline_D):
    from benchmarks._models import LABELS

    akeys = [_a_key(a) for a in extents]
    print(f"\ntorque RMS [N·m], median over {figures['num_datasets']} data sets, family '{FAMILIES[0]}', "
          f"noise 0, {figures['num_grid_points']} grid points")
    print("model".ljust(16) + "D".rjust(5) + "".join(f"{k:>11s}" for k in akeys))
    print("zero".ljust(16) + "".rjust(5) + "".join(f"{figures.get(f'rms_zero_{k}', np.nan):11.4g}" for k in akeys))
    for m in models:
        for D in sizes:
            vals = [figures.get(f"rms_{m}_D{D}_s0_{k}") for k in akeys]
            if all(x is None for x in vals):
                continue
            print(LABELS[m].ljust(16) + f"{D:5d}" + "".join(f"{x:11.4g}" if x is not None else f"{'-':>11s}" for x in vals))
    print(f"\nD = {headline_D}: RMS (coverage, NLPD) at {akeys[0]} per noise level and family")
    for m in models:
        for family in families:
            suffix = "" if family == FAMILIES[0] else f"_{family}"
            for s in noises:
                rms = figures.get(f"rms_{m}_D{headline_D}_s{s}_{akeys[0]}{suffix}")
                if rms is None:
                    continue
                cov = figures.get(f"coverage_{m}_D{headline_D}_s{s}_{akeys[0]}{suffix}")
                nl = figures.get(f"nlpd_{m}_D{headline_D}_s{s}_{akeys[0]}{suffix}")
                extra = "" if cov is None else f"   coverage {cov:.3f}   NLPD {nl:.3g}"
                print(f"{LABELS[m]:16s} {family:8s} s = {s:2d} %   RMS {rms:.4g}{extra}")


def _legend(ax, axes):
    """One legend on ``ax`` with every labelled line of ``axes`` (a model may lack a panel)."""
    handles = {}
    for other in axes:
        for handle, label in zip(*other.get_legend_handles_labels()):
            handles.setdefault(label, handle)
    ax.legend(handles.values(), handles.keys(), fontsize=7)


def plot(figures, models, sizes, extents, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from benchmarks._models import LABELS

    akeys = [_a_key(a) for a in extents]
    sizes = [D for D in sizes if any(f"rms_{m}_D{D}_s0_{akeys[0]}" in figures for m in models)]
    # a panel per D, at least 5 inches in all: the two-line title must fit over a single panel
    fig, axes = plt.subplots(1, max(len(sizes), 1), figsize=(max(3.2 * len(sizes), 5.0), 3.6), sharey=True,
                             squeeze=False, layout="constrained")
    for ax, D in zip(axes[0], sizes):
        ax.plot(extents, [figures.get(f"rms_zero_{k}") for k in akeys], "k:", label="zero predictor")
        for i, m in enumerate(models):
            med = [figures.get(f"rms_{m}_D{D}_s0_{k}") for k in akeys]
            if any(x is None for x in med):
                continue
            lo = [figures[f"rms_{m}_D{D}_s0_{k}_min"] for k in akeys]
            hi = [figures[f"rms_{m}_D{D}_s0_{k}_max"] for k in akeys]
            ax.plot(extents, med, "o-", color=f"C{i}", label=LABELS[m])
            ax.fill_between(extents, lo, hi, color=f"C{i}", alpha=0.2)
        ax.axvspan(0, 1, color="0.9", zorder=0)
        ax.set_xlim(min(extents) * 0.9, max(extents) * 1.05)
        ax.set_yscale("log")
        ax.set_xlabel("grid extent a")
        ax.set_title(f"D = {D}")
    axes[0][0].set_ylabel("torque RMS [N·m] (median, min–max)")
    _legend(axes[0][-1], axes[0])
    fig.suptitle("two-link, q̇ = q̈ = 1 data, noise 0: torque error on [−a, a]^6\n"
                 "(shaded: the data's q range)", fontsize=9)
    fig.savefig(out / "generalisation_rms_vs_a.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, len(extents), figsize=(3.4 * len(extents), 3.4), sharey=True, squeeze=False,
                             layout="constrained")
    for ax, k in zip(axes[0], akeys):
        for i, m in enumerate(models):
            Ds = [D for D in sizes if f"rms_{m}_D{D}_s0_{k}" in figures]
            if Ds:
                ax.plot(Ds, [figures[f"rms_{m}_D{D}_s0_{k}"] for D in Ds], "o-", color=f"C{i}", label=LABELS[m])
        if f"rms_zero_{k}" in figures:
            ax.axhline(figures[f"rms_zero_{k}"], color="k", ls=":", label="zero predictor")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(sizes, [str(D) for D in sizes])  # the measured sizes, no crowded minor labels
        ax.minorticks_off()
        ax.set_xlabel("data-set size D")
        ax.set_title(k.replace("a", "a = "))
    axes[0][0].set_ylabel("torque RMS [N·m] (median)")
    _legend(axes[0][-1], axes[0])
    fig.suptitle("two-link, q̇ = q̈ = 1 data, noise 0: torque error against the data-set size", fontsize=9)
    fig.savefig(out / "generalisation_rms_vs_D.png", dpi=110)
    plt.close(fig)

    # coverage: a panel per noise level (headline family); a line per model and D
    noises = sorted({int(name.split("_s")[1].split("_")[0]) for name in figures
                     if name.startswith("coverage_") and "_D" in name and not name.endswith(("_mean", "_min", "_max"))
                     and "_uniform" not in name}) or [0]
    fig, axes = plt.subplots(1, len(noises), figsize=(max(3.6 * len(noises), 5.0), 3.6), sharey=True, squeeze=False,
                             layout="constrained")
    for ax, s in zip(axes[0], noises):
        for i, m in enumerate(models):
            for j, D in enumerate(sizes):
                cov = [figures.get(f"coverage_{m}_D{D}_s{s}_{k}") for k in akeys]
                if any(x is None for x in cov):
                    continue
                ax.plot(extents, cov, ["o-", "s--", "^:", "v-.", "d-"][j % 5], color=f"C{i}",
                        label=f"{LABELS[m]}, D = {D}")
        ax.axhline(0.95, color="k", lw=0.8)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("grid extent a")
        ax.set_title(f"noise {s} % of the torque std", fontsize=9)
    axes[0][0].set_ylabel("95 % interval coverage (median)")
    _legend(axes[0][-1], axes[0])
    fig.savefig(out / "generalisation_coverage_vs_a.png", dpi=110)
    plt.close(fig)


# --- command line ---------------------------------------------------------------------------------
def main(argv=None):
    from benchmarks._models import MODELS, available

    parser = argparse.ArgumentParser(prog="python -m benchmarks.generalisation", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/generalisation"))
    parser.add_argument("--quick", action="store_true",
                        help="tiny grid (2000 points), D in (10, 20), 2 data sets, lgp and gp (the test suite's run)")
    parser.add_argument("--models", nargs="+", default=None, choices=list(MODELS),
                        help="default: every registered model (--quick: lgp and gp)")
    parser.add_argument("--sizes", nargs="+", type=int, default=list(SIZES))
    parser.add_argument("--noises", nargs="+", type=int, default=list(NOISES), help="percent of the torque std")
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    parser.add_argument("--extents", nargs="+", type=float, default=list(EXTENTS))
    parser.add_argument("--datasets", type=int, default=len(SEEDS.report))
    parser.add_argument("--grid-points", type=int, default=NUM_GRID_POINTS)
    parser.add_argument("--uq-points", type=int, default=NUM_UQ_POINTS)
    parser.add_argument("--headline-D", type=int, default=HEADLINE_D)
    parser.add_argument("--all-cells", action="store_true", help="the full Cartesian grid (no cuts)")
    parser.add_argument("--workers", type=int, default=None, help="process-pool size (default: all cores)")
    parser.add_argument("--dask", type=int, default=0, metavar="N", help="run on a Dask local cluster of N processes")
    parser.add_argument("--in-process", action="store_true",
                        help="run the jobs one by one in this process (a thread; for tests: no worker start-up)")
    parser.add_argument("--no-run", action="store_true",
                        help="run nothing: gather the jobs already stored (a partial study) into the JSON and plots")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.models = args.models or ["lgp", "gp"]
        args.sizes, args.datasets, args.grid_points, args.uq_points = [10, 20], 2, 2000, 1000
        args.noises, args.families, args.headline_D = [0, 10], ["fixed"], 10
    if args.datasets > len(SEEDS.report):
        parser.error(f"--datasets: at most {len(SEEDS.report)}")
    models = []
    for m in args.models or list(MODELS):
        if available(m):
            models.append(m)
        else:
            print(f"[generalisation] skipping {m}: drake_pigp.models.delan is not importable here", file=sys.stderr)
    seeds = SEEDS.report[: args.datasets]
    jobs = study_jobs(models, args.sizes, args.noises, args.families, seeds, args.grid_points, args.uq_points,
                      args.extents, args.headline_D, args.all_cells, args.quick)
    directory = args.out / "generalisation_jobs"
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    print(f"[generalisation] {len(jobs)} jobs ({', '.join(models)}) in {directory}", flush=True)
    if args.no_run:
        report = None
    elif args.dask:
        from distributed import Client, LocalCluster

        with LocalCluster(n_workers=args.dask, threads_per_worker=1) as cluster, Client(cluster) as client:
            report = run_study(jobs, directory, executor=client.get_executor(), progress=not args.no_progress)
    elif args.in_process:
        with cf.ThreadPoolExecutor(max_workers=1) as executor:
            report = run_study(jobs, directory, executor=executor, progress=not args.no_progress)
    else:
        report = run_study(jobs, directory, max_workers=args.workers, progress=not args.no_progress)
    rows = collect(jobs, directory, include_elapsed=True, missing="skip" if args.no_run else "raise")
    figures = figures_from_rows(rows, models, args.sizes, args.noises, args.families, args.extents,
                                args.headline_D, len(seeds))
    figures.update(num_jobs=len(jobs), num_stored=len(rows), num_run=0 if report is None else report.num_run,
                   job_wall_s=float(sum(r["elapsed_s"] for r in rows)),
                   job_cpu_s=float(sum(r["fit_cpu_s"] + r["eval_cpu_s"] for r in rows)))
    # what this plan and the full grid cost, from the jobs measured here (module docstring, "Cost")
    costs = job_cost_s(rows)
    figures.update({f"job_cpu_s_{m}_D{D}": c for (m, D), c in costs.items()})
    full = study_jobs(models, args.sizes, args.noises, args.families, seeds, args.grid_points, args.uq_points,
                      args.extents, args.headline_D, all_cells=True, quick=args.quick)
    plan_cpu, plan_unknown = estimate_cpu_s(jobs, costs)
    full_cpu, full_unknown = estimate_cpu_s(full, costs)
    figures.update(plan_cpu_s_estimate=plan_cpu, plan_jobs_without_estimate=plan_unknown,
                   full_grid_num_jobs=len(full), full_grid_cpu_s_estimate=full_cpu,
                   full_grid_jobs_without_estimate=full_unknown,
                   **{f"full_grid_wall_h_w{w}": full_cpu / w / 3600.0 for w in COST_WORKERS})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "generalisation.json").write_text(json.dumps(figures, indent=1, sort_keys=True))
    print_table(figures, models, args.sizes, args.noises, args.families, args.extents, args.headline_D)
    plot(figures, models, args.sizes, args.extents, args.out)
    print(f"\nwrote {args.out / 'generalisation.json'} and 3 PNG plots beside it "
          f"({figures['num_run']} of {len(jobs)} jobs run, {len(rows)} stored)")
    return figures


if __name__ == "__main__":
    main()
