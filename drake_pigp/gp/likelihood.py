"""Gaussian log marginal likelihood with an exact, fast derivative.

Seed 000, slide "Hyperparameter Learning":

    log p(γ | Ξ, θ) = -½ rᵀ K⁻¹ r - ½ log det K - (n/2) log 2π,
    r = γ - m(Ξ),  K = k(Ξ, Ξ) + σ_n² I.

(The slide writes the three terms under an ``argmax`` with their signs dropped; we take the
standard reading of Rasmussen & Williams 2006, eq. 2.30 — the log density — which is what
the slide's "maximizing data evidence" maximises.)

JAX's reverse-mode derivative of the Cholesky factorisation costs several factorisations.
:func:`gaussian_log_likelihood` has a custom JVP with the classical derivative
(Rasmussen & Williams, eq. 5.9)

    d log p = ½ αᵀ dK α - ½ tr(K⁻¹ dK) - αᵀ dr,   α = K⁻¹ r,

which is linear in ``(dK, dr)``, so JAX transposes it for reverse mode into the cotangent
``½ (ααᵀ - K⁻¹)`` for ``K`` — the gradient ``½ tr((ααᵀ - K⁻¹) ∂K/∂θ)`` — and the chain rule
through ``K(θ)`` is ordinary autodiff of the Gram matrix (O(n² d); the squared-exponential
Gram has its own matrix-form JVP so that this pass costs a few reductions and one GEMM).
``K⁻¹`` comes from the Cholesky factor with LAPACK ``dpotri`` (triangular inverse + ``LᵀL``
product: 2/3 n³ flops, twice a factorisation) through :func:`jax.pure_callback` for
``n >= LAPACK_INVERSE_MIN_SIZE``, and from two JAX triangular solves below.

Measured (``python -m benchmarks.gp_core``, one thread, n = 4000, d = 4): value + gradient
about 2x the bare Cholesky and 5x faster than tinygp, whose gradient is JAX's reverse-mode
Cholesky; gradients agree with it to ~1e-13.

Limitation: second derivatives (a Hessian of the likelihood) are available only below
``LAPACK_INVERSE_MIN_SIZE`` (a host callback has no derivative).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from drake_pigp.gp.linalg import cho_solve

jax.config.update("jax_enable_x64", True)

__all__ = ["gaussian_log_likelihood", "naive_gaussian_log_likelihood", "cho_inverse"]

_LOG_2PI = float(np.log(2.0 * np.pi))

#: From this size on, ``K⁻¹`` in the likelihood's derivative comes from LAPACK ``dpotri``
#: through a host callback; below it from two JAX triangular solves. The callback's fixed
#: cost (a host round trip, waking BLAS threads outside XLA's pool) dominates small
#: problems, its 3x fewer flops dominate large ones (``benchmarks/gp_core.py``).
LAPACK_INVERSE_MIN_SIZE = 1000


def _potri_host(L):
    """Host side of :func:`cho_inverse`: LAPACK dpotri on the lower factor ``L`` (C order)."""
    L = np.asarray(L)
    if not np.all(np.isfinite(np.diagonal(L))):
        return np.full(L.shape, np.nan)
    # A C-ordered lower L is, read in Fortran order, the upper factor U = Lᵀ with K = UᵀU.
    inv, info = scipy.linalg.lapack.dpotri(L.T, lower=0, overwrite_c=0)
    if info != 0:
        return np.full(L.shape, np.nan)
    return np.asarray(inv)  # inv[i, j] = K⁻¹[i, j] for i <= j; the rest is unspecified


def _cho_inverse_upper(L):
    """Upper triangle of ``K⁻¹`` (the lower one is unspecified), from dpotri via a callback."""
    n = L.shape[0]
    shape = jax.ShapeDtypeStruct((n, n), jnp.float64)
    return jax.pure_callback(_potri_host, shape, L, vmap_method="sequential")


def cho_inverse(L, method: str = "lapack"):
    """``K⁻¹ = (L Lᵀ)⁻¹`` from the lower Cholesky factor ``L``, symmetric (n, n).

    ``method="lapack"``: ``dpotri`` through :func:`jax.pure_callback` (fastest, measured in
    ``benchmarks/gp_core.py``); ``method="jax"``: two triangular solves (pure JAX).
    """
    n = L.shape[0]
    if method == "jax":
        return cho_solve(L, jnp.eye(n, dtype=L.dtype))
    if method != "lapack":
        raise ValueError(f"method: expected 'lapack' or 'jax', found {method!r}")
    A = _cho_inverse_upper(L)
    # dpotri filled the upper triangle of its (Fortran) output: A[i, j] = K⁻¹[i, j] for i <= j.
    return jnp.triu(A) + jnp.triu(A, 1).T


def _lml_from_factor(L, r):
    alpha = cho_solve(L, r)
    n = r.shape[0]
    value = -0.5 * jnp.dot(r, alpha) - jnp.sum(jnp.log(jnp.diag(L))) - 0.5 * n * _LOG_2PI
    return value, alpha


@jax.custom_jvp
def gaussian_log_likelihood(K, r):
    """``log N(r | 0, K)`` for a symmetric positive-definite ``K`` (n, n) and residual ``r`` (n,).

    The derivative assumes SYMMETRIC perturbations ``dK`` (true whenever ``K = K(θ)`` is a
    symmetric matrix function, as every Gram matrix is): the cotangent it returns for ``K``
    is ``½(ααᵀ - K⁻¹)`` folded onto the upper triangle, which pairs with any symmetric
    ``dK`` exactly as the symmetric gradient does.

    NaN (not an exception) if ``K`` is not positive definite — JAX's Cholesky returns NaN;
    callers that need a clear error factorise concrete matrices with
    :func:`drake_pigp.gp.linalg.cholesky` first.
    """
    L = _cholesky(K)
    return _lml_from_factor(L, r)[0]


def _cholesky(K):
    # K is symmetric by construction: skip JAX's (K + Kᵀ)/2, an extra O(n²) transpose pass.
    return jax.lax.linalg.cholesky(K, symmetrize_input=False)


@gaussian_log_likelihood.defjvp
def _gaussian_log_likelihood_jvp(primals, tangents):
    K, r = primals
    dK, dr = tangents
    L = _cholesky(K)
    value, alpha = _lml_from_factor(L, r)
    # tr(K⁻¹ dK) = Σ_ij W_ij dK_ij for SYMMETRIC dK, with W = K⁻¹ on the diagonal, 2 K⁻¹
    # above it, 0 below: only dpotri's upper triangle is read and no transpose is needed.
    n = K.shape[0]
    A = _cho_inverse_upper(L) if n >= LAPACK_INVERSE_MIN_SIZE else cho_solve(L, jnp.eye(n, dtype=L.dtype))
    row = jax.lax.broadcasted_iota(jnp.int32, (n, n), 0)
    col = jax.lax.broadcasted_iota(jnp.int32, (n, n), 1)
    W = jnp.where(col > row, 2.0 * A, jnp.where(col == row, A, 0.0))
    dvalue = 0.5 * jnp.dot(alpha, dK @ alpha) - 0.5 * jnp.sum(W * dK) - jnp.dot(alpha, dr)
    return value, dvalue


def naive_gaussian_log_likelihood(K, r):
    """The same value with plain JAX autodiff (reference for tests and benchmarks)."""
    L = jnp.linalg.cholesky(K)
    return _lml_from_factor(L, r)[0]
