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

**The bound at work** (:func:`tracking_error_bound`, issue 17 item 3): a bound ``Δ̄`` on the model's
torque error turns into a guaranteed ultimate bound on the tracking error of the augmented PD
law of seed 001 (``AugmentedPDController``). See that function for the derivation.
"""

from __future__ import annotations

import numpy as np
import scipy.special

__all__ = ["TrackingErrorBound", "beta", "coriolis_gain", "mass_matrix_bounds", "tracking_error_bound",
           "uniform_error_bound"]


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


class TrackingErrorBound:
    """The result of :func:`tracking_error_bound`: the ultimate bound and the envelope over time.

    Attributes: ``ultimate`` (the bound on ``limsup ‖[e, ė]‖``, the ``θ → 1`` limit), ``c`` (the
    Lyapunov cross weight chosen), ``alpha_1``, ``alpha_2`` (``α₁‖z‖² ≤ V ≤ α₂‖z‖²``),
    ``lambda_q`` (``λ_min(Q)``), ``delta_tau`` (``Δ̄``).
    """

    THETAS = np.linspace(0.02, 0.98, 49)

    def __init__(self, *, ultimate, c, alpha_1, alpha_2, lambda_q, delta_tau):
        self.ultimate, self.c = float(ultimate), float(c)
        self.alpha_1, self.alpha_2, self.lambda_q = float(alpha_1), float(alpha_2), float(lambda_q)
        self.delta_tau = float(delta_tau)

    def radius(self, theta):
        """``μ(θ) = sqrt(1 + c²) Δ̄ / (θ λ_Q)``: outside it ``V̇ ≤ -(1 - θ) λ_Q ‖z‖²``."""
        return np.sqrt(1 + self.c ** 2) * self.delta_tau / (theta * self.lambda_q)

    def envelope(self, t, initial_error):
        """``‖[e, ė](t)‖ ≤ min_θ sqrt(max(α₂ ‖z₀‖² e^{-γ(θ) t}, α₂ μ(θ)²) / α₁)``, ``γ(θ) = (1 - θ) λ_Q / α₂``,
        for ``t ≥ 0`` (s) and ``z₀ = [e, ė](0)``: each ``θ ∈ (0, 1)`` gives a bound, so does their
        minimum (over ``THETAS``)."""
        t = np.asarray(t, dtype=float)[..., None]
        z0 = float(np.linalg.norm(initial_error))
        th = self.THETAS
        v = np.maximum(self.alpha_2 * z0 ** 2 * np.exp(-(1 - th) * self.lambda_q / self.alpha_2 * t),
                       self.alpha_2 * self.radius(th) ** 2)
        return np.sqrt(v.min(axis=-1) / self.alpha_1)

    def __repr__(self):
        return (f"TrackingErrorBound(ultimate={self.ultimate:.4g}, delta_tau={self.delta_tau:.4g}, "
                f"c={self.c:.3g})")


def tracking_error_bound(delta_tau, kp, kd, mass_min, mass_max, coriolis_bound, *,
                         num_c=400) -> TrackingErrorBound:
    """Ultimate bound on ``z = [e, ė]`` of the augmented PD law from a torque-error bound ``Δ̄``.

    **Closed loop.** Plant ``M v̇ + C(q, v) v + g + d = τ``; the augmented PD law
    ``τ = M̂ v̇_d + Ĉ v_d + ĝ + d̂ - K_p e - K_d ė``. With ``Δτ`` the model's error in the
    feed-forward (``M̂ v̇_d + Ĉ v_d + ĝ + d̂`` minus the same with the true terms) and a plant
    damping linear in ``v`` (``d(v) - d(v_d) = D ė``, ``D ⪰ 0``; pass ``kd = K_d + D``)::

        M ë + (C + K_d) ė + K_p e = Δτ.

    **Lyapunov function** ``V = ½ ėᵀ M ė + ½ eᵀ K_p e + c eᵀ M ė`` (``c > 0``). With
    ``Ṁ = C + Cᵀ`` (skew-symmetry of ``Ṁ - 2C``, Christoffel ``C``)::

        V̇ = -ėᵀ(K_d - c M)ė - c eᵀK_p e - c eᵀK_d ė + c eᵀCᵀė + (ė + c e)ᵀ Δτ
           ≤ -zᵀ Q z + sqrt(1 + c²) Δ̄ ‖z‖,         z = (‖e‖, ‖ė‖),
        Q = [[c k_p, -c (‖K_d‖ + k_C)/2], [-c (‖K_d‖ + k_C)/2, k_d - c λ_M]],

    ``k_p = λ_min(K_p)``, ``k_d = λ_min(K_d)``, ``λ_m ≤ M ≤ λ_M``, ``k_C ≥ ‖C(q, v)‖``. And
    ``α₁‖z‖² ≤ V ≤ α₂‖z‖²`` with ``α₁ = λ_min(½[[k_p, -cλ_M], [-cλ_M, λ_m]])``,
    ``α₂ = λ_max(½[[λ_max(K_p), cλ_M], [cλ_M, λ_M]])``. For ``‖z‖ ≥ μ = sqrt(1 + c²) Δ̄ / (θ λ_Q)``,
    ``V̇ ≤ -(1 - θ) λ_Q ‖z‖² ≤ -γ V`` with ``γ = (1 - θ) λ_Q / α₂``, and ``{V ≤ α₂ μ²}`` is
    invariant, so (Khalil, *Nonlinear Systems*, Thm. 4.18)::

        ‖z(t)‖ ≤ sqrt(max(α₂ ‖z₀‖² e^{-γ t}, α₂ μ²) / α₁),   limsup ‖z‖ ≤ sqrt(α₂/α₁) μ,

    for every ``θ ∈ (0, 1)``: the envelope is the minimum over a grid of ``θ``, the ultimate bound
    the ``θ → 1`` limit ``sqrt(α₂/α₁) sqrt(1 + c²) Δ̄ / λ_Q ∝ Δ̄``.

    ``c`` is chosen on a grid of ``num_c`` values where ``Q ≻ 0`` and ``α₁ > 0`` to minimise the
    ultimate bound.

    **Assumptions** (the caller's to establish): ``λ_m I ⪯ M(q) ⪯ λ_M I`` and ``‖C(q, v)‖ ≤ k_C``
    on the region the trajectory stays in (``C`` grows with ``v``: ``k_C`` holds for bounded
    velocities only, so the statement is local); ``‖Δτ(t)‖ ≤ Δ̄`` along the closed-loop trajectory
    -- for a GP model, Δ̄ from :func:`uniform_error_bound` (``LagrangianGP.torque_error_bound``),
    which holds with probability ``1 - δ`` jointly on its grid points; off them the Lipschitz and
    ``s(d)`` terms must be added, and between the reference (where the feed-forward *is* the
    inverse dynamics the GP models) and the closed-loop state the feed-forward error changes by a
    Lipschitz term in ``‖z‖``; the plant's damping is linear in ``v`` (else leave it out of ``kd``
    and in ``Δ̄``). ``K_p``, ``K_d`` symmetric positive definite.

    Args:
      delta_tau: ``Δ̄ ≥ 0``, the bound on ``‖Δτ‖`` (N m).
      kp, kd: (N, N) symmetric gains (``kd`` including the plant's linear damping ``D``).
      mass_min, mass_max: ``λ_m``, ``λ_M`` bounds of the true inertia matrix's eigenvalues.
      coriolis_bound: ``k_C`` bound of ``‖C(q, v)‖`` (spectral norm) on the region.
      num_c: the grid of ``c`` searched.
    """
    delta_tau = float(delta_tau)
    if not (np.isfinite(delta_tau) and delta_tau >= 0):
        raise ValueError(f"delta_tau: expected a finite number ≥ 0, found {delta_tau}")
    kp, kd = np.atleast_2d(np.asarray(kp, dtype=float)), np.atleast_2d(np.asarray(kd, dtype=float))
    for name, k in (("kp", kp), ("kd", kd)):
        if k.ndim != 2 or k.shape[0] != k.shape[1] or not np.allclose(k, k.T):
            raise ValueError(f"{name}: expected a symmetric (N, N) matrix, found {k.shape}")
        if np.linalg.eigvalsh(k).min() <= 0:
            raise ValueError(f"{name}: expected positive definite, found eigenvalues {np.linalg.eigvalsh(k)}")
    if not 0 < mass_min <= mass_max < np.inf:
        raise ValueError(f"mass_min, mass_max: expected 0 < mass_min ≤ mass_max, found {mass_min}, {mass_max}")
    if not (np.isfinite(coriolis_bound) and coriolis_bound >= 0):
        raise ValueError(f"coriolis_bound: expected a finite number ≥ 0, found {coriolis_bound}")
    kp_min, kp_max = np.linalg.eigvalsh(kp)[[0, -1]]
    kd_min, kd_norm = np.linalg.eigvalsh(kd).min(), np.linalg.norm(kd, 2)
    lm, lM, kc = float(mass_min), float(mass_max), float(coriolis_bound)
    # c must keep k_d - c λ_M > 0 and α₁ > 0 (k_p λ_m > c² λ_M²): search below both limits
    c_max = min(kd_min / lM, np.sqrt(kp_min * lm) / lM)
    best = None
    for c in c_max * np.linspace(0, 1, num_c + 2)[1:-1]:
        off = -0.5 * c * (kd_norm + kc)
        lam_q = np.linalg.eigvalsh(np.array([[c * kp_min, off], [off, kd_min - c * lM]]))[0]
        a1 = np.linalg.eigvalsh(0.5 * np.array([[kp_min, -c * lM], [-c * lM, lm]]))[0]
        a2 = np.linalg.eigvalsh(0.5 * np.array([[kp_max, c * lM], [c * lM, lM]]))[-1]
        if lam_q <= 0 or a1 <= 0:
            continue
        scale = np.sqrt(a2 / a1) * np.sqrt(1 + c * c) / lam_q  # ultimate / Δ̄
        if best is None or scale < best[0]:
            best = (scale, c, lam_q, a1, a2)
    if best is None:
        raise ValueError("kp, kd, mass bounds, coriolis_bound: no c > 0 makes Q and V positive definite")
    scale, c, lam_q, a1, a2 = best
    return TrackingErrorBound(ultimate=scale * delta_tau, c=c, alpha_1=a1, alpha_2=a2, lambda_q=lam_q,
                              delta_tau=delta_tau)


def mass_matrix_bounds(model, q):
    """``(λ_m, λ_M)``: the extreme eigenvalues of ``model.mass_matrix`` over the configurations
    ``q`` (m, N) -- a grid that must cover the region (a sup over samples, not a proof)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    eig = np.array([np.linalg.eigvalsh(np.asarray(model.mass_matrix(x))) for x in q])
    return float(eig.min()), float(eig.max())


def coriolis_gain(model, q):
    """``k_c`` with ``‖C(q, v)‖ ≤ k_c ‖v‖`` over the configurations ``q`` (m, N).

    ``C(q, v)`` is linear in ``v``, so ``‖C(q, v)‖ ≤ Σ_k |v_k| ‖C(q, e_k)‖ ≤ ‖v‖ sqrt(Σ_k ‖C(q, e_k)‖²)``
    (Cauchy-Schwarz): ``N`` calls of ``model.coriolis_matrix`` per configuration.
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    n = q.shape[1]
    out = 0.0
    for x in q:
        norms = [np.linalg.norm(np.asarray(model.coriolis_matrix(x, u)), 2) for u in np.eye(n)]
        out = max(out, float(np.sqrt(np.sum(np.square(norms)))))
    return out
