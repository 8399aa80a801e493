"""numba kernels of the compiled L-GP's single-state hot paths (:mod:`.lgp_compiled`).

At the sizes of a Drake closed loop (``N`` = 2–7 joints, ``n`` = 30–300 training points) the NumPy
evaluator is bound by the cost of its calls, not by its arithmetic: each of its vectorised
products is a few hundred flops behind a microsecond of dispatch. These kernels compute the same
closed forms as plain loops over the training points, in one compiled call each:

* :func:`kinetic_shared`, :func:`kinetic_per_entry`: ``M̃(q)`` and the Christoffel form
  ``C̃(q, q̇) w = 1/2 [(∂_q̇ M̃) w + (∂_w M̃) q̇ - ∇_q (q̇ᵀ M̃ w)]`` of the kinetic GP (shared or per-entry
  SE kernels, the formulas of :class:`.lgp_compiled.CompiledLagrangianGP._kinetic` and
  :class:`.lgp_compiled._EntryTerms`);
* :func:`gravity_rows`: ``g̃ = σ_G² [Σ_i k_i (W_G α_i - t_i u_i) + anchor]`` at a few configurations;
* :func:`projector_gp`: the two above and the viscous dissipation for the projector law, one call;
* :func:`projector_law`: the whole projector PD+ law (GP part, the two-link prior's closed form, the
  projector arithmetic) in one call, ``[tau_static; e + edot]``;
* :func:`adaptive_gain`: the variance-adaptive gain ``K(Sigma)`` of that covariance, one call;
* :func:`torque_covariance`: ``k** - k*ᵀ (K + Σ_n)⁻¹ k*`` at one state, the cross-covariance blocks of
  :meth:`.lgp_compiled.CompiledLagrangianGP._torque_blocks` and the forward substitution with the
  posterior's Cholesky factor in loops.

The NumPy methods stay the reference (and the path without numba: ``DRAKE_PIGP_NO_NUMBA=1`` or numba
not importable); the two agree to round-off (summation order differs), which the tests check.
Seed ``001_4e261a0bf7300cac.txt`` (Lagrangian GPs) is the source of the formulas.
"""

from __future__ import annotations

import math
import os

import numpy as np

try:
    import numba
except ImportError:  # the NumPy path only
    numba = None

__all__ = ["DISABLE_ENV", "available", "enabled", "warm_up"]

DISABLE_ENV = "DRAKE_PIGP_NO_NUMBA"


def available():
    """Whether numba is importable."""
    return numba is not None


def enabled():
    """Whether the compiled evaluators use these kernels by default: numba importable and the
    environment variable ``DRAKE_PIGP_NO_NUMBA`` not set to a true value (``1``, ``true``, ``yes``)."""
    return available() and os.environ.get(DISABLE_ENV, "").strip().lower() not in ("1", "true", "yes")


def _jit(fn):
    return numba.njit(cache=True, fastmath=False)(fn) if numba is not None else fn


@_jit
def _coriolis_product(DvM, DwM, grad, v, w):
    """``C̃(q, q̇) w = 1/2 (D_v M̃ w + D_w M̃ q̇ - ∇_q(q̇ᵀ M̃ w))`` from the directional derivatives
    ``D_v M̃``, ``D_w M̃`` and the gradient term (both kinetic kernels' last step)."""
    N = v.shape[0]
    Cw = np.empty(N)
    for b in range(N):
        acc = 0.0
        for c in range(N):
            acc += DvM[b, c] * w[c] + DwM[b, c] * v[c]
        Cw[b] = 0.5 * (acc - grad[b])
    return Cw


@_jit
def kinetic_shared(q, v, w, Q, V, Al, WV, WAl, wT, Sigma, T, iu0, iu1):
    """``(M̃(q), C̃(q, q̇) w)`` of the shared-SE kinetic GP.

    Per training point ``i``: ``d = q - q_i``, ``u = W d``, ``k = exp(-1/2 dᵀu)``, ``s = q̇_i·u``,
    ``t = α_i·u`` and ``M̃ = Σ ∘ Σ_i (k T1_i + k s T2_i + k t T3_i)`` with the packed upper triangles
    ``T = [sym(α_i q̈_iᵀ); sym(α_i q̇_iᵀ); -1/2 q̇_i q̇_iᵀ]`` (3, n, P). The directional derivatives of
    ``(k, k s, k t)`` along ``y`` are ``dk = -(y·u) k``, ``d(ks) = dk s + k y·W q̇_i``,
    ``d(kt) = dk t + k y·W α_i``; ``∇_q (q̇ᵀ M̃ w) = Σ_i [-u c_i + k e2_i W q̇_i + k e3_i W α_i]`` with
    ``e_i = <T_i, Σ ∘ sym(q̇ wᵀ)>`` and ``c_i = k (e1 + s e2 + t e3)``.
    """
    n, N = Q.shape
    P = iu0.shape[0]
    Mp = np.zeros(P)
    Dv = np.zeros(P)
    Dw = np.zeros(P)
    y = np.empty(P)  # Σ ∘ sym(q̇ wᵀ), packed with the off-diagonal counted twice (a Frobenius product)
    for p in range(P):
        b, c = iu0[p], iu1[p]
        f = 0.5 if b == c else 1.0
        y[p] = f * Sigma[b, c] * (v[b] * w[c] + v[c] * w[b])
    grad = np.zeros(N)
    for i in range(n):
        du = 0.0
        s = 0.0
        t = 0.0
        vu = 0.0
        wu = 0.0
        vWV = 0.0
        vWA = 0.0
        wWV = 0.0
        wWA = 0.0
        for m in range(N):
            d = q[m] - Q[i, m]
            u = wT[m] * d
            du += d * u
            s += V[i, m] * u
            t += Al[i, m] * u
            vu += v[m] * u
            wu += w[m] * u
            vWV += v[m] * WV[i, m]
            vWA += v[m] * WAl[i, m]
            wWV += w[m] * WV[i, m]
            wWA += w[m] * WAl[i, m]
        k = math.exp(-0.5 * du)
        ks = k * s
        kt = k * t
        dk_v = -vu * k
        dks_v = dk_v * s + k * vWV
        dkt_v = dk_v * t + k * vWA
        dk_w = -wu * k
        dks_w = dk_w * s + k * wWV
        dkt_w = dk_w * t + k * wWA
        e1 = 0.0
        e2 = 0.0
        e3 = 0.0
        for p in range(P):
            t1 = T[0, i, p]
            t2 = T[1, i, p]
            t3 = T[2, i, p]
            Mp[p] += k * t1 + ks * t2 + kt * t3
            Dv[p] += dk_v * t1 + dks_v * t2 + dkt_v * t3
            Dw[p] += dk_w * t1 + dks_w * t2 + dkt_w * t3
            e1 += t1 * y[p]
            e2 += t2 * y[p]
            e3 += t3 * y[p]
        ci = k * (e1 + s * e2 + t * e3)
        ke2 = k * e2
        ke3 = k * e3
        for m in range(N):
            grad[m] += -wT[m] * (q[m] - Q[i, m]) * ci + ke2 * WV[i, m] + ke3 * WAl[i, m]
    M = np.empty((N, N))
    DvM = np.empty((N, N))
    DwM = np.empty((N, N))
    for p in range(P):
        b, c = iu0[p], iu1[p]
        M[b, c] = M[c, b] = Sigma[b, c] * Mp[p]
        DvM[b, c] = DvM[c, b] = Sigma[b, c] * Dv[p]
        DwM[b, c] = DwM[c, b] = Sigma[b, c] * Dw[p]
    return M, _coriolis_product(DvM, DwM, grad, v, w)


@_jit
def kinetic_per_entry(q, v, w, Q, V, Al, Wt, Sigma, E1, E2, E3):
    """``(M̃(q), C̃(q, q̇) w)`` of the per-entry kinetic GP: entry ``(b, c)`` has its own SE weights
    ``W_bc = Wt[b, c]`` (N,), ``k_bc = exp(-1/2 Σ_m W_bc,m d_m²)``, ``s_bc = Σ_m W_bc,m q̇_i,m d_m``,
    ``t_bc = Σ_m W_bc,m α_i,m d_m`` and ``H = Σ ∘ Σ_i k (E1_i + s E2_i + t E3_i)``, ``M̃ = sym(H)``
    (:class:`.lgp_compiled._EntryTerms`)."""
    n, N = Q.shape
    H = np.zeros((N, N))
    Dv = np.zeros((N, N))
    Dw = np.zeros((N, N))
    grad = np.zeros(N)
    d = np.empty(N)
    for i in range(n):
        for m in range(N):
            d[m] = q[m] - Q[i, m]
        for b in range(N):
            for c in range(N):
                dd = 0.0
                s = 0.0
                t = 0.0
                dv = 0.0
                dw = 0.0
                Vv = 0.0
                Vw = 0.0
                Av = 0.0
                Aw = 0.0
                for m in range(N):
                    W = Wt[b, c, m]
                    Wd = W * d[m]
                    dd += Wd * d[m]
                    s += Wd * V[i, m]
                    t += Wd * Al[i, m]
                    dv += Wd * v[m]
                    dw += Wd * w[m]
                    Vv += W * V[i, m] * v[m]
                    Vw += W * V[i, m] * w[m]
                    Av += W * Al[i, m] * v[m]
                    Aw += W * Al[i, m] * w[m]
                k = math.exp(-0.5 * dd)
                e2 = E2[i, b, c]
                e3 = E3[i, b, c]
                R = E1[i, b, c] + s * e2 + t * e3
                H[b, c] += k * R
                Dv[b, c] += -k * dv * R + k * (Vv * e2 + Av * e3)
                Dw[b, c] += -k * dw * R + k * (Vw * e2 + Aw * e3)
                Y = Sigma[b, c] * 0.5 * (v[b] * w[c] + v[c] * w[b])
                kY = k * Y
                for m in range(N):
                    grad[m] += kY * Wt[b, c, m] * (-R * d[m] + e2 * V[i, m] + e3 * Al[i, m])
    M = np.empty((N, N))
    DvM = np.empty((N, N))
    DwM = np.empty((N, N))
    for b in range(N):
        for c in range(N):
            M[b, c] = 0.5 * (Sigma[b, c] * H[b, c] + Sigma[c, b] * H[c, b])
            DvM[b, c] = 0.5 * (Sigma[b, c] * Dv[b, c] + Sigma[c, b] * Dv[c, b])
            DwM[b, c] = 0.5 * (Sigma[b, c] * Dw[b, c] + Sigma[c, b] * Dw[c, b])
    return M, _coriolis_product(DvM, DwM, grad, v, w)


@_jit
def gravity_rows(Qs, Q, Al, wG, var_G, anchor, ae_value, ae_grad, equilibrium):
    """``g̃ = ∇Ṽ`` at the rows of ``Qs`` (r, N): ``σ_G² [Σ_i k_i (W_G α_i - t_i u_i) + k_e g_e]`` with
    ``u_i = W_G (q - q_i)``, ``k_i = exp(-1/2 (q - q_i)ᵀ u_i)``, ``t_i = α_i·u_i``, and the anchor's
    virtual observations ``g_e = -α_e0 u_e`` (+ ``W_G α_e' - u_e (u_e·α_e')`` with the equilibrium)."""
    r, N = Qs.shape
    n = Q.shape[0]
    g = np.zeros((r, N))
    u = np.empty(N)
    for j in range(r):
        for i in range(n):
            du = 0.0
            t = 0.0
            for m in range(N):
                d = Qs[j, m] - Q[i, m]
                u[m] = wG[m] * d
                du += d * u[m]
                t += Al[i, m] * u[m]
            k = math.exp(-0.5 * du)
            for m in range(N):
                g[j, m] += k * (wG[m] * Al[i, m] - t * u[m])
        de = 0.0
        ua = 0.0
        for m in range(N):
            d = Qs[j, m] - anchor[m]
            u[m] = wG[m] * d
            de += d * u[m]
            ua += u[m] * ae_grad[m]
        ke = math.exp(-0.5 * de)
        for m in range(N):
            ge = u[m] * ae_value
            if equilibrium:
                ge += wG[m] * ae_grad[m] - u[m] * ua
            g[j, m] = var_G * (g[j, m] + ke * ge)
    return g


@_jit
def projector_gp(X, Q, V, Al, WV, WAl, wT, Sigma, T, iu0, iu1, wG, var_G, anchor, ae_value, ae_grad, equilibrium,
                 viscous):
    """The GP part of the projector law's terms at ``X = [q; q̇; w; e; ė]`` (5, N) in one call:
    ``(M̃(q), C̃(q, q̇) w, [g̃(q); g̃(e)], [D q̇; D ė])`` (:func:`kinetic_shared`, :func:`gravity_rows`,
    the viscous dissipation ``D = diag(viscous)``); all None when ``X`` is not finite."""
    for r in range(X.shape[0]):
        for m in range(X.shape[1]):
            if not math.isfinite(X[r, m]):
                return None, None, None, None
    M, Cw = kinetic_shared(X[0], X[1], X[2], Q, V, Al, WV, WAl, wT, Sigma, T, iu0, iu1)
    Qs = np.empty((2, X.shape[1]))
    Qs[0] = X[0]
    Qs[1] = X[3]
    g = gravity_rows(Qs, Q, Al, wG, var_G, anchor, ae_value, ae_grad, equilibrium)
    d = np.empty((2, X.shape[1]))
    d[0] = viscous * X[1]
    d[1] = viscous * X[4]
    return M, Cw, g, d


@_jit
def torque_covariance(q, v, a, Q, V, A, wT, Sigma, wG, var_G, visc_var, coul_var, phi_v, phi_V, anchor,
                      equilibrium, L, discrepancy):
    """Posterior covariance ``k** - k*ᵀ (K + Σ_n)⁻¹ k*`` (N, N) of ``τ(q, q̇, q̈)`` at one state.

    ``k*``: per training state ``j`` the block ``Cov(τ(q, q̇, q̈), τ_j)`` of
    :meth:`.lgp_compiled.CompiledLagrangianGP._torque_blocks` (kinetic, potential and viscous/Coulomb
    parts), then the anchor's virtual observations; ``k**``: the same block at ``d = 0``
    (:meth:`~.lgp_compiled.CompiledLagrangianGP._torque_prior_block`). ``Z = L⁻¹ k*`` by forward
    substitution with the posterior's lower Cholesky factor ``L``; the result is symmetrised, its
    diagonal clipped at 0 (round-off), plus ``discrepancy`` (diag δ²).
    ``visc_var``, ``coul_var``: the dissipation variances (zeros without); ``phi_v``, ``phi_V``: the
    Coulomb feature at ``q̇`` and at the training velocities."""
    n, N = Q.shape
    n_tot = L.shape[0]
    B = np.zeros((N, n_tot))  # k*ᵀ: row a, column j N + b = Cov(τ_a, τ_j,b)
    d = np.empty(N)
    u = np.empty(N)
    uG = np.empty(N)
    Saa = np.empty(N)
    Sav = np.empty(N)
    Sva = np.empty(N)
    Svv = np.empty(N)
    vw = np.empty(N)
    for m in range(N):
        vw[m] = v[m] * wT[m]
    for j in range(n):
        du = 0.0
        dG = 0.0
        s1 = 0.0
        s2 = 0.0
        Vvw = 0.0
        for m in range(N):
            d[m] = q[m] - Q[j, m]
            u[m] = d[m] * wT[m]
            uG[m] = d[m] * wG[m]
            du += d[m] * u[m]
            dG += d[m] * uG[m]
            s1 += u[m] * v[m]
            s2 += V[j, m] * u[m]
            Vvw += V[j, m] * vw[m]
        k = math.exp(-0.5 * du)
        kG = var_G * math.exp(-0.5 * dG)
        e5 = Vvw - s1 * s2
        for c in range(N):  # (x ∘ y) Σ for x, y in (A_j, V_j) × (a, v)
            xaa = 0.0
            xav = 0.0
            xva = 0.0
            xvv = 0.0
            for b in range(N):
                S = Sigma[b, c]
                xaa += A[j, b] * a[b] * S
                xav += V[j, b] * a[b] * S
                xva += A[j, b] * v[b] * S
                xvv += V[j, b] * v[b] * S
            Saa[c] = xaa
            Sav[c] = xav
            Sva[c] = xva
            Svv[c] = xvv
        c9 = 0.0
        for m in range(N):
            c9 += V[j, m] * v[m] * Svv[m]
        row = j * N
        for ia in range(N):
            y0 = 0.5 * (A[j, ia] + V[j, ia] * s2)
            y1 = 0.5 * (V[j, ia] * e5 - A[j, ia] * s1)
            hA = -0.5 * V[j, ia] * Svv[ia]
            l0 = -0.5 * V[j, ia] * Sav[ia] - s1 * hA
            l3 = V[j, ia] * wT[ia] - u[ia] * s2
            l4 = -0.25 * c9 * u[ia]
            for ib in range(N):
                K = Sigma[ia, ib] * (y0 * a[ib] + y1 * v[ib])
                K += (l0 * u[ib] + hA * vw[ib] + u[ia] * 0.5 * v[ib] * Sva[ib] - l3 * 0.5 * v[ib] * Svv[ib]
                      + l4 * u[ib])
                if ia == ib:
                    K += 0.5 * (Saa[ia] + Sav[ia] * s2 - Sva[ia] * s1 + Svv[ia] * e5) + 0.25 * c9 * wT[ia]
                K *= k
                K -= kG * uG[ia] * uG[ib]
                if ia == ib:
                    K += kG * wG[ia] + visc_var[ia] * v[ia] * V[j, ia] + coul_var[ia] * phi_v[ia] * phi_V[j, ia]
                B[ia, row + ib] = K
    # the anchor's virtual observations: -σ_G² k_e u_e (and σ_G² k_e (W_G - u_e u_eᵀ) with the equilibrium)
    de = 0.0
    for m in range(N):
        d[m] = q[m] - anchor[m]
        uG[m] = wG[m] * d[m]
        de += uG[m] * d[m]
    ke = var_G * math.exp(-0.5 * de)
    for ia in range(N):
        B[ia, n * N] = -ke * uG[ia]
        if equilibrium:
            for c in range(N):
                B[ia, n * N + 1 + c] = ke * ((wG[ia] if ia == c else 0.0) - uG[ia] * uG[c])
    # Zᵀ = (L⁻¹ k*)ᵀ by forward substitution, in place, row by row of L (contiguous dot products)
    for c in range(N):
        for r in range(n_tot):
            acc = B[c, r]
            for s in range(r):
                acc -= L[r, s] * B[c, s]
            B[c, r] = acc / L[r, r]
    # k** at d = 0: Σ ∘ (1/2 a aᵀ + 1/2 e v vᵀ) + h (v∘w)ᵀ + (v∘w) hᵀ + diag(...) + σ_G² W_G (+ dissipation)
    e0 = 0.0
    for m in range(N):
        e0 += v[m] * vw[m]
    for c in range(N):
        xaa = 0.0
        xvv = 0.0
        for b in range(N):
            xaa += a[b] * a[b] * Sigma[b, c]
            xvv += v[b] * v[b] * Sigma[b, c]
        Saa[c] = xaa
        Svv[c] = xvv
    c9 = 0.0
    for m in range(N):
        c9 += v[m] * v[m] * Svv[m]
    cov = np.empty((N, N))
    for ia in range(N):
        ha = -0.5 * v[ia] * Svv[ia]
        for ib in range(N):
            hb = -0.5 * v[ib] * Svv[ib]
            K = Sigma[ia, ib] * (0.5 * a[ia] * a[ib] + 0.5 * e0 * v[ia] * v[ib]) + ha * vw[ib] + vw[ia] * hb
            if ia == ib:
                K += (0.5 * (Saa[ia] + Svv[ia] * e0) + 0.25 * c9 * wT[ia] + var_G * wG[ia]
                      + visc_var[ia] * v[ia] * v[ia] + coul_var[ia] * phi_v[ia] * phi_v[ia])
            acc = 0.0
            for r in range(n_tot):
                acc += B[ia, r] * B[ib, r]
            cov[ia, ib] = K - acc
    for ia in range(N):
        for ib in range(ia + 1, N):
            x = 0.5 * (cov[ia, ib] + cov[ib, ia])
            cov[ia, ib] = x + discrepancy[ia, ib]
            cov[ib, ia] = x + discrepancy[ib, ia]
        cov[ia, ia] = max(cov[ia, ia], 0.0) + discrepancy[ia, ia]
    return cov


# projector_law's parameter vector: these named blocks in this order (pack_projector_params); sizes in N
_LAW_BLOCKS = (("wT", 1), ("Sigma", 2), ("wG", 1), ("anchor", 1), ("ae_grad", 1), ("viscous", 1), ("kp", 2),
               ("kd", 2))
_LAW_SCALARS = ("var_G", "ae_value", "equilibrium", "epsilon", "damping", "prior_damping")
PRIOR_TWO_LINK_SIZE = 7  # [a1, a2, a3, b1, b2, d1, d2] of models.two_link.TwoLinkModel.closed_form


def pack_projector_params(N, prior, **blocks):
    """The flat float vector :func:`projector_law` reads: the blocks of ``_LAW_BLOCKS`` (each of
    ``N`` or ``N*N`` entries, row-major), the scalars of ``_LAW_SCALARS`` (flags as 0/1), then the
    two-link prior's 7 closed-form constants ``prior``. One array instead of twenty arguments: a
    numba call pays for every argument it unboxes."""
    parts = []
    for name, dims in _LAW_BLOCKS:
        x = np.asarray(blocks[name], dtype=float).reshape(-1)
        if x.size != N ** dims:
            raise ValueError(f"{name}: expected {N ** dims} entries, found {x.size}")
        parts.append(x)
    parts.append(np.array([float(blocks[name]) for name in _LAW_SCALARS]))
    prior = np.asarray(prior, dtype=float).reshape(-1)
    if prior.size != PRIOR_TWO_LINK_SIZE:
        raise ValueError(f"prior: expected the two-link's {PRIOR_TWO_LINK_SIZE} constants, found {prior.size}")
    parts.append(prior)
    return np.ascontiguousarray(np.concatenate(parts))


def bind_projector_law(data, T, params):
    """``law(x, x_d, vdot_d) -> [tau_static; e + edot]`` or None where not finite (:func:`projector_law`
    on these arrays), with ``law.with_gain(x, x_d, vdot_d, vec(K), out) -> bool``
    (:func:`projector_law_gain`): the callables a model's ``fused_projector_law`` returns."""
    N = data.shape[2]

    def law(x, x_d, vdot_d):
        out = np.empty(2 * N)
        return out if projector_law(x, x_d, vdot_d, data, T, params, out) else None

    def with_gain(x, x_d, vdot_d, gain, out):
        return projector_law_gain(x, x_d, vdot_d, gain, data, T, params, out)

    law.with_gain = with_gain
    return law


@_jit
def _projected(x, f, eps):
    """``(I - H(x^T f) x x^T / (eps + ||x||^2)) f`` with ``H(0) = 1/2`` (systems.projector.projected_compensation):
    ``f`` where ``x^T f <= 0`` (at 0 the projected part ``s x / 2`` vanishes with ``s``)."""
    s = 0.0
    xx = 0.0
    for m in range(x.shape[0]):
        s += x[m] * f[m]
        xx += x[m] * x[m]
    out = f.copy()
    if s > 0.0:
        c = s / (eps + xx)
        for m in range(x.shape[0]):
            out[m] = f[m] - c * x[m]
    elif not s <= 0.0:  # NaN: propagate (the caller reports a non-finite result)
        for m in range(x.shape[0]):
            out[m] = f[m] - 0.5 * s * x[m]
    return out


@_jit
def projector_law(x, x_d, vdot_d, data, T, params, out):
    """``out = [tau_static; e + edot]`` (2N) by :func:`_projector_law_into` (its docstring); False
    where an input or the result is not finite."""
    return _projector_law_into(x, x_d, vdot_d, data, T, params, out)


@_jit
def projector_law_gain(x, x_d, vdot_d, gain, data, T, params, out):
    """``out = tau_static - K (e + edot)`` (N) with the held gain ``K`` (``gain``: ``vec(K)``,
    row-major, N*N): the sample-and-hold variance-adaptive law (systems.projector) in one call;
    False where an input or the result is not finite (``out`` unspecified)."""
    N = data.shape[2]
    buf = np.empty(2 * N)
    if not _projector_law_into(x, x_d, vdot_d, data, T, params, buf):
        return False
    for b in range(N):
        acc = 0.0
        for c in range(N):
            acc += gain[b * N + c] * buf[N + c]
        out[b] = buf[b] - acc
        if not math.isfinite(out[b]):
            return False
    return True


@_jit
def _law_inputs_finite(x, x_d, vdot_d, N):
    """True when every entry of the law's inputs ``x``, ``x_d`` (2N,) and ``vdot_d`` (N,) is finite."""
    for m in range(2 * N):
        if not (math.isfinite(x[m]) and math.isfinite(x_d[m])):
            return False
    for m in range(N):
        if not math.isfinite(vdot_d[m]):
            return False
    return True


@_jit
def _projector_law_into(x, x_d, vdot_d, data, T, params, out):
    """The projector PD+ law without the adaptive gain and the error it multiplies, fused:
    ``out = [tau_static; e + edot]`` (2N) for the compiled L-GP with the two-link closed-form prior.

    ``tau_static = (M vdot_d + C(q, v) v_d) + (Pi(e, g(q)) g(q) - g(e)) + (Pi(edot, d(q, v)) d(q, v)
    - d(q, edot)) - K_p e - K_d edot`` (systems.projector, module docstring; the damping terms only
    with ``damping``), each model term the GP part (:func:`kinetic_shared`, :func:`gravity_rows`, the
    viscous ``D q̇``) plus the prior's closed form (models.two_link: ``M0``, ``C0(q, v) w``, ``g0``,
    ``D0 v`` with ``prior_damping``). ``data`` (5, n, N): ``Q, V, Al, W q̇_i, W α_i``; ``T`` the packed
    kinetic tensor; ``params`` from :func:`pack_projector_params`. Returns False (``out``
    unspecified) when an input or the result is not finite.
    """
    N = data.shape[2]
    if not _law_inputs_finite(x, x_d, vdot_d, N):
        return False
    o = 0
    wT = params[o:o + N]
    o += N
    Sigma = params[o:o + N * N].reshape((N, N))
    o += N * N
    wG = params[o:o + N]
    o += N
    anchor = params[o:o + N]
    o += N
    ae_grad = params[o:o + N]
    o += N
    viscous = params[o:o + N]
    o += N
    kp = params[o:o + N * N].reshape((N, N))
    o += N * N
    kd = params[o:o + N * N].reshape((N, N))
    o += N * N
    var_G, ae_value, equilibrium = params[o], params[o + 1], params[o + 2] > 0.5
    eps, damping, prior_damping = params[o + 3], params[o + 4] > 0.5, params[o + 5] > 0.5
    pr = params[o + 6:o + 6 + PRIOR_TWO_LINK_SIZE]
    q = x[:N]
    v = x[N:]
    v_d = x_d[N:]
    e = q - x_d[:N]
    de = v - v_d
    P = N * (N + 1) // 2
    iu0 = np.empty(P, dtype=np.intp)
    iu1 = np.empty(P, dtype=np.intp)
    p = 0
    for b in range(N):
        for c in range(b, N):
            iu0[p] = b
            iu1[p] = c
            p += 1
    M, Cw = kinetic_shared(q, v, v_d, data[0], data[1], data[2], data[3], data[4], wT, Sigma, T, iu0, iu1)
    Qs = np.empty((2, N))
    Qs[0] = q
    Qs[1] = e
    g2 = gravity_rows(Qs, data[0], data[2], wG, var_G, anchor, ae_value, ae_grad, equilibrium)
    g = g2[0].copy()
    g_e = g2[1].copy()
    d = viscous * v
    d_e = viscous * de
    # the two-link prior (models.two_link): M0, C0(q, v) v_d, g0(q), g0(e), D0 v, D0 edot
    a1, a2, a3, b1, b2 = pr[0], pr[1], pr[2], pr[3], pr[4]
    c2 = math.cos(q[1])
    h = -a2 * math.sin(q[1])
    M[0, 0] += a1 + 2.0 * a2 * c2
    M[0, 1] += a3 + a2 * c2
    M[1, 0] += a3 + a2 * c2
    M[1, 1] += a3
    Cw[0] += h * (v[1] * v_d[0] + v[0] * v_d[1] + v[1] * v_d[1])
    Cw[1] += -h * v[0] * v_d[0]
    s12 = b2 * math.sin(q[0] + q[1])
    g[0] += b1 * math.sin(q[0]) + s12
    g[1] += s12
    s12 = b2 * math.sin(e[0] + e[1])
    g_e[0] += b1 * math.sin(e[0]) + s12
    g_e[1] += s12
    if prior_damping:
        d[0] += pr[5] * v[0]
        d[1] += pr[6] * v[1]
        d_e[0] += pr[5] * de[0]
        d_e[1] += pr[6] * de[1]
    # the law, summed in systems.projector's order
    gp = _projected(e, g, eps)
    dp = _projected(de, d, eps)
    for b in range(N):
        ff = 0.0
        pd_p = 0.0
        pd_d = 0.0
        for c in range(N):
            ff += M[b, c] * vdot_d[c]
            pd_p += kp[b, c] * e[c]
            pd_d += kd[b, c] * de[c]
        tau = (ff + Cw[b]) + (gp[b] - g_e[b])
        if damping:
            tau = tau + (dp[b] - d_e[b])
        tau = tau + (-pd_p - pd_d)
        if not math.isfinite(tau):
            return False
        out[b] = tau
        out[N + b] = e[b] + de[b]
    return True


@_jit
def adaptive_gain(x, x_d, vdot_d, Q, V, A, wT, Sigma, wG, var_G, visc_var, coul_var, phi_V, anchor, equilibrium, L,
                  discrepancy, k1, k2, k3, out):
    """The variance-adaptive gain ``K(Sigma) = K_1 - K_1 (K_3 (K_2 + Sigma) K_3 + K_1)^-1 K_1``
    (systems.projector.VarianceAdaptiveGain.gain) at ``Sigma`` = :func:`torque_covariance` at
    ``(q, v, vdot_d)``, written to ``out`` (``vec(K)``, row-major) in one call, for a model without
    Coulomb friction (``phi_v = 0``). False (``out`` unspecified) where an input (``x``, ``x_d``,
    ``vdot_d``: all the law's inputs, as the policy checks them) or ``K`` is not finite."""
    N = Q.shape[1]
    if not _law_inputs_finite(x, x_d, vdot_d, N):
        return False
    q = x[:N].copy()
    v = x[N:].copy()
    cov = torque_covariance(q, v, vdot_d, Q, V, A, wT, Sigma, wG, var_G, visc_var, coul_var, np.zeros(N), phi_V,
                            anchor, equilibrium, L, discrepancy)
    # a = K_3 (K_2 + Sigma) K_3 + K_1, then K = K_1 - K_1 a^-1 K_1 (loops: numba's BLAS/LAPACK bindings
    # would triple this kernel's compile time for 2x2 products)
    S = k2 + cov
    a = k1.copy()
    for b in range(N):
        for c in range(N):
            acc = 0.0
            for i in range(N):
                for j in range(N):
                    acc += k3[b, i] * S[i, j] * k3[j, c]
            a[b, c] += acc
    X = _solve_small(a, k1)
    for b in range(N):
        for c in range(N):
            acc = 0.0
            for i in range(N):
                acc += k1[b, i] * X[i, c]
            K = k1[b, c] - acc
            if not math.isfinite(K):
                return False
            out[b * N + c] = K
    return True


@_jit
def _solve_small(A, B):
    """``A^-1 B`` for a small square ``A`` by Gaussian elimination with partial pivoting (LAPACK
    ``gesv``'s method); a singular ``A`` gives inf/NaN, which the caller reports."""
    N = A.shape[0]
    M = A.copy()
    X = B.copy()
    for k in range(N):
        p = k
        for r in range(k + 1, N):
            if abs(M[r, k]) > abs(M[p, k]):
                p = r
        if p != k:
            for c in range(N):
                M[k, c], M[p, c] = M[p, c], M[k, c]
            for c in range(X.shape[1]):
                X[k, c], X[p, c] = X[p, c], X[k, c]
        for r in range(k + 1, N):
            f = M[r, k] / M[k, k]
            for c in range(k, N):
                M[r, c] -= f * M[k, c]
            for c in range(X.shape[1]):
                X[r, c] -= f * X[k, c]
    for k in range(N - 1, -1, -1):
        for c in range(X.shape[1]):
            acc = X[k, c]
            for j in range(k + 1, N):
                acc -= M[k, j] * X[j, c]
            X[k, c] = acc / M[k, k]
    return X


def warm_up(per_entry=False, covariance=True):
    """Compile (or load from numba's cache) the kernels a model uses once, on tiny inputs of the hot
    path's types, so that no compilation falls inside a timed simulation: the kinetic kernel of the
    shared or the ``per_entry`` form, the gravity, and with ``covariance`` the torque covariance."""
    if numba is None:
        return
    N, n = 2, 1
    x = np.zeros(N)
    Q = np.zeros((n, N))
    S = np.eye(N)
    if per_entry and "kinetic_per_entry" not in _warm:
        E = np.zeros((n, N, N))
        kinetic_per_entry(x, x, x, Q, Q, Q, np.ones((N, N, N)), S, E, E, E)
        _warm.add("kinetic_per_entry")
    if not per_entry and "kinetic_shared" not in _warm:
        iu = np.triu_indices(N)
        kinetic_shared(x, x, x, Q, Q, Q, Q, Q, x, S, np.zeros((3, n, iu[0].size)), iu[0], iu[1])
        _warm.add("kinetic_shared")
    if "gravity_rows" not in _warm:
        gravity_rows(np.zeros((2, N)), Q, Q, x + 1.0, 1.0, x, 0.0, x, True)
        _warm.add("gravity_rows")
    if not per_entry and "projector_gp" not in _warm:
        iu = np.triu_indices(N)
        projector_gp(np.zeros((5, N)), Q, Q, Q, Q, Q, x, S, np.zeros((3, n, iu[0].size)), iu[0], iu[1], x + 1.0,
                     1.0, x, 0.0, x, True, x)
        _warm.add("projector_gp")
    if not per_entry and "projector_law" not in _warm:
        z, p = np.zeros(2 * N), np.zeros(6 * N + 3 * N * N + len(_LAW_SCALARS) + PRIOR_TWO_LINK_SIZE)
        data, T = np.zeros((5, n, N)), np.zeros((3, n, N * (N + 1) // 2))
        projector_law(z, z, x, data, T, p, np.empty(2 * N))
        held = np.zeros(N * N)
        projector_law_gain(z, z, x, held, data, T, p, np.empty(N))
        held.setflags(write=False)  # a Context's discrete state, read in place, is a read-only view
        projector_law_gain(z, z, x, held, data, T, p, np.empty(N))
        _warm.add("projector_law")
    if covariance and "torque_covariance" not in _warm:
        torque_covariance(x, x, x, Q, Q, Q, x, S, x, 1.0, x, x, x, Q, x, False, np.eye(n * N + 1), S)
        _warm.add("torque_covariance")
    if covariance and not per_entry and "adaptive_gain" not in _warm:
        z = np.zeros(2 * N)
        adaptive_gain(z, z, x, Q, Q, Q, x, S, x, 1.0, x, x, Q, x, False, np.eye(n * N + 1), S, S, S, S, np.empty(N * N))
        _warm.add("adaptive_gain")


_warm = set()  # the kernels warm_up has run in this process
