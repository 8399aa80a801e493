"""Sparse Lagrangian GP: the L-GP of seed 001 at robot-log scale, with the guarantees intact (issue 16).

Seed 001 ("L-GP Modeling Framework", "Equilibria & Conservatism"; "Data efficiency & reliability
versus computational complexity"). The exact :class:`.LagrangianGP` conditions on an ``nN × nN``
torque Gram; this model replaces it by ``M`` inducing states and Titsias' (2009) collapsed
variational bound, so that a fit costs ``O(n M² N³)`` time and ``O(M² N² + chunk·M·N²)`` memory.

**Inducing variables (the method).** At ``M`` inducing states ``z_j = (q_j, q̇_j, q̈_j)`` the inducing
variables are ``u_j = 𝓛[T, V, τ_f](z_j)``: the Lagrange operator ``d/dt ∂/∂q̇ - ∂/∂q`` (plus the
dissipation) applied to the *energy* GPs at ``z_j`` — inter-domain inducing variables on the energy
level, noise-free. Their covariance with each other and with the torque data is the Lagrange
operator applied on both sides of the energy kernel, which is the project's closed form
:func:`.lgp_kernels.torque_gram` (``K_uu = k_τ(Z, Z)``, ``K_uf = k_τ(Z, X)``); nothing new is
assembled. We chose them over point values of ``T``'s entries or of ``V`` because

* the posterior mean is then ``m(x*) + k_τ(x*, Z) α_u + k(x*, q_e) α_e``: the *same* kernel sections
  as the exact model's at "pseudo training points" ``Z``, so ``T̂`` is a quadratic form in ``q̇``,
  ``Ĉ`` comes from the Christoffel symbols of ``M̂`` (``dM̂/dt - 2Ĉ`` skew), the unforced undamped
  model conserves ``Ê = T̂ + V̂`` — by construction, as for the exact model;
* a sparse posterior *is* a :class:`.LagrangianGPPosterior` (pseudo-points, weights, a factor), so
  every query of :class:`.LagrangianGP` and the NumPy :class:`.CompiledLagrangianGP` are reused as
  they are: the compiled evaluator's per-state cost depends on ``M``, not on ``n``;
* with ``Z = X`` it reproduces the exact posterior (``K_fu K_uu⁻¹ K_uf = K_ff``).

**The anchor.** The exact model's noise-free virtual observations ``V(q_e) = 0``, ``∇V(q_e) = 0``
are kept, exactly: the GP is first conditioned on them (``k_e = k - k_·e K_ee⁻¹ k_e·``,
``m_e = k_·e K_ee⁻¹ y_e``) and the sparse approximation applies to that conditioned GP. Every
posterior mean is a combination of sections at ``Z`` and at ``q_e``, and those at ``q_e`` enforce
``V̂(q_e) = 0``, ``∇V̂(q_e) = 0`` to round-off, as in the exact model.

**The bound** (:func:`collapsed_bound`), with ``Σ_n`` the exact model's per-sample noise blocks,
``L = chol(K^e_uu)``, ``W = L⁻¹ K^e_uf``, ``A = W Σ_n⁻¹ Wᵀ``, ``B = I + A``, ``c = W Σ_n⁻¹ r``::

    log p(τ, y_e) ≥ log N(y_e | 0, K_ee) + log N(r | 0, Q_ff + Σ_n) - 1/2 tr(Σ_n⁻¹ (K^e_ff - Q_ff))
                  = log N(y_e | 0, K_ee) - 1/2 [nN log 2π + log|Σ_n| + log|B| + rᵀΣ_n⁻¹r - |chol(B)⁻¹c|²
                                                 + tr(Σ_n⁻¹ K^e_ff) - tr A],

``r = τ - m_τ - m_e``. Every data term is a sum over samples, so ``A``, ``c``, ``rᵀΣ_n⁻¹r``,
``log|Σ_n|`` and the trace are accumulated over fixed-size chunks (``lax.scan``, checkpointed for
the gradient). Hyperparameters (the same :class:`.LagrangianGPHyperparameters` tree) maximise the
bound by the shared trainer (:func:`drake_pigp.gp.regression.train_hyperparameters`, restarts of
:func:`.lgp_fit.restart_points`) on a seeded subsample of ``max_fit_samples``; the model is then
conditioned on *all* ``n`` samples in one chunked pass (a collapsed bound needs no mini-batch
optimiser: its optimal ``q(u)`` is closed form).

**Inducing states**: a subset of the training states, fixed (not optimised), chosen by k-means++
seeding (:func:`inducing_states`) on the standardised ``(q, q̇, q̈)``. Being training states keeps
the effective pseudo-noise below (``Λ ⪯ Σ_n`` at ``Z``, below) and so its factorisation well posed;
optimising ``3 N M`` inducing inputs by L-BFGS would cost more than a larger ``M``. Training uses
the first ``num_fit_inducing`` of them on a subsample (:meth:`SparseLagrangianGP.fit`).

**Posterior** (DTC/SGPR predictive, Titsias' optimal ``q(u)``): with ``P = K_uu⁻¹ - (K_uu + G)⁻¹``
for the anchor-conditioned kernel, ``G = K^e_uf Σ_n⁻¹ K^e_fu``, the torque covariance is
``k_τ(x*, x*) - k*ᵀ P k*``. Written like the exact model's, ``k** - k*ᵀ K̃⁻¹ k*`` with
``K̃ = [[K_uu + Λ, K_ue], [K_eu, K_ee]]`` and the effective pseudo-noise ``Λ = K^e_uu G⁻¹ K^e_uu``
(``= Σ_n`` at ``Z = X``): the posterior stores ``chol(K̃)`` where the exact one stores
``chol(K + Σ_n)``, and pseudo-targets ``τ̃ = K̃ [α_u; α_e] + m`` at ``Z`` where it stores ``τ``.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from drake_pigp._npz import read_npz_with_header
from drake_pigp.gp.linalg import cholesky, small_cholesky, small_forward_solve, small_spd_trace_solve
from drake_pigp.gp.regression import train_hyperparameters
from drake_pigp.models.lgp import LagrangianGP, _torque_prior_blocks, _tree_from_arrays
from drake_pigp.models.lgp_fit import fit_subsample, fixed_names, legacy_bounds, restart_points
from drake_pigp.models.lgp_hyperparameters import LagrangianGPHyperparameters
from drake_pigp.models.lgp_kernels import DISSIPATIONS, anchor_cross, anchor_gram, torque_gram
from drake_pigp.models.lgp_posterior import (
    LagrangianGPPosterior, check_prior, check_structure, chunked_torque_gram, prior_mass_matrices,
    prior_torque_mean, torque_residual, virtual_observations,
)

jax.config.update("jax_enable_x64", True)

__all__ = ["SparseLagrangianGP", "collapsed_bound", "sparse_data", "condition_sparse", "inducing_states",
           "SPARSE_FORMAT", "SPARSE_FORMAT_VERSION", "BOUND_JITTER"]

SPARSE_FORMAT = "drake_pigp.SparseLagrangianGP"
SPARSE_FORMAT_VERSION = 1
#: Relative jitter (times ``mean diag K^e_uu``) of the bound's ``chol(K^e_uu)`` during training,
#: where the escalating jitter policy cannot run (traced); conditioning uses the policy.
BOUND_JITTER = 1e-8
_DEFAULT_CHUNK = 256


# ---------------------------------------------------------------------------------------------
# inducing states
# ---------------------------------------------------------------------------------------------
def inducing_states(q, v, vdot, num_inducing, rng):
    """Indices of ``num_inducing`` training states chosen by k-means++ seeding (Arthur &
    Vassilvitskii 2007) on the standardised features ``[q, q̇, q̈]``: each next state is drawn with
    probability proportional to its squared distance to the nearest one chosen. Distinct states
    (a chosen one has distance 0), spread over the data; ``O(n M)``. In the order chosen, so the
    first ``m`` are themselves a k-means++ seeding of ``m`` states."""
    X = np.hstack([q, v, vdot])
    X = (X - X.mean(axis=0)) / np.where(X.std(axis=0) > 0, X.std(axis=0), 1.0)
    n = X.shape[0]
    chosen = [int(rng.integers(n))]
    d2 = np.sum((X - X[chosen[0]]) ** 2, axis=1)
    for _ in range(num_inducing - 1):
        total = d2.sum()
        nxt = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.choice(np.flatnonzero(d2 >= 0)))
        chosen.append(nxt)
        d2 = np.minimum(d2, np.sum((X - X[nxt]) ** 2, axis=1))
    return np.asarray(chosen)


# ---------------------------------------------------------------------------------------------
# the bound's data terms, accumulated over chunks
# ---------------------------------------------------------------------------------------------
def sparse_data(hyperparameters, q, v, vdot, tau, inducing, *, prior=None, anchor=None, equilibrium=True,
                chunk=_DEFAULT_CHUNK, jitter=BOUND_JITTER):
    """The data pytree of :func:`collapsed_bound`: inducing states ``Z = (q, v, vdot)[inducing]``, the
    samples in ``(num_chunks, chunk, ...)`` arrays (the last chunk padded by wrapping, a mask of 0
    on the padding), the prior's torque mean and masses, the anchor, the virtual observations'
    targets and the relative ``jitter`` of ``chol(K^e_uu)``."""
    q, v, vdot, tau = (np.asarray(x, dtype=float) for x in (q, v, vdot, tau))
    n, N = q.shape
    anchor = np.zeros(N) if anchor is None else np.asarray(anchor, dtype=float)
    mtau = prior_torque_mean(prior, q, v, vdot, hyperparameters.dissipation_kind)
    M0 = np.asarray(prior_mass_matrices(prior, q, 1.0))
    chunk = int(min(chunk, n))
    num_chunks = -(-n // chunk)
    idx = np.arange(num_chunks * chunk)
    mask = (idx < n).astype(float).reshape(num_chunks, chunk)
    idx = idx % n
    chunks = tuple(jnp.asarray(x[idx].reshape((num_chunks, chunk) + x.shape[1:])) for x in (q, v, vdot, tau, mtau, M0))
    Z = tuple(jnp.asarray(x[inducing]) for x in (q, v, vdot))
    y_anchor = virtual_observations(prior, anchor, equilibrium)
    return {"Z": Z, "chunks": chunks + (jnp.asarray(mask),), "anchor": jnp.asarray(anchor),
            "y_anchor": jnp.asarray(y_anchor), "jitter": jnp.asarray(float(jitter))}


def _anchor_blocks(hp, Z, anchor, with_gradient):
    """``K_ue`` (MN, n_e) and ``diag K_ee`` (n_e,) of the virtual observations (``K_ee`` is diagonal)."""
    return anchor_cross(hp.potential, Z[0], anchor, with_gradient), jnp.diag(anchor_gram(hp.potential, with_gradient))


def _conditioned_inducing_gram(hp, Z, Kue, kee):
    """``K^e_uu = k_τ(Z, Z) - K_ue K_ee⁻¹ K_eu`` (the torque Gram of the anchor-conditioned GP)."""
    Kuu = torque_gram(hp, Z, Z)
    return Kuu - (Kue / kee) @ Kue.T


def _accumulate(hp, data, L):
    """The bound's sums over samples (``A``, ``c``, ``rᵀΣ_n⁻¹r``, ``log|Σ_n|``, ``tr Σ_n⁻¹K^e_ff``,
    ``nN``) by a ``lax.scan`` over the chunks; ``L = chol(K^e_uu)``."""
    Z, anchor, y_anchor = data["Z"], data["anchor"], data["y_anchor"]
    with_gradient = y_anchor.shape[0] > 1
    Kue, kee = _anchor_blocks(hp, Z, anchor, with_gradient)
    w_anchor = y_anchor / kee  # K_ee⁻¹ y_e
    MN = Kue.shape[0]
    N = Z[0].shape[1]

    @jax.checkpoint
    def body(carry, chunk):
        q, v, a, tau, mtau, M0, mask = chunk
        c = q.shape[0]
        if hp.m0 is not None:  # no prior: M0 = m0 I
            M0 = hp.m0 * jnp.broadcast_to(jnp.eye(N), M0.shape)
        Kfe = anchor_cross(hp.potential, q, anchor, with_gradient)  # (cN, n_e)
        Kuf = torque_gram(hp, Z, (q, v, a)) - (Kue / kee) @ Kfe.T  # K^e_uf (MN, cN)
        W = jax.scipy.linalg.solve_triangular(L, Kuf, lower=True)
        S = hp.noise_blocks(M0)  # Σ_n blocks (c, N, N)
        # per-sample N x N blocks by unrolled recursions, not batched LAPACK calls (which can
        # deadlock on CPU when two run at once: drake_pigp.gp.linalg, "batches of small matrices")
        LS = small_cholesky(S)
        r = (torque_residual(hp, tau, a, mtau).reshape(-1) - Kfe @ w_anchor).reshape(c, N)
        rt = small_forward_solve(LS, r[..., None])[..., 0] * mask[:, None]
        Wc = jnp.transpose(W.reshape(MN, c, N), (1, 2, 0))  # (c, N, MN)
        Vt = small_forward_solve(LS, Wc) * mask[:, None, None]
        Vt = Vt.reshape(c * N, MN)
        Kff = _torque_prior_blocks(hp, q, v, a)
        Kfe3 = Kfe.reshape(c, N, -1)
        Kff = Kff - jnp.einsum("cie,cje->cij", Kfe3 / kee, Kfe3)  # K^e_ii
        tr = small_spd_trace_solve(LS, Kff)  # tr(Σ_n⁻¹ K^e_ii)
        A, cvec, rr, logdet, trK, count = carry
        return (A + Vt.T @ Vt, cvec + Vt.T @ rt.reshape(-1), rr + jnp.sum(rt * rt),
                logdet + jnp.sum(mask * 2.0 * jnp.sum(jnp.log(jnp.diagonal(LS, axis1=1, axis2=2)), axis=1)),
                trK + jnp.sum(mask * tr), count + N * jnp.sum(mask)), None

    zero = jnp.zeros((), dtype=Kue.dtype)
    init = (jnp.zeros((MN, MN)), jnp.zeros(MN), zero, zero, zero, zero)
    out, _ = jax.lax.scan(body, init, data["chunks"])
    return out


def _bound_from_terms(terms, y_anchor, kee):
    A, c, rr, logdet, trK, count = terms
    LB = jnp.linalg.cholesky(jnp.eye(A.shape[0]) + A)
    cw = jax.scipy.linalg.solve_triangular(LB, c, lower=True)
    data_fit = -0.5 * (count * math.log(2 * math.pi) + logdet + 2.0 * jnp.sum(jnp.log(jnp.diag(LB))) + rr - cw @ cw
                       + trK - jnp.trace(A))
    anchor_fit = -0.5 * (y_anchor.shape[0] * math.log(2 * math.pi) + jnp.sum(jnp.log(kee)) + jnp.sum(y_anchor ** 2 / kee))
    return data_fit + anchor_fit


def collapsed_bound(hyperparameters, data):
    """Titsias' collapsed lower bound of ``log p(τ, y_e | θ)`` (module docstring), JAX, traceable.

    ``data`` from :func:`sparse_data`. With inducing states at every sample (and ``jitter = 0``) it
    equals the exact model's log marginal likelihood (:func:`.lgp_fit.negative_log_marginal_likelihood`,
    negated); otherwise it is below it.
    """
    hp = hyperparameters
    with_gradient = data["y_anchor"].shape[0] > 1
    Kue, kee = _anchor_blocks(hp, data["Z"], data["anchor"], with_gradient)
    Kuu = _conditioned_inducing_gram(hp, data["Z"], Kue, kee)
    Kuu = Kuu + data["jitter"] * jnp.mean(jnp.diag(Kuu)) * jnp.eye(Kuu.shape[0])
    L = jnp.linalg.cholesky(Kuu)
    return _bound_from_terms(_accumulate(hp, data, L), data["y_anchor"], kee)


def _negative_bound(hyperparameters, data):
    return -collapsed_bound(hyperparameters, data)


_accumulate_jit = jax.jit(_accumulate)
_bound_from_terms_jit = jax.jit(_bound_from_terms)
_anchor_blocks_jit = jax.jit(_anchor_blocks, static_argnames=("with_gradient",))


def condition_sparse(hyperparameters, q, v, vdot, tau, inducing, *, prior=None, anchor=None, equilibrium=True,
                     chunk=_DEFAULT_CHUNK):
    """The sparse posterior (Titsias' optimal ``q(u)``) as a :class:`.LagrangianGPPosterior` on the
    inducing states, and the collapsed bound at it.

    The weights are ``α_u = L⁻ᵀ B⁻¹ c`` and ``α_e = K_ee⁻¹ (y_e - K_eu α_u)``; the factor is
    ``chol(K̃)``, ``K̃ = [[K_uu + Λ, K_ue], [K_eu, K_ee]]``, ``Λ = L A⁻¹ Lᵀ`` (module docstring).
    One chunked pass over the samples; the jitter policy of :func:`drake_pigp.gp.linalg.cholesky`
    for ``K^e_uu``, ``A`` and ``K̃``.
    """
    hp = hyperparameters
    check_structure(hp, prior)
    data = sparse_data(hp, q, v, vdot, tau, inducing, prior=prior, anchor=anchor, equilibrium=equilibrium,
                       chunk=chunk, jitter=0.0)
    Z, anchor, y_e = data["Z"], data["anchor"], np.asarray(data["y_anchor"])
    with_gradient = y_e.shape[0] > 1
    Kue, kee = (np.asarray(x) for x in _anchor_blocks_jit(hp, Z, anchor, with_gradient=with_gradient))
    Kuu_full = chunked_torque_gram(hp, Z, Z)
    Kuu = Kuu_full - (Kue / kee) @ Kue.T
    L = np.asarray(cholesky(Kuu, name="K^e_uu (sparse L-GP inducing Gram, anchor-conditioned)"))
    terms = _accumulate_jit(hp, data, jnp.asarray(L))
    bound = float(_bound_from_terms_jit(terms, data["y_anchor"], jnp.asarray(kee)))
    A, c = np.asarray(terms[0]), np.asarray(terms[1])
    A = 0.5 * (A + A.T)
    LB = np.linalg.cholesky(np.eye(A.shape[0]) + A)
    alpha_u = scipy.linalg.solve_triangular(L, scipy.linalg.cho_solve((LB, True), c), lower=True, trans="T")
    alpha_e = (y_e - Kue.T @ alpha_u) / kee
    LA = np.asarray(cholesky(A, name="A = L⁻¹ G L⁻ᵀ (sparse L-GP data precision at the inducing states)"))
    Y = scipy.linalg.solve_triangular(LA, L.T, lower=True)
    Lam = Y.T @ Y  # effective pseudo-noise Λ = L A⁻¹ Lᵀ
    Kt = np.block([[Kuu_full + Lam, Kue], [Kue.T, np.diag(kee)]])
    Kt = 0.5 * (Kt + Kt.T)
    Lt = np.asarray(cholesky(Kt, name="K_uu + Λ (sparse L-GP pseudo-data Gram with virtual observations)"))
    Zq, Zv, Za = (np.asarray(x) for x in Z)
    M, N = Zq.shape
    y_tilde = (Kt @ np.concatenate([alpha_u, alpha_e]))[: M * N].reshape(M, N)
    mtau = prior_torque_mean(prior, Zq, Zv, Za, hp.dissipation_kind)
    tau_tilde = y_tilde + mtau + (float(hp.m0) * Za if hp.m0 is not None else 0.0)
    post = LagrangianGPPosterior(hyperparameters=hp, q=Zq, v=Zv, vdot=Za, tau=tau_tilde, alpha=alpha_u.reshape(M, N),
                                 anchor=np.asarray(anchor), alpha_anchor=alpha_e, equilibrium=bool(equilibrium),
                                 cholesky=Lt, prior=prior)
    return post, bound


# ---------------------------------------------------------------------------------------------
# the model
# ---------------------------------------------------------------------------------------------
class SparseLagrangianGP(LagrangianGP):
    """A trained sparse Lagrangian GP (immutable): a :class:`.LagrangianGP` whose posterior lives on
    ``M`` inducing states (module docstring), so every query — ``mass_matrix``, ``coriolis_matrix``,
    ``bias_term``, ``gravity``, ``potential_energy``, ``kinetic_energy``, ``inverse_dynamics`` ->
    ``(τ̂, Cov τ)`` (the DTC/SGPR covariance), ``torque_variance``, ``forward_dynamics`` — and
    :meth:`compile` are the exact model's, at a cost set by ``M`` instead of ``n``.

    Build it with :meth:`fit`, :meth:`condition` or :meth:`load`.

    Args:
      posterior: the :class:`.LagrangianGPPosterior` on the inducing states (:func:`condition_sparse`).
      info: fit diagnostics; ``info["num_samples"]`` is the number of samples it was conditioned on.
    """

    @classmethod
    def condition(cls, hyperparameters, q, v, vdot, tau, prior=None, *, num_inducing=256, inducing=None, seed=0,
                  anchor=None, equilibrium=True, batch_size=None, info=None):
        """The sparse model with these hyperparameters conditioned on all samples.

        ``inducing``: indices of the inducing states among the samples (default: ``num_inducing`` of
        them by :func:`inducing_states`, seeded by ``seed``); ``batch_size``: samples per chunk of the
        accumulation (memory ``O(batch_size · M · N²)``; default 256).
        """
        if not isinstance(hyperparameters, LagrangianGPHyperparameters):
            raise TypeError(f"hyperparameters: expected a LagrangianGPHyperparameters, found "
                            f"{type(hyperparameters).__name__}")
        check_prior(prior)
        q, v, vdot, tau, N = _check_arrays(q, v, vdot, tau)
        n = q.shape[0]
        chunk = _check_batch_size(batch_size)
        if inducing is None:
            inducing = inducing_states(q, v, vdot, _check_num_inducing(num_inducing, n), np.random.default_rng(seed))
        inducing = np.asarray(inducing)
        if inducing.ndim != 1 or inducing.dtype.kind not in "iu" or len(np.unique(inducing)) != len(inducing) \
                or inducing.size == 0 or inducing.min() < 0 or inducing.max() >= n:
            raise ValueError(f"inducing: expected distinct sample indices in [0, {n}), found {inducing!r}")
        post, bound = condition_sparse(hyperparameters, q, v, vdot, tau, inducing, prior=prior, anchor=anchor,
                                       equilibrium=equilibrium, chunk=chunk)
        info = dict(info or {})
        info.update(num_samples=int(n), num_inducing=int(inducing.size), bound=bound)
        return cls(post, info=info)

    @classmethod
    def fit(cls, q, v=None, vdot=None, tau=None, prior=None, dissipation=None, seed=0, *, num_inducing=256,
            batch_size=None, maxiter=100, hyperparameters=None, max_fit_samples=500, num_fit_inducing=64, restarts=1,
            equilibrium=True, anchor=None, fixed=(), bounds=None, **options):
        """Inducing states, training by the collapsed bound, conditioning on all samples.

        Args:
          q, v, vdot, tau: (n, N) samples (``τ = M q̈ + C q̇ + g + τ_f``); a :class:`drake_pigp.data.Dataset`
            may be passed as ``q`` alone.
          prior, dissipation: as for :meth:`.LagrangianGP.fit`.
          seed: seeds the inducing states, the training subsample and the restarts.
          num_inducing: ``M``, the number of inducing states (at most ``n``).
          batch_size: samples per chunk of the bound's sums (memory; default 256).
          maxiter: L-BFGS-B iterations per restart.
          hyperparameters: a :class:`.LagrangianGPHyperparameters` tree to condition with, untrained
            (``None``: train from :meth:`.LagrangianGP.initial_hyperparameters`).
          max_fit_samples, num_fit_inducing: the bound is maximised on a seeded subsample of
            ``max_fit_samples`` samples with the first ``num_fit_inducing`` inducing states (a bound
            evaluation costs ``O(n_fit (m N)²)``: the hyperparameters of a smooth energy kernel are
            set by fewer states than the posterior needs); the model is then conditioned on every
            sample with all ``M``.
          restarts, equilibrium, anchor, fixed, bounds, options: as for :meth:`.LagrangianGP.fit`.
        """
        from drake_pigp.data import Dataset

        if isinstance(q, Dataset) and v is None and vdot is None and tau is None:
            q, v, vdot, tau = q.arrays()
        for name, val in (("v", v), ("vdot", vdot), ("tau", tau)):
            if val is None:
                raise TypeError(f"{name}: expected an (n, N) array (or pass a Dataset as the only argument), found None")
        q, v, vdot, tau, N = _check_arrays(q, v, vdot, tau)
        n = q.shape[0]
        if dissipation not in DISSIPATIONS:
            raise ValueError(f"dissipation: expected one of {DISSIPATIONS}, found {dissipation!r}")
        check_prior(prior)
        M = _check_num_inducing(num_inducing, n)
        chunk = _check_batch_size(batch_size)
        if int(restarts) < 1:
            raise ValueError(f"restarts: expected at least 1, found {restarts}")
        rng = np.random.default_rng(seed)
        inducing = inducing_states(q, v, vdot, M, rng)
        info = {"num_fit_samples": 0, "selection": "given"}
        hp = hyperparameters
        if hp is None:
            hp = cls.initial_hyperparameters(q, v, vdot, tau, prior, dissipation, **options)
            fixed = fixed_names(hp, fixed, options, prior)
            bounds = legacy_bounds(bounds, hp)
            if (isinstance(num_fit_inducing, bool) or not isinstance(num_fit_inducing, (int, np.integer))
                    or num_fit_inducing < 1):
                raise ValueError(f"num_fit_inducing: expected a positive int, found {num_fit_inducing!r}")
            fit_inducing = inducing[: min(M, int(num_fit_inducing))]  # the first of the M, at most all
            sub = np.union1d(fit_subsample(n, int(max_fit_samples), rng), fit_inducing)
            data = sparse_data(hp, q[sub], v[sub], vdot[sub], tau[sub], np.searchsorted(sub, fit_inducing), prior=prior,
                               anchor=anchor, equilibrium=equilibrium, chunk=chunk)
            starts = restart_points(hp, restarts, rng, fixed=fixed, bounds=bounds)
            try:
                result = train_hyperparameters(hp, _negative_bound, data, initial_points=starts, fixed=fixed,
                                               bounds=bounds, maxiter=maxiter)
            except RuntimeError:
                raise RuntimeError("SparseLagrangianGP training: every restart ended at a non-finite bound; check "
                                   "the data's units and the initial hyperparameters") from None
            runs = [r for r in result.runs if r.finite]
            best = min(runs, key=lambda r: r.fun)
            hp = hp.from_vector(jnp.asarray(best.x))
            info = {"num_fit_samples": int(sub.size), "num_fit_inducing": int(fit_inducing.size),
                    "selection": "collapsed bound",
                    "restart_negative_bound": [float(r.fun) for r in runs]}
        elif not isinstance(hp, LagrangianGPHyperparameters):
            raise TypeError(f"hyperparameters: expected None or a LagrangianGPHyperparameters, found {type(hp).__name__}")
        elif options:
            raise TypeError(f"fit: {sorted(options)} shape the default initial point; they do not apply with "
                            "hyperparameters=<tree>")
        return cls.condition(hp, q, v, vdot, tau, prior, inducing=inducing, anchor=anchor, equilibrium=equilibrium,
                             batch_size=chunk, info=info)

    # --- what the model is ----------------------------------------------------------------------
    @property
    def num_inducing(self) -> int:
        """``M``, the number of inducing states."""
        return self.posterior.num_samples

    @property
    def num_samples(self) -> int:
        """``n``, the number of samples the model was conditioned on."""
        return int(self.info.get("num_samples", self.posterior.num_samples))

    def inducing_inputs(self):
        """``(q, v, vdot)`` of the inducing states, (M, N) NumPy copies each."""
        post = self.posterior
        return post.q.copy(), post.v.copy(), post.vdot.copy()

    def training_inputs(self):
        """The inducing states (:meth:`inducing_inputs`): the pseudo training points the posterior is on."""
        return self.inducing_inputs()

    # --- persistence ----------------------------------------------------------------------------
    def save(self, path):
        """Write the posterior to an ``.npz`` (format :data:`SPARSE_FORMAT`): a JSON header (the tree's
        structure and ``vector_names``, settings, ``info``) and its arrays."""
        post, hp = self.posterior, self.hyperparameters
        header = {"format": SPARSE_FORMAT, "version": SPARSE_FORMAT_VERSION, "num_dof": self.num_dof,
                  "dissipation": self.dissipation_kind, "equilibrium": self.equilibrium, "elastic": self.elastic,
                  "coulomb_width": getattr(hp.dissipation, "coulomb_width", None), "kernel_form": self.kernel_form,
                  "parameter_names": [name for name, _, _ in hp.parameter_specs()],
                  "has_prior": self.prior is not None,
                  "prior_type": None if self.prior is None else type(self.prior).__name__, "info": self.info}
        leaves = jax.tree_util.tree_leaves(hp)
        arrays = {f"param__{name}": np.asarray(x) for (name, _, _), x in zip(hp.parameter_specs(), leaves)}
        arrays.update({name: getattr(post, name) for name in _ARRAYS})
        np.savez(path, header=np.array(json.dumps(header)), **arrays)

    @classmethod
    def load(cls, path, prior=None):
        """Load a model written by :meth:`save`; a model fitted with a prior needs the same ``prior``."""
        header, contents = read_npz_with_header(path, SPARSE_FORMAT, SPARSE_FORMAT_VERSION, "SparseLagrangianGP",
                                                on_version=" (refit the model)")
        if bool(header.get("has_prior")) != (prior is not None):
            raise ValueError(f"prior: {path} was fitted {'with a prior (' + str(header.get('prior_type')) + ')' if header.get('has_prior') else 'without a prior'}; "
                             f"pass {'the same prior' if header.get('has_prior') else 'prior=None'} to load()")
        check_prior(prior)
        try:
            params = {k[len("param__"):]: x for k, x in contents.items() if k.startswith("param__")}
            hp = _tree_from_arrays(header, params)
            post = LagrangianGPPosterior(hyperparameters=hp, prior=prior, equilibrium=bool(header["equilibrium"]),
                                         **{k: contents[k] for k in _ARRAYS})
        except KeyError as err:
            raise ValueError(f"path: {path} lacks the array {err}; the file is truncated or foreign") from None
        except (TypeError, ValueError) as err:
            raise ValueError(f"path: {path} is inconsistent ({err})") from None
        for name in _ARRAYS:
            if not np.all(np.isfinite(getattr(post, name))):
                raise ValueError(f"path: {path} holds non-finite values in {name!r}")
        return cls(post, info=header.get("info"))

    def __repr__(self):
        return (f"SparseLagrangianGP(num_dof={self.num_dof}, num_samples={self.num_samples}, "
                f"num_inducing={self.num_inducing}, dissipation={self.dissipation_kind!r}, "
                f"prior={type(self.prior).__name__ if self.prior else None})")


_ARRAYS = ("q", "v", "vdot", "tau", "alpha", "anchor", "alpha_anchor", "cholesky")


def _check_arrays(q, v, vdot, tau):
    from drake_pigp.data import check_samples

    q = check_samples("q", q)
    n, N = q.shape
    v, vdot, tau = (check_samples(name, x, N, n) for name, x in (("v", v), ("vdot", vdot), ("tau", tau)))
    if n < 2:
        raise ValueError(f"q: expected at least 2 samples to fit a sparse Lagrangian GP, found {n}")
    return q, v, vdot, tau, N


def _check_num_inducing(num_inducing, n):
    if isinstance(num_inducing, bool) or not isinstance(num_inducing, (int, np.integer)):
        raise TypeError(f"num_inducing: expected an int, found {type(num_inducing).__name__}")
    if not 1 <= num_inducing <= n:
        raise ValueError(f"num_inducing: expected 1 <= num_inducing <= n = {n} (inducing states are training "
                         f"states), found {num_inducing}")
    return int(num_inducing)


def _check_batch_size(batch_size):
    if batch_size is None:
        return _DEFAULT_CHUNK
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive int (samples per chunk), found {batch_size!r}")
    return int(batch_size)
