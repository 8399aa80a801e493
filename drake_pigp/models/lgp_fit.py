"""Training a Lagrangian GP: the objective, the restarts, the shared trainer, and selection.

Seed 001 ("L-GP Modeling Framework"). The steps :meth:`.LagrangianGP.fit` runs, each callable on
its own::

    hp0 = initial_hyperparameters(q, v, vdot, residual, M0=..., dissipation=...)   # lgp_hyperparameters
    runs = train(hp0, q, v, vdot, tau, prior=prior, fixed=..., bounds=..., restarts=3, seed=0)
    best = min(runs, key=lambda r: r.nlml)              # or select_by_validation(...)
    model = LagrangianGP.condition(best.hyperparameters, q, v, vdot, tau, prior=prior)
    model = select_discrepancy_by_validation(model, (q_val, v_val, vdot_val, tau_val))   # optional

:func:`train` maximises the log marginal likelihood of the torques and the virtual observations
(:func:`negative_log_marginal_likelihood`, the joint Gram of :func:`.joint_covariance`) with
:func:`drake_pigp.gp.regression.train_hyperparameters` — the trainer of every GP of the library —
from the restarts of :func:`restart_points`, and returns *every* restart.

:func:`select_discrepancy_by_validation` chooses the model-discrepancy term ``δ`` (or any other
leaves) on a validation split instead: the same shared trainer minimises the validation records'
negative log predictive density (:func:`validation_nlpd`), the model re-conditioned at every
step. The marginal likelihood cannot tell a misfit of the model class (a friction law the
dissipation model lacks) from measurement noise, and a learned ``σ_τ`` absorbs it; a posterior
whose torque covariance leaves it out is overconfident wherever the misfit dominates its error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from drake_pigp.gp.linalg import small_cholesky, small_forward_solve
from drake_pigp.gp.regression import free_indices, train_hyperparameters, unconstrained_bounds
from drake_pigp.models.lgp_hyperparameters import (
    BlackBoxDissipation, ElasticEnergyKernel, KineticEnergyKernel, LagrangianGPHyperparameters,
    PotentialEnergyKernel, RayleighDissipation, ViscousCoulombDissipation, ViscousDissipation, factor_bounds,
    structural_zeros,
)
from drake_pigp.models.lgp_kernels import anchor_cross, torque_gram
from drake_pigp.models.lgp_posterior import (
    check_structure, joint_covariance, prior_mass_matrices, prior_torque_mean, torque_residual, virtual_observations,
)

jax.config.update("jax_enable_x64", True)

__all__ = ["Restart", "negative_log_marginal_likelihood", "fit_subsample", "restart_points", "train",
           "select_by_validation", "validation_nlpd", "select_discrepancy_by_validation", "calibrate_discrepancy",
           "DISCREPANCY_FORMS", "LOW_SPEED_STARTS", "legacy_initial",
           "legacy_bounds", "RESTART_SCALE"]

#: Standard deviation of the restarts' perturbation of the initial point (unconstrained space).
RESTART_SCALE = 0.7


@dataclass(frozen=True)
class Restart:
    """One L-BFGS-B run of :func:`train`: its hyperparameters and final negative log marginal likelihood."""

    hyperparameters: LagrangianGPHyperparameters
    nlml: float
    success: bool
    message: str
    nit: int


def negative_log_marginal_likelihood(hyperparameters, data):
    """``-log p(τ, virtual observations | θ)`` (JAX, traceable): ``1/2 yᵀK⁻¹y + log|L| + n/2 log 2π``.

    ``data = (q, v, vdot, tau, mtau, M0, anchor, y_anchor)``: the samples, the prior's torque mean
    and masses at them (``M0 = m0 I`` is taken from the tree without a prior), the anchor and the
    targets of the virtual observations (``1 + N`` of them with ``equilibrium``).
    """
    q, v, vdot, tau, mtau, M0, anchor, y_anchor = data
    hp = hyperparameters
    if hp.m0 is not None:  # no prior: M0 = m0 I
        M0 = hp.m0 * jnp.broadcast_to(jnp.eye(q.shape[1]), M0.shape)
    K = joint_covariance(hp, q, v, vdot, M0, anchor, y_anchor.shape[0] > 1)
    y = jnp.concatenate([torque_residual(hp, tau, vdot, mtau).reshape(-1), y_anchor])
    L = jnp.linalg.cholesky(K)
    z = jax.scipy.linalg.solve_triangular(L, y, lower=True)
    return 0.5 * z @ z + jnp.sum(jnp.log(jnp.diag(L))) + 0.5 * y.shape[0] * math.log(2 * math.pi)


def fit_subsample(num_samples, max_fit_samples, rng):
    """Sorted indices of a seeded random subsample of ``max_fit_samples`` (all samples if fewer)."""
    if num_samples > max_fit_samples:
        return np.sort(rng.choice(num_samples, size=max_fit_samples, replace=False))
    return np.arange(num_samples)


# The restarts' draws are assigned to the free entries in the order of the format-1 names of the
# hyperparameters (alphabetical), so that a seed gives the starting points -- hence the fits -- of
# earlier versions. The order is all this table is used for.
_DRAW_ORDER = {"kinetic.factor": "chol_T", "kinetic.lengthscale": "log_len_T", "potential.variance": "log_var_G",
               "potential.lengthscale": "log_len_G", "elastic.factor": "chol_U", "elastic.lengthscale": "log_len_U",
               "dissipation.variance": "log_var_viscous", "dissipation.viscous_variance": "log_var_viscous",
               "dissipation.coulomb_variance": "log_var_coulomb", "dissipation.factor": "chol_D",
               "dissipation.lengthscale": "log_len_D", "noise_tau": "log_noise_tau", "noise_acc": "log_noise_acc",
               "m0": "log_m0"}


def restart_points(hyperparameters, restarts, rng, *, fixed=(), bounds=None, scale=RESTART_SCALE):
    """Starting points (unconstrained vectors) of :func:`train`: the initial point, moved into the
    box of ``bounds``, then ``restarts - 1`` perturbations of it by ``N(0, scale²)`` on every free
    entry except the structural zeros of squared-entry factors (:func:`.structural_zeros`: a
    perturbed restart would search another model class)."""
    if int(restarts) < 1:
        raise ValueError(f"restarts: expected at least 1, found {restarts}")
    theta0 = np.asarray(hyperparameters.to_vector(), dtype=float)
    free = free_indices(hyperparameters, fixed)
    box = unconstrained_bounds(hyperparameters, bounds, free)
    if box is not None:
        theta0 = np.clip(theta0, box[0], box[1])
    specs = [(name, int(np.prod(shape))) for name, _, shape in hyperparameters.parameter_specs()]
    entry_leaf = np.concatenate([[i] * size for i, (_, size) in enumerate(specs)]).astype(int)
    order = sorted(free, key=lambda i: (_DRAW_ORDER.get(specs[entry_leaf[i]][0], specs[entry_leaf[i]][0]), i))
    perturb = ~structural_zeros(hyperparameters)
    starts = [theta0]
    for _ in range(int(restarts) - 1):
        z = rng.normal(0.0, scale, len(order))
        x = theta0.copy()
        x[order] += perturb[order] * z
        starts.append(x if box is None else np.clip(x, box[0], box[1]))
    return starts


def train(hyperparameters, q, v, vdot, tau, *, prior=None, anchor=None, equilibrium=True, fixed=(), bounds=None,
          restarts=3, seed=0, maxiter=200, rng=None, initial_points=None):
    """Maximum-likelihood hyperparameters by the shared trainer, from every restart.

    Args:
      hyperparameters: the initial point (e.g. :func:`.initial_hyperparameters`); its structure (which
        energies, which dissipation, which noises) is the model's.
      q, v, vdot, tau: the (n, N) samples to train on.
      prior, anchor, equilibrium: as for :func:`.condition`.
      fixed: globs over ``hyperparameters.vector_names()`` held at their initial values.
      bounds: ``{glob: (low, high)}`` in natural units (e.g. ``{"kinetic.lengthscale": (0.5, None)}``;
        :func:`.factor_bounds` bounds ``diag Σ`` through a squared-entry factor).
      restarts, seed, rng: the starting points of :func:`restart_points` (``rng`` overrides ``seed``).
      maxiter: L-BFGS-B iterations per restart.
      initial_points: explicit starting points (unconstrained vectors) instead of ``restarts``.

    Returns:
      a tuple of :class:`Restart`, one per starting point that ended at a finite likelihood, in the
      order of the starting points. The caller picks one (lowest ``nlml``, or :func:`select_by_validation`).
    """
    hp = hyperparameters
    check_structure(hp, prior)
    q, v, vdot, tau = (np.asarray(x, dtype=float) for x in (q, v, vdot, tau))
    N = q.shape[1]
    anchor = np.zeros(N) if anchor is None else np.asarray(anchor, dtype=float)
    if initial_points is None:
        rng = np.random.default_rng(seed) if rng is None else rng
        initial_points = restart_points(hp, restarts, rng, fixed=fixed, bounds=bounds)
    mtau = prior_torque_mean(prior, q, v, vdot, hp.dissipation_kind)
    M0 = np.asarray(prior_mass_matrices(prior, q, 1.0))
    y_anchor = virtual_observations(prior, anchor, equilibrium)
    data = tuple(jnp.asarray(x) for x in (q, v, vdot, tau, mtau, M0, anchor, y_anchor))
    try:
        result = train_hyperparameters(hp, negative_log_marginal_likelihood, data, initial_points=initial_points,
                                       fixed=fixed, bounds=bounds, maxiter=maxiter)
    except RuntimeError:
        raise RuntimeError("LagrangianGP training: every restart ended at a non-finite marginal likelihood; "
                           "check the data's units and the initial hyperparameters") from None
    return tuple(Restart(hp.from_vector(jnp.asarray(r.x)), r.fun, r.success, r.message, r.nit)
                 for r in result.runs if r.finite)


def select_by_validation(models, validation):
    """The model with the lowest torque RMS on ``validation = (q, v, vdot, tau)``, and that RMS.

    ``models``: conditioned models (one per restart, say) with ``inverse_dynamics(q, v, vdot)``.
    """
    qv, vv, av, tv = validation
    best, best_rms = None, np.inf
    for model in models:
        rms = float(np.sqrt(np.mean((model.inverse_dynamics(qv, vv, av)[0] - tv) ** 2)))
        if rms < best_rms:
            best, best_rms = model, rms
    return best, best_rms


def validation_nlpd(hyperparameters, data):
    """Mean negative log predictive density of validation torques (JAX, traceable) under the model
    with ``hyperparameters`` conditioned on the training samples.

    ``data = (train, val)``: ``train = (q, v, vdot, tau, mtau, M0, anchor, y_anchor)`` as in
    :func:`negative_log_marginal_likelihood`, ``val = (q, v, vdot, tau, mtau, M0)`` the validation
    samples (measured like the training ones), their prior torque mean and prior masses. Each
    validation torque is ``N(τ̂(x), Σ(x) + Σ_n(x))``: the posterior of the Lagrangian part plus the
    per-sample noise blocks (:meth:`.LagrangianGPHyperparameters.noise_blocks`, which carry the
    discrepancy ``δ`` too)::

        NLPD = 1/b Σ_i 1/2 [N log 2π + log det S_i + r_iᵀ S_i⁻¹ r_i],  S_i = Σ(x_i) + Σ_n(x_i).
    """
    (q, v, vdot, tau, mtau, M0, anchor, y_anchor), (qv, vv, av, tv, mv, M0v) = data
    hp = hyperparameters
    n, N = q.shape
    b = qv.shape[0]
    with_gradient = y_anchor.shape[0] > 1
    if hp.m0 is not None:
        M0 = hp.m0 * jnp.broadcast_to(jnp.eye(N), M0.shape)
        M0v = hp.m0 * jnp.broadcast_to(jnp.eye(N), M0v.shape)
    K = joint_covariance(hp, q, v, vdot, M0, anchor, with_gradient)
    y = jnp.concatenate([torque_residual(hp, tau, vdot, mtau).reshape(-1), y_anchor])
    L = jnp.linalg.cholesky(K)
    alpha = jax.scipy.linalg.cho_solve((L, True), y)
    Ks = jnp.concatenate([torque_gram(hp, (qv, vv, av), (q, v, vdot)),
                          anchor_cross(hp.potential, qv, anchor, with_gradient)], axis=1)  # (b N, n_tot)
    r = (torque_residual(hp, tv, av, mv).reshape(-1) - Ks @ alpha).reshape(b, N)
    Z = jax.scipy.linalg.solve_triangular(L, Ks.T, lower=True).reshape(-1, b, N)
    prior_blocks = jax.vmap(lambda x1, x2, x3: torque_gram(hp, (x1[None], x2[None], x3[None]),
                                                           (x1[None], x2[None], x3[None])))(qv, vv, av)
    S = prior_blocks - jnp.einsum("kbi,kbj->bij", Z, Z) + hp.noise_blocks(M0v, vv)
    Ls = small_cholesky(S)  # per-sample blocks: no batched LAPACK call (drake_pigp.gp.linalg)
    w = small_forward_solve(Ls, r[..., None])[..., 0]
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(Ls, axis1=1, axis2=2)), axis=1)
    return jnp.mean(0.5 * (N * math.log(2 * math.pi) + logdet + jnp.sum(w * w, axis=1)))


def _validation_arrays(validation, N):
    """``validation = (q, v, vdot, tau)`` as four finite (b, N) arrays, or a ``ValueError``."""
    qv, vv, av, tv = (np.atleast_2d(np.asarray(x, dtype=float)) for x in validation)
    if not (qv.shape == vv.shape == av.shape == tv.shape and qv.ndim == 2 and qv.shape[1] == N):
        raise ValueError(f"validation: expected four (b, {N}) arrays (q, v, vdot, tau), found shapes "
                         f"{[x.shape for x in (qv, vv, av, tv)]}")
    if not all(np.all(np.isfinite(x)) for x in (qv, vv, av, tv)):
        raise ValueError("validation: expected finite values, found NaN or inf")
    return qv, vv, av, tv


def select_discrepancy_by_validation(model, validation, *, free=("discrepancy",), initial=None, bounds=None,
                                     maxiter=100):
    """``model`` re-conditioned with the leaves ``free`` chosen on validation data.

    The shared trainer minimises :func:`validation_nlpd` of ``validation = (q, v, vdot, tau)``
    (measured like the training samples, never the test data) over the entries of ``free`` (globs
    over ``vector_names()``), every other hyperparameter held at the model's value. A model without
    a discrepancy term gets one first, starting at ``initial`` (default
    :func:`.initial_discrepancy` of the validation residual, per joint).

    Args:
      model: a conditioned :class:`.LagrangianGP` (e.g. by maximum likelihood).
      validation: ``(q, v, vdot, tau)``, (b, N) each.
      free: the leaves to choose (default the discrepancy ``δ`` alone).
      initial: the initial ``δ`` [N·m] (scalar or (N,)) of a model without a discrepancy term.
      bounds, maxiter: as for :func:`train`.

    Returns:
      the re-conditioned model; ``info["validation_nlpd"]`` (before, after) and ``info["selection"]``.
    """
    from drake_pigp.models.lgp import LagrangianGP
    from drake_pigp.models.lgp_hyperparameters import initial_discrepancy

    post = model.posterior
    hp, prior = post.hyperparameters, post.prior
    N = post.num_dof
    qv, vv, av, tv = _validation_arrays(validation, N)
    mv = prior_torque_mean(prior, qv, vv, av, hp.dissipation_kind)
    if hp.discrepancy is None:
        start = initial_discrepancy(tv - mv) if initial is None else initial
        hp = hp.replace(discrepancy=np.broadcast_to(np.asarray(start, dtype=float), (N,)).copy())
    names = hp.vector_names()
    free = (free,) if isinstance(free, str) else tuple(free)
    held = tuple(names[i] for i in free_indices(hp, free))  # every entry the globs ``free`` do not match
    q, v, vdot, tau = post.q, post.v, post.vdot, post.tau
    mtau = prior_torque_mean(prior, q, v, vdot, hp.dissipation_kind)
    M0 = np.asarray(prior_mass_matrices(prior, q, 1.0))
    M0v = np.asarray(prior_mass_matrices(prior, qv, 1.0))
    y_anchor = virtual_observations(prior, post.anchor, post.equilibrium)
    data = (tuple(jnp.asarray(x) for x in (q, v, vdot, tau, mtau, M0, post.anchor, y_anchor)),
            tuple(jnp.asarray(x) for x in (qv, vv, av, tv, mv, M0v)))
    before = float(validation_nlpd(hp, data))
    result = train_hyperparameters(hp, validation_nlpd, data, initial_points=[np.asarray(hp.to_vector())],
                                   fixed=held, bounds=bounds, maxiter=maxiter)
    chosen = hp.from_vector(jnp.asarray(result.x))
    info = dict(model.info)
    info.update({"selection": f"{info.get('selection', 'likelihood')}, then {list(free)} by validation NLPD",
                 "validation_nlpd": [before, float(result.fun)], "num_validation_samples": int(qv.shape[0])})
    return LagrangianGP.condition(chosen, q, v, vdot, tau, prior, anchor=post.anchor, equilibrium=post.equilibrium,
                                  info=info)


#: The forms of :func:`calibrate_discrepancy`'s discrepancy: a constant ``δ_j`` per joint, or
#: ``δ_j(q̇_j)² = δ_j² + δ_s,j² exp(-q̇_j² / (2 v_δ,j²))`` (:meth:`.LagrangianGPHyperparameters.discrepancy_variance`).
DISCREPANCY_FORMS = ("constant", "low_speed")

#: Starting values of ``v_δ`` [rad/s] of the low-speed form's per-joint search.
LOW_SPEED_STARTS = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0)


def _low_speed_fit(r2, s2, v, delta_bounds, velocity_bounds=(1e-3, 10.0)):
    """``(δ, δ_s, v_δ)`` of one joint minimising the marginal validation NLPD with variance
    ``s2 + δ² + δ_s² exp(-v² / (2 v_δ²))`` (L-BFGS-B in logs, from each of :data:`LOW_SPEED_STARTS`)."""
    from scipy.optimize import minimize

    def f(x):
        d2 = np.exp(2 * x[0]) + np.exp(2 * x[1]) * np.exp(-0.5 * v ** 2 * np.exp(-2 * x[2]))
        return float(np.mean(np.log(s2 + d2) + r2 / (s2 + d2)))

    scale = math.sqrt(max(float(np.mean(np.clip(r2 - s2, 0.0, None))), delta_bounds[0] ** 2))
    box = [tuple(np.log(delta_bounds))] * 2 + [tuple(np.log(velocity_bounds))]
    best = None
    for v0 in LOW_SPEED_STARTS:
        x0 = np.clip(np.log([0.5 * scale, scale, v0]), [b[0] for b in box], [b[1] for b in box])
        res = minimize(f, x0, method="L-BFGS-B", bounds=box)
        if best is None or res.fun < best.fun:
            best = res
    return np.exp(best.x)


def calibrate_discrepancy(model, validation, *, iterations=3, bounds=(1e-6, 1e3), form="constant"):
    """``model`` re-conditioned with the per-joint discrepancy ``δ`` that maximises the validation
    likelihood joint by joint; cheap enough for thousands of training samples.

    Each of ``iterations`` steps takes the current model's validation residuals ``r_ij`` and
    predictive variances without the discrepancy, ``s_ij² = Σ_jj(x_i) - δ_j(x_i)² + Σ_n,jj(x_i)``
    (the Lagrangian posterior plus the noise blocks), sets each ``δ_j`` to the minimiser of the
    joint's marginal validation NLPD

        1/b Σ_i [log(s_ij² + δ_j²) + r_ij² / (s_ij² + δ_j²)] / 2   (bounded scalar search in log δ_j),

    or, with ``form="low_speed"``, ``δ_j²`` replaced by ``δ_j² + δ_s,j² exp(-q̇_ij² / (2 v_δ,j²))``
    and the three per-joint values searched together (:data:`LOW_SPEED_STARTS`): the form for a
    misfit concentrated near velocity reversals (a friction law the model class lacks,
    :class:`.LagrangianGPHyperparameters`),

    and re-conditions on the training samples (so the Gram carries the new ``δ`` too). A fixed point
    of the steps is a stationary point of the per-joint marginal validation likelihood with the
    posterior's dependence on ``δ`` through the Gram held at the previous step: the exact joint
    optimum, at the cost of a gradient through the Cholesky factor, is :func:`select_discrepancy_by_validation`.

    Args:
      model: a conditioned :class:`.LagrangianGP`, with or without a discrepancy term.
      validation: ``(q, v, vdot, tau)`` (b, N) each, measured like the training samples.
      iterations: re-conditionings (at least 1).
      bounds: the range of ``δ_j`` (and ``δ_s,j``) [N·m].
      form: one of :data:`DISCREPANCY_FORMS`; ``"constant"`` (default) keeps ``δ`` constant.

    Returns:
      the re-conditioned model; ``info["validation_nlpd"]`` (before, after: the mean over samples of
      the summed per-joint marginal NLPDs) and ``info["selection"]``.
    """
    from scipy.optimize import minimize_scalar

    from drake_pigp.models.lgp import LagrangianGP

    post = model.posterior
    N = post.num_dof
    qv, vv, av, tv = _validation_arrays(validation, N)
    if int(iterations) < 1:
        raise ValueError(f"iterations: expected at least 1, found {iterations}")
    if form not in DISCREPANCY_FORMS:
        raise ValueError(f"form: expected one of {DISCREPANCY_FORMS}, found {form!r}")
    M0v = prior_mass_matrices(post.prior, qv, post.hyperparameters.m0 if post.hyperparameters.m0 is not None else 1.0)

    def residuals(m):
        hp = m.hyperparameters
        mean, cov = m.inverse_dynamics(qv, vv, av)
        noise = np.asarray(hp.noise_blocks(jnp.asarray(M0v), jnp.asarray(vv)))
        d2 = np.asarray(hp.discrepancy_variance(vv))
        base = np.diagonal(cov + noise, axis1=1, axis2=2) - 2 * d2
        return tv - mean, np.clip(base, 1e-300, None), d2

    def marginal_nlpd(r2, s2, d2):
        return float(np.mean(np.sum(0.5 * (np.log(2 * np.pi * (s2 + d2)) + r2 / (s2 + d2)), axis=1)))

    current, before = model, None
    for _ in range(int(iterations)):
        r, s2, d2 = residuals(current)
        # noise_blocks carry δ² once and the covariance once: ``base`` has both taken out
        if before is None:
            before = marginal_nlpd(r ** 2, s2, d2)
        delta = np.empty(N)
        if form == "low_speed":
            low_speed, velocity = np.empty(N), np.empty(N)
            for j in range(N):
                delta[j], low_speed[j], velocity[j] = _low_speed_fit(r[:, j] ** 2, s2[:, j], vv[:, j], bounds)
            hp = current.hyperparameters.replace(discrepancy=delta, discrepancy_low_speed=low_speed,
                                                 discrepancy_velocity=velocity)
        else:
            for j in range(N):
                f = lambda log_d: float(np.mean(np.log(s2[:, j] + np.exp(2 * log_d)) +  # noqa: E731
                                                r[:, j] ** 2 / (s2[:, j] + np.exp(2 * log_d))))
                delta[j] = math.exp(minimize_scalar(f, bounds=tuple(np.log(bounds)), method="bounded").x)
            hp = current.hyperparameters.replace(discrepancy=delta)
        current = LagrangianGP.condition(hp, post.q, post.v, post.vdot, post.tau, post.prior, anchor=post.anchor,
                                         equilibrium=post.equilibrium)
    r, s2, d2 = residuals(current)
    info = dict(model.info)
    info.update({"selection": f"{info.get('selection', 'likelihood')}, then the discrepancy by validation "
                              f"(calibrate_discrepancy, {form}, {int(iterations)} steps)",
                 "validation_nlpd": [before, marginal_nlpd(r ** 2, s2, d2)], "num_validation_samples": int(qv.shape[0])})
    return LagrangianGP(current.posterior, info=info)


# ---------------------------------------------------------------------------------------------
# the names of format 1, still accepted by LagrangianGP.fit(initial=dict, bounds=...)
# ---------------------------------------------------------------------------------------------
_LEGACY_BOUNDS = {"len_T": "kinetic.lengthscale", "len_G": "potential.lengthscale", "var_G": "potential.variance",
                  "noise_tau": "noise_tau", "noise_acc": "noise_acc", "m0": "m0", "len_U": "elastic.lengthscale",
                  "var_coulomb": "dissipation.coulomb_variance", "len_D": "dissipation.lengthscale",
                  "len_F": "dissipation.lengthscale"}
_LEGACY_SIGMA = {"Sigma_T": "kinetic.factor", "Sigma_U": "elastic.factor", "Sigma_D": "dissipation.factor"}


def fixed_names(hyperparameters, fixed, options, prior):
    """The hyperparameters held fixed in training: ``fixed`` (a name or names) plus the noises the
    caller specified in ``options`` (``torque_noise``, ``accel_noise``); without a prior the
    acceleration noise is always fixed (``σ_α² m0² I`` would duplicate ``σ_τ² I``)."""
    fixed = tuple((fixed,) if isinstance(fixed, str) else fixed)
    if hyperparameters.noise_tau is not None and options.get("torque_noise") is not None:
        fixed += ("noise_tau",)
    if hyperparameters.noise_acc is not None and (options.get("accel_noise") is not None or prior is None):
        fixed += ("noise_acc",)
    return fixed


def legacy_bounds(bounds, hyperparameters):
    """``bounds`` with the format-1 keys (``len_T``, ``Sigma_T`` ...) translated to globs over
    ``hyperparameters.vector_names()``; other keys pass through. ``Sigma_*: (None, hi)`` becomes the
    factor box of :func:`.factor_bounds`."""
    if bounds is None:
        return None
    if not isinstance(bounds, dict):
        raise TypeError(f"bounds: expected a dict of (low, high) pairs, found {type(bounds).__name__}")
    out = {}
    for key, pair in bounds.items():
        if key in _LEGACY_SIGMA:
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2) or pair[0] is not None:
                raise ValueError(f"bounds[{key!r}]: only an upper bound on diag {key} is supported, "
                                 f"expected (None, hi), found {pair!r}")
            out[_LEGACY_SIGMA[key]] = factor_bounds(pair[1], hyperparameters.num_dof)
        elif key == "var_viscous":
            kind = hyperparameters.dissipation_kind
            out["dissipation.viscous_variance" if kind == "viscous_coulomb" else "dissipation.variance"] = pair
        else:
            out[_LEGACY_BOUNDS.get(key, key)] = pair
    return out


def legacy_initial(initial, hyperparameters):
    """``hyperparameters`` with the constrained values of a format-1 ``initial`` dict
    (``Sigma_T, len_T, len_G, var_G, noise_tau, noise_acc, m0, var_viscous, var_coulomb, Sigma_D,
    len_D, B, len_F, Sigma_U, len_U``); keys for parts the model lacks are ignored."""
    known = {"Sigma_T", "len_T", "len_G", "var_G", "noise_tau", "noise_acc", "m0", "var_viscous", "var_coulomb",
             "Sigma_D", "len_D", "B", "len_F", "Sigma_U", "len_U"}
    unknown = set(initial) - known
    if unknown:
        raise ValueError(f"initial: unknown keys {sorted(unknown)}; expected some of {sorted(known)}")
    hp = hyperparameters
    get = lambda key, default: np.asarray(initial[key], dtype=float) if key in initial else default  # noqa: E731
    kin = KineticEnergyKernel(
        KineticEnergyKernel.from_sigma(initial["Sigma_T"], hp.kinetic.lengthscale).factor if "Sigma_T" in initial
        else hp.kinetic.factor, get("len_T", hp.kinetic.lengthscale))
    pot = PotentialEnergyKernel(get("var_G", hp.potential.variance), get("len_G", hp.potential.lengthscale))
    el = hp.elastic
    if el is not None:
        el = ElasticEnergyKernel(ElasticEnergyKernel.from_sigma(initial["Sigma_U"], el.lengthscale).factor
                                 if "Sigma_U" in initial else el.factor, get("len_U", el.lengthscale))
    d = hp.dissipation
    if isinstance(d, ViscousDissipation):
        d = ViscousDissipation(get("var_viscous", d.variance))
    elif isinstance(d, ViscousCoulombDissipation):
        d = ViscousCoulombDissipation(get("var_viscous", d.viscous_variance), get("var_coulomb", d.coulomb_variance),
                                      d.coulomb_width)
    elif isinstance(d, RayleighDissipation):
        d = RayleighDissipation(RayleighDissipation.from_sigma(initial["Sigma_D"], d.lengthscale).factor
                                if "Sigma_D" in initial else d.factor, get("len_D", d.lengthscale))
    elif isinstance(d, BlackBoxDissipation):
        d = BlackBoxDissipation(BlackBoxDissipation.from_sigma(initial["B"], d.lengthscale).factor
                                if "B" in initial else d.factor, get("len_F", d.lengthscale))
    noise = {k: (get(k, getattr(hp, k)) if getattr(hp, k) is not None else None)
             for k in ("noise_tau", "noise_acc", "m0")}
    return LagrangianGPHyperparameters(kin, pot, elastic=el, dissipation=d, discrepancy=hp.discrepancy, **noise)
