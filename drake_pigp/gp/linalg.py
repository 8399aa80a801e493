"""Dense linear algebra for GPs: Cholesky with a jitter policy, solves and log-determinants.

The jitter policy (DESIGN.md, "Conventions"): try the plain factorisation; if it fails, add
``jitter * mean(diag K)`` to the diagonal, escalating by 10x from ``1e-10`` up to ``1e-4``, with a
:class:`JitterWarning` naming the jitter used; if every try fails, raise
:class:`CholeskyError` naming the matrix and its condition number. JAX's Cholesky returns NaN
instead of raising, so failure is detected by a finiteness check of the factor.

Inside ``jax.jit`` / ``grad`` tracing the factor cannot be inspected, so :func:`cholesky`
then applies only the fixed ``traced_jitter`` (default 0) and returns; callers that train
hyperparameters check the final loss for finiteness instead.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

__all__ = [
    "CholeskyError",
    "JitterWarning",
    "cholesky",
    "cho_solve",
    "logdet_from_cholesky",
    "posterior_covariance",
    "small_cholesky",
    "small_forward_solve",
    "small_spd_trace_solve",
    "JITTER_LADDER",
]

#: Relative jitters tried after a failed factorisation, each times ``mean(diag K)``.
JITTER_LADDER = (1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4)


class CholeskyError(np.linalg.LinAlgError, ValueError):
    """The matrix is not positive definite even with the largest jitter of the ladder."""


class JitterWarning(UserWarning):
    """A Cholesky factorisation needed diagonal jitter to succeed."""


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def cholesky(K, *, name: str = "K", traced_jitter: float = 0.0):
    """Lower Cholesky factor ``L`` with ``L Lᵀ = K (+ jitter I)``.

    Args:
      K: (n, n) symmetric matrix (NumPy or JAX array).
      name: how error messages name the matrix (for example ``"K + σ²I"``).
      traced_jitter: relative jitter applied when called under JAX tracing, where the
        escalation policy cannot run.

    Returns:
      The (n, n) lower factor as a JAX array.

    Raises:
      CholeskyError: no jitter of :data:`JITTER_LADDER` makes ``K`` factorisable; the message
        gives the condition number.
    """
    K = jnp.asarray(K)
    if K.ndim != 2 or K.shape[0] != K.shape[1]:
        raise ValueError(f"{name}: expected a square matrix, found shape {tuple(K.shape)}")
    n = K.shape[0]
    if _is_tracer(K):
        if traced_jitter:
            scale = jnp.mean(jnp.diag(K))
            K = K + traced_jitter * scale * jnp.eye(n, dtype=K.dtype)
        return jnp.linalg.cholesky(K)

    if not bool(jnp.all(jnp.isfinite(K))):
        raise ValueError(f"{name}: expected finite entries, found NaN or inf")
    L = jnp.linalg.cholesky(K)
    if bool(jnp.all(jnp.isfinite(L))):
        return L
    scale = float(jnp.mean(jnp.diag(K)))
    scale = scale if scale > 0 else 1.0
    eye = jnp.eye(n, dtype=K.dtype)
    for rel in JITTER_LADDER:
        L = jnp.linalg.cholesky(K + rel * scale * eye)
        if bool(jnp.all(jnp.isfinite(L))):
            warnings.warn(
                f"{name}: Cholesky needed jitter {rel:g} x mean(diag) = {rel * scale:.3g} "
                f"(n = {n})",
                JitterWarning,
                stacklevel=2,
            )
            return L
    eig = np.linalg.eigvalsh(np.asarray(K))
    cond = np.inf if eig[0] <= 0 else eig[-1] / eig[0]
    raise CholeskyError(
        f"{name}: not positive definite even with jitter {JITTER_LADDER[-1]:g} x mean(diag); "
        f"condition number {cond:.3g}, smallest eigenvalue {eig[0]:.3g}, size {n}x{n}. "
        "Typical causes: duplicate inputs with zero noise, a vanishing noise level, "
        "or hyperparameters far outside the data's scale."
    )


def cho_solve(L, b):
    """Solve ``(L Lᵀ) x = b`` given the lower factor ``L``; ``b`` is (n,) or (n, k)."""
    y = jax.scipy.linalg.solve_triangular(L, b, lower=True)
    return jax.scipy.linalg.solve_triangular(L.T, y, lower=False)


def logdet_from_cholesky(L):
    """``log det(L Lᵀ) = 2 Σ log L_ii``."""
    return 2.0 * jnp.sum(jnp.log(jnp.diag(L)))


def posterior_covariance(prior_cov, Z):
    """``k** - Zᵀ Z`` for whitened cross-covariances ``Z = L⁻¹ k*``, as a NumPy covariance.

    ``prior_cov`` (..., m, m), ``Z`` (..., r, m). The result is symmetrised, and diagonal entries
    that round-off left below zero are set to zero: a posterior variance is ``>= 0`` exactly
    (``k** - k*ᵀ K⁻¹ k*`` is a Schur complement of a PSD matrix), but where the data pin it down
    the subtraction of two nearly equal numbers leaves ~``-1e-16 k**``.
    """
    cov = np.asarray(prior_cov) - np.swapaxes(np.asarray(Z), -1, -2) @ np.asarray(Z)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    diag = np.einsum("...ii->...i", cov)  # a writable view of the diagonal
    np.maximum(diag, 0.0, out=diag)
    return cov


# --- batches of small matrices, in plain array operations -------------------------------------
# jaxlib 0.10's batched LAPACK kernels on CPU (``jnp.linalg.cholesky``/``solve`` and
# ``triangular_solve`` of a (..., N, N) batch) split the batch over XLA's intra-op thread pool and
# wait for it from inside a pool thread. Two such calls running at once (independent branches of
# one program, e.g. a scan body's per-sample factor and solves) can hold every pool thread while
# their sub-tasks wait in the queue: the program deadlocks (observed on this project's 2-core
# machine, in the sparse L-GP's bound, intermittently; gdb showed both pool threads in
# ``jax::ParallelBatchMap`` under ``lapack_dtrsm_ffi``). For the per-sample N x N blocks
# (N = the number of joints) the unrolled recursions below are as cheap, exact to rounding,
# differentiable, and never leave XLA's fused kernels.
def small_cholesky(S):
    """Lower Cholesky factors ``L`` (..., N, N) of a batch of small SPD matrices ``S`` (..., N, N),
    ``L Lᵀ = S``: the Cholesky-Banachiewicz recursion ``L_jj = sqrt(S_jj - Σ_{k<j} L_jk²)``,
    ``L_ij = (S_ij - Σ_{k<j} L_ik L_jk) / L_jj``, unrolled over the static ``N`` (NaN where ``S`` is
    not positive definite, like ``jnp.linalg.cholesky``). Like it, the factor is of the symmetrised
    ``(S + Sᵀ)/2``, so gradients are symmetric."""
    S = 0.5 * (S + jnp.swapaxes(S, -1, -2))
    N = S.shape[-1]
    L = [[None] * N for _ in range(N)]
    for j in range(N):
        d = jnp.sqrt(S[..., j, j] - sum((L[j][k] ** 2 for k in range(j)), jnp.zeros_like(S[..., j, j])))
        L[j][j] = d
        for i in range(j + 1, N):
            L[i][j] = (S[..., i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros_like(d))) / d
    zero = jnp.zeros_like(S[..., 0, 0])
    return jnp.stack([jnp.stack([L[i][j] if j <= i else zero for j in range(N)], axis=-1) for i in range(N)],
                     axis=-2)


def small_forward_solve(L, B):
    """``X = L⁻¹ B`` for a batch of small lower-triangular ``L`` (..., N, N) and ``B`` (..., N, K):
    forward substitution ``X_i = (B_i - Σ_{k<i} L_ik X_k) / L_ii`` unrolled over ``N``."""
    N = L.shape[-1]
    rows = []
    for i in range(N):
        x = B[..., i, :]
        for k in range(i):
            x = x - L[..., i, k, None] * rows[k]
        rows.append(x / L[..., i, i, None])
    return jnp.stack(rows, axis=-2)


def small_spd_trace_solve(L, K):
    """``tr(S⁻¹ K)`` (...) for ``S = L Lᵀ`` (``L`` from :func:`small_cholesky`) and symmetric ``K``
    (..., N, N): ``tr(L⁻¹ K L⁻ᵀ)`` by two forward substitutions."""
    Y = small_forward_solve(L, K)  # L⁻¹ K
    Z = small_forward_solve(L, jnp.swapaxes(Y, -1, -2))  # L⁻¹ (L⁻¹ K)ᵀ = L⁻¹ K L⁻ᵀ
    return jnp.trace(Z, axis1=-2, axis2=-1)
