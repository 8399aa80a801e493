"""What a trained Lagrangian GP *is*: the posterior object, the prior's mean, and the joint Gram.

Seed 001 ("L-GP Modeling Framework", "Equilibria & Conservatism"). Given hyperparameters ``θ`` (a
:class:`.LagrangianGPHyperparameters` tree) and torque data ``(q_i, q̇_i, q̈_i, τ_i)``, the joint
covariance of the torques and of the noise-free virtual observations ``[V(q_e), ∇V(q_e)]`` at the
anchor ``q_e`` is (:func:`joint_covariance`, the only place it is assembled)::

    K = [[k_τ(X, X) + Σ_n,  Cov(τ, [V, ∇V](q_e))],
         [        ·ᵀ,       Cov([V, ∇V](q_e))  ]],   Σ_n = blockdiag(σ_τ² I + σ_α² M0_i M0_iᵀ),

and the posterior weights are ``α = K⁻¹ (y - m)``, ``y = [τ; 0; -g0(q_e)]`` (:func:`condition`).
:class:`LagrangianGPPosterior` holds the result; the JAX model (:class:`.LagrangianGP`) and the
NumPy evaluator (:class:`.CompiledLagrangianGP`) both read it, and ``save``/``load`` store it.

The prior's mean (NumPy, single-state calls of a prior object with ``mass_matrix(q)``,
``bias_term(q, v)``, ``gravity(q)``, optionally ``dissipation(q, v)``, ``potential_energy(q)``) is
``m_τ = M0 q̈ + C0 q̇ + g0 (+ τ_f0)``, or ``m0 q̈`` without a prior; the potential's prior mean is
``m_G(q) = V0(q) - V0(q_e)`` (:func:`prior_potential`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from drake_pigp.gp.linalg import cho_solve, cholesky
from drake_pigp.models.lgp_hyperparameters import LagrangianGPHyperparameters
from drake_pigp.models.lgp_kernels import anchor_cross, anchor_gram, torque_gram

jax.config.update("jax_enable_x64", True)

__all__ = ["LagrangianGPPosterior", "condition", "joint_covariance", "torque_residual", "virtual_observations",
           "prior_mass_matrices", "prior_torque_mean", "prior_potential", "eval_prior", "check_prior",
           "check_structure", "has_prior_dissipation", "chunked_torque_gram"]

_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(20)
_GL_NODES = 0.5 * (_GL_NODES + 1.0)
_GL_WEIGHTS = 0.5 * _GL_WEIGHTS


# ---------------------------------------------------------------------------------------------
# the prior's mean (NumPy, single-state calls: the protocol's contract)
# ---------------------------------------------------------------------------------------------
def eval_prior(fn, *arrays):
    """``fn`` (a prior's single-state method) over rows of ``arrays``, stacked."""
    return np.stack([np.asarray(fn(*row), dtype=float) for row in zip(*arrays)])


def check_prior(prior):
    """``TypeError`` unless ``prior`` is None or has ``mass_matrix``, ``bias_term``, ``gravity``."""
    if prior is None:
        return
    missing = [m for m in ("mass_matrix", "bias_term", "gravity") if not callable(getattr(prior, m, None))]
    if missing:
        raise TypeError(f"prior: expected an object with mass_matrix(q), bias_term(q, v), gravity(q); "
                        f"{type(prior).__name__} lacks {missing}")


def check_structure(hyperparameters, prior):
    """``ValueError`` unless the tree fits the prior: ``m0`` (the scale of ``M0 = m0 I``) is learned
    exactly when there is no prior."""
    if (prior is None) != (hyperparameters.m0 is not None):
        raise ValueError("prior: a hyperparameter tree with m0 is for a model without a prior, one without m0 for a "
                         f"model with a prior; found prior={type(prior).__name__ if prior is not None else None}, "
                         f"m0={hyperparameters.m0}")


def has_prior_dissipation(prior, dissipation_kind) -> bool:
    """Whether the prior's ``dissipation(q, v)`` enters the mean (a dissipative model and a prior that has one)."""
    return prior is not None and dissipation_kind is not None and callable(getattr(prior, "dissipation", None))


def prior_mass_matrices(prior, q, m0=None):
    """``M0(q_i)`` (n, N, N): the prior's, or ``m0 I`` without a prior."""
    if prior is None:
        N = q.shape[1]
        return np.broadcast_to(float(m0) * np.eye(N), (q.shape[0], N, N))
    return eval_prior(prior.mass_matrix, q)


def prior_torque_mean(prior, q, v, vdot, dissipation_kind):
    """``M0 q̈ + C0 q̇ + g0 (+ τ_f0)`` (n, N) of a prior; zeros without one (``m0 q̈`` is a
    hyperparameter's, see :func:`torque_residual`)."""
    if prior is None:
        return np.zeros(q.shape)
    m = np.einsum("nij,nj->ni", eval_prior(prior.mass_matrix, q), vdot) + eval_prior(prior.bias_term, q, v) \
        + eval_prior(prior.gravity, q)
    if has_prior_dissipation(prior, dissipation_kind):
        m = m + eval_prior(prior.dissipation, q, v)
    return m


def prior_potential(prior, anchor, q):
    """``m_G(q) = V0(q) - V0(q_e)`` (n,): the prior's ``potential_energy``, or 20-point Gauss-Legendre
    quadrature of its ``gravity`` along the segment from ``q_e`` (``g0`` is a gradient field); zeros
    without a prior."""
    if prior is None:
        return np.zeros(q.shape[0])
    if callable(getattr(prior, "potential_energy", None)):
        e = float(prior.potential_energy(anchor))
        return np.array([float(prior.potential_energy(x)) - e for x in q])
    out = np.empty(q.shape[0])
    for i, x in enumerate(q):
        d = x - anchor
        pts = anchor + _GL_NODES[:, None] * d
        out[i] = float(np.sum(_GL_WEIGHTS * (eval_prior(prior.gravity, pts) @ d)))
    return out


def virtual_observations(prior, anchor, equilibrium):
    """Targets of the virtual observations minus their prior mean: ``V(q_e) - m_G(q_e) = 0`` and,
    with ``equilibrium``, ``∇V(q_e) - ∇m_G(q_e) = -g0(q_e)``."""
    if not equilibrium:
        return np.zeros(1)
    g0 = np.zeros(anchor.shape) if prior is None else np.asarray(prior.gravity(anchor), dtype=float)
    return np.concatenate([[0.0], -g0])


def torque_residual(hyperparameters, tau, vdot, mtau):
    """``τ - m_τ``, where ``m_τ`` is the prior's mean ``mtau`` plus ``m0 q̈`` without a prior."""
    m0 = hyperparameters.m0
    return tau - (mtau + (m0 * vdot if m0 is not None else 0.0))


# ---------------------------------------------------------------------------------------------
# the joint Gram (the one place it is assembled)
# ---------------------------------------------------------------------------------------------
def joint_covariance(hyperparameters, q, v, vdot, M0, anchor, equilibrium, *, gram=torque_gram):
    """The joint covariance ``K`` of the training torques (with noise) and the virtual observations
    (module docstring), ``(n N + n_e, n N + n_e)``, ``n_e = 1 + N`` with ``equilibrium``, else 1.

    ``M0`` (n, N, N) are the prior's masses at the samples (``m0 I`` without a prior) for the
    acceleration noise. ``gram(hyperparameters, X1, X2)`` computes ``k_τ``: :func:`.torque_gram`
    (traceable, used by the likelihood) or a chunked NumPy assembly for large ``n`` (conditioning).
    """
    hp = hyperparameters
    n, N = q.shape
    X = (q, v, vdot)
    K = jnp.asarray(gram(hp, X, X))
    idx = jnp.arange(n)
    K = K.reshape(n, N, n, N).at[idx, :, idx, :].add(hp.noise_blocks(M0, v)).reshape(n * N, n * N)
    Kx = anchor_cross(hp.potential, q, anchor, equilibrium)
    Ke = anchor_gram(hp.potential, equilibrium)
    return jnp.block([[K, Kx], [Kx.T, Ke]])


_gram_jit = jax.jit(torque_gram)


def chunked_torque_gram(hyperparameters, X1, X2, chunk=256):
    """``k_τ(X1, X2)`` as a NumPy array, assembled by a jitted :func:`.torque_gram` in row chunks
    of fixed shape (one compilation; bounded memory for thousands of samples)."""
    q, v, a = X1
    n, N = q.shape
    if n <= chunk:
        return np.array(_gram_jit(hyperparameters, X1, X2))
    K = np.empty((n * N, X2[0].shape[0] * N))
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        idx = np.arange(start, start + chunk) % n  # pad the last chunk by wrapping (static shape)
        rows = np.asarray(_gram_jit(hyperparameters, (q[idx], v[idx], a[idx]), X2))
        K[start * N:stop * N] = rows[: (stop - start) * N]
    return K


# ---------------------------------------------------------------------------------------------
# the posterior
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LagrangianGPPosterior:
    """A Lagrangian GP conditioned on torque data: everything its predictions need.

    Attributes:
      hyperparameters: the :class:`.LagrangianGPHyperparameters` tree it was conditioned with.
      q, v, vdot, tau: the training samples (n, N) each.
      alpha: the weights of the torque observations, (n, N): ``α = K⁻¹ (y - m)`` restricted to them.
      anchor: the configuration ``q_e`` of the virtual observations (N,).
      alpha_anchor: the weights of the virtual observations, ``(1 + N,)`` with ``equilibrium``, else ``(1,)``.
      equilibrium: whether ``∇V(q_e) = 0`` is imposed besides the gauge ``V(q_e) = 0``.
      cholesky: the lower Cholesky factor of the joint covariance :func:`joint_covariance`.
      prior: the prior object (``mass_matrix``, ``bias_term``, ``gravity``, ...) or ``None``.

    Posterior means are ``m(x*) + k(x*, [X; q_e]) [α; α_anchor]``; covariances whiten ``k(x*, ·)``
    with ``cholesky``. Build it with :func:`condition`.
    """

    hyperparameters: LagrangianGPHyperparameters
    q: np.ndarray
    v: np.ndarray
    vdot: np.ndarray
    tau: np.ndarray
    alpha: np.ndarray
    anchor: np.ndarray
    alpha_anchor: np.ndarray
    equilibrium: bool
    cholesky: np.ndarray
    prior: Any = None

    def __post_init__(self):
        n, N = np.shape(self.q)
        for name in ("v", "vdot", "tau", "alpha"):
            if np.shape(getattr(self, name)) != (n, N):
                raise ValueError(f"{name}: expected shape ({n}, {N}) like q, found {np.shape(getattr(self, name))}")
        n_e = 1 + N if self.equilibrium else 1
        if np.shape(self.anchor) != (N,) or np.shape(self.alpha_anchor) != (n_e,):
            raise ValueError(f"anchor, alpha_anchor: expected shapes ({N},), ({n_e},), found "
                             f"{np.shape(self.anchor)}, {np.shape(self.alpha_anchor)}")
        if np.shape(self.cholesky) != (n * N + n_e,) * 2:
            raise ValueError(f"cholesky: expected shape {(n * N + n_e,) * 2}, found {np.shape(self.cholesky)}")
        if self.hyperparameters.num_dof != N:
            raise ValueError(f"hyperparameters: expected a {N}-DoF tree like q, found {self.hyperparameters.num_dof}")
        for name in ("q", "v", "vdot", "tau", "alpha", "anchor", "alpha_anchor", "cholesky"):
            arr = np.asarray(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def num_dof(self) -> int:
        return self.q.shape[1]

    @property
    def num_samples(self) -> int:
        return self.q.shape[0]

    @property
    def dissipation_kind(self):
        """The dissipation model's kind: ``None``, ``"viscous"``, ``"viscous_coulomb"``, ``"rayleigh"``,
        ``"black_box"``."""
        return self.hyperparameters.dissipation_kind


def condition(hyperparameters, q, v, vdot, tau, *, prior=None, anchor=None, equilibrium=True):
    """The posterior of a Lagrangian GP with ``hyperparameters`` given the samples ``(q, v, vdot, tau)``.

    ``prior`` must match the tree (``m0`` is learned exactly when there is no prior); ``anchor``
    defaults to ``0``. Raises the jitter policy's ``CholeskyError`` if the joint Gram is not
    positive definite.
    """
    hp = hyperparameters
    q, v, vdot, tau = (np.asarray(x, dtype=float) for x in (q, v, vdot, tau))
    n, N = q.shape
    check_structure(hp, prior)
    anchor = np.zeros(N) if anchor is None else np.asarray(anchor, dtype=float)
    mtau = prior_torque_mean(prior, q, v, vdot, hp.dissipation_kind)
    M0 = prior_mass_matrices(prior, q, hp.m0)
    y_anchor = virtual_observations(prior, anchor, equilibrium)
    K = joint_covariance(hp, q, v, vdot, jnp.asarray(M0), jnp.asarray(anchor), bool(equilibrium),
                         gram=chunked_torque_gram)
    y = np.concatenate([torque_residual(hp, tau, vdot, mtau).reshape(-1), y_anchor])
    L = cholesky(K, name="K + Σ_n (L-GP torque Gram with virtual observations)")
    alpha = np.asarray(cho_solve(L, jnp.asarray(y)))
    return LagrangianGPPosterior(hyperparameters=hp, q=q, v=v, vdot=vdot, tau=tau,
                                 alpha=alpha[: n * N].reshape(n, N), anchor=anchor, alpha_anchor=alpha[n * N:],
                                 equilibrium=bool(equilibrium), cholesky=np.asarray(L), prior=prior)
