"""Variance-aware (cautious) constraint tightening: the margins and the covariance they come from.

Hewing, Kabzan and Zeilinger 2019, "Cautious Model Predictive Control using Gaussian Process
Regression" (IEEE TCST 28(6)), Sections III-IV: with the prediction error ``x_k - x̄_k`` Gaussian,
``N(0, Σ_k)``, a state constraint row ``aᵀ x ≤ b`` holds with probability ``level`` at stage ``k``
(one-sided, per row) when the mean plan satisfies the tightened row

    aᵀ x̄_k ≤ b - Φ⁻¹(level) · sqrt(aᵀ Σ_k a),

``Φ⁻¹ = scipy.special.ndtri`` (the same values as ``scipy.stats.norm.ppf``, without its
argument checking: a few µs per call, where ``norm.ppf`` takes ~0.1 ms in a 4 ms MPC step).
``Σ_k`` is propagated along the horizon by linearisation about the plan,

    Σ_0 = 0 (x_0 is measured),   Σ_{k+1} = A_k Σ_k A_kᵀ + Σ_w,k,

``A_k = ∂f/∂x`` at the plan's stage ``k``, ``Σ_w,k`` the additive state-disturbance covariance
of that stage (for a learned torque model, ``Σ_w,k = B_k Σ_τ,k B_kᵀ`` with ``B_k = ∂f/∂τ``:
:class:`~drake_pigp.control.cautious.CautiousRealTimeIteration`). For a box row
(``a = ±e_j``) the margin is ``Φ⁻¹(level) sqrt(Σ_k[j, j])``.

* :func:`tightening_margin` -- ``Φ⁻¹(level) sqrt(aᵀ Σ a)`` per row (the one margin formula of
  the project: the breathing reference uses it too);
* :func:`propagate_covariance` -- the recursion above;
* :func:`tighten_box` -- a state box tightened stage by stage.
"""

from __future__ import annotations

import numpy as np
import scipy.special

__all__ = ["propagate_covariance", "tighten_box", "tightening_margin"]


def _level(level):
    if isinstance(level, bool) or not np.isscalar(level) or not (0.0 < float(level) < 1.0):
        raise ValueError(f"level: expected a probability in (0, 1), found {level!r}")
    return float(level)


def tightening_margin(covariance, rows=None, level=0.95):
    """``Φ⁻¹(level) · sqrt(aᵀ Σ a)`` for each row ``a`` of ``rows``.

    Args:
        covariance: ``Σ`` (n, n), or a stack (..., n, n).
        rows: ``(m, n)`` constraint rows ``a``; ``None`` for the coordinate rows (the standard
            deviations ``sqrt(diag Σ)``).
        level: the one-sided per-row satisfaction probability, in (0, 1).
    Returns:
        ``(..., m)`` margins (``(..., n)`` for ``rows=None``); zero where ``aᵀ Σ a`` is zero.
    """
    level = _level(level)
    S = np.asarray(covariance, dtype=float)
    if S.ndim < 2 or S.shape[-1] != S.shape[-2]:
        raise ValueError(f"covariance: expected shape (..., n, n), found {S.shape}")
    if not np.all(np.isfinite(S)):
        raise ValueError("covariance: expected finite entries, found NaN or inf")
    if rows is None:
        var = np.diagonal(S, axis1=-2, axis2=-1)
    else:
        a = np.atleast_2d(np.asarray(rows, dtype=float))
        if a.ndim != 2 or a.shape[1] != S.shape[-1]:
            raise ValueError(f"rows: expected shape (m, {S.shape[-1]}), found {np.shape(rows)}")
        var = np.einsum("mi,...ij,mj->...m", a, S, a)
    if np.any(var < -1e-12 * (1.0 + np.abs(var).max())):
        raise ValueError(f"covariance: expected positive semidefinite, found aᵀΣa = {var.min():.3g}")
    return scipy.special.ndtri(level) * np.sqrt(np.maximum(var, 0.0))


def propagate_covariance(A, disturbance_covariance, initial=None):
    """``Σ_0 = initial`` (default 0), ``Σ_{k+1} = A_k Σ_k A_kᵀ + Σ_w,k`` for ``k = 0..N-1``.

    Args:
        A: ``(N, n, n)`` the linearised dynamics ``∂f/∂x`` along the plan.
        disturbance_covariance: ``(N, n, n)`` ``Σ_w,k``.
        initial: ``(n, n)`` ``Σ_0``; ``None`` for zeros.
    Returns:
        ``(N+1, n, n)`` ``Σ_0..Σ_N`` (symmetrised).
    """
    A = np.asarray(A, dtype=float)
    W = np.asarray(disturbance_covariance, dtype=float)
    if A.ndim != 3 or A.shape[1] != A.shape[2] or W.shape != A.shape:
        raise ValueError(f"A, disturbance_covariance: expected matching shapes (N, n, n), found "
                         f"{A.shape} and {W.shape}")
    N, n = A.shape[0], A.shape[1]
    S = np.zeros((N + 1, n, n))
    if initial is not None:
        S[0] = np.asarray(initial, dtype=float).reshape(n, n)
    for k in range(N):
        nxt = A[k] @ S[k] @ A[k].T + W[k]
        S[k + 1] = 0.5 * (nxt + nxt.T)
    return S


def tighten_box(lower, upper, covariances, level=0.95):
    """The box ``lower ≤ x ≤ upper`` tightened per stage: ``lower + m_k``, ``upper - m_k``,
    ``m_k = Φ⁻¹(level) sqrt(diag Σ_k)``.

    Infinite bounds stay infinite. Where a stage's margins would cross (``lower + m > upper - m``)
    both bounds meet at the box's midpoint (the tightest feasible box; the chance constraint
    cannot be met there at ``level``, and the plan is pushed to the middle).

    Args:
        lower, upper: ``(n,)`` bounds.
        covariances: ``(K, n, n)`` ``Σ_k`` of the stages the box holds on.
        level: the one-sided per-row satisfaction probability.
    Returns:
        ``(lower_k, upper_k)``, each ``(K, n)``.
    """
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    m = tightening_margin(covariances, None, level)
    if m.ndim != 2 or m.shape[1] != lo.shape[0] or hi.shape != lo.shape:
        raise ValueError(f"lower, upper, covariances: expected (n,), (n,), (K, n, n), found {lo.shape}, "
                         f"{hi.shape}, {np.shape(covariances)}")
    lo_k = np.where(np.isfinite(lo), lo + m, lo)
    hi_k = np.where(np.isfinite(hi), hi - m, hi)
    crossed = lo_k > hi_k
    if np.any(crossed):
        mid = np.broadcast_to(0.5 * (lo + hi), lo_k.shape)
        lo_k, hi_k = np.where(crossed, mid, lo_k), np.where(crossed, mid, hi_k)
    return lo_k, hi_k
