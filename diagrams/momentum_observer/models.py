"""The observers' models: the manufacturer model, the identified parametric model, the L-GP."""

from __future__ import annotations

import pathlib

import numpy as np

from .scenario import NUM_DOF


def nominal_model(scale):
    """The manufacturer model: the published iiwa 14 with per-link mass/inertia factors ``scale``,
    no friction, no armature."""
    from drake_pigp.plants import MultibodyModel, make_iiwa14_plant

    return MultibodyModel(make_iiwa14_plant(friction=False, scale=scale))


def identify_parametric(meas, nominal_scale, *, coulomb_width, stride=10):
    """Least-squares identification of per-link scales and per-joint viscous/Coulomb friction.

    ``tau_m = tau_nominal + sum_i (theta_i - 1) dY_i + D_v v + F_c tanh(v / eps)`` where ``dY_i`` is
    the change of the manufacturer model's inverse dynamics when link i's mass and inertia double
    (exact: rigid-body dynamics are linear in them). Returns ``(model, fit, theta)``: the identified
    model (``MultibodyModel`` of ``make_iiwa14_plant(scale=nominal_scale * theta, damping=D_v)``
    with the Coulomb term added), the :class:`~drake_pigp.models.identification.LinearFit` and the
    link factors ``theta``.
    """
    from drake_pigp.models.identification import fit_linear_parameters, friction_regressor
    from drake_pigp.plants import MultibodyModel, StribeckCoulombFriction, make_iiwa14_plant

    q, v, vdot, tau = (meas[k][::stride] for k in ("q", "v", "vdot", "tau_m"))
    n = NUM_DOF
    base = nominal_model(nominal_scale).inverse_dynamics(q, v, vdot)[0]
    columns = []
    for i in range(n):
        doubled = nominal_scale.copy()
        doubled[i] *= 2.0
        tau_i = nominal_model(doubled).inverse_dynamics(q, v, vdot)[0]
        columns.append(tau_i - base)
    Y = np.concatenate([np.stack(columns, axis=2), friction_regressor(v, coulomb_width)], axis=2)
    # parameter vector: theta - 1 (7), D_v (7), F_c (7)
    names = [f"scale_link{i + 1}" for i in range(n)] + [f"viscous{i + 1}" for i in range(n)] + \
            [f"coulomb{i + 1}" for i in range(n)]
    lower = np.r_[np.full(n, 0.2 - 1.0), np.zeros(2 * n)]
    upper = np.r_[np.full(n, 5.0 - 1.0), np.full(2 * n, np.inf)]
    fit = fit_linear_parameters(Y, tau - base, names=names, lower=lower, upper=upper)
    theta = 1.0 + fit.params[:n]
    d_v, f_c = fit.params[n:2 * n], fit.params[2 * n:]
    plant = make_iiwa14_plant(friction=True, scale=nominal_scale * theta, damping=d_v)
    model = StribeckCoulombFriction(f_c, coulomb_width).wrap(MultibodyModel(plant))
    return model, fit, theta


def validation_split(meas, num_samples):
    """The validation samples of the training record: every second midpoint between the
    ``num_samples`` equidistant samples :func:`fit_lgp` trains on (measured, noisy; never fitted)."""
    idx = np.linspace(0, len(meas["t"]) - 1, num_samples).round().astype(int)
    mid = ((idx[:-1] + idx[1:]) // 2)[::2]
    return tuple(meas[k][mid] for k in ("q", "v", "vdot", "tau_m"))


#: Every how many samples (1 kHz) of a discrepancy-validation record :func:`fit_lgp` scores.
VALIDATION_STRIDE = 40


def discrepancy_validation_record(scenario, duration=8.0):
    """The measured record of ``scenario.discrepancy_validation`` (``duration`` s) on which
    :func:`fit_lgp` chooses the model discrepancy: simulated like the training record, its own
    measurement-noise seed."""
    from .truth import measure, simulate_truth

    return measure(simulate_truth(scenario.discrepancy_validation, duration, truth=scenario.truth,
                                  controller_scale=scenario.nominal_scale, label="discrepancy validation"),
                   scenario.noise, scenario.measurement_seeds["discrepancy_validation"])


def fit_lgp(meas, prior, *, num_samples, seed, fit_samples=100, restarts=1, maxiter=40,
            lengthscale_min=2.0, coulomb_width=None, discrepancy=True, torque_noise=None, accel_noise=None,
            validation=None, discrepancy_form="constant", calibrate=True):
    """Fit the L-GP on ``num_samples`` equidistant samples of the training excitation.

    The hyperparameters are trained on a seeded random subsample of ``fit_samples`` of them
    (``max_fit_samples``), ``restarts`` L-BFGS-B runs of at most ``maxiter`` iterations, to keep the
    fit inside the diagram's time budget; the model is then conditioned on all ``num_samples``.
    ``equilibrium=False``: ``q = 0`` is not an equilibrium of the arm, only the gauge ``V(0) = 0``.

    What an engineer knows about the arm enters as initial values and box bounds (``fit(initial=,
    bounds=)``); without them the likelihood overfits (a larger torque error on the validation
    run and an *indefinite* ``M^`` further from the truth than the prior; more iterations or
    hyperparameter samples made it worse). Chosen on two other excitations (seeds 1 and 2), never
    on the reported validation:

    * the kinetic GP is diagonal (``Sigma_T`` starts diagonal and stays so: the model's
      corrections of ``M`` are per joint, like the prior's errors -- link scales and rotor
      inertia), its 1-sigma at most 25 % of the prior's mean inertia (the manufacturer's tolerance)
      plus 0.1 kg m^2 of unmodelled rotor inertia per joint;
    * length scales of the kinetic and potential GPs at least ``lengthscale_min`` = 2 rad, above the
      excitation's per-joint range: smooth corrections, not interpolation;
    * the potential GP's torque std at most twice the prior's largest per-joint residual std;
    * friction: the Coulomb variance starts at 4 (N m)^2 instead of a small data-driven value that
      pinned it far below the arm's friction levels (which short-length-scale kinetic/potential
      corrections then absorbed), viscous/Coulomb variances at most 4 / 9;
    * ``coulomb_width``: the Coulomb feature ``tanh(v / eps)`` with the drives' ``eps`` (the same
      shape the identified parametric model uses) instead of ``sign(v)``.

    ``discrepancy`` (default True): a per-joint model-discrepancy term ``δ``, part of the torque's
    predictive covariance. A learned ``σ_τ`` (and ``σ_α``) absorbs the friction the viscous-Coulomb
    model lacks, and the posterior of the Lagrangian part alone is several times too confident
    (``benchmarks.calibration``). The noise of a measurement cannot be told from a misfit by any
    likelihood, so the sensors' noise std ``torque_noise`` (N m) and ``accel_noise`` (rad/s^2) --
    their specification, known to the engineer -- are fixed, ``δ`` is learned with the other
    hyperparameters and then re-chosen on held-out data
    (:func:`drake_pigp.models.lgp_fit.calibrate_discrepancy`, form ``discrepancy_form``):
    ``validation``, a measured record of another motion (every :data:`VALIDATION_STRIDE`-th
    sample; :func:`discrepancy_validation_record`), or without one the training record's held-out
    midpoints (:func:`validation_split`). The midpoints lie 25 ms from training samples of the same
    motion, where the GP's corrections interpolate the friction misfit of the training trajectory
    itself; their residuals understate the error along any other motion and the δ chosen on them
    leaves the posterior overconfident (``benchmarks.calibration``). ``calibrate=False``: the
    maximum-likelihood model with its learned ``δ``, before that choice.

    The resulting model quality is reported by the study (``torque_rms_lgp_static``,
    ``mass_matrix_error_lgp_static``, ``torque_z_rms_lgp_static``).
    """
    from drake_pigp.models import LagrangianGP

    idx = np.linspace(0, len(meas["t"]) - 1, num_samples).round().astype(int)
    q, v, vdot, tau = (meas[k][idx] for k in ("q", "v", "vdot", "tau_m"))
    n = q.shape[1]
    m0_diag = np.mean([np.diag(prior.mass_matrix(x)) for x in q], axis=0)
    sigma_T_max = (0.25 * m0_diag + 0.1) ** 2
    resid = tau - np.asarray(prior.inverse_dynamics(q, v, vdot)[0])
    var_G_max = (2.0 * lengthscale_min * float(np.max(np.std(resid, axis=0)))) ** 2
    initial = {"Sigma_T": np.diag(sigma_T_max / 4.0),
               "var_viscous": np.full(n, 1.0), "var_coulomb": np.full(n, 4.0)}
    bounds = {"len_T": (lengthscale_min, None), "len_G": (lengthscale_min, None),
              "Sigma_T": (None, sigma_T_max), "var_G": (None, var_G_max),
              "var_viscous": (None, 4.0), "var_coulomb": (None, 9.0)}
    noise = {"discrepancy": "auto", "torque_noise": torque_noise, "accel_noise": accel_noise} if discrepancy else {}
    model = LagrangianGP.fit(q, v, vdot, tau, prior=prior, dissipation="viscous_coulomb", seed=seed,
                             equilibrium=False, max_fit_samples=min(fit_samples, num_samples),
                             restarts=restarts, maxiter=maxiter, initial=initial, bounds=bounds,
                             coulomb_width=coulomb_width, **noise)
    if not (discrepancy and calibrate):
        return model
    from drake_pigp.models.lgp_fit import calibrate_discrepancy

    if validation is None:
        held_out = validation_split(meas, num_samples)
    elif isinstance(validation, dict):
        k = np.arange(0, len(validation["t"]), VALIDATION_STRIDE)
        held_out = tuple(validation[key][k] for key in ("q", "v", "vdot", "tau_m"))
    else:
        held_out = tuple(validation)
    return calibrate_discrepancy(model, held_out, form=discrepancy_form)


#: Where ``benchmarks.lgp_scale`` saves its largest sparse L-GP, fitted on the ten-minute 1 kHz
#: robot log (``sparse_model_path(DIR / "models", 100_000)`` of its committed results folder).
DEFAULT_SPARSE_MODEL = (pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "lgp_scale"
                        / "models" / "sparse_n100000.npz")


def load_sparse_model(path):
    """The sparse L-GP of the robot log at ``path`` (:meth:`SparseLagrangianGP.load`, no prior:
    ``benchmarks.lgp_scale`` fits it without one); a missing file is a ``ValueError`` naming it."""
    from drake_pigp.models import SparseLagrangianGP

    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"sparse_model: expected a SparseLagrangianGP file written by benchmarks.lgp_scale, "
                         f"found no file at {path}")
    model = SparseLagrangianGP.load(path, prior=None)
    if model.num_dof != NUM_DOF:
        raise ValueError(f"sparse_model: expected a {NUM_DOF}-DoF model, found {model.num_dof} DoF in {path}")
    return model
