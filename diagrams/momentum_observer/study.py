"""The study: run (simulate, identify, fit, replay the observers) and report (the figures)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from diagrams._common import Timer, progress
from drake_pigp.metrics import estimation_error_std

from .models import discrepancy_validation_record, fit_lgp, identify_parametric, nominal_model
from .replay import calibrate_contact_test, observer_info, run_median_gain_control, run_observers
from .scenario import NUM_DOF, Scenario
from .truth import exact_model, measure, simulate_truth

OBSERVERS = ("nominal", "parametric", "lgp_static", "lgp_adaptive", "lgp_median_gain",
             "lgp_sparse_log_static", "lgp_sparse_log_adaptive", "exact")
LABELS = {"nominal": "nominal (manufacturer)", "parametric": "parametric MO (identified)",
          "lgp_static": "static L-GP-MO", "lgp_adaptive": "Σ-adaptive L-GP-MO",
          "lgp_median_gain": "control: median gain",
          "lgp_sparse_log_static": "static sparse L-GP-MO (log)",
          "lgp_sparse_log_adaptive": "Σ-adaptive sparse L-GP-MO (log)", "exact": "exact model"}
#: The observers of the sparse L-GP fitted on the robot log (``run(sparse_model=...)``).
SPARSE_OBSERVERS = ("lgp_sparse_log_static", "lgp_sparse_log_adaptive")

#: ``(numerator, denominator)`` observers whose error-std ratio :func:`report` gives per seed
#: (``ratio_<num>_over_<den>[_ext]``): what the Σ-adaptive gain buys over the static gain and over
#: its own median gain held constant, paired on the same records.
PAIRED_RATIOS = (("lgp_adaptive", "lgp_static"), ("lgp_adaptive", "lgp_median_gain"),
                 ("lgp_median_gain", "lgp_static"), ("lgp_sparse_log_adaptive", "lgp_sparse_log_static"),
                 ("lgp_sparse_log_static", "lgp_static"))


def sweep_name(value):
    """Observer name of the sweep's Σ-adaptive observer with ``reference_std = value`` N m."""
    return f"lgp_adaptive_sigma{float(value):g}"


@dataclass
class Validation:
    """One validation run: the true and the measured record, the observers' estimates and logs."""

    truth: dict
    measured: dict
    estimates: dict
    info: dict
    logs: dict
    observer_seconds: float


@dataclass
class StudyResults:
    """What :func:`run` produced; :func:`report` turns it into figures."""

    scenario: Scenario
    settings: dict
    models: dict
    identification: tuple  # (LinearFit, theta, seconds)
    fit_seconds: float | None = None
    residual_covariance: np.ndarray | None = None
    sparse_residual_covariance: np.ndarray | None = None
    validations: dict = field(default_factory=dict)  # "" (free motion), "_ext" (contact pulses)


def run(scenario: Scenario, *, duration=8.0, train_duration=15.0, num_samples=300, gain=20.0,
        include_lgp=True, include_exact=True, meshcat=None, fit_options=None, reference_std=0.05,
        sweep=(), acceleration="residual", contact_test=True, contact_gain=80.0, median_gain_control=True,
        acceleration_time_constant=0.05, variants=None, sparse_model=None):
    """Simulate the arm, identify and fit the models, replay the observers on both validations.

    ``sweep``: extra Σ-adaptive observers, one per ``reference_std`` value (N m) (the
    gain-strength trade-off). ``contact_test``: the adaptive observers use ``MomentumObserver``'s
    contact test, with ``C_0`` calibrated on the scenario's contact-free calibration record, and
    ``contact_gain`` (1/s; None: ``K_0``) during a detected contact. ``median_gain_control``: add
    the control row ``lgp_median_gain`` (:func:`~.replay.run_median_gain_control`).
    ``acceleration_time_constant`` (s, None: no filter): the adaptive observers' filter of the
    acceleration at which they evaluate ``Σ_τ``. ``variants``: ``{name: settings}`` of further
    Σ-adaptive observers (names ``lgp_adaptive_sigma*``, left out of ``model_quality``), each with its
    own ``reference_std``, ``contact_gain`` and ``acceleration_time_constant`` (:mod:`.tuning`).

    ``sparse_model``: a fitted model of the protocol, e.g. the ``SparseLagrangianGP`` trained on the
    ten-minute 1 kHz robot log of :mod:`drake_pigp.plants.robot_log` (``benchmarks.lgp_scale``; no
    prior). It adds the rows ``lgp_sparse_log_static`` and ``lgp_sparse_log_adaptive``: the same
    static gain, and the same Σ-adaptive gain law, ``σ_ref``, contact gain and acceleration filter
    as ``lgp_adaptive``, with the contact test's ``C_0`` calibrated for this model on the same
    contact-free record. The log's arm is this study's "real" arm (the same plant, damping, rotor
    inertia and drive friction), so one model, trained once, serves every seed; it never saw this
    study's records (another controller, excitation and sensors).
    Returns a :class:`StudyResults`.
    """
    truth, noise, seeds = scenario.truth, scenario.noise, scenario.measurement_seeds
    settings = {"duration_s": duration, "train_duration_s": train_duration, "seed": scenario.seed,
                "observer_gain": gain, "num_samples": num_samples,
                "adaptive_reference_std": reference_std if isinstance(reference_std, str) else float(reference_std),
                "adaptive_acceleration": acceleration, "adaptive_contact_test": bool(contact_test),
                "adaptive_contact_gain": float(contact_gain if contact_gain is not None else gain),
                "adaptive_acceleration_time_constant_s": float(acceleration_time_constant or 0.0),
                "validation": scenario.validation_kind}
    nominal = nominal_model(scenario.nominal_scale)

    progress("simulating the training excitation ...")
    train = measure(simulate_truth(scenario.training, train_duration, truth=truth,
                                   controller_scale=scenario.nominal_scale, label="training"),
                    noise, seeds["training"])
    progress("identifying the parametric model ...")
    with Timer() as t_id:
        parametric, fit, theta = identify_parametric(train, scenario.nominal_scale,
                                                     coulomb_width=truth.coulomb_width)
    models = {"nominal": nominal, "parametric": parametric}
    if include_exact:
        models["exact"] = exact_model(truth)
    results = StudyResults(scenario, settings, models, (fit, theta, t_id.seconds))

    adaptive, options, lgp = {}, {}, None
    recorded = {}
    start_up = min(1.0, 0.2 * duration)  # left out of C_0, as of the reported figures

    def calibration_record():  # the contact-free record of the contact test's C_0, simulated once
        if "calibration" not in recorded:
            recorded["calibration"] = measure(simulate_truth(scenario.calibration, duration, truth=truth,
                                                             controller_scale=scenario.nominal_scale,
                                                             label="calibration"),
                                              noise, seeds["calibration"])
        return recorded["calibration"]

    if include_lgp:
        fit_kw = {"coulomb_width": truth.coulomb_width, "torque_noise": noise.tau, "accel_noise": noise.vdot,
                  **(fit_options or {})}
        if fit_kw.get("discrepancy", True) and "validation" not in fit_kw:
            progress("simulating the discrepancy-validation excitation ...")
            fit_kw["validation"] = discrepancy_validation_record(scenario, duration)
        progress(f"fitting the L-GP on {num_samples} samples ...")
        with Timer() as t_fit:
            lgp = fit_lgp(train, nominal, num_samples=num_samples, seed=scenario.seed, **fit_kw)
        results.fit_seconds = t_fit.seconds
        progress(f"  L-GP fitted in {t_fit.seconds:.1f} s")
        models["lgp_static"] = lgp
        models["lgp_adaptive"] = lgp
        adaptive = {"lgp_adaptive": reference_std}
        for value in sweep:
            models[sweep_name(value)] = lgp
            adaptive[sweep_name(value)] = float(value)
        if contact_test:
            calibration = calibration_record()
            results.residual_covariance = C0 = calibrate_contact_test(lgp, calibration, gain, skip=start_up)
            options = {name: {"residual_covariance": C0, "contact_gain": contact_gain} for name in adaptive}
        for name in adaptive:
            options.setdefault(name, {})["acceleration_time_constant"] = acceleration_time_constant
        for name, setting in (variants or {}).items():
            if not name.startswith("lgp_adaptive_sigma"):
                raise ValueError(f"variants: expected names starting with 'lgp_adaptive_sigma', found {name!r}")
            models[name] = lgp
            adaptive[name] = float(setting["reference_std"])
            options[name] = {"acceleration_time_constant": setting["acceleration_time_constant"] or None}
            if contact_test:
                options[name].update(residual_covariance=results.residual_covariance,
                                     contact_gain=setting["contact_gain"])

    if sparse_model is not None:
        static, adaptive_name = SPARSE_OBSERVERS
        models[static] = models[adaptive_name] = sparse_model
        adaptive[adaptive_name] = reference_std
        options[adaptive_name] = {"acceleration_time_constant": acceleration_time_constant}
        if contact_test:
            progress("sparse L-GP (log): calibrating its contact test ...")
            results.sparse_residual_covariance = calibrate_contact_test(sparse_model, calibration_record(), gain,
                                                                      skip=start_up)
            options[adaptive_name].update(residual_covariance=results.sparse_residual_covariance,
                                          contact_gain=contact_gain)

    for suffix, tau_ext, label, seed in (("", None, "free motion", seeds["free"]),
                                         ("_ext", scenario.contact_pulses, "with contacts", seeds["contact"])):
        progress(f"validation ({label}): simulating the arm ...")
        val_true = simulate_truth(scenario.validation, duration, truth=truth,
                                  controller_scale=scenario.nominal_scale, tau_ext=tau_ext, label=label,
                                  meshcat=meshcat)
        val = measure(val_true, noise, seed)
        progress(f"validation ({label}): running {len(models)} observers ...")
        with Timer() as t_obs:
            r, observers, logs = run_observers(models, val, gain, adaptive=adaptive, label=label,
                                               acceleration=acceleration, options=options)
            info = observer_info(observers, logs, gain)
            if lgp is not None and contact_test and median_gain_control:
                r_c, observers_c, logs_c = run_median_gain_control(
                    lgp, val, gain, info["adaptive_free_gain_median"], info["adaptive_reference_std"],
                    options["lgp_adaptive"], label=label)
                r.update(r_c)
                logs.update(logs_c)
                info.update(observer_info(observers_c, logs_c, gain))
        results.validations[suffix] = Validation(val_true, val, r, info, logs, t_obs.seconds)
    return results


def model_quality(models, data, exact, stride=40):
    """How good each observer's model is on a (noise-free, contact-free) validation record.

    ``torque_rms_<name>``: RMS over samples and joints of ``tau^(q, v, vdot) - tau_m``;
    ``mass_matrix_error_<name>``: mean relative Frobenius error of ``M^(q)`` against the exact
    model's (armature included); every ``stride``-th sample. For a model with ``torque_variance``
    (the L-GP), how well its posterior std ``s_j = sqrt(Σ_τ,jj)`` describes its error ``e_j``:
    ``torque_z_rms_<name>`` = RMS of ``e_j / s_j`` (1 if calibrated) and, per joint,
    ``torque_error_std_corr_<name>_joint<j>`` = the correlation over time of ``|e_j|`` with ``s_j``
    (what a gain that follows ``Σ_τ`` relies on); ``torque_error_slow_share_<name>``: the RMS of the
    error's 0.2 s moving average over its RMS, mean over joints (the share no observer gain filters).
    """
    idx = np.arange(0, len(data["t"]), stride)
    q, v, vdot, tau = (data[k][idx] for k in ("q", "v", "vdot", "tau_m"))
    M_true = [exact.mass_matrix(x) for x in q]
    out = {}
    for name, model in models.items():
        if name in ("lgp_adaptive", "lgp_median_gain", "lgp_sparse_log_adaptive") \
                or name.startswith("lgp_adaptive_sigma"):
            continue  # the same model as lgp_static (lgp_sparse_log_static)
        ev = model.compile() if hasattr(model, "compile") else model
        mean = getattr(ev, "torque_mean", None) or (lambda *x: ev.inverse_dynamics(*x)[0])  # no covariance
        tau_hat = np.array([mean(q[i], v[i], vdot[i]) for i in range(len(idx))])
        out[f"torque_rms_{name}"] = float(np.sqrt(np.mean((tau_hat - tau) ** 2)))
        variance = getattr(ev, "torque_variance", None)
        if variance is not None:
            std = np.sqrt(np.array([np.clip(np.diag(np.asarray(variance(q[i], v[i], vdot[i]))), 1e-300, None)
                                    for i in range(len(idx))]))
            err = tau_hat - tau
            out[f"torque_z_rms_{name}"] = float(np.sqrt(np.mean((err / std) ** 2)))
            for j in range(err.shape[1]):
                out[f"torque_error_std_corr_{name}_joint{j + 1}"] = float(
                    np.corrcoef(np.abs(err[:, j]), std[:, j])[0, 1])
            # the slow share of the error: RMS of its 0.2 s moving average over its RMS (mean of joints)
            width = max(1, int(round(0.2 / (stride * (data["t"][1] - data["t"][0])))))
            slow = np.array([np.convolve(e, np.ones(width) / width, mode="valid") for e in err.T])
            out[f"torque_error_slow_share_{name}"] = float(np.mean(
                np.sqrt(np.mean(slow**2, axis=1)) / np.sqrt(np.mean(err**2, axis=0))))
        out[f"mass_matrix_error_{name}"] = float(np.mean(
            [np.linalg.norm(ev.mass_matrix(x) - M) / np.linalg.norm(M) for x, M in zip(q, M_true)]))
    return out


def report(results: StudyResults):
    """The flat figures of the study (the JSON the diagram writes).

    ``std_<observer>[_ext]``: ``sqrt(mean_j std_t(r_j - tau_ext,j)^2)``, the RMS over joints of the
    per-joint standard deviation over time of the estimation error (N m), after a start-up of
    ``min(1 s, 0.2 duration)``; ``rms_*`` the RMS error (bias included); ``_ext``: the validation
    with contact pulses; ``ratio_<a>_over_<b>[_ext]`` = ``std_a / std_b`` for the pairs of
    :data:`PAIRED_RATIOS` (paired on the same record). Beside them the models' quality
    (:func:`model_quality`, free validation, true signals), the identification, the contact test's
    calibration and what the adaptive observers did (:func:`~.replay.observer_info`).
    """
    figures = dict(results.settings)
    fit, theta, seconds = results.identification
    figures["identification_time_s"] = seconds
    figures["identification_residual_rms"] = fit.rms
    scale = results.scenario.nominal_scale
    for i in range(NUM_DOF):
        figures[f"identified_scale_error_link{i + 1}"] = float(scale[i] * theta[i] - 1.0)
    if results.fit_seconds is not None:
        figures["fit_time_s"] = results.fit_seconds
    if results.residual_covariance is not None:
        for j, c in enumerate(np.sqrt(np.diag(results.residual_covariance))):
            figures[f"contact_free_residual_rms_joint{j + 1}"] = float(c)
    if results.sparse_residual_covariance is not None:
        for j, c in enumerate(np.sqrt(np.diag(results.sparse_residual_covariance))):
            figures[f"contact_free_residual_rms_lgp_sparse_log_joint{j + 1}"] = float(c)
    duration = results.settings["duration_s"]
    for suffix, val in results.validations.items():
        if suffix == "":
            exact = results.models.get("exact") or exact_model(results.scenario.truth)
            figures.update(model_quality(results.models, val.truth, exact))
        for key, value in val.info.items():
            if np.ndim(value) == 1:  # per joint
                for j, v_j in enumerate(value):
                    figures[f"{key}_joint{j + 1}{suffix}"] = float(v_j)
            else:
                figures[f"{key}{suffix}"] = value
        figures[f"observer_sim_time_s{suffix}"] = val.observer_seconds
        for name, est in val.estimates.items():
            std, rms = estimation_error_std(est, val.measured["tau_ext"], val.measured["t"],
                                            skip=min(1.0, 0.2 * duration))
            figures[f"std_{name}{suffix}"] = std
            figures[f"rms_{name}{suffix}"] = rms
        for num, den in PAIRED_RATIOS:
            if f"std_{num}{suffix}" in figures and f"std_{den}{suffix}" in figures:
                ratio = figures[f"std_{num}{suffix}"] / figures[f"std_{den}{suffix}"]
                figures[f"ratio_{num}_over_{den}{suffix}"] = ratio
    return figures
