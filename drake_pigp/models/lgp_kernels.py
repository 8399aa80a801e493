"""Matrix-valued torque kernels of the Lagrangian GP: closed form and the autodiff reference.

Seed 001 ("L-GP Modeling Framework", "Differential Equation Embedding") and Evangelisti & Hirche
(2022, 2024). The Lagrangian ``L = T - V`` is a GP with kernel ``k_L = k_T + k_V``:

* kinetic:   ``k_T(x, x') = 1/4 Σ_ij q̇_i q̇_j q̇'_i q̇'_j Θ_ij(q, q')``, ``Θ = k_SE(q, q') Σ_T``,
  ``Σ_T = (L∘L)(L∘L)ᵀ`` (PSD with non-negative entries), ARD squared exponential
  ``k_SE(q, q') = exp(-1/2 Σ_k w_k (q_k - q'_k)²)`` with ``w = 1/ℓ²``;
* potential: ``k_V(q, q') = σ_G² exp(-1/2 Σ_k w_Gk (q_k - q'_k)²)``.

**Reading of the symmetric mass matrix.** ``k_T`` is exactly the covariance of
``T = 1/2 q̇ᵀ M q̇`` when ``M`` is the *symmetric* matrix GP with
``Cov(M_bc(q), M_b'c'(q')) = 1/2 Σ_bc (δ_bb' δ_cc' + δ_bc' δ_cb') k_SE(q, q')``, i.e. independent GPs
on the upper-triangular entries, ``M_cb ≡ M_bc``, with variances ``Σ_bb`` on the diagonal and
``Σ_bc / 2`` off it (that is what the seed's kernel implies: only the symmetric part of ``M``
enters ``T``).

The torque is the Lagrange operator ``𝓛_q = (∂/∂q̇ᵀ q̈ + ∂/∂qᵀ q̇) ∂/∂q̇ - ∂/∂q`` applied to ``L``
(seed: ``k_τ = 𝓛_q 𝓛_q'ᵀ k_L``). For the kinetic part, in terms of the entries of ``M``::

    τ_a = Σ_bc X^(a)_bc M_bc,   X^(a) = sym(e_a q̈ᵀ) + sym(e_a q̇ᵀ)(q̇·∂_q) - 1/2 q̇ q̇ᵀ ∂_a

so ``Cov(τ_a, τ'_a') = Σ_bc Σ_bc X^(a)_bc X'^(a')_bc k_SE`` (the ``∂`` of ``X`` acting on ``q``, of
``X'`` on ``q'``). With ``u = W (q - q')``, ``∂_m k = -u_m k``, ``∂'_m k = u_m k``,
``∂_m ∂'_n k = (W_mn - u_m u_n) k`` and the inner products
``⟨sym(e_a xᵀ), sym(e_a' yᵀ)⟩_Σ = 1/2 δ_aa' (Σ(x∘y))_a + 1/2 Σ_aa' x_a' y_a``,
``⟨sym(e_a xᵀ), y yᵀ⟩_Σ = y_a (Σ(x∘y))_a``, every ``N×N`` block is a diagonal plus a few rank-one
terms, some weighted elementwise by ``Σ`` (:func:`kinetic_torque_gram`). All pairs are evaluated at
once as dense elementwise products and small batched matmuls over ``(n1, n2)`` — no per-pair
autodiff. The potential part is the SE Hessian ``σ_G² (W_G - u u ᵀ) k_G``. The optional elastic
energy ``U = 1/2 qᵀ S(q) q`` (seed: ``k_U = 1/4 (q∘q')ᵀ Θ_U (q∘q')``) has the same structure with
``q`` in place of ``q̇`` (:func:`elastic_torque_gram`).

**The seed's per-entry form** (slide "L-GP Modeling Framework": ``Θ_k ≡ R_kᵀ R_k`` a
"Cholesky decomposed matrix kernel", and "for stiffness and inertia matrices
``h_knm(q) ~ GP(η_knm(q), θ_knm(q, q'))``"). The slide leaves open whether the SE kernels sit in
the entries of ``R_k`` or of ``H_k``; we take the reading of Evangelisti & Hirche (2022) in which
every entry ``h_knm`` of the energy's matrix ``H_k`` (``M`` for ``k = 1``, ``S`` for ``k = 0``) is
its own GP with its own SE hyperparameters, and the Cholesky factor fixes their scales:
``Θ_k(q, q') = Σ_k ∘ [k_SE(q, q'; ℓ_k,nm)]_nm``, ``Σ_k = R_kᵀ R_k``, ``R_k = (L∘L)ᵀ`` (so
``Θ_k(q, q) = Σ_k`` is PSD with non-negative entries and each ``θ_knm = Σ_k,nm k_SE(ℓ_k,nm)`` is a
valid kernel). Its energy covariance is still ``κ_k = 1/4 (q^(k)∘q'^(k))ᵀ Θ_k (q^(k)∘q'^(k))``
(the independent-entries reading above, with the entry's own ``k_SE`` in place of the shared
one), and the torque covariance is the same nine products of ``X^(a)`` and ``X'^(a')``, now with
the kernel and its derivatives *inside* the sum over entries: ``u^bc = W_bc (q - q')`` per entry,
so the Σ-weighted sums become sums over ``P = Σ ∘ [k_bc]`` per pair and the ``∂``-terms
contractions ``Σ_c G_ac W_ac,a'`` (:func:`_per_entry_blocks`, derivation in its docstring).
With all ``ℓ_nm`` equal it is the shared form above exactly (tested). Per pair it costs ``O(N³)``
instead of ``O(N²)``; it is assembled one row of samples at a time with the pairs on the last
axis, and a Gram of a sample set with itself computes only half of its blocks
(:func:`per_entry_quadratic_gram`).

:func:`autodiff_torque_gram` is the generic reference: ``𝓛_q 𝓛_q'ᵀ k_L`` from the scalar
``k_L`` by JAX (a JVP of the gradient, i.e. Hessian-vector products, never a full Hessian),
``lax.map`` over chunks of pairs. The tests check closed form = autodiff to 1e-10.

Dissipation kernels (seed "L-GP: Dissipative Extension"), added to the torque kernel:

* ``"viscous"``: ``τ_f = D_v q̇``, ``D_v = diag(d)``, ``d ~ N(d_0, diag(s_v))`` → ``δ_aa' s_v,a q̇_a q̇'_a``;
* ``"viscous_coulomb"``: plus ``D_c φ(q̇)`` → ``+ δ_aa' s_c,a φ(q̇_a) φ(q̇'_a)``, with
  ``φ = sign``, or ``φ(q̇) = tanh(q̇ / ε)`` with a fixed ``coulomb_width`` ε (the smooth Coulomb
  law of drive-friction models, :meth:`.ViscousCoulombDissipation.coulomb_feature`);
* ``"rayleigh"``: ``R = 1/2 q̇ᵀ D(q) q̇``, ``τ_f = ∂R/∂q̇ = D(q) q̇``, ``D`` a symmetric matrix GP like ``M``
  (``Σ_D``, ``w_D``) → ``(1/2 δ_aa' (Σ_D(q̇∘q̇'))_a + 1/2 Σ_D,aa' q̇_a' q̇'_a) k_D(q, q')``;
* ``"black_box"``: ``(B) ∘ (q̇ q̇'ᵀ) k_SE(q̇, q̇'; w_F)``, ``B = L Lᵀ``, so ``τ_f(q̇ = 0) = 0``.

Every function takes the hyperparameters as the :class:`.LagrangianGPHyperparameters` tree (or one
of its children). :func:`se` is this module's own SE, not :class:`drake_pigp.gp.SquaredExponential`:
every closed form here needs the kernel value *and* the scaled differences ``u = W (q - q')`` of
the same pairs, which it returns from one pass.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

__all__ = [
    "DISSIPATIONS",
    "se",
    "kinetic_torque_gram",
    "potential_torque_gram",
    "elastic_torque_gram",
    "per_entry_quadratic_gram",
    "elastic_gram",
    "dissipation_torque_gram",
    "torque_gram",
    "anchor_cross",
    "anchor_gram",
    "energy_kernel",
    "autodiff_torque_gram",
]

DISSIPATIONS = (None, "viscous", "viscous_coulomb", "rayleigh", "black_box")


def se(q1, q2, w):
    """``k(q1_i, q2_j) = exp(-1/2 Σ_k w_k (q1_ik - q2_jk)²)`` (n1, n2) and ``u = w∘(q1_i - q2_j)`` (n1, n2, N)."""
    d = q1[:, None, :] - q2[None, :, :]
    u = d * w
    k = jnp.exp(-0.5 * jnp.sum(d * u, axis=-1))
    return k, u


def _sigma_prod(S, x, y):
    """``(Σ (x_i ∘ y_j))_a = Σ_c (x_ic Σ_ac) y_jc`` for all pairs: (n1, n2, N), one BLAS matmul."""
    n1, N = x.shape
    xs = (x[:, None, :] * S[None, :, :]).reshape(n1 * N, N)  # [i a, c] = x_ic Σ_ac
    return jnp.transpose((xs @ y.T).reshape(n1, N, -1), (0, 2, 1))


def kinetic_torque_gram(Sigma, w, q1, v1, a1, q2, v2, a2):
    """Closed-form ``Cov(τ_T,a(x1_i), τ_T,b(x2_j))`` as (n1, N, n2, N) ``[i, a, j, b]``, ``τ_T`` the kinetic torque.

    Sum of the nine terms of ``⟨X^(a), X'^(a')⟩_Σ`` (module docstring), grouped as
    ``k [diag + Σ ∘ (Σ_r y_r x_rᵀ) + Σ_r l_r r_rᵀ]`` per pair.
    """
    k, u = se(q1, q2, w)
    s1 = jnp.einsum("ik,ijk->ij", v1, u)  # q̇ · u
    s2 = jnp.einsum("jk,ijk->ij", v2, u)  # q̇' · u
    vWv = (v1 * w) @ v2.T  # q̇ᵀ W q̇'
    Saa = _sigma_prod(Sigma, a1, a2)
    Sav = _sigma_prod(Sigma, a1, v2)
    Sva = _sigma_prod(Sigma, v1, a2)
    Svv = _sigma_prod(Sigma, v1, v2)
    c9 = jnp.einsum("ik,jk,ijk->ij", v1, v2, Svv)  # (q̇∘q̇')ᵀ Σ (q̇∘q̇')
    e5 = vWv - s1 * s2  # D D' k / k
    # diagonal: 1/2 δ [Σ(a∘a') + Σ(a∘v') s2 - Σ(v∘a') s1 + Σ(v∘v') e5] + 1/4 c9 w
    diag = 0.5 * (Saa + Sav * s2[..., None] - Sva * s1[..., None] + Svv * e5[..., None]) \
        + 0.25 * c9[..., None] * w
    V1 = jnp.broadcast_to(v1[:, None, :], u.shape)
    A1 = jnp.broadcast_to(a1[:, None, :], u.shape)
    V2 = jnp.broadcast_to(v2[None, :, :], u.shape)
    A2 = jnp.broadcast_to(a2[None, :, :], u.shape)
    # Σ-weighted rank-two part: 1/2 Σ_aa' [y_a x_a'] with x ∈ {a, v} (pair i), y from pair j
    y_a = 0.5 * (A2 + V2 * s2[..., None])
    y_v = 0.5 * (-A2 * s1[..., None] + V2 * e5[..., None])
    # plain rank-one terms (T3 + T6, T7, T8, T9)
    hA = -0.5 * V2 * Svv  # -1/2 q̇'_a (Σ(q̇∘q̇'))_a
    l1 = -0.5 * V2 * Sav - s1[..., None] * hA
    r1 = u
    l2 = hA
    r2 = V1 * w
    l3 = u
    r3 = 0.5 * V1 * Sva
    l4 = V2 * w - u * s2[..., None]
    r4 = -0.5 * V1 * Svv
    l5 = -0.25 * c9[..., None] * u
    r5 = u
    # assemble straight into the (n1, N, n2, N) block layout of the Gram: [i, a, j, b]
    L = lambda x: jnp.transpose(x, (0, 2, 1))[:, :, :, None]  # noqa: E731  (i, a, j, 1)
    R = lambda x: x[:, None, :, :]  # noqa: E731  (i, 1, j, b)
    N = q1.shape[1]
    K = Sigma[None, :, None, :] * (L(y_a) * R(A1) + L(y_v) * R(V1))
    for l, r in ((l1, r1), (l2, r2), (l3, r3), (l4, r4), (l5, r5)):
        K = K + L(l) * R(r)
    K = K + L(diag) * jnp.eye(N)[None, :, None, :]
    return k[:, None, :, None] * K


def per_entry_quadratic_gram(Sigma, W, q1, a1, v1, c1, q2, a2, v2, c2, c_sign=1.0, *, layout="pair"):
    """Torque covariance of a quadratic-form energy whose matrix has per-entry SE kernels:
    ``layout="pair"`` (n1, n2, N, N) ``[i, j, a, b]`` or ``"block"`` (n1, N, n2, N) ``[i, a, j, b]``.

    The blocks are :func:`_per_entry_blocks`, one row ``i`` of side 1 against many samples of side
    2 per step of a ``lax.map`` (long, unit-stride vectors over the samples; the temporaries are
    ``N²`` times one row of the Gram). ``v1 = v2 = None`` drops the velocity terms (the elastic
    energy, :func:`elastic_gram`).

    **The Gram of a sample set with itself** (the same arrays passed for both sides, as
    :func:`torque_gram` does for ``K(X, X)``) is symmetric, ``K[i, a, j, b] = K[j, b, i, a]``, so
    only half of its blocks are computed: row ``i`` against the columns ``j = (i + t) mod n``,
    ``0 ≤ t ≤ ⌊n/2⌋`` (every unordered pair once, a circulant split with equal work per row), and
    the rest is the transposed blocks, gathered once into the requested layout.
    """
    if layout not in ("pair", "block"):
        raise ValueError(f"layout: expected 'pair' or 'block', found {layout!r}")
    n1, N = q1.shape
    n2 = q2.shape[0]
    side1 = (q1, a1, v1, c1)
    side2 = (q2, a2, v2, c2)
    T = lambda x: None if x is None else x.T  # noqa: E731  (N, n): one sample per column

    def blocks(x1, X2):  # row x1 (vectors (N,)) against the columns of X2 ((N, n_p) each): (n_p, N, N) [j, a, b]
        x1 = tuple(None if x is None else x[:, None] for x in x1)
        K = _per_entry_blocks(Sigma, W, x1[0] - X2[0], *x1[1:], *X2[1:], c_sign)
        return jnp.transpose(K, (2, 0, 1))

    if all(x is y for x, y in zip(side1, side2)) and n1 > 1:
        h = n1 // 2 + 1
        twice = tuple(None if x is None else jnp.concatenate([x.T, x.T], axis=1) for x in side1)  # (N, 2n)

        def row(i):  # K[i, (i + t) mod n] for t < h
            x1 = tuple(None if x is None else x[i] for x in side1)
            X2 = tuple(None if x is None else jax.lax.dynamic_slice_in_dim(x, i, h, axis=1) for x in twice)
            return blocks(x1, X2)

        half = jax.lax.map(row, jnp.arange(n1))  # (n, h, N, N) [i, t, a, b]
        i = jax.lax.broadcasted_iota(jnp.int32, (n1, n1), 0)
        j = jax.lax.broadcasted_iota(jnp.int32, (n1, n1), 1)
        upper = (j - i) % n1 < h  # K[i, j] was computed as row i, else as row j (transposed)
        K = half[jnp.where(upper, i, j), jnp.where(upper, (j - i) % n1, (i - j) % n1)]
        K = jnp.where(upper[:, :, None, None], K, jnp.swapaxes(K, -1, -2))
    else:
        X2 = tuple(T(x) for x in side2)
        K = jax.lax.map(lambda x1: blocks(x1, X2), side1)  # (n1, n2, N, N)
    return K if layout == "pair" else jnp.transpose(K, (0, 2, 1, 3))


def _per_entry_blocks(Sigma, W, d, a1, v1, c1, a2, v2, c2, c_sign=1.0):
    """Torque covariance blocks of a quadratic-form energy with per-entry SE kernels, (N, N, n_p) ``[a, a', p]``.

    The vectors are (N, n_p) (or (N, 1), broadcast) with one pair ``p`` of samples per column:
    ``d = q - q'`` and ``a, v, c`` of side 1, ``a', v', c'`` of side 2 (``v = v' = None``: no
    velocity terms). Keeping the pairs on the last axis gives every elementwise product long
    unit-stride loops; the contractions over ``m`` are matrix products with the pairs as columns.

    The energy's matrix ``H`` (``M`` or ``S``) has independent entries ``H_bc`` with kernels
    ``θ_bc = Σ_bc k_bc``, ``k_bc = exp(-1/2 Σ_m W_bc,m d_m²)`` (seed 001,
    ``h_knm ~ GP(η_knm, θ_knm)``; module docstring). The torque is ``τ_a = Σ_bc X^(a)_bc H_bc`` with
    ``X^(a) = sym(e_a aᵀ) + sym(e_a vᵀ)(v·∂_q) - 1/2 σ c cᵀ ∂_a`` (kinetic: ``a = q̈``,
    ``c = v = q̇``, ``σ = 1``; elastic: ``a = c = q``, ``v = 0``, ``σ = -1``), so
    ``Cov(τ_a, τ'_a') = Σ_bc P_bc [X^(a) X'^(a') k]_bc / k_bc`` with ``P = Σ ∘ [k_bc]`` per pair.
    With ``u^bc = W_bc ∘ d``, ``s = v·u^bc``, ``s' = v'·u^bc``, ``e = vᵀW_bc v' - s s'`` and
    ``∂_m k = -u_m k``, ``∂'_n k = u_n k``, ``∂_m ∂'_n k = (W_m δ_mn - u_m u_n) k`` the nine products
    of ``X`` and ``X'`` are (``G ∘ W`` below is ``Σ_c G_ac W_ac,a'``)::

        T1-T4  1/2 δ_aa' Σ_c P_ac (a_c a'_c + s'_ac a_c v'_c - s_ac v_c a'_c + e_ac v_c v'_c)
               + 1/2 P_aa' (a_a' a'_a + s'_aa' a_a' v'_a - s_aa' v_a' a'_a + e_aa' v_a' v'_a)
        T5     -σ/2 c'_a d_a' [(P ∘ a c') ∘ W]_aa'
        T6     -σ/2 c'_a ([(P ∘ v c') ∘ W]_aa' v_a' - [(P ∘ v c' ∘ s) ∘ W]_aa' d_a')
        T7     +σ/2 c_a' d_a [(P ∘ c a') ∘ W]_a'a
        T8     -σ/2 c_a' ([(P ∘ c v') ∘ W]_a'a v'_a - [(P ∘ c v' ∘ s') ∘ W]_a'a d_a)
        T9     1/4 (δ_aa' Σ_bc γ_bc W_bc,a - d_a d_a' Σ_bc γ_bc W_bc,a W_bc,a'),  γ_bc = P_bc c_b c_c c'_b c'_c

    (``x ∘ y'`` of vectors means the matrix ``[x_c y'_c]`` broadcast over the row ``a``). They are
    grouped as ``Q₁ = P ∘ (a - s ∘ v)``, ``Q₂ = P ∘ (s' ∘ a + e ∘ v)`` (rows ``c``) for T1-T4 and
    T5-T6, and ``T9`` runs over the ``N(N+1)/2`` distinct entries (``γ`` and ``W`` are symmetric in
    ``b, c``). With all ``W_bc = W`` this is :func:`kinetic_torque_gram` /
    :func:`elastic_torque_gram` (tested). Every pair costs ``O(N³)``.
    """
    N, n_p = d.shape[0], d.shape[-1]
    Wf = W.reshape(N * N, N)  # [(b, c), m]

    def weighted(x):  # Σ_m W_bc,m x_m for every pair: (N, N, n_p), one matrix product
        return (Wf @ jnp.broadcast_to(x, (N, n_p))).reshape(N, N, n_p)

    C = lambda x: x[None]  # noqa: E731  a vector indexed by c (or a'), the middle axis
    A = lambda x: x[:, None]  # noqa: E731  a vector indexed by a, the first axis
    k = jnp.exp(-0.5 * weighted(d * d))
    P = Sigma[:, :, None] * k
    if v1 is None:  # no velocity terms: s = s' = e = 0
        Q1, Q2 = P * C(a1), None
        diag = 0.5 * jnp.sum(Q1 * C(a2), axis=1)
        K = 0.5 * Q1 * A(a2)
    else:
        s = weighted(v1 * d)
        sp = weighted(v2 * d)
        e = weighted(v1 * v2) - s * sp
        Q1 = P * (C(a1) - s * C(v1))
        Q2 = P * (sp * C(a1) + e * C(v1))
        diag = 0.5 * jnp.sum(Q1 * C(a2) + Q2 * C(v2), axis=1)
        K = 0.5 * (Q1 * A(a2) + Q2 * A(v2))
    K = K + jnp.eye(N)[:, :, None] * diag[:, None]
    # T5-T8: Σ_c W[a, c, a'] G[a, c] (and the transposed pattern), unrolled over c (fused loops)
    Wx = W[:, :, :, None]  # [a, c, a']
    Wt = jnp.transpose(W, (2, 1, 0))[:, :, :, None]  # [a, c, a'] = W[a', c, a]
    by_row = lambda G: sum(Wx[:, c] * G[:, c][:, None] for c in range(N))  # noqa: E731  Σ_c W_ac,a' G_ac
    by_col = lambda G: sum(Wt[:, c] * G[:, c][None] for c in range(N))  # noqa: E731  Σ_c W_a'c,a G_a'c
    T56 = by_row(Q1 * C(c2)) * C(d)
    T78 = by_col(P * C(c1 * a2) + (0 if v2 is None else P * sp * C(c1 * v2))) * A(d)
    if v1 is not None:
        T56 = T56 + by_row(P * C(v1 * c2)) * C(v1)
        T78 = T78 - by_col(P * C(c1 * v2)) * A(v2)
    K = K + (0.5 * c_sign) * (C(c1) * T78 - A(c2) * T56)
    # T9 over the distinct entries b ≥ c (weight 2 off the diagonal)
    rows, cols = np.tril_indices(N)
    twice = np.where(rows == cols, 1.0, 2.0)[:, None]
    Wu = W[rows, cols]  # (N(N+1)/2, N)
    WWu = (Wu[:, :, None] * Wu[:, None, :]).reshape(-1, N * N)
    z = c1 * c2
    gamma = P.reshape(N * N, n_p)[rows * N + cols] * (z[rows] * z[cols] * twice)
    g = jnp.concatenate([Wu, WWu], axis=1).T @ gamma  # [Σ γ W_·,a ; Σ γ W_·,a W_·,a']
    return K + 0.25 * (jnp.eye(N)[:, :, None] * g[:N][:, None] - A(d) * C(d) * g[N:].reshape(N, N, n_p))


def potential_torque_gram(var, w, q1, q2):
    """``Cov(∂_a G(q1_i), ∂_b G(q2_j)) = σ² (W - u uᵀ) k`` as (n1, N, n2, N) ``[i, a, j, b]``."""
    k, u = se(q1, q2, w)
    uT = jnp.transpose(u, (0, 2, 1))
    return var * k[:, None, :, None] * (jnp.diag(w)[None, :, None, :] - uT[:, :, :, None] * u[:, None, :, :])


def elastic_torque_gram(Sigma, w, q1, q2):
    """Elastic part ``U = 1/2 qᵀ S(q) q`` (``S`` a symmetric matrix GP like ``M``): (n1, n2, N, N).

    ``τ_U,a = ∂_a U = ⟨X^(a), S⟩``, ``X^(a) = sym(e_a qᵀ) + 1/2 q qᵀ ∂_a``, so with ``c = (q∘q')ᵀΣ(q∘q')``::

        Cov = k [1/2 δ_aa' (Σ(q∘q'))_a + 1/2 Σ_aa' q_a' q'_a + 1/2 q'_a (Σ(q∘q'))_a u_a'
                 - 1/2 u_a q_a' (Σ(q∘q'))_a' + 1/4 c (W_aa' - u_a u_a')]
    """
    k, u = se(q1, q2, w)
    Sqq = _sigma_prod(Sigma, q1, q2)
    c = jnp.einsum("ik,jk,ijk->ij", q1, q2, Sqq)
    Q1 = jnp.broadcast_to(q1[:, None, :], u.shape)
    Q2 = jnp.broadcast_to(q2[None, :, :], u.shape)
    N = q1.shape[1]
    K = (0.5 * Sqq + 0.25 * c[..., None] * w)[..., :, None] * jnp.eye(N) \
        + 0.5 * Sigma * (Q2[..., :, None] * Q1[..., None, :]) \
        + 0.5 * (Q2 * Sqq)[..., :, None] * u[..., None, :] \
        - 0.5 * u[..., :, None] * (Q1 * Sqq)[..., None, :] \
        - 0.25 * c[..., None, None] * u[..., :, None] * u[..., None, :]
    return k[..., None, None] * K


def elastic_gram(elastic, q1, q2):
    """Elastic part of the torque kernel (n1, n2, N, N) for an :class:`.ElasticEnergyKernel`, shared
    (:func:`elastic_torque_gram`) or per-entry (:func:`per_entry_quadratic_gram` with ``a = c = q``,
    no velocity terms, ``σ = -1``)."""
    if not elastic.per_entry:
        return elastic_torque_gram(elastic.sigma, elastic.weights, q1, q2)
    return per_entry_quadratic_gram(elastic.sigma, elastic.weights, q1, q1, None, q1, q2, q2, None, q2, c_sign=-1.0)


def dissipation_torque_gram(dissipation, q1, v1, q2, v2):
    """Dissipation part of the torque kernel (n1, n2, N, N) for a dissipation model of
    :mod:`.lgp_hyperparameters` (zeros for ``None``)."""
    n1, N = v1.shape
    n2 = v2.shape[0]
    eye = jnp.eye(N)
    kind = None if dissipation is None else dissipation.kind
    if kind is None:
        return jnp.zeros((n1, n2, N, N))
    if kind == "viscous":
        diag = dissipation.variance * v1[:, None, :] * v2[None, :, :]
        return diag[..., :, None] * eye
    if kind == "viscous_coulomb":
        phi = dissipation.coulomb_feature
        diag = dissipation.viscous_variance * v1[:, None, :] * v2[None, :, :]
        diag = diag + dissipation.coulomb_variance * phi(v1)[:, None, :] * phi(v2)[None, :, :]
        return diag[..., :, None] * eye
    if kind == "rayleigh":
        S = dissipation.sigma
        k, _ = se(q1, q2, dissipation.weights)
        Svv = _sigma_prod(S, v1, v2)
        K = 0.5 * Svv[..., :, None] * eye + 0.5 * S * (v2[None, :, :, None] * v1[:, None, None, :])
        return k[..., None, None] * K
    if kind == "black_box":
        k, _ = se(v1, v2, dissipation.weights)
        return k[..., None, None] * dissipation.sigma * (v1[:, None, :, None] * v2[None, :, None, :])
    raise ValueError(f"dissipation: expected one of {DISSIPATIONS}, found {kind!r}")


def torque_gram(hyperparameters, X1, X2):
    """Full torque kernel ``k_τ(X1, X2)`` as an (n1 N, n2 N) matrix (sample-major, joint-minor).

    ``X = (q, v, vdot)``, each (n, N); ``hyperparameters`` a :class:`.LagrangianGPHyperparameters`.
    """
    hp = hyperparameters
    q1, v1, a1 = X1
    q2, v2, a2 = X2
    K = potential_torque_gram(hp.potential.variance, hp.potential.weights, q1, q2)
    extra = None  # the rarer parts are written pair-major (n1, n2, N, N) and transposed once
    if hp.kinetic.per_entry:
        K = K + per_entry_quadratic_gram(hp.kinetic.sigma, hp.kinetic.weights, q1, a1, v1, v1, q2, a2, v2, v2,
                                         layout="block")
    else:
        K = K + kinetic_torque_gram(hp.kinetic.sigma, hp.kinetic.weights, q1, v1, a1, q2, v2, a2)
    if hp.elastic is not None:
        f = elastic_gram(hp.elastic, q1, q2)
        extra = f if extra is None else extra + f
    if hp.dissipation is not None:
        f = dissipation_torque_gram(hp.dissipation, q1, v1, q2, v2)
        extra = f if extra is None else extra + f
    if extra is not None:
        K = K + jnp.transpose(extra, (0, 2, 1, 3))
    n1, N, n2, _ = K.shape
    return K.reshape(n1 * N, n2 * N)


def anchor_cross(potential, q1, anchor, with_gradient):
    """``Cov(τ(x1_i), [G(q_e), ∇G(q_e)])`` (n1 N, 1 + N) — only the potential part correlates.

    ``Cov(∂_a G(q), G(q_e)) = -σ² u_a k``, ``Cov(∂_a G(q), ∂_b G(q_e)) = σ² (W_ab - u_a u_b) k``,
    ``u = W (q - q_e)``; ``potential`` a :class:`.PotentialEnergyKernel`.
    """
    var, w = potential.variance, potential.weights
    k, u = se(q1, anchor[None, :], w)
    k, u = k[:, 0], u[:, 0]
    n1, N = q1.shape
    col0 = (-var * k[:, None] * u).reshape(n1 * N, 1)
    if not with_gradient:
        return col0
    grad = var * k[:, None, None] * (jnp.diag(w) - u[:, :, None] * u[:, None, :])
    return jnp.concatenate([col0, grad.reshape(n1 * N, N)], axis=1)


def anchor_gram(potential, with_gradient):
    """Covariance of the virtual observations ``[G(q_e), ∇G(q_e)]``: ``σ² diag(1, w_G)``."""
    var, w = potential.variance, potential.weights
    if not with_gradient:
        return var * jnp.ones((1, 1))
    return var * jnp.diag(jnp.concatenate([jnp.ones(1), w]))


# ---------------------------------------------------------------------------------------------
# Autodiff reference
# ---------------------------------------------------------------------------------------------
def energy_kernel(hyperparameters, q, v, q2, v2):
    """Scalar Lagrangian kernel ``k_L = k_T + k_V`` (seed: ``k_T = 1/4 (q̇∘q̇')ᵀ Θ (q̇∘q̇')``)."""
    hp = hyperparameters
    dq = q - q2
    z = v * v2
    kin = 0.25 * z @ _matrix_kernel(hp.kinetic, dq) @ z
    pot = hp.potential.variance * jnp.exp(-0.5 * jnp.sum(hp.potential.weights * dq * dq))
    if hp.elastic is not None:  # k_U = 1/4 (q∘q')ᵀ Θ_U (q∘q'), the seed's elastic kernel
        zq = q * q2
        pot = pot + 0.25 * zq @ _matrix_kernel(hp.elastic, dq) @ zq
    return kin + pot


def _matrix_kernel(kernel, dq):
    """``Θ(q, q')`` (N, N) of a matrix kernel at ``dq = q - q'``: ``Σ k_SE`` (shared) or
    ``Σ ∘ [exp(-1/2 Σ_m W_bc,m dq_m²)]_bc`` (per-entry)."""
    if kernel.per_entry:
        return kernel.sigma * jnp.exp(-0.5 * kernel.weights @ (dq * dq))
    return kernel.sigma * jnp.exp(-0.5 * jnp.sum(kernel.weights * dq * dq))


def _rayleigh_kernel(rayleigh, q, v, q2, v2):
    """``k_R = 1/4 (q̇∘q̇')ᵀ Σ_D (q̇∘q̇') k_D(q, q')``: the Rayleigh potential's kernel."""
    dq = q - q2
    kD = jnp.exp(-0.5 * jnp.sum(rayleigh.weights * dq * dq))
    z = v * v2
    return 0.25 * kD * z @ rayleigh.sigma @ z


def _lagrange_op(f, q, v, a):
    """``𝓛 f = (∂/∂q̇ᵀ q̈ + ∂/∂qᵀ q̇) ∂f/∂q̇ - ∂f/∂q`` for scalar ``f(q, v)``: a JVP of the gradient."""
    grad_v = jax.grad(f, argnums=1)
    _, dgrad = jax.jvp(grad_v, (q, v), (v, a))
    return dgrad - jax.grad(f, argnums=0)(q, v)


def _autodiff_block(hp, x1, x2):
    q1, v1, a1 = x1
    q2, v2, a2 = x2
    N = q1.shape[0]

    def right(q, v):  # 𝓛' applied to the second argument: (N,) function of (q, v)
        return _lagrange_op(lambda qq, vv: energy_kernel(hp, q, v, qq, vv), q2, v2, a2)

    def row(e):  # e · 𝓛 𝓛'ᵀ k_L, one row index a' at a time (vmap over unit vectors)
        return _lagrange_op(lambda q, v: right(q, v) @ e, q1, v1, a1)

    K = jax.vmap(row)(jnp.eye(N)).T  # [a, a']
    if hp.dissipation_kind == "rayleigh":
        # τ_f = ∂R/∂q̇: Cov = ∂_q̇ ∂_q̇'ᵀ k_R
        g2 = lambda v: jax.grad(_rayleigh_kernel, argnums=4)(hp.dissipation, q1, v, q2, v2)
        K = K + jax.jacfwd(g2)(v1).T
    elif hp.dissipation is not None:
        K = K + dissipation_torque_gram(hp.dissipation, q1[None], v1[None], q2[None], v2[None])[0, 0]
    return K


def autodiff_torque_gram(hyperparameters, X1, X2, chunk=256):
    """Reference ``k_τ = 𝓛_q 𝓛_q'ᵀ k_L`` (+ dissipation) by JAX autodiff, (n1 N, n2 N).

    Pairs are processed by ``lax.map`` over chunks of ``chunk`` pairs, each chunk ``vmap`` ped, so
    memory stays bounded; each pair costs a few JVPs of gradients (no full Hessian).
    """
    q1, v1, a1 = (jnp.asarray(x) for x in X1)
    q2, v2, a2 = (jnp.asarray(x) for x in X2)
    n1, N = q1.shape
    n2 = q2.shape[0]
    I, J = jnp.meshgrid(jnp.arange(n1), jnp.arange(n2), indexing="ij")
    I, J = I.ravel(), J.ravel()
    P = I.shape[0]
    pad = (-P) % chunk
    I = jnp.concatenate([I, jnp.zeros(pad, I.dtype)]).reshape(-1, chunk)
    J = jnp.concatenate([J, jnp.zeros(pad, J.dtype)]).reshape(-1, chunk)

    block = jax.vmap(lambda i, j: _autodiff_block(hyperparameters, (q1[i], v1[i], a1[i]),
                                                  (q2[j], v2[j], a2[j])))
    blocks = jax.lax.map(lambda ij: block(*ij), (I, J)).reshape(-1, N, N)[:P]
    K = blocks.reshape(n1, n2, N, N)
    return jnp.transpose(K, (0, 2, 1, 3)).reshape(n1 * N, n2 * N)
