"""Calibration of the L-GP's torque uncertainty on held-out data, before and after the model-discrepancy term.

    python -m benchmarks.calibration --out DIR          # DIR/calibration.json, DIR/calibration.png
    python -m benchmarks.calibration --quick --out DIR  # the reduced run of tests/test_calibration.py
    python -m benchmarks.calibration --spread-seeds 3,4,5,6,7 --out DIR   # + the spread over data seeds

A probabilistic torque model is *calibrated* when its errors against the true torque look like
draws from its own predictive ``N(τ̂, Σ)``: z-scores ``(τ̂_j - τ_j) / sqrt(Σ_jj)`` with RMS 1, 95 %
intervals that hold 95 % of the samples, and a low negative log predictive density
(:mod:`drake_pigp.metrics`). Every figure here is on *test* data that neither the fit nor the
choice of the discrepancy saw, against the true (noise-free) torque.

Two tasks, each with three disjoint data sets (train / validation / test):

* **two_link** -- the data of ``benchmarks.lgp.two_link_study`` (seed 001, "Two-link: Additional
  Dissipation"): the unit two-link with joint damping 1 N·m·s/rad, prior with every parameter off
  by ±50 %, D = 34 samples uniform in ``[-1, 1]⁶`` (q, v, vdot) with σ_τ = 0.1 N·m, σ_α = π/180
  rad/s² (known: fixed in the fit), viscous dissipation, 3 restarts. Validation: 34 further samples
  of the same distribution and noise. Test: the 4⁶ = 4096-point grid of ``two_link_study``.
* **iiwa** -- the momentum-observer study's 7-DoF arm (``diagrams.momentum_observer``: published
  inertials plus rotor inertia and a Stribeck friction that the L-GP's viscous-Coulomb
  dissipation lacks), the study's own fit (``fit_lgp``: 300 samples of the 15 s training record,
  manufacturer prior). Validation: the study's discrepancy-validation record
  (``diagrams.momentum_observer.models.discrepancy_validation_record``: another motion near the
  training one, 8 s, measured, every 40th sample). Test: the free validation record (the "nearby"
  excitation, 8 s, true torques, every 40th sample), which ``model_quality`` scores.

"before" is the maximum-likelihood fit of earlier versions (two-link: the benchmark's, sensor
noises fixed at their true values; iiwa: ``fit_lgp(discrepancy=False)``, ``σ_τ`` and ``σ_α``
learned). "after" fixes the sensor noises at their specification, learns a per-joint
model-discrepancy term ``δ`` with the other hyperparameters and re-chooses it on the validation
split (:func:`drake_pigp.models.lgp_fit.calibrate_discrepancy`); ``δ`` is part of the torque's
predictive covariance. The iiwa's discrepancy has the form :data:`IIWA_DISCREPANCY_FORM`.

**Why the iiwa posterior was overconfident** (measured on the seed-0 fit, the constant ``δ``
chosen on the training record's midpoints, z-RMS 1.23 on the test). (i) The Lagrangian
posterior's own std is 0.01-0.05 N·m against errors of 0.03-0.2 N·m: ``δ`` carries nearly all of
the predictive variance, so its size decides the calibration. (ii) The test error is the friction
misfit: per joint it correlates with the truth's Stribeck excess (the part of the Stribeck-Coulomb
law the model's viscous-Coulomb dissipation lacks) at -0.2 to -0.76, not with the distance from the
training inputs (correlation of a sample's z-RMS with it -0.07). (iii) It depends on speed: the
z-RMS is 1.3-1.6 for ``|q̇_j| < 0.2`` rad/s and 0.55-0.77 above 0.4 rad/s. (iv) The choice of ``δ``
on the midpoints of the training record, 25 ms from training samples of the same motion, is the
largest error: there the GP's kinetic and potential corrections interpolate the training
trajectory's own misfit, the residuals understate the error along any other motion, and ``δ``
comes out too small (a low-speed form chosen there even collapses the constant part and does
worse). Chosen on a second record of another nearby motion instead, the constant ``δ`` is
calibrated (``*_midpoints`` figures: the earlier choice, same fit). The state-dependent form
:meth:`~drake_pigp.models.lgp_hyperparameters.LagrangianGPHyperparameters.discrepancy_variance` was
compared with it on the tuning seeds 100-102 (``--form``); :data:`IIWA_DISCREPANCY_FORM` is the one
with the lower test NLPD there.

Figures (``calibration.json``): ``z_rms_<task>``, ``coverage95_<task>``, ``nlpd_<task>`` and the
same with ``_before``; ``<figure>_<task>_seed_mean`` / ``_seed_std`` (``--spread-seeds``: the
"after" model on each of those data seeds, mean and std with ddof 1; seeds never used to choose
anything), ``spread_seeds``; ``z_rms_iiwa_midpoints``, ``coverage95_iiwa_midpoints``,
``nlpd_iiwa_midpoints`` (the same fit, ``δ`` chosen on the training record's midpoints as before); ``torque_rms_<task>`` (the mean is hardly changed by ``δ``),
``std_rms_<task>[_before]`` (RMS of the predicted std), ``discrepancy_<task>_joint<j>`` (``δ_j``,
N·m), ``noise_tau_<task>`` (the learned or fixed ``σ_τ``), ``error_std_corr_<task>[_before]`` (the
correlation of ``|e|`` with the predicted std over the test samples, mean over joints).
``calibration.png``: reliability diagrams (observed against nominal central-interval coverage)
and predicted std against ``|error|``, both tasks, before and after.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import numpy as np
from scipy.special import ndtri

jax.config.update("jax_enable_x64", True)

from drake_pigp.metrics import gaussian_nlpd, interval_coverage  # noqa: E402

TWO_LINK_SIGMA_TAU = 0.1
TWO_LINK_SIGMA_ACC = np.pi / 180
IIWA_STRIDE = 40
#: The form of the iiwa's discrepancy (:data:`drake_pigp.models.lgp_fit.DISCREPANCY_FORMS`), chosen on seeds 100-102.
IIWA_DISCREPANCY_FORM = "low_speed"
SPREAD_FIGURES = ("z_rms", "coverage95", "nlpd", "torque_rms")
LEVELS = np.linspace(0.05, 0.99, 20)


def scores(mean, cov, truth):
    """The calibration figures of predictions ``N(mean, cov)`` (b, N), (b, N, N) against ``truth`` (b, N)."""
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 1e-300, None))
    err = mean - truth
    z = err / std
    return {"z_rms": float(np.sqrt(np.mean(z ** 2))), "coverage95": interval_coverage(mean, cov, truth, 0.95),
            "nlpd": gaussian_nlpd(mean, cov, truth), "torque_rms": float(np.sqrt(np.mean(err ** 2))),
            "std_rms": float(np.sqrt(np.mean(std ** 2))),
            "error_std_corr": float(np.mean([np.corrcoef(np.abs(err[:, j]), std[:, j])[0, 1]
                                             for j in range(err.shape[1])])),
            "reliability": [interval_coverage(mean, cov, truth, float(a)) for a in LEVELS],
            "arrays": (np.abs(err), std)}


def _task_figures(name, before, after, extra):
    out = dict(extra)
    for key in ("z_rms", "coverage95", "nlpd", "torque_rms", "std_rms", "error_std_corr"):
        out[f"{key}_{name}_before"] = before[key]
        out[f"{key}_{name}"] = after[key]
    return out


# --- two-link ------------------------------------------------------------------------------------------
def two_link_data(seed=0, num_samples=34, num_validation=34, grid=4):
    """Train / validation / test of the two-link task (module docstring); the training draw is
    ``benchmarks.lgp.two_link_study``'s (same generator, same order)."""
    from benchmarks.lgp import _samples
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    true = MultibodyModel(make_two_link_plant(masses=(1.0, 1.0), lengths=(1.0, 1.0), gravity=10.0,
                                              damping=(1.0, 1.0)))
    prior = MultibodyModel(make_two_link_plant(masses=(1.5, 0.5), lengths=(1.5, 0.5), gravity=10.0,
                                               damping=(1.5, 0.5)))
    rng = np.random.default_rng(seed)

    def measured(n):
        q, v, a, tau = _samples(true, n, rng)
        tau_meas = tau + TWO_LINK_SIGMA_TAU * rng.standard_normal(tau.shape)
        a_meas = a + TWO_LINK_SIGMA_ACC * rng.standard_normal(a.shape)
        return q, v, a_meas, tau_meas

    train = measured(num_samples)
    validation = measured(num_validation)
    g1 = np.linspace(-1, 1, grid)
    G = np.stack(np.meshgrid(*([g1] * 6), indexing="ij"), axis=-1).reshape(-1, 6)
    qg, vg, ag = G[:, :2], G[:, 2:4], G[:, 4:]
    tau_g = np.stack([true.inverse_dynamics(*x)[0] for x in zip(qg, vg, ag)])
    return prior, train, validation, (qg, vg, ag, tau_g)


def two_link_task(seed=0, restarts=3, grid=4, maxiter=200, with_before=True):
    """``(before, after, test, extra)`` of the two-link task (``before`` None without ``with_before``)."""
    from drake_pigp.models import LagrangianGP
    from drake_pigp.models.lgp_fit import calibrate_discrepancy

    prior, train, validation, test = two_link_data(seed, grid=grid)
    options = {"prior": prior, "dissipation": "viscous", "seed": seed, "restarts": restarts, "maxiter": maxiter,
               "torque_noise": TWO_LINK_SIGMA_TAU, "accel_noise": TWO_LINK_SIGMA_ACC}
    t0 = time.perf_counter()
    before = LagrangianGP.fit(*train, **options) if with_before else None
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    after = calibrate_discrepancy(LagrangianGP.fit(*train, discrepancy="auto", **options), validation)
    t_sel = time.perf_counter() - t0
    return before, after, test, {"fit_s_two_link_before": t_fit, "fit_s_two_link": t_sel,
                                 "num_test_two_link": int(test[0].shape[0])}


# --- iiwa (the momentum-observer study's arm) -----------------------------------------------------------
def iiwa_records(seed=0, train_duration=15.0, duration=8.0):
    """The study's scenario for ``seed``: the measured training record and the true free validation record."""
    from diagrams.momentum_observer.scenario import make_scenario
    from diagrams.momentum_observer.truth import measure, simulate_truth

    scenario = make_scenario(seed)
    train = measure(simulate_truth(scenario.training, train_duration, truth=scenario.truth,
                                   controller_scale=scenario.nominal_scale, label="training"),
                    scenario.noise, scenario.measurement_seeds["training"])
    test = simulate_truth(scenario.validation, duration, truth=scenario.truth,
                          controller_scale=scenario.nominal_scale, label="validation")
    return scenario, train, test


def iiwa_task(seed=0, train_duration=15.0, duration=8.0, num_samples=300, fit_options=None, with_before=True,
              form=None, forms=()):
    """``(before, after, test, extra)`` of the iiwa task (``before`` None without ``with_before``).

    ``after``: the maximum-likelihood fit with ``δ`` (sensor noises fixed), ``δ`` of ``form`` (default
    :data:`IIWA_DISCREPANCY_FORM`) chosen on the discrepancy-validation record. ``extra["models"]``:
    the same fit with ``δ`` of each of ``forms`` chosen there, and ``"midpoints"`` (the constant ``δ``
    chosen on the training record's midpoints, the earlier choice).
    """
    from diagrams.momentum_observer.models import (
        VALIDATION_STRIDE, discrepancy_validation_record, fit_lgp, nominal_model, validation_split)
    from drake_pigp.models.lgp_fit import calibrate_discrepancy

    form = IIWA_DISCREPANCY_FORM if form is None else form
    scenario, train, test_record = iiwa_records(seed, train_duration, duration)
    val_record = discrepancy_validation_record(scenario, duration)
    k = np.arange(0, len(val_record["t"]), VALIDATION_STRIDE)
    validation = tuple(val_record[key][k] for key in ("q", "v", "vdot", "tau_m"))
    prior = nominal_model(scenario.nominal_scale)
    options = {"num_samples": num_samples, "seed": seed, "coulomb_width": scenario.truth.coulomb_width,
               **(fit_options or {})}
    t0 = time.perf_counter()
    before = fit_lgp(train, prior, discrepancy=False, **options) if with_before else None
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    learned = fit_lgp(train, prior, discrepancy=True, torque_noise=scenario.noise.tau,
                      accel_noise=scenario.noise.vdot, calibrate=False, **options)
    after = calibrate_discrepancy(learned, validation, form=form)
    t_sel = time.perf_counter() - t0
    models = {f: calibrate_discrepancy(learned, validation, form=f) for f in forms if f != form}
    models["midpoints"] = calibrate_discrepancy(learned, validation_split(train, num_samples))
    idx = np.arange(0, len(test_record["t"]), IIWA_STRIDE)
    test = tuple(test_record[k][idx] for k in ("q", "v", "vdot", "tau_m"))
    return before, after, test, {"fit_s_iiwa_before": t_fit, "fit_s_iiwa": t_sel, "num_test_iiwa": int(idx.size),
                                 "iiwa_seed": seed, "iiwa_discrepancy_form": form, "models": models}


def evaluate(name, before, after, test, extra):
    """Scores of both models on ``test = (q, v, vdot, tau_true)``; figures and the plot's arrays.
    ``extra["models"]`` (optional): further models, scored as ``<figure>_<name>_<label>``."""
    q, v, a, tau = test
    extra = dict(extra)
    others = extra.pop("models", {})
    s_before = scores(*before.inverse_dynamics(q, v, a), tau)
    s_after = scores(*after.inverse_dynamics(q, v, a), tau)
    figures = _task_figures(name, s_before, s_after, extra)
    for label, model in others.items():
        s = scores(*model.inverse_dynamics(q, v, a), tau)
        for key in ("z_rms", "coverage95", "nlpd", "torque_rms", "std_rms", "error_std_corr"):
            figures[f"{key}_{name}_{label}"] = s[key]
    hp = after.hyperparameters
    for j, d in enumerate(np.asarray(hp.discrepancy)):
        figures[f"discrepancy_{name}_joint{j + 1}"] = float(d)
    if hp.state_dependent_discrepancy:
        for j, (d, w) in enumerate(zip(np.asarray(hp.discrepancy_low_speed), np.asarray(hp.discrepancy_velocity))):
            figures[f"discrepancy_low_speed_{name}_joint{j + 1}"] = float(d)
            figures[f"discrepancy_velocity_{name}_joint{j + 1}"] = float(w)
    figures[f"noise_tau_{name}"] = float(after.hyperparameters.noise_tau)
    figures[f"validation_nlpd_{name}_before"], figures[f"validation_nlpd_{name}"] = after.info["validation_nlpd"]
    return figures, {"before": s_before, "after": s_after}


def plot(results, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    names = list(results)
    fig, axes = plt.subplots(2, len(names), figsize=(5.2 * len(names), 9), squeeze=False)
    for col, name in enumerate(names):
        ax = axes[0, col]
        ax.plot([0, 1], [0, 1], "k:", lw=1, label="calibrated")
        for key, style in (("before", "C3o-"), ("after", "C0s-")):
            ax.plot(LEVELS, results[name][key]["reliability"], style, ms=3,
                    label=f"{key}: z-RMS {results[name][key]['z_rms']:.2f}, "
                          f"95 % cov. {100 * results[name][key]['coverage95']:.1f} %")
        ax.set_xlabel("nominal central-interval probability")
        ax.set_ylabel("observed fraction of test torques inside")
        ax.set_title(f"{name}: reliability (test data)")
        ax.legend(loc="upper left", fontsize=8)
        ax = axes[1, col]
        for key, color in (("before", "C3"), ("after", "C0")):
            err, std = results[name][key]["arrays"]
            ax.loglog(std.ravel(), err.ravel(), ".", color=color, ms=2, alpha=0.4, label=f"{key}")
        lo = min(results[name][k]["arrays"][1].min() for k in ("before", "after"))
        hi = max(max(results[name][k]["arrays"][0].max(), results[name][k]["arrays"][1].max())
                 for k in ("before", "after"))
        xs = np.geomspace(max(lo, 1e-6), hi, 10)
        ax.loglog(xs, xs, "k:", lw=1, label="|e| = σ")
        ax.loglog(xs, float(ndtri(0.975)) * xs, "k--", lw=1, label="|e| = 1.96 σ")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("predicted std σ_j [N·m]")
        ax.set_ylabel("|error| against the true torque [N·m]")
        ax.set_title(f"{name}: predicted std vs |error|")
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "calibration.png", dpi=110)
    plt.close(fig)


class _InTurn:
    """A ``concurrent.futures`` executor that runs each job when its result is asked for."""

    def submit(self, fn, *args, **kwargs):
        from concurrent.futures import Future

        class _Lazy(Future):
            def result(self, timeout=None):
                if not self.done():
                    self.set_result(fn(*args, **kwargs))
                return super().result(timeout)
        return _Lazy()

    def shutdown(self, wait=True):
        pass


def _executor(workers):
    if workers <= 0:
        return _InTurn()
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))


def _forms(args):
    from drake_pigp.models.lgp_fit import DISCREPANCY_FORMS

    return DISCREPANCY_FORMS if args.compare_forms else ()


def spread_job(task, seed, quick=False, form=None, forms=()):
    """One job of :func:`seed_spread`: ``{name: figures}`` of the "after" model of ``task`` on data
    ``seed`` (and, on the iiwa, of ``forms`` and ``midpoints`` as ``iiwa_<label>``)."""
    jax.config.update("jax_enable_x64", True)
    keep = lambda s: {k: s[k] for k in SPREAD_FIGURES}  # noqa: E731
    if task == "two_link":
        _, after, test, _ = two_link_task(seed, restarts=1 if quick else 3, grid=3 if quick else 4,
                                          maxiter=60 if quick else 200, with_before=False)
        return {"two_link": keep(scores(*after.inverse_dynamics(*test[:3]), test[3]))}
    kw = dict(train_duration=4.0, duration=2.0, num_samples=80,
              fit_options={"fit_samples": 40, "maxiter": 15}) if quick else {}
    _, after, test, extra = iiwa_task(seed, with_before=False, form=form, forms=forms, **kw)
    out = {"iiwa": keep(scores(*after.inverse_dynamics(*test[:3]), test[3]))}
    for label, model in extra["models"].items():
        out[f"iiwa_{label}"] = keep(scores(*model.inverse_dynamics(*test[:3]), test[3]))
    return out


def submit_spread(executor, tasks, seeds, **options):
    """The futures of :func:`spread_job` for every task and seed (``executor``: any
    ``concurrent.futures.Executor``), in :func:`seed_spread`'s order."""
    return [(seed, executor.submit(spread_job, task, seed, **options)) for seed in seeds for task in tasks]


def seed_spread(jobs):
    """``<figure>_<task>[_<label>]_seed_mean`` / ``_seed_std`` (ddof 1) of the "after" model (and of
    the other forms and ``midpoints`` on the iiwa) over the data seeds of ``jobs`` (from
    :func:`submit_spread`), each seed's figures as ``<figure>_<task>_seed<k>``; no "before" fits."""
    rows, seeds = {}, []
    for seed, future in jobs:
        if seed not in seeds:
            seeds.append(seed)
        for name, figures in future.result().items():
            rows.setdefault(name, []).append((seed, figures))
    out = {"spread_seeds": seeds}
    for name, per_seed in rows.items():
        for key in SPREAD_FIGURES:
            values = np.array([s[key] for _, s in per_seed])
            out[f"{key}_{name}_seed_mean"] = float(np.mean(values))
            out[f"{key}_{name}_seed_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
            for (seed, _), value in zip(per_seed, values):
                out[f"{key}_{name}_seed{seed}"] = float(value)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/calibration", help="output directory")
    parser.add_argument("--seed", type=int, default=0, help="data seed of both tasks (default 0)")
    parser.add_argument("--quick", action="store_true", help="reduced run (smaller data, one restart)")
    parser.add_argument("--tasks", default="two_link,iiwa", help="comma-separated tasks (default both)")
    parser.add_argument("--spread-seeds", default="",
                        help="comma-separated data seeds on which to repeat the 'after' model of each task: "
                             "<figure>_<task>_seed_mean / _seed_std (seeds never used to choose anything, e.g. 3,4,5,6,7)")
    parser.add_argument("--form", default=None,
                        help=f"the iiwa's discrepancy form (default {IIWA_DISCREPANCY_FORM!r}); "
                             "--compare-forms scores the others on the same fit as <figure>_iiwa_<form>")
    parser.add_argument("--compare-forms", action="store_true", help="score every discrepancy form on the iiwa")
    parser.add_argument("--workers", type=int, default=0,
                        help="processes for the --spread-seeds jobs, beside the main run (default 0: in turn)")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    figures, results = {"seed": args.seed, "quick": bool(args.quick)}, {}
    t_start = time.perf_counter()
    spread = [int(s) for s in args.spread_seeds.split(",") if s.strip()]
    executor = _executor(args.workers)
    jobs = submit_spread(executor, tasks, spread, quick=args.quick, form=args.form, forms=_forms(args))
    if "two_link" in tasks:
        run = two_link_task(args.seed, restarts=1 if args.quick else 3, grid=3 if args.quick else 4,
                            maxiter=60 if args.quick else 200)
        f, results["two_link"] = evaluate("two_link", *run)
        figures.update(f)
    if "iiwa" in tasks:
        if args.quick:
            run = iiwa_task(args.seed, train_duration=4.0, duration=2.0, num_samples=80,
                            fit_options={"fit_samples": 40, "maxiter": 15})
        else:
            run = iiwa_task(args.seed, form=args.form, forms=_forms(args))
        f, results["iiwa"] = evaluate("iiwa", *run)
        figures.update(f)
    if spread:
        figures.update(seed_spread(jobs))
    executor.shutdown()
    figures["wall_s"] = time.perf_counter() - t_start
    (out / "calibration.json").write_text(json.dumps(figures, indent=1, sort_keys=True))
    plot(results, out)
    print(f"{'figure':<22}" + "".join(f"{t:>22}" for t in results))
    for key in ("z_rms", "coverage95", "nlpd", "torque_rms", "std_rms"):
        print(f"{key:<22}" + "".join(f"{figures[f'{key}_{t}_before']:>10.3f} -> {figures[f'{key}_{t}']:<8.3f}"
                                      for t in results))
    return figures


if __name__ == "__main__":
    main()
