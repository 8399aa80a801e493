"""Uniform multidimensional error bound of seed 001 (Lemma "Probabilistically Exact Error Bound").

Seed 001: pick ``δ ∈ (0, 1)``, ``d > 0`` and set
``β(δ, d) = sqrt(2 Γ⁻¹_{N/2}(δ Γ(N/2) / M_d(X)))``; then for all ``x ∈ X``, with probability ``1 - δ``,

    ‖f(x) - μ(x)‖ ≤ β(δ, d) sqrt(λ_max(Σ_f(x)) + s(d)) + (L_f + L_μ) d.

**Our reading** (Lederer, Umlauft & Hirche 2019, "Uniform Error Bounds for Gaussian Process
Regression with Application to Safe Control", extended to ``N`` outputs in Evangelisti & Hirche
2024): at a fixed ``x`` the error ``e = f(x) - μ(x) ~ N(0, Σ_f(x))`` obeys
``‖e‖² ≤ λ_max(Σ_f) χ²_N``, and ``Pr{χ²_N > β²} = Q(N/2, β²/2)`` with ``Q = Γ(N/2, ·)/Γ(N/2)`` the
*regularised upper* incomplete gamma function. ``Γ_{N/2}`` on the slide is the unregularised upper
incomplete gamma ``Γ(N/2, x)``, and ``γ(N/2)`` is the gamma function ``Γ(N/2)``, so
``Γ(N/2, β²/2) = δ Γ(N/2) / M_d`` is ``Q(N/2, β²/2) = δ / M_d``; a union bound over the
``M_d(X)`` points of a ``d``-grid (covering number) makes it hold on the whole grid with probability
``≥ 1 - δ``. Hence ``β² = 2 Q⁻¹(N/2, δ/M_d) = 2 gammaincinv(N/2, 1 - δ/M_d)`` (scipy's
``gammainccinv(N/2, δ/M_d)``, used here because it keeps precision for small ``δ/M_d``).
Off the grid, Lipschitz continuity of ``f`` (``L_f``) and ``μ`` (``L_μ``) adds ``(L_f + L_μ) d`` and
the modulus of continuity ``s(d)`` of ``λ_max(Σ_f)`` covers the variance change over ``d``. On the
grid points themselves (``d = 0``) the extra terms vanish and the statement is exact for a sample
of the prior (that is what the coverage test measures).
"""

from __future__ import annotations

import numpy as np
import scipy.special

__all__ = ["beta", "uniform_error_bound"]


def beta(delta: float, num_outputs: int, covering_number: float) -> float:
    """``β(δ, d) = sqrt(2 Q⁻¹(N/2, δ / M_d))`` (see module docstring).

    Args:
      delta: failure probability ``δ ∈ (0, 1)``.
      num_outputs: ``N``, the output dimension of ``f``.
      covering_number: ``M_d(X) ≥ 1``, the number of grid points covering ``X`` at resolution ``d``.
    """
    delta = float(delta)
    if not 0.0 < delta < 1.0:
        raise ValueError(f"delta: expected a probability in (0, 1), found {delta}")
    if int(num_outputs) != num_outputs or num_outputs < 1:
        raise ValueError(f"num_outputs: expected a positive integer, found {num_outputs!r}")
    if not covering_number >= 1:
        raise ValueError(f"covering_number: expected M_d ≥ 1, found {covering_number}")
    return float(np.sqrt(2.0 * scipy.special.gammainccinv(0.5 * num_outputs, delta / covering_number)))


def uniform_error_bound(cov, delta: float, covering_number: float, d: float = 0.0, s_d: float = 0.0,
                        lipschitz_f: float = 0.0, lipschitz_mu: float = 0.0) -> np.ndarray:
    """``β(δ, d) sqrt(λ_max(Σ_f(x)) + s(d)) + (L_f + L_μ) d`` for each covariance in ``cov``.

    Args:
      cov: posterior covariances ``Σ_f(x)``, (N, N) or (m, N, N).
      delta, covering_number: as in :func:`beta`.
      d: grid resolution (0 on the grid points themselves).
      s_d: modulus of continuity of ``λ_max(Σ_f)`` over distance ``d``.
      lipschitz_f, lipschitz_mu: Lipschitz constants of the unknown ``f`` and of the mean ``μ``.

    Returns:
      The bound on ``‖f(x) - μ(x)‖`` per point: a float for one covariance, (m,) otherwise.
    """
    cov = np.asarray(cov, dtype=float)
    if cov.ndim not in (2, 3) or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"cov: expected (N, N) or (m, N, N), found shape {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError("cov: expected finite entries, found NaN or inf")
    for name, val in (("d", d), ("s_d", s_d), ("lipschitz_f", lipschitz_f), ("lipschitz_mu", lipschitz_mu)):
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"{name}: expected a finite non-negative number, found {val}")
    lam = np.linalg.eigvalsh(cov)[..., -1]
    lam = np.maximum(lam, 0.0)  # round-off below zero on a (numerically) singular covariance
    b = beta(delta, cov.shape[-1], covering_number)
    out = b * np.sqrt(lam + s_d) + (lipschitz_f + lipschitz_mu) * d
    return float(out) if cov.ndim == 2 else out
