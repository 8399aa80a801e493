"""Lagrangian Gaussian process (L-GP): a physically consistent GP model of an Euler-Lagrange system.

Seed 001 ("L-GP Modeling Framework" … "Equilibria & Conservatism"), Evangelisti & Hirche 2022/2024.

Model::

    L = T - V,  T = 1/2 q̇ᵀ M(q) q̇,  V = G(q),
    τ = d/dt ∂L/∂q̇ - ∂L/∂q + τ_f + ε = M q̈ + C(q, q̇) q̇ + g(q) + τ_f + ε,

* ``M_bc(q) ~ GP(M0_bc(q), ·)`` with the kinetic kernel of :mod:`.lgp_kernels`
  (``Σ_T = (L∘L)(L∘L)ᵀ``, ARD SE in ``q``), ``M`` symmetric (independent GPs on the upper triangle);
* ``G(q) ~ GP(m_G, σ_G² k_SE)``, conditioned on the noise-free *virtual observations*
  ``V(q_e) = 0`` and ``∇V(q_e) = 0`` at the anchor ``q_e`` (default ``0``, seed: ``V̂(0) = 0``,
  ``∇V̂(0) = 0``). They are rows of the joint Gram, so the guarantee holds to round-off.
  ``equilibrium=False`` keeps only ``V(q_e) = 0`` (the potential's additive constant is not
  observable from torques; this gauge is always imposed): use it when ``q_e`` is *not* an
  equilibrium of the system — e.g. the DeLaN character arm, whose ``g(q)`` is far from zero
  everywhere near ``q = 0``;
* the dissipation ``τ_f`` is one of :data:`.lgp_kernels.DISSIPATIONS`;
* noise per sample ``Σ_n = σ_τ² I + σ_α² M0 M0ᵀ`` (acceleration noise through the prior ``M0``).

Prior mean: ``prior`` is any object with ``mass_matrix(q)``, ``bias_term(q, v)``, ``gravity(q)``
(optionally ``dissipation(q, v)``, ``coriolis_matrix(q, v)``, ``potential_energy(q)``), e.g.
``drake_pigp.plants.MultibodyModel`` of a nominal plant; see :mod:`.lgp_posterior`. ``prior=None``:
``M0 = m0 I`` with a learned scale ``m0``, ``m_G = 0``.

Posterior means are cross-covariances with the torque data times ``α = (K + Σ_n)⁻¹ (y - m)``,
in closed form (no autodiff at query time):

* ``M̂(q) = M0(q) + Σ_T ∘ [sym(Σ_i k_i α_i q̈_iᵀ + Σ_i k_i s_i α_i q̇_iᵀ) - 1/2 Σ_i k_i t_i q̇_i q̇_iᵀ]``,
  ``u_i = W_T (q - q_i)``, ``s_i = q̇_i·u_i``, ``t_i = α_i·u_i`` — symmetric by construction;
* ``Ĉ`` from the Christoffel symbols of ``M̂`` (so ``dM̂/dt - 2Ĉ`` is skew), ``ĝ = ∇V̂``, ``V̂``,
  ``T̂ = 1/2 q̇ᵀ M̂ q̇`` (a quadratic form in ``q̇``), ``τ̂_f``.

The layers of a model::

    lgp_hyperparameters   the Module tree θ and the data-driven initial point
    lgp_fit               the likelihood, the restarts, training by the shared GP trainer
    lgp_posterior         LagrangianGPPosterior: what a trained model is; the joint Gram; conditioning
    lgp                   LagrangianGP: queries of a posterior (JAX), fit = the steps in a row, save/load
    lgp_compiled          CompiledLagrangianGP: the same queries in NumPy, for Drake callbacks
"""

from __future__ import annotations

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from drake_pigp._npz import read_npz_with_header
from drake_pigp.gp.linalg import posterior_covariance
from drake_pigp.models import error_bound as _eb
from drake_pigp.models import lgp_hyperparameters as _hyper
from drake_pigp.models.lgp_fit import (
    fit_subsample, fixed_names, legacy_bounds, legacy_initial, restart_points, train,
)
from drake_pigp.models.lgp_hyperparameters import LagrangianGPHyperparameters, initial_hyperparameters
from drake_pigp.models.lgp_kernels import DISSIPATIONS, anchor_cross, se, torque_gram
from drake_pigp.models.lgp_posterior import (
    LagrangianGPPosterior, check_prior, condition, eval_prior, has_prior_dissipation, prior_mass_matrices,
    prior_potential, prior_torque_mean,
)

jax.config.update("jax_enable_x64", True)

__all__ = ["LagrangianGP", "FORMAT", "FORMAT_VERSION"]

FORMAT = "drake_pigp.LagrangianGP"
#: 2: the posterior object (hyperparameter tree by vector names, Cholesky factor); 1: a dict of
#: constrained hyperparameters (``Sigma_T``, ``w_T``, ...), not read any more.
FORMAT_VERSION = 2


# ---------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------
def _as_states(name, x, N):
    """``x`` as ``(batch, N)`` float64 plus whether it was a single state; clear errors."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a numeric array, found {type(x).__name__}") from None
    if arr.ndim not in (1, 2) or arr.shape[-1] != N:
        raise ValueError(f"{name}: expected shape ({N},) or (batch, {N}) for this {N}-DoF model, "
                         f"found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, found NaN or inf")
    return np.atleast_2d(arr), arr.ndim == 1


def _states(N, **arrays):
    out, single, batch = [], None, None
    for name, x in arrays.items():
        arr, s = _as_states(name, x, N)
        if single is None:
            single, batch = s, arr.shape[0]
        elif s != single or arr.shape[0] != batch:
            raise ValueError(f"{name}: expected the same leading shape as {next(iter(arrays))} "
                             f"({'single state' if single else batch}), found {np.shape(x)}")
        out.append(arr)
    return out, single


def _unbatch(x, single):
    return x[0] if single else x


# ---------------------------------------------------------------------------------------------
# posterior means of the GP parts (JAX, one state; vmapped for batches)
# ---------------------------------------------------------------------------------------------
def _entry_se(kernel, tr, q):
    """Per-entry ``k_i,bc``, ``s_i,bc = q̇_i·u``, ``t_i,bc = α_i·u``, ``u = W_bc (q - q_i)``, each (n, N, N)."""
    W = kernel.weights
    N = q.shape[0]
    Wf = W.reshape(N * N, N).T  # (m, (b, c))
    d = q[None, :] - tr["q"]
    k = jnp.exp(-0.5 * (d * d) @ Wf)
    s = (tr["v"] * d) @ Wf
    t = (tr["alpha"] * d) @ Wf
    return tuple(x.reshape(-1, N, N) for x in (k, s, t))


def _sym_outer(x, y):
    return 0.5 * (x[:, :, None] * y[:, None, :] + y[:, :, None] * x[:, None, :])


def _mass_gp(hp, tr, q):
    """GP part of ``M̂(q)`` (N, N), closed form (module docstring; per-entry kernels:
    ``M̂_bc = Σ_bc Σ_i k_i,bc [sym(α_i q̈_iᵀ) + s_i,bc sym(α_i q̇_iᵀ) - 1/2 t_i,bc q̇_i q̇_iᵀ]_bc``)."""
    if hp.kinetic.per_entry:
        k, s, t = _entry_se(hp.kinetic, tr, q)
        al, vv, aa = tr["alpha"], tr["v"], tr["vdot"]
        terms = k * (_sym_outer(al, aa) + s * _sym_outer(al, vv) - 0.5 * t * vv[:, :, None] * vv[:, None, :])
        Mt = hp.kinetic.sigma * jnp.sum(terms, axis=0)
        return 0.5 * (Mt + Mt.T)
    k, u = se(q[None], tr["q"], hp.kinetic.weights)
    k, u = k[0], u[0]
    al, vv, aa = tr["alpha"], tr["v"], tr["vdot"]
    s = jnp.sum(vv * u, axis=1)
    t = jnp.sum(al * u, axis=1)
    A = (k[:, None] * al).T @ aa + ((k * s)[:, None] * al).T @ vv
    B = ((k * t)[:, None] * vv).T @ vv
    Mt = hp.kinetic.sigma * (0.5 * (A + A.T) - 0.5 * B)
    return 0.5 * (Mt + Mt.T)  # bitwise symmetric (a matmul VᵀDV need not be)


def _potential_gp(hp, tr, q, with_gradient):
    """GP part of ``V̂(q)`` (scalar): data term plus the anchor's virtual observations."""
    var = hp.potential.variance
    k, u = se(q[None], tr["q"], hp.potential.weights)
    val = var * jnp.sum(k[0] * jnp.sum(u[0] * tr["alpha"], axis=1))
    ke, ue = se(q[None], tr["anchor"][None], hp.potential.weights)
    ke, ue = ke[0, 0], ue[0, 0]
    ae = tr["alpha_anchor"]
    val = val + var * ke * ae[0]
    if with_gradient:
        val = val + var * ke * (ue @ ae[1:])
    if hp.elastic is not None:
        val = val + 0.5 * q @ _stiffness_gp(hp, tr, q) @ q  # Û = 1/2 qᵀ Ŝ q (elastic energy)
    return val


def _stiffness_gp(hp, tr, q):
    """GP part of ``Ŝ(q)``: ``Σ_U ∘ Σ_i k_i [sym(α_i q_iᵀ) + 1/2 t_i q_i q_iᵀ]``, ``t_i = α_i·W_U(q - q_i)``
    (per-entry kernels: ``k_i``, ``t_i`` per entry)."""
    if hp.elastic.per_entry:
        k, _, t = _entry_se(hp.elastic, tr, q)
        al, qq = tr["alpha"], tr["q"]
        S = hp.elastic.sigma * jnp.sum(k * (_sym_outer(al, qq) + 0.5 * t * qq[:, :, None] * qq[:, None, :]), axis=0)
        return 0.5 * (S + S.T)
    k, u = se(q[None], tr["q"], hp.elastic.weights)
    k, u = k[0], u[0]
    al, qq = tr["alpha"], tr["q"]
    t = jnp.sum(al * u, axis=1)
    A = (k[:, None] * al).T @ qq
    B = ((k * t)[:, None] * qq).T @ qq
    S = hp.elastic.sigma * (0.5 * (A + A.T) + 0.5 * B)
    return 0.5 * (S + S.T)


def _dissipation_gp(hp, tr, q, v):
    """GP part of ``τ̂_f(q, q̇)`` (N,)."""
    al, vv, d = tr["alpha"], tr["v"], hp.dissipation
    kind = hp.dissipation_kind
    if kind is None:
        return jnp.zeros_like(v)
    if kind == "viscous":
        return d.variance * v * jnp.sum(vv * al, axis=0)
    if kind == "viscous_coulomb":
        phi = d.coulomb_feature
        return (d.viscous_variance * v * jnp.sum(vv * al, axis=0)
                + d.coulomb_variance * phi(v) * jnp.sum(phi(vv) * al, axis=0))
    if kind == "rayleigh":
        k, _ = se(q[None], tr["q"], d.weights)
        A = (k[0][:, None] * al).T @ vv
        return (d.sigma * 0.5 * (A + A.T)) @ v
    k, _ = se(v[None], vv, d.weights)  # black_box
    return v * (d.sigma @ jnp.sum(k[0][:, None] * vv * al, axis=0))


def _christoffel(dM, v):
    """``C_ij = Σ_k 1/2 (∂_k M_ij + ∂_j M_ik - ∂_i M_jk) v_k`` from ``dM[i, j, k] = ∂_k M_ij``."""
    return 0.5 * (dM @ v + jnp.einsum("ikj,k->ij", dM, v) - jnp.einsum("jki,k->ij", dM, v))


@partial(jax.jit, static_argnames=("with_gradient",))
def _gp_parts(hp, tr, q, v, *, with_gradient):
    """Batched GP parts: ``M̃ (b,N,N), C̃ (b,N,N), g̃ (b,N), Ṽ (b,), τ̃_f (b,N)``."""

    def one(qq, vv):
        M = _mass_gp(hp, tr, qq)
        dM = jax.jacfwd(lambda x: _mass_gp(hp, tr, x))(qq)
        V, g = jax.value_and_grad(lambda x: _potential_gp(hp, tr, x, with_gradient))(qq)
        return M, _christoffel(dM, vv), g, V, _dissipation_gp(hp, tr, qq, vv)

    return jax.vmap(one)(q, v)


@partial(jax.jit, static_argnames=("with_gradient",))
def _torque_gp_jacobian(hp, tr, q, v, a, *, with_gradient):
    """``jax.jacfwd`` of the GP part ``M̃ q̈ + C̃ q̇ + g̃ + τ̃_f`` w.r.t. ``(q, q̇)`` at one state."""

    def torque(qq, vv):
        M = _mass_gp(hp, tr, qq)
        dM = jax.jacfwd(lambda x: _mass_gp(hp, tr, x))(qq)
        g = jax.grad(lambda x: _potential_gp(hp, tr, x, with_gradient))(qq)
        return M @ a + _christoffel(dM, vv) @ vv + g + _dissipation_gp(hp, tr, qq, vv)

    return jax.jacfwd(torque, argnums=(0, 1))(q, v)


@partial(jax.jit, static_argnames=("with_gradient",))
def _torque_gp_jacobian_batch(hp, tr, q, v, a, *, with_gradient):
    """:func:`_torque_gp_jacobian` at each row of ``(q, v, a)`` (b, N): ``jax.vmap`` ped, (b, N, N) each."""
    one = partial(_torque_gp_jacobian, with_gradient=with_gradient)
    return jax.vmap(one, in_axes=(None, None, 0, 0, 0))(hp, tr, q, v, a)


@partial(jax.jit, static_argnames=("with_gradient",))
def _cross_cov(hp, tr, q, v, a, *, with_gradient):
    """``Cov(τ(x*), [τ_train; anchor])`` (b N, n N + n_e) and the prior block ``k_τ(x*, x*)`` (b, N, N)."""
    Xs = (q, v, a)
    Xt = (tr["q"], tr["v"], tr["vdot"])
    Kx = torque_gram(hp, Xs, Xt)
    Ka = anchor_cross(hp.potential, q, tr["anchor"], with_gradient)
    return jnp.concatenate([Kx, Ka], axis=1), _torque_prior_blocks(hp, q, v, a)


@jax.jit
def _torque_prior_blocks(hp, q, v, a):
    """The prior blocks ``k_τ(x_i, x_i)`` (b, N, N) at the states ``(q, v, a)`` (b, N) each."""
    b, N = q.shape
    Kss = jax.vmap(lambda x1, x2, x3: torque_gram(hp, (x1[None], x2[None], x3[None]),
                                                  (x1[None], x2[None], x3[None])))(q, v, a)
    return Kss.reshape(b, N, N)


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
class LagrangianGP:
    """A trained Lagrangian GP (immutable): the queries of a :class:`.LagrangianGPPosterior`.

    Build it with :meth:`fit` (all steps in a row), :meth:`condition` (given hyperparameters) or
    :meth:`load`. Every query method takes single states ``(N,)`` or batches ``(batch, N)`` and
    returns accordingly. Sign convention ``τ = M q̈ + C q̇ + g + τ_f`` (Drake's ``g = -τ_g``).

    Args:
      posterior: the :class:`.LagrangianGPPosterior`.
      info: fit diagnostics (a JSON-serialisable dict, saved with the model).
    """

    def __init__(self, posterior, info=None):
        if not isinstance(posterior, LagrangianGPPosterior):
            raise TypeError(f"posterior: expected a LagrangianGPPosterior, found {type(posterior).__name__}")
        self.posterior = posterior
        self.info = dict(info or {})
        post = posterior
        self._tr = {"q": jnp.asarray(post.q), "v": jnp.asarray(post.v), "vdot": jnp.asarray(post.vdot),
                    "alpha": jnp.asarray(post.alpha), "alpha_anchor": jnp.asarray(post.alpha_anchor),
                    "anchor": jnp.asarray(post.anchor)}

    # --- construction: the steps ----------------------------------------------------------------
    @staticmethod
    def initial_hyperparameters(q, v, vdot, tau, prior=None, dissipation=None, **options):
        """The data-driven initial point (:func:`.lgp_hyperparameters.initial_hyperparameters`) for
        these samples and prior; ``options``: ``elastic``, ``coulomb_width``, ``torque_noise``,
        ``accel_noise``, ``kernel_form``, ``discrepancy``."""
        check_prior(prior)
        q, v, vdot, tau = (np.asarray(x, dtype=float) for x in (q, v, vdot, tau))
        mtau = prior_torque_mean(prior, q, v, vdot, dissipation)
        M0 = None if prior is None else prior_mass_matrices(prior, q)
        return initial_hyperparameters(q, v, vdot, tau - mtau, M0=M0, dissipation=dissipation, **options)

    @classmethod
    def condition(cls, hyperparameters, q, v, vdot, tau, prior=None, *, anchor=None, equilibrium=True, info=None):
        """The model with these hyperparameters conditioned on the samples (:func:`.lgp_posterior.condition`)."""
        if not isinstance(hyperparameters, LagrangianGPHyperparameters):
            raise TypeError(f"hyperparameters: expected a LagrangianGPHyperparameters, found "
                            f"{type(hyperparameters).__name__}")
        check_prior(prior)
        return cls(condition(hyperparameters, q, v, vdot, tau, prior=prior, anchor=anchor, equilibrium=equilibrium),
                   info=info)

    @classmethod
    def fit(cls, q, v=None, vdot=None, tau=None, prior=None, dissipation=None, seed=0, *, restarts=3, maxiter=200,
            max_fit_samples=300, equilibrium=True, anchor=None, initial=None, fixed=(), bounds=None, **options):
        """Initial point, training (restarts), selection by likelihood, conditioning on all samples.

        Args:
          q, v, vdot, tau: (n, N) samples (``τ = M q̈ + C q̇ + g + τ_f``). A
            :class:`drake_pigp.data.Dataset` may be passed as ``q`` alone.
          prior: ``None`` or an object with ``mass_matrix``, ``bias_term``, ``gravity``
            (optionally ``dissipation``, ``coriolis_matrix``, ``potential_energy``).
          dissipation: one of ``None, "viscous", "viscous_coulomb", "rayleigh", "black_box"``.
          seed: seeds the fit subsample and the restarts' initial points.
          restarts: number of L-BFGS-B runs (the first from the initial point).
          maxiter: L-BFGS-B iterations per restart.
          max_fit_samples: train the hyperparameters on a seeded subsample of this many samples; the
            model is then conditioned on all of them.
          equilibrium: impose ``∇V(q_e) = 0`` too (True) or only the gauge ``V(q_e) = 0`` (False).
          anchor: the configuration ``q_e`` of the virtual observations (default ``0``).
          initial: the initial :class:`.LagrangianGPHyperparameters` (default: :meth:`initial_hyperparameters`).
            A zero in a squared-entry factor (``kinetic.factor``, ``elastic.factor``, a Rayleigh
            ``dissipation.factor``) is structural: training and restarts keep it (a diagonal initial
            ``Σ_T`` gives a diagonal kinetic GP). A dict of format-1 names (``Sigma_T``, ``len_T`` ...,
            :func:`.lgp_fit.legacy_initial`) is still accepted.
          fixed: globs over ``initial.vector_names()`` held at their initial values.
          bounds: ``{glob: (low, high)}`` in natural units over ``vector_names()`` (e.g.
            ``{"kinetic.lengthscale": (0.5, None), "kinetic.factor": factor_bounds(hi, N)}``, the latter
            bounding ``diag Σ_T ≤ hi``, see :func:`.lgp_hyperparameters.factor_bounds`); format-1 keys
            (``len_T``, ``Sigma_T: (None, hi)`` ...) are translated (:func:`.lgp_fit.legacy_bounds`).
            Initial points outside the box are moved onto it.
          options: for :meth:`initial_hyperparameters`: ``elastic`` (the elastic energy
            ``U = 1/2 qᵀ S(q) q``; needs ``anchor = 0``), ``coulomb_width`` (``"viscous_coulomb"``:
            ε > 0 for ``tanh(q̇/ε)`` instead of ``sign``), ``torque_noise``, ``accel_noise`` (fixed
            ``σ_τ``, ``σ_α``; ``None`` learns them — ``σ_α`` only with a prior's ``M0(q)``, else it is 0),
            ``kernel_form`` (``"shared"``, the default: one SE per energy scaled by a constant PSD
            matrix; ``"per_entry"``: the seed's per-entry SE kernels of ``M`` and ``S``,
            :class:`.lgp_hyperparameters.PerEntryKineticEnergyKernel`),
            ``discrepancy`` (the initial ``δ`` of a learned per-joint model-discrepancy term, part of the
            torque's predictive covariance, or ``"auto"``; learn it with a fixed ``torque_noise``: see
            :class:`.LagrangianGPHyperparameters`).

        Choosing among the restarts by a validation error instead of the likelihood: call
        :func:`.lgp_fit.train`, :meth:`condition` per restart and :func:`.lgp_fit.select_by_validation`.
        """
        from drake_pigp.data import check_samples

        if hasattr(q, "arrays") and v is None and vdot is None and tau is None:
            q, v, vdot, tau = q.arrays()  # a drake_pigp.data.Dataset
        for name, val in (("v", v), ("vdot", vdot), ("tau", tau)):
            if val is None:
                raise TypeError(f"{name}: expected an (n, N) array (or pass a Dataset as the only argument), found None")
        unknown = set(options) - {"elastic", "coulomb_width", "torque_noise", "accel_noise", "kernel_form",
                                  "discrepancy"}
        if unknown:
            raise TypeError(f"fit: unexpected keyword arguments {sorted(unknown)}")
        q = check_samples("q", q)
        n, N = q.shape
        v = check_samples("v", v, N, n)
        vdot = check_samples("vdot", vdot, N, n)
        tau = check_samples("tau", tau, N, n)
        if n < 2:
            raise ValueError(f"q: expected at least 2 samples to fit a Lagrangian GP, found {n}")
        if dissipation not in DISSIPATIONS:
            raise ValueError(f"dissipation: expected one of {DISSIPATIONS}, found {dissipation!r}")
        check_prior(prior)
        if int(restarts) < 1:
            raise ValueError(f"restarts: expected at least 1, found {restarts}")
        anchor = np.zeros(N) if anchor is None else np.asarray(anchor, dtype=float)
        if anchor.shape != (N,) or not np.all(np.isfinite(anchor)):
            raise ValueError(f"anchor: expected a finite ({N},) configuration, found {np.shape(anchor)}")
        if options.get("elastic") and np.any(anchor != 0):
            raise ValueError(f"anchor: the elastic energy vanishes at q = 0, so elastic=True needs anchor = 0, "
                             f"found {anchor}")
        for name in ("torque_noise", "accel_noise"):
            val = options.get(name)
            if val is not None and not (np.isfinite(val) and val >= 0):
                raise ValueError(f"{name}: expected a finite non-negative std, found {val}")

        hp = initial
        if isinstance(hp, LagrangianGPHyperparameters) and options:
            raise TypeError(f"fit: {sorted(options)} shape the default initial point; with initial=<tree> set them in "
                            "the tree (LagrangianGP.initial_hyperparameters) and pass fixed=(...)")
        if isinstance(hp, LagrangianGPHyperparameters) and dissipation not in (None, hp.dissipation_kind):
            raise ValueError(f"dissipation: {dissipation!r} differs from the initial tree's "
                             f"{hp.dissipation_kind!r}; the tree decides the model (pass dissipation=None)")
        if not isinstance(hp, LagrangianGPHyperparameters):
            hp = cls.initial_hyperparameters(q, v, vdot, tau, prior, dissipation, **options)
            if initial:
                hp = legacy_initial(initial, hp)
        fixed = fixed_names(hp, fixed, options, prior)
        bounds = legacy_bounds(bounds, hp)

        rng = np.random.default_rng(seed)
        idx = fit_subsample(n, max_fit_samples, rng)
        starts = restart_points(hp, restarts, rng, fixed=fixed, bounds=bounds)
        runs = train(hp, q[idx], v[idx], vdot[idx], tau[idx], prior=prior, anchor=anchor, equilibrium=equilibrium,
                     fixed=fixed, bounds=bounds, maxiter=maxiter, initial_points=starts)
        best = min(runs, key=lambda r: r.nlml)
        info = {"num_samples": n, "num_fit_samples": int(len(idx)), "restart_nlml": [r.nlml for r in runs],
                "selection": "likelihood", "nlml": best.nlml}
        return cls.condition(best.hyperparameters, q, v, vdot, tau, prior, anchor=anchor, equilibrium=equilibrium,
                             info=info)

    # --- what the model is ----------------------------------------------------------------------
    @property
    def hyperparameters(self) -> LagrangianGPHyperparameters:
        """The hyperparameter tree (:mod:`.lgp_hyperparameters`)."""
        return self.posterior.hyperparameters

    @property
    def prior(self):
        return self.posterior.prior

    @property
    def dissipation_kind(self):
        """The ``dissipation`` it was fitted with: ``None``, ``"viscous"``, ``"viscous_coulomb"``,
        ``"rayleigh"`` or ``"black_box"`` (the method :meth:`dissipation` is the torque ``τ̂_f``)."""
        return self.posterior.dissipation_kind

    @property
    def equilibrium(self) -> bool:
        return self.posterior.equilibrium

    @property
    def anchor(self) -> np.ndarray:
        return self.posterior.anchor

    @property
    def num_dof(self) -> int:
        return self.posterior.num_dof

    @property
    def num_samples(self) -> int:
        return self.posterior.num_samples

    @property
    def kernel_form(self) -> str:
        """``"shared"`` (one SE per energy) or ``"per_entry"`` (the seed's per-entry SE kernels)."""
        return "per_entry" if self.hyperparameters.kinetic.per_entry else "shared"

    @property
    def elastic(self) -> bool:
        """Whether the model has the elastic energy ``U = 1/2 qᵀ S(q) q``."""
        return self.hyperparameters.elastic is not None

    def training_inputs(self):
        """``(q, v, vdot)`` of the samples the model is conditioned on, (n, N) NumPy copies each."""
        post = self.posterior
        return post.q.copy(), post.v.copy(), post.vdot.copy()

    # --- prior pieces (NumPy) -------------------------------------------------------------------
    def _prior_mass(self, q):
        return prior_mass_matrices(self.prior, q, self.hyperparameters.m0)

    def _prior_gravity(self, q):
        return np.zeros_like(q) if self.prior is None else eval_prior(self.prior.gravity, q)

    def _prior_bias(self, q, v):
        return np.zeros_like(q) if self.prior is None else eval_prior(self.prior.bias_term, q, v)

    def _prior_dissipation(self, q, v):
        if not has_prior_dissipation(self.prior, self.dissipation_kind):
            return np.zeros_like(q)
        return eval_prior(self.prior.dissipation, q, v)

    def _prior_coriolis(self, q, v):
        if self.prior is None:
            return np.zeros((q.shape[0], self.num_dof, self.num_dof))
        if not callable(getattr(self.prior, "coriolis_matrix", None)):
            raise AttributeError("prior: coriolis_matrix(q, v) is needed for the Christoffel matrix Ĉ of a model "
                                 f"with a prior; {type(self.prior).__name__} has none")
        return eval_prior(self.prior.coriolis_matrix, q, v)

    # --- the model protocol ---------------------------------------------------------------------
    def _gp(self, q, v=None):
        vv = np.zeros_like(q) if v is None else v
        out = _gp_parts(self.hyperparameters, self._tr, jnp.asarray(q), jnp.asarray(vv),
                        with_gradient=self.equilibrium)
        out = [np.asarray(o) for o in out]
        # XLA may contract to FMAs, which breaks bitwise symmetry; mirror the upper triangle (exact)
        M = out[0]
        out[0] = np.triu(M) + np.swapaxes(np.triu(M, 1), -1, -2)
        return out

    def mass_matrix(self, q):
        """``M̂(q)`` (N, N): symmetric (by construction), positive definite with high probability."""
        (q,), single = _states(self.num_dof, q=q)
        return _unbatch(self._prior_mass(q) + self._gp(q)[0], single)

    def coriolis_matrix(self, q, v):
        """``Ĉ(q, q̇)`` (N, N) from the Christoffel symbols of ``M̂`` (``dM̂/dt - 2Ĉ`` skew)."""
        (q, v), single = _states(self.num_dof, q=q, v=v)
        return _unbatch(self._prior_coriolis(q, v) + self._gp(q, v)[1], single)

    def bias_term(self, q, v):
        """``Ĉ(q, q̇) q̇`` (N,)."""
        (q, v), single = _states(self.num_dof, q=q, v=v)
        C = self._gp(q, v)[1]
        return _unbatch(self._prior_bias(q, v) + np.einsum("bij,bj->bi", C, v), single)

    def gravity(self, q):
        """``ĝ(q) = ∇V̂(q)`` (N,)."""
        (q,), single = _states(self.num_dof, q=q)
        return _unbatch(self._prior_gravity(q) + self._gp(q)[2], single)

    def stiffness_matrix(self, q):
        """``Ŝ(q)`` (N, N) of the elastic energy ``Û = 1/2 qᵀ Ŝ q`` (zeros without ``elastic``)."""
        (q,), single = _states(self.num_dof, q=q)
        if not self.elastic:
            return _unbatch(np.zeros((q.shape[0], self.num_dof, self.num_dof)), single)
        S = np.asarray(jax.vmap(lambda x: _stiffness_gp(self.hyperparameters, self._tr, x))(jnp.asarray(q)))
        return _unbatch(np.triu(S) + np.swapaxes(np.triu(S, 1), -1, -2), single)

    def potential_energy(self, q):
        """``V̂(q)`` [J]; ``V̂(q_e) = 0`` and (with ``equilibrium``) ``∇V̂(q_e) = 0``."""
        (q,), single = _states(self.num_dof, q=q)
        return _unbatch(prior_potential(self.prior, self.anchor, q) + self._gp(q)[3], single)

    def kinetic_energy(self, q, v):
        """``T̂(q, q̇) = 1/2 q̇ᵀ M̂(q) q̇`` [J] (the posterior mean of ``T`` is this quadratic form)."""
        (q, v), single = _states(self.num_dof, q=q, v=v)
        M = self._prior_mass(q) + self._gp(q)[0]
        return _unbatch(0.5 * np.einsum("bi,bij,bj->b", v, M, v), single)

    def dissipation(self, q, v):
        """``τ̂_f(q, q̇)`` (N,) (zeros for a conservative model)."""
        (q, v), single = _states(self.num_dof, q=q, v=v)
        return _unbatch(self._prior_dissipation(q, v) + self._gp(q, v)[4], single)

    def gp_energy_functions(self):
        """JAX-traceable posterior means of the GP's energy terms, for autodiff through the learned
        model: ``(mass_matrix, potential_energy)``, ``q (N,) -> M̃(q) (N, N)`` (with ``m0 I`` when the
        model has no prior) and ``q -> Ṽ(q)`` (data and anchor terms, the elastic energy included).
        A prior's terms (a NumPy model) are not included: with a prior they are the GP's part alone.
        E.g. ``dM̂/dt = jax.jvp(mass_matrix, (q,), (v,))[1]`` checks ``dM̂/dt - 2Ĉ`` skew, and
        ``jax.grad(potential_energy)`` the gravity ``ĝ = ∇V̂``."""
        hp, tr = self.hyperparameters, self._tr
        m0 = 0.0 if hp.m0 is None else hp.m0
        with_gradient = bool(self.equilibrium)

        def mass_matrix(q):
            return m0 * jnp.eye(self.num_dof) + _mass_gp(hp, tr, q)

        def potential_energy(q):
            return _potential_gp(hp, tr, q, with_gradient)

        return mass_matrix, potential_energy

    def _parts(self, q, v):
        M, C, g, _, f = self._gp(q, v)
        M = self._prior_mass(q) + M
        Cv = self._prior_bias(q, v) + np.einsum("bij,bj->bi", C, v)
        return M, Cv, self._prior_gravity(q) + g, self._prior_dissipation(q, v) + f

    def inverse_dynamics(self, q, v, vdot):
        """``(τ̂, Cov τ)``: ``τ̂ = M̂ q̈ + Ĉ q̇ + ĝ + τ̂_f`` (N,) and the posterior covariance (N, N)."""
        (q, v, vdot), single = _states(self.num_dof, q=q, v=v, vdot=vdot)
        M, Cv, g, f = self._parts(q, v)
        tau = np.einsum("bij,bj->bi", M, vdot) + Cv + g + f
        cov = self._torque_cov(q, v, vdot)
        return _unbatch(tau, single), _unbatch(cov, single)

    def torque_mean_direct(self, q, v, vdot):
        """``m_τ(x*) + k_τ(x*, X) α`` — the torque posterior mean straight from the kernel (for checks)."""
        (q, v, vdot), single = _states(self.num_dof, q=q, v=v, vdot=vdot)
        Kx, _ = _cross_cov(self.hyperparameters, self._tr, jnp.asarray(q), jnp.asarray(v), jnp.asarray(vdot),
                           with_gradient=self.equilibrium)
        alpha = np.concatenate([self.posterior.alpha.reshape(-1), self.posterior.alpha_anchor])
        mean = (np.asarray(Kx) @ alpha).reshape(q.shape)
        m0 = self.hyperparameters.m0
        prior_mean = float(m0) * vdot if m0 is not None else prior_torque_mean(self.prior, q, v, vdot,
                                                                              self.dissipation_kind)
        mean = mean + prior_mean
        return _unbatch(mean, single)

    def _torque_cov(self, q, v, vdot):
        Kx, Kss = _cross_cov(self.hyperparameters, self._tr, jnp.asarray(q), jnp.asarray(v), jnp.asarray(vdot),
                             with_gradient=self.equilibrium)
        Z = scipy.linalg.solve_triangular(self.posterior.cholesky, np.asarray(Kx).T, lower=True)  # (n_tot, b N)
        b, N = q.shape
        Z = Z.reshape(-1, b, N)
        # the model-discrepancy term (zeros without one) is part of the torque, not of the noise
        return posterior_covariance(Kss, np.swapaxes(Z, 0, 1)) + np.asarray(self.hyperparameters.discrepancy_covariance(v))

    def torque_variance(self, q, v, vdot):
        """Posterior covariance of the (noise-free) torque ``τ(q, q̇, q̈)`` (N, N), the
        model-discrepancy term ``diag δ²`` included."""
        (q, v, vdot), single = _states(self.num_dof, q=q, v=v, vdot=vdot)
        return _unbatch(self._torque_cov(q, v, vdot), single)

    def torque_prior_variance(self, q, v, vdot):
        """Prior covariance ``k_τ(x, x)`` of the GP part of the torque (N, N), before any data:
        an upper bound of :meth:`torque_variance` on the diagonal."""
        (q, v, vdot), single = _states(self.num_dof, q=q, v=v, vdot=vdot)
        Kss = _torque_prior_blocks(self.hyperparameters, *(jnp.asarray(x) for x in (q, v, vdot)))
        return _unbatch(np.asarray(Kss), single)

    def inverse_dynamics_jacobian(self, q, v, vdot):
        """``(∂τ̂/∂q, ∂τ̂/∂q̇)`` (N, N) each -- (batch, N, N) for a batch -- of the posterior-mean torque.

        The GP part by ``jax.jacfwd`` of the closed-form posterior means, ``jax.vmap`` ped over a
        batch (one compiled call); a prior's part by its own
        ``inverse_dynamics_jacobian(q, v, vdot, include_dissipation=...)`` (``MultibodyModel``:
        Drake AutoDiffXd, one state at a time), which a prior must then provide.
        """
        (q, v, vdot), single = _states(self.num_dof, q=q, v=v, vdot=vdot)
        Jq, Jv = (np.asarray(j) for j in _torque_gp_jacobian_batch(
            self.hyperparameters, self._tr, jnp.asarray(q), jnp.asarray(v), jnp.asarray(vdot),
            with_gradient=self.equilibrium))
        if self.prior is not None:
            fn = getattr(self.prior, "inverse_dynamics_jacobian", None)
            if not callable(fn):
                raise AttributeError("prior: inverse_dynamics_jacobian(q, v, vdot) is needed for the Jacobian of a "
                                     f"model with a prior; {type(self.prior).__name__} has none")
            include = has_prior_dissipation(self.prior, self.dissipation_kind)
            prior = [fn(qi, vi, ai, include_dissipation=include) for qi, vi, ai in zip(q, v, vdot)]
            Jq = Jq + np.stack([p[0] for p in prior])
            Jv = Jv + np.stack([p[1] for p in prior])
        return (Jq[0], Jv[0]) if single else (Jq, Jv)

    def forward_dynamics(self, q, v, tau):
        """``q̈ = M̂⁻¹ (τ - Ĉ q̇ - ĝ - τ̂_f)`` (N,)."""
        (q, v, tau), single = _states(self.num_dof, q=q, v=v, tau=tau)
        M, Cv, g, f = self._parts(q, v)
        return _unbatch(np.linalg.solve(M, (tau - Cv - g - f)[..., None])[..., 0], single)

    def torque_error_bound(self, q, v, vdot, delta=0.05, covering_number=None, d=0.0, s_d=0.0,
                           lipschitz_f=0.0, lipschitz_mu=0.0):
        """Seed 001's uniform bound on ``‖τ(x) - τ̂(x)‖`` at the query points (see :mod:`.error_bound`).

        ``covering_number`` defaults to the number of query points: the bound then holds jointly on
        that finite set with probability ``≥ 1 - δ`` (``d = 0``).
        """
        cov = self.torque_variance(q, v, vdot)
        cov3 = np.atleast_3d(cov) if np.ndim(cov) == 3 else cov[None]
        m = cov3.shape[0] if covering_number is None else covering_number
        out = _eb.uniform_error_bound(cov3, delta, m, d, s_d, lipschitz_f, lipschitz_mu)
        return out if np.ndim(cov) == 3 else float(out[0])

    # --- persistence ----------------------------------------------------------------------------
    def save(self, path):
        """Write the posterior to an ``.npz``: a JSON header (format, version, the tree's structure and
        ``vector_names``, settings, ``info``) and its arrays; hyperparameters as their natural values."""
        post, hp = self.posterior, self.hyperparameters
        d = hp.dissipation
        header = {"format": FORMAT, "version": FORMAT_VERSION, "num_dof": self.num_dof,
                  "dissipation": self.dissipation_kind, "equilibrium": self.equilibrium,
                  "elastic": self.elastic, "coulomb_width": getattr(d, "coulomb_width", None),
                  "kernel_form": self.kernel_form,
                  "parameter_names": [name for name, _, _ in hp.parameter_specs()],
                  "has_prior": self.prior is not None,
                  "prior_type": None if self.prior is None else type(self.prior).__name__, "info": self.info}
        leaves = jax.tree_util.tree_leaves(hp)
        arrays = {f"param__{name}": np.asarray(x) for (name, _, _), x in zip(hp.parameter_specs(), leaves)}
        arrays.update({name: getattr(post, name) for name in ("q", "v", "vdot", "tau", "alpha", "anchor",
                                                               "alpha_anchor", "cholesky")})
        np.savez(path, header=np.array(json.dumps(header)), **arrays)

    @classmethod
    def load(cls, path, prior=None):
        """Load a model written by :meth:`save` (format version :data:`FORMAT_VERSION`). A model
        fitted with a prior needs the same ``prior``."""
        header, contents = read_npz_with_header(
            path, FORMAT, FORMAT_VERSION, "LagrangianGP",
            on_version=" (refit the model, or load it with the version that wrote it)")
        if header["has_prior"] and prior is None:
            raise ValueError(f"prior: {path} was fitted with a prior ({header['prior_type']}); pass the same prior to load()")
        if not header["has_prior"] and prior is not None:
            raise ValueError(f"prior: {path} was fitted without a prior; pass prior=None")
        check_prior(prior)
        try:
            params = {k[len("param__"):]: v for k, v in contents.items() if k.startswith("param__")}
            hp = _tree_from_arrays(header, params)
            post = LagrangianGPPosterior(hyperparameters=hp, prior=prior, equilibrium=bool(header["equilibrium"]),
                                         **{k: contents[k] for k in ("q", "v", "vdot", "tau", "alpha", "anchor",
                                                                     "alpha_anchor", "cholesky")})
        except KeyError as err:
            raise ValueError(f"path: {path} lacks the array {err}; the file is truncated or foreign") from None
        except (TypeError, ValueError) as err:
            raise ValueError(f"path: {path} is inconsistent ({err})") from None
        for name in ("q", "v", "vdot", "tau", "alpha", "alpha_anchor", "cholesky"):
            if not np.all(np.isfinite(getattr(post, name))):
                raise ValueError(f"path: {path} holds non-finite values in {name!r}")
        return cls(post, info=header.get("info"))

    # --- deployment -----------------------------------------------------------------------------
    def compile(self):
        """A NumPy evaluator of the posterior (same protocol; for Drake callbacks)."""
        from drake_pigp.models.lgp_compiled import CompiledLagrangianGP

        return CompiledLagrangianGP(self.posterior)

    def __repr__(self):
        return (f"LagrangianGP(num_dof={self.num_dof}, num_samples={self.num_samples}, "
                f"dissipation={self.dissipation_kind!r}, prior={type(self.prior).__name__ if self.prior else None})")


def _tree_from_arrays(header, arrays):
    """The hyperparameter tree of a saved model from its header and ``param__<name>`` arrays."""
    names = header["parameter_names"]
    missing = [n for n in names if n not in arrays]
    if missing:
        raise KeyError(f"param__{missing[0]}")
    p = {n: np.asarray(arrays[n], dtype=float) for n in names}
    if not all(np.all(np.isfinite(x)) for x in p.values()):
        raise ValueError("non-finite hyperparameters")
    per_entry = header.get("kernel_form", "shared") == "per_entry"
    kinetic = (_hyper.PerEntryKineticEnergyKernel if per_entry else _hyper.KineticEnergyKernel)(
        p["kinetic.factor"], p["kinetic.lengthscale"])
    potential = _hyper.PotentialEnergyKernel(p["potential.variance"], p["potential.lengthscale"])
    elastic = (_hyper.PerEntryElasticEnergyKernel if per_entry else _hyper.ElasticEnergyKernel)(
        p["elastic.factor"], p["elastic.lengthscale"]) if header["elastic"] else None
    kind = header["dissipation"]
    dissipation = None
    if kind == "viscous":
        dissipation = _hyper.ViscousDissipation(p["dissipation.variance"])
    elif kind == "viscous_coulomb":
        dissipation = _hyper.ViscousCoulombDissipation(p["dissipation.viscous_variance"],
                                                       p["dissipation.coulomb_variance"], header["coulomb_width"])
    elif kind in ("rayleigh", "black_box"):
        dissipation = _hyper.DISSIPATION_MODELS[kind](p["dissipation.factor"], p["dissipation.lengthscale"])
    elif kind is not None:
        raise ValueError(f"unknown dissipation {kind!r}")
    hp = LagrangianGPHyperparameters(kinetic, potential, elastic=elastic, dissipation=dissipation,
                                     **{k: p.get(k) for k in ("noise_tau", "noise_acc", "m0", "discrepancy",
                                                               "discrepancy_low_speed", "discrepancy_velocity")})
    if [n for n, _, _ in hp.parameter_specs()] != names:
        raise ValueError(f"hyperparameters {names} do not form a tree")
    return hp
