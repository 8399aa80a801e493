"""The L-GP at robot-log scale (issue 16): the exact and the sparse L-GP on a ten-minute 1 kHz log.

    python -m benchmarks.lgp_scale --out out/lgp_scale            # the issue's sizes
    python -m benchmarks.lgp_scale --quick --out out/lgp_quick    # tiny sizes (the test suite's run)

**Data** (:mod:`drake_pigp.plants.robot_log`, cached in ``--logs`` (default ``DIR/logs/``)): the 7-DoF arm with viscous
damping, rotor inertia and Stribeck-Coulomb drive friction, tracking a band-limited excitation,
logged at 1 kHz with a quantised, noisy encoder and a noisy torque; ``v``, ``vdot`` estimated from
the encoder by Savitzky-Golay. Training: a :data:`TRAIN_DURATION` log of excitation seed
:data:`TRAIN_SEED`; held-out: a :data:`TEST_DURATION` log of another excitation (seed
:data:`TEST_SEED`), of which :data:`NUM_TEST` rows are the test set -- never used for fitting or for
any choice. The models train on what a user has: encoder ``q``, estimated ``v``, ``vdot``, noisy
``tau``. Training sets are ``n`` rows drawn uniformly from the training log
(``derive_rng(SEED, "train", n)``); the exact and the sparse model at the same ``n`` get the same rows.

**Models**: :class:`~drake_pigp.models.LagrangianGP` (exact) and
``drake_pigp.models.SparseLagrangianGP`` (imported inside the sparse job; the sparse parts are
skipped while the class is missing), both without a prior, ``dissipation="viscous_coulomb"`` with the
drives' sign width, ``equilibrium=True`` at ``q = 0`` (the arm's gravity torque there is ~0.02 N m):
:data:`EXACT_OPTIONS`, :data:`SPARSE_OPTIONS`. The exact L-GP trains its hyperparameters on a seeded
subsample of ``max_fit_samples`` and is conditioned on all ``n`` (``LagrangianGP.fit``).

**Jobs**: one (model, n) per *fresh* spawned process, one at a time (:mod:`drake_pigp.studies`,
results stored per job in ``DIR/lgp_scale_jobs/``, a rerun skips finished jobs), as in
:mod:`benchmarks.efficiency` (whose :class:`~benchmarks.efficiency.PeakMemory` it reuses).

**Figures** (``DIR/lgp_scale.json``; ``<m>`` = ``exact`` or ``sparse``):

* ``<m>_fit_s_n7_n<n>`` / ``<m>_fit_cpu_s_n7_n<n>``: wall / process-CPU time of ``fit`` in the
  fresh process (JIT compilation included); ``<m>_peak_mb_n7_n<n>``: the rise of the resident set's
  high-water mark during the fit (``PeakMemory``).
* ``<m>_rms_n7_n<n>``: held-out torque RMS (N m, all joints) of the mean torque (:func:`mean_torque`) at the
  test rows' *true* states against their true torques (the model's error); ``<m>_rms_measured_n7_n<n>``
  the same at the estimated states against the logged torques (what a user can measure; it contains
  the torque noise and the estimates' errors).
* ``sparse_over_exact_rms_n7_n<n>``: ``sparse_rms / exact_rms`` on the same ``n`` samples;
  ``sparse_exact_hp_over_exact_rms_n7_n<n>``: the same with the sparse model conditioned with the exact
  model's hyperparameters (the inducing approximation alone).
* ``exact_query_us_n7_n<n>`` (the exact model's hyperparameters conditioned on ``n`` of its rows) and
  ``sparse_query_us_n7``: median wall time of one single-state mean-torque query of the *compiled*
  evaluator over :data:`NUM_QUERIES` test states, after a warm-up.
* Guarantee residuals of the largest model of each kind (:func:`quadratic_form_error`,
  :func:`potential_at_anchor`, :func:`gravity_at_anchor`, :func:`energy_drift`):
  ``<m>_quadratic_form_err``, ``<m>_V0``, ``<m>_gradV0``, ``<m>_energy_drift`` (and
  ``<m>_energy_drift_rtol1e-6``: integrator error falls with the tolerance); for the largest sparse
  model, loaded back from its file, the same guarantees on the vector field by autodiff
  (:func:`structure_residuals`): ``sparse_skew_err`` (``dM̂/dt - 2Ĉ`` skew), ``sparse_power_residual``
  (``dÊ/dt = 0`` of the unforced undamped model) and ``sparse_V_evaluation_err`` (the rounding of one
  evaluation of ``V̂``, against which ``sparse_V0`` is judged).
* ``log_generation_s`` / ``log_generation_cpu_s``: time to simulate the training log (when this run
  generated it; from the cache's record otherwise), ``log_*``: the log's size and the filter's errors.

Plot ``lgp_scale.png``: held-out RMS and fit time against ``n``, and an excerpt of the estimated
against the true acceleration.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

from benchmarks.efficiency import PeakMemory, fresh_process_pool
from drake_pigp.studies import collect, derive_rng, job_grid, run_study

SEED = 0
TRAIN_SEED, TEST_SEED = 1, 2
TRAIN_DURATION, TEST_DURATION = 600.0, 60.0
EXACT_SIZE, SPARSE_SIZES, EXACT_QUERY_SIZE = 2000, (2000, 100_000), 500
NUM_TEST, NUM_QUERIES = 2000, 200
COULOMB_WIDTH = 0.02  # the drives' sign width (rad/s), known to the engineer
EXACT_OPTIONS = {"dissipation": "viscous_coulomb", "coulomb_width": COULOMB_WIDTH, "equilibrium": True,
                 "restarts": 1, "maxiter": 60, "max_fit_samples": 200}
SPARSE_OPTIONS = {"dissipation": "viscous_coulomb", "coulomb_width": COULOMB_WIDTH, "equilibrium": True,
                  "restarts": 1, "num_inducing": 256}
QUICK = {"train_duration": 4.0, "test_duration": 2.0, "exact_size": 80, "sparse_sizes": (80, 400),
         "exact_query_size": 30, "num_test": 200, "num_queries": 20,
         "exact": {"maxiter": 5, "max_fit_samples": 30}, "sparse": {"maxiter": 5, "max_fit_samples": 40,
                                                                    "num_inducing": 20},
         "energy_duration": 0.3}
ENERGY_DURATION = 3.0


def plan(quick):
    """The sizes and durations of a run: the issue's, or :data:`QUICK`'s."""
    p = {"train_duration": TRAIN_DURATION, "test_duration": TEST_DURATION, "exact_size": EXACT_SIZE,
         "sparse_sizes": SPARSE_SIZES, "exact_query_size": EXACT_QUERY_SIZE, "num_test": NUM_TEST,
         "num_queries": NUM_QUERIES, "exact": {}, "sparse": {}, "energy_duration": ENERGY_DURATION}
    if quick:
        p.update(QUICK)
    return p


# --- data ----------------------------------------------------------------------------------------
def log_paths(logs_dir, quick):
    p = plan(quick)
    logs_dir = pathlib.Path(logs_dir)
    return (logs_dir / f"train_seed{TRAIN_SEED}_{p['train_duration']:g}s.npz",
            logs_dir / f"test_seed{TEST_SEED}_{p['test_duration']:g}s.npz")


def make_logs(logs_dir, quick):
    """``(train, test)`` logs, simulated once and cached (:func:`~drake_pigp.plants.cached_robot_log`)."""
    from drake_pigp.plants.robot_log import cached_robot_log

    p = plan(quick)
    train_path, test_path = log_paths(logs_dir, quick)
    return (cached_robot_log(train_path, p["train_duration"], TRAIN_SEED),
            cached_robot_log(test_path, p["test_duration"], TEST_SEED))


def training_rows(train, n):
    """The ``n`` rows of the training log both models train on at this ``n``."""
    return train.subsample(n, derive_rng(SEED, "train", n))


def test_rows(test, num_test):
    return test.subsample(num_test, derive_rng(SEED, "test"))


def log_figures(train, test):
    """The log's size and the Savitzky-Golay estimates' errors against the simulated truth."""
    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    return {"log_train_samples": int(train.num_samples), "log_train_duration_s": train.duration,
            "log_test_samples": int(test.num_samples), "log_rate_hz": 1.0 / float(train.info["settings"]["dt"]),
            "log_generation_s": float(train.info["generation_s"]),
            "log_generation_cpu_s": float(train.info.get("generation_cpu_s", float("nan"))),
            "log_v_est_rms_err": rms(train.v - train.v_true), "log_v_rms": rms(train.v_true),
            "log_vdot_est_rms_err": rms(train.vdot - train.vdot_true), "log_vdot_rms": rms(train.vdot_true),
            "log_tau_noise_rms": rms(train.tau - train.tau_true), "test_tau_std": float(np.std(test.tau_true))}


# --- guarantee residuals: any model of the protocol ----------------------------------------------
def quadratic_form_error(model, q, v, alpha):
    """``max_i |T(q_i, a_i v_i) - a_i^2 T(q_i, v_i)| / max(1, |T(q_i, a_i v_i)|)``: ``T`` quadratic in
    ``v`` (``tests/test_lgp.py::test_kinetic_energy_is_quadratic_in_velocity``)."""
    worst = 0.0
    for qi, vi, ai in zip(q, v, alpha):
        t1, t2 = float(model.kinetic_energy(qi, vi)), float(model.kinetic_energy(qi, ai * vi))
        worst = max(worst, abs(t2 - ai**2 * t1) / max(1.0, abs(t2)))
    return worst


def potential_at_anchor(model, anchor):
    """``|V(q_e)|`` (the gauge ``V(0) = 0``; ``tests/test_lgp.py::test_equilibrium_at_origin``)."""
    return abs(float(model.potential_energy(np.asarray(anchor, dtype=float))))


def gravity_at_anchor(model, anchor):
    """``max |grad V(q_e)|`` = ``max |g(q_e)|`` (the equilibrium; same test)."""
    return float(np.max(np.abs(model.gravity(np.asarray(anchor, dtype=float)))))


def energy_drift(model, q0, v0, duration, rtol):
    """``max_t |E(t) - E(0)| / |E(0)|``, ``E = T + V``, along the model's unforced *undamped* dynamics
    ``vdot = forward_dynamics(q, v, tau_f(q, v))`` (the applied torque cancels the model's own
    dissipation, if it has one) from ``(q0, v0)``, by ``scipy.integrate.solve_ivp`` (RK45,
    ``atol = 1e-2 rtol``); as ``tests/test_lgp.py::test_energy_conservation_and_passivity``. For a
    conservative model the drift is integrator error: it falls with ``rtol``."""
    from scipy.integrate import solve_ivp

    n = len(q0)
    dissipation = getattr(model, "dissipation", None)

    def rhs(t, x):
        q, v = x[:n], x[n:]
        tau = np.zeros(n) if dissipation is None else np.asarray(dissipation(q, v), dtype=float)
        return np.concatenate([v, model.forward_dynamics(q, v, tau)])

    def energy(x):
        return float(model.kinetic_energy(x[:n], x[n:])) + float(model.potential_energy(x[:n]))

    x0 = np.concatenate([q0, v0])
    e0 = energy(x0)
    sol = solve_ivp(rhs, (0.0, duration), x0, rtol=rtol, atol=rtol * 1e-2, method="RK45")
    return max(abs(energy(x) - e0) for x in sol.y.T) / abs(e0), e0


def guarantee_residuals(model, test, prefix, energy_duration):
    """The four residuals of ``model`` (any protocol model; its compiled evaluator where it has one)."""
    fast = model.compile() if callable(getattr(model, "compile", None)) else model
    rng = derive_rng(SEED, "guarantees")
    rows = rng.choice(test.num_samples, size=20, replace=False)
    anchor = np.asarray(getattr(model, "anchor", np.zeros(test.num_dof)), dtype=float)
    out = {f"{prefix}_quadratic_form_err": quadratic_form_error(fast, test.q_true[rows], test.v_true[rows],
                                                                rng.uniform(-5.0, 5.0, rows.size)),
           f"{prefix}_V0": potential_at_anchor(fast, anchor), f"{prefix}_gradV0": gravity_at_anchor(fast, anchor)}
    q0, v0 = test.q_true[rows[0]], test.v_true[rows[0]]
    for rtol, name in ((1e-9, f"{prefix}_energy_drift"), (1e-6, f"{prefix}_energy_drift_rtol1e-6")):
        out[name], out[f"{prefix}_energy_E0"] = energy_drift(fast, q0, v0, energy_duration, rtol)
    return out


def structure_residuals(model, q, v, prefix):
    """The guarantees on the vector field itself, by JAX autodiff of the model's energies
    (:meth:`~drake_pigp.models.LagrangianGP.gp_energy_functions`; a model without a prior), no
    integrator involved, over the states ``(q, v)`` (K, N):

    * ``<prefix>_skew_err``: ``max |S + Sᵀ| / max |dM̂/dt|``, ``S = dM̂/dt - 2Ĉ``, ``dM̂/dt`` a JVP of ``M̂``;
    * ``<prefix>_power_residual``: ``max |q̇ᵀ(M̂ q̈ + ½ dM̂/dt q̇) + ∇V̂ᵀ q̇| / max |term|`` along the unforced
      undamped model ``q̈ = forward_dynamics(q, q̇, τ̂_f)``: ``dÊ/dt = 0`` up to rounding (the energy drift
      of :func:`energy_drift` is then the integrator's);
    * ``<prefix>_V_evaluation_err``: ``max |V̂_compiled(q) - V̂_jax(q)|``, the rounding of one evaluation
      of ``V̂`` (sums of ``n`` large weighted terms): the scale against which ``<prefix>_V0`` is judged.
    """
    import jax
    import jax.numpy as jnp

    mass_matrix, potential_energy = model.gp_energy_functions()
    mass_matrix_rate = jax.jit(lambda x, w: jax.jvp(mass_matrix, (x,), (w,))[1])
    gravity, potential = jax.jit(jax.grad(potential_energy)), jax.jit(potential_energy)
    fast = model.compile() if callable(getattr(model, "compile", None)) else model
    skew, power, v_err = 0.0, 0.0, 0.0
    for qi, vi in zip(np.asarray(q, dtype=float), np.asarray(v, dtype=float)):
        Mdot = np.asarray(mass_matrix_rate(jnp.asarray(qi), jnp.asarray(vi)))
        S = Mdot - 2.0 * np.asarray(fast.coriolis_matrix(qi, vi))
        skew = max(skew, float(np.max(np.abs(S + S.T)) / max(np.max(np.abs(Mdot)), 1e-300)))
        vdot = np.asarray(fast.forward_dynamics(qi, vi, np.asarray(fast.dissipation(qi, vi))))
        terms = np.array([vi @ np.asarray(fast.mass_matrix(qi)) @ vdot, 0.5 * vi @ Mdot @ vi,
                          np.asarray(gravity(jnp.asarray(qi))) @ vi])
        power = max(power, abs(float(terms.sum())) / max(float(np.max(np.abs(terms))), 1e-300))
        v_err = max(v_err, abs(float(fast.potential_energy(qi)) - float(potential(jnp.asarray(qi)))))
    return {f"{prefix}_skew_err": skew, f"{prefix}_power_residual": power, f"{prefix}_V_evaluation_err": v_err}


def sparse_structure_residuals(models_dir, test, n):
    """:func:`structure_residuals` of the saved sparse model fitted on ``n`` rows, at the guarantee rows
    of :func:`guarantee_residuals` (``{}`` when the model file is missing)."""
    path = sparse_model_path(models_dir, n)
    if not path.exists():
        return {}
    _setup_jax()
    from drake_pigp.models import SparseLagrangianGP

    rows = derive_rng(SEED, "guarantees").choice(test.num_samples, size=20, replace=False)
    return structure_residuals(SparseLagrangianGP.load(path), test.q_true[rows], test.v_true[rows], "sparse")


# --- timing and accuracy -------------------------------------------------------------------------
def mean_torque(model):
    """``(q, v, vdot) -> tau`` (batched): the compiled evaluator's ``torque_mean`` where there is one
    (the mean alone; ``inverse_dynamics`` also computes the covariance, an ``nN``-sized solve per state),
    else ``inverse_dynamics(...)[0]``."""
    fast = model.compile() if callable(getattr(model, "compile", None)) else model
    mean = getattr(fast, "torque_mean", None)
    return mean if callable(mean) else (lambda q, v, vdot: fast.inverse_dynamics(q, v, vdot)[0])


def torque_rms(model, rows):
    """``(rms at true states vs true torque, rms at estimated states vs logged torque)`` (N m)."""
    mean = mean_torque(model)
    tau_true = np.asarray(mean(rows.q_true, rows.v_true, rows.vdot_true))
    tau_meas = np.asarray(mean(rows.q, rows.v, rows.vdot))
    return (float(np.sqrt(np.mean((tau_true - rows.tau_true) ** 2))),
            float(np.sqrt(np.mean((tau_meas - rows.tau) ** 2))))


def query_us(model, rows, num_queries):
    """Median wall time (µs) of one single-state mean-torque query of the compiled evaluator."""
    query = mean_torque(model)
    query(rows.q_true[0], rows.v_true[0], rows.vdot_true[0])  # warm-up (JIT, caches)
    times = np.empty(num_queries)
    for i in range(num_queries):
        t0 = time.perf_counter()
        query(rows.q_true[i], rows.v_true[i], rows.vdot_true[i])
        times[i] = time.perf_counter() - t0
    return 1e6 * float(np.median(times))


def _load(logs_dir, quick, n):
    from drake_pigp.plants.robot_log import RobotLog

    p = plan(quick)
    train_path, test_path = log_paths(logs_dir, quick)
    return training_rows(RobotLog.load(train_path), n), test_rows(RobotLog.load(test_path), p["num_test"])


def _setup_jax():
    import jax

    jax.config.update("jax_enable_x64", True)


def exact_job(n, logs_dir, models_dir, quick, seed):
    """Fit the exact L-GP on ``n`` training rows in this (fresh) process; time, memory, accuracy,
    guarantees; the query time of its hyperparameters conditioned on ``exact_query_size`` rows."""
    _setup_jax()
    from drake_pigp.models import LagrangianGP

    p = plan(quick)
    train, test = _load(logs_dir, quick, n)
    options = {**EXACT_OPTIONS, **p["exact"]}
    with PeakMemory() as peak:
        t0, c0 = time.perf_counter(), time.process_time()
        model = LagrangianGP.fit(*train.arrays(), prior=None, seed=seed, **options)
        fit_s, fit_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    save_hyperparameters(model.hyperparameters, pathlib.Path(models_dir) / f"exact_hp_n{n}.npz")
    rms, rms_measured = torque_rms(model, test)
    out = {f"exact_fit_s_n7_n{n}": fit_s, f"exact_fit_cpu_s_n7_n{n}": fit_cpu_s,
           f"exact_peak_mb_n7_n{n}": peak.rise_mb, f"exact_peak_total_mb_n7_n{n}": peak.total_mb,
           f"exact_rms_n7_n{n}": rms, f"exact_rms_measured_n7_n{n}": rms_measured}
    out.update(guarantee_residuals(model, test, "exact", p["energy_duration"]))
    m = p["exact_query_size"]
    small = LagrangianGP.condition(model.hyperparameters, *(x[:m] for x in train.arrays()), prior=None,
                                   equilibrium=options["equilibrium"])
    out[f"exact_query_us_n7_n{m}"] = query_us(small, test, p["num_queries"])
    out[f"exact_query_us_n7_n{n}"] = query_us(model, test, p["num_queries"])
    return out


HYPERPARAMETER_FORMAT, HYPERPARAMETER_VERSION = "drake_pigp.lgp_scale.hyperparameters", 1


def save_hyperparameters(hyperparameters, path):
    """The tree's ``vector_names`` and ``to_vector()`` (the exact model's, for the sparse job), in the
    project's save-file layout (a JSON header read by :func:`drake_pigp._npz.read_npz_with_header`)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": HYPERPARAMETER_FORMAT, "version": HYPERPARAMETER_VERSION,
              "names": list(hyperparameters.vector_names())}
    np.savez(path, header=np.array(json.dumps(header)), vector=np.asarray(hyperparameters.to_vector()))


def load_hyperparameters(structure, path):
    """``structure.from_vector`` of a vector written by :func:`save_hyperparameters` (names checked; a
    corrupt or foreign file is a ``ValueError`` naming it)."""
    from drake_pigp._npz import read_npz_with_header

    header, arrays = read_npz_with_header(path, HYPERPARAMETER_FORMAT, HYPERPARAMETER_VERSION,
                                          "lgp_scale hyperparameter")
    names = header.get("names")
    if names != list(structure.vector_names()):
        raise ValueError(f"path: {path} holds hyperparameters {names[:3] if names else names}..., "
                         f"expected {structure.vector_names()[:3]}...")
    return structure.from_vector(arrays["vector"])


def sparse_available():
    """Whether ``drake_pigp.models.SparseLagrangianGP`` imports here (the sparse jobs need it)."""
    try:
        from drake_pigp.models import SparseLagrangianGP  # noqa: F401
    except ImportError:
        return False
    return True


def sparse_model_path(models_dir, n):
    """Where the sparse job writes its model fitted on ``n`` log rows (:meth:`SparseLagrangianGP.save`)."""
    return pathlib.Path(models_dir) / f"sparse_n{n}.npz"


def sparse_job(n, logs_dir, models_dir, quick, seed):
    """Fit the sparse L-GP on ``n`` training rows in this (fresh) process; time, memory, accuracy,
    guarantees, query time; at the exact model's ``n`` also the sparse model conditioned with the
    exact model's hyperparameters."""
    _setup_jax()
    from drake_pigp.models import LagrangianGP, SparseLagrangianGP

    p = plan(quick)
    train, test = _load(logs_dir, quick, n)
    options = {**SPARSE_OPTIONS, **p["sparse"]}
    with PeakMemory() as peak:
        t0, c0 = time.perf_counter(), time.process_time()
        model = SparseLagrangianGP.fit(*train.arrays(), prior=None, seed=seed, **options)
        fit_s, fit_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    rms, rms_measured = torque_rms(model, test)
    out = {f"sparse_fit_s_n7_n{n}": fit_s, f"sparse_fit_cpu_s_n7_n{n}": fit_cpu_s,
           f"sparse_peak_mb_n7_n{n}": peak.rise_mb, f"sparse_peak_total_mb_n7_n{n}": peak.total_mb,
           f"sparse_rms_n7_n{n}": rms, f"sparse_rms_measured_n7_n{n}": rms_measured,
           f"sparse_query_us_n7_n{n}": query_us(model, test, p["num_queries"])}
    if n == max(p["sparse_sizes"]):
        out.update(guarantee_residuals(model, test, "sparse", p["energy_duration"]))
        model.save(sparse_model_path(models_dir, n))  # the log-scale model the observer and efficiency rows load
    exact_path = pathlib.Path(models_dir) / f"exact_hp_n{n}.npz"
    if exact_path.exists():
        structure = LagrangianGP.initial_hyperparameters(*train.arrays(), None, options["dissipation"],
                                                         coulomb_width=options["coulomb_width"])
        hp = load_hyperparameters(structure, exact_path)
        fixed = SparseLagrangianGP.fit(*train.arrays(), prior=None, seed=seed, hyperparameters=hp,
                                       num_inducing=options["num_inducing"], equilibrium=options["equilibrium"])
        out[f"sparse_exact_hp_rms_n7_n{n}"] = torque_rms(fixed, test)[0]
    return out


# --- the run ---------------------------------------------------------------------------------------
def figures_from_rows(rows, p):
    figures = {}
    for r in rows:
        figures.update({k: v for k, v in r.items() if k not in ("key", "name", "seed", "params", "model", "n",
                                                                "logs_dir", "models_dir", "quick")})
    n = p["exact_size"]
    exact = figures.get(f"exact_rms_n7_n{n}")
    if exact:
        for name in ("sparse_rms", "sparse_exact_hp_rms"):
            if f"{name}_n7_n{n}" in figures:
                ratio = name.replace("_rms", "") + "_over_exact_rms"
                figures[f"{ratio}_n7_n{n}"] = figures[f"{name}_n7_n{n}"] / exact
    largest = max(p["sparse_sizes"])
    if f"sparse_query_us_n7_n{largest}" in figures:
        figures["sparse_query_us_n7"] = figures[f"sparse_query_us_n7_n{largest}"]
    return figures


def plot(figures, p, train, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    sizes = {"exact": [p["exact_size"]], "sparse": list(p["sparse_sizes"])}
    for ax, (name, label) in zip(axes[:2], [("rms", "held-out torque RMS [N m]"), ("fit_s", "fit time [s]")]):
        for i, m in enumerate(("exact", "sparse")):
            ns = [n for n in sizes[m] if f"{m}_{name}_n7_n{n}" in figures]
            if ns:
                ax.plot(ns, [figures[f"{m}_{name}_n7_n{n}"] for n in ns], "o-", color=f"C{i}", label=f"{m} L-GP")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training samples n")
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=8)
    k = slice(0, min(train.num_samples, 3000))
    joint = 4
    axes[2].plot(train.t[k], train.vdot_true[k, joint], "k-", lw=1.2, label="true")
    axes[2].plot(train.t[k], train.vdot[k, joint], "C3-", lw=0.7, label="Savitzky-Golay from encoder")
    axes[2].set_xlabel("t [s]")
    axes[2].set_title(f"joint {joint + 1} acceleration [rad/s²]", fontsize=9)
    axes[2].legend(fontsize=8)
    fig.suptitle("7-DoF arm with drive friction, 1 kHz log: exact and sparse L-GP", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "lgp_scale.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.lgp_scale", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/lgp_scale"))
    parser.add_argument("--quick", action="store_true", help="a 4-s log and tiny sizes (seconds per fit)")
    parser.add_argument("--logs", type=pathlib.Path, default=None,
                        help="folder of the cached logs (default OUT/logs; the 10-min log is ~0.3 GB)")
    parser.add_argument("--only", nargs="+", choices=["exact", "sparse"], default=["exact", "sparse"])
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    p = plan(args.quick)
    logs_dir, models_dir = args.logs or args.out / "logs", args.out / "models"
    t0 = time.perf_counter()
    train, test = make_logs(logs_dir, args.quick)
    print(f"[lgp_scale] logs ready in {time.perf_counter() - t0:.1f} s ({train.num_samples} training rows)",
          file=sys.stderr)

    common = {"logs_dir": [str(logs_dir)], "models_dir": [str(models_dir)], "quick": [args.quick]}
    has_sparse = sparse_available()
    if not has_sparse:
        print("[lgp_scale] skipping the sparse parts: drake_pigp.models.SparseLagrangianGP is not importable here",
              file=sys.stderr)
    planned = {"exact": job_grid(exact_job, seeds=[SEED], name="lgp_scale_exact", n=[p["exact_size"]], **common),
               "sparse": job_grid(sparse_job, seeds=[SEED], name="lgp_scale_sparse", n=list(p["sparse_sizes"]),
                                  **common) if has_sparse else []}
    jobs = [job for part in args.only for job in planned[part]]  # --only picks what runs ...
    directory = args.out / "lgp_scale_jobs"
    with fresh_process_pool(1) as executor:
        report = run_study(jobs, directory, executor=executor, progress=not args.no_progress, raise_on_failure=False)
    for key, error in report.failed.items():
        print(f"[lgp_scale] job {key} failed: {error}", file=sys.stderr)
    # ... the figures come from every stored job (a rerun of one part keeps the other's figures)
    rows = collect(planned["exact"] + planned["sparse"], directory, missing="skip")
    figures = figures_from_rows(rows, p)
    figures.update(log_figures(train, test))
    figures.update(num_dof=7, quick=bool(args.quick), sparse_available=has_sparse, num_test=p["num_test"],
                   exact_max_fit_samples=int({**EXACT_OPTIONS, **p["exact"]}["max_fit_samples"]),
                   num_jobs=len(jobs), num_run=report.num_run, num_stored=len(rows))
    if has_sparse:
        figures["sparse_num_inducing"] = int({**SPARSE_OPTIONS, **p["sparse"]}["num_inducing"])
        figures.update(sparse_structure_residuals(models_dir, test_rows(test, p["num_test"]), max(p["sparse_sizes"])))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "lgp_scale.json").write_text(json.dumps(figures, indent=1, sort_keys=True))
    print("\nmodel      n     fit [s]  fit CPU [s]  peak [MB]  held-out RMS [N m]  query [µs]")
    for m, sizes in (("exact", [p["exact_size"]]), ("sparse", p["sparse_sizes"])):
        for n in sizes:
            if f"{m}_fit_s_n7_n{n}" not in figures:
                continue
            print(f"{m:7s} {n:7d} {figures[f'{m}_fit_s_n7_n{n}']:10.3g} {figures[f'{m}_fit_cpu_s_n7_n{n}']:11.3g} "
                  f"{figures[f'{m}_peak_mb_n7_n{n}']:10.4g} {figures[f'{m}_rms_n7_n{n}']:18.4g} "
                  f"{figures.get(f'{m}_query_us_n7_n{n}', float('nan')):11.3g}")
    for name in sorted(figures):
        if name.startswith(("exact_query", "sparse_over", "sparse_exact_hp_over")) or name.endswith(
                ("_quadratic_form_err", "_V0", "_gradV0", "_energy_drift", "_skew_err", "_power_residual",
                 "_V_evaluation_err")) or name.startswith("log_generation"):
            print(f"{name}: {figures[name]:.4g}")
    plot(figures, p, train, args.out)
    print(f"wrote {args.out / 'lgp_scale.json'} and lgp_scale.png ({report.num_run} of {len(jobs)} jobs run)")
    return figures


if __name__ == "__main__":
    main()
