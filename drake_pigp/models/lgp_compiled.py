"""NumPy evaluator of a :class:`~drake_pigp.models.lgp_posterior.LagrangianGPPosterior` for Drake callbacks.

A Drake callback runs at every integrator step and a jitted JAX dispatch costs more than a
Python call, so the
hot path (``mass_matrix``, ``bias_term``, ``gravity``, ``dissipation`` and their combinations) is plain
NumPy over precomputed weights, vectorised over the training set (a handful of ``(n, N)``
elementwise products and ``(N, n) @ (n, N)`` matmuls per call). The formulas are those of
:mod:`.lgp`, with ``u_i = W (q - q_i)``, ``k_i = exp(-1/2 (q - q_i)ᵀ W (q - q_i))``:

* ``M̃ = Σ_T ∘ (sym(A) - 1/2 B)``, ``A = Σ_i k_i α_i q̈_iᵀ + Σ_i k_i s_i α_i q̇_iᵀ``,
  ``B = Σ_i k_i t_i q̇_i q̇_iᵀ``, ``s_i = q̇_i·u_i``, ``t_i = α_i·u_i``;
* ``C̃(q, q̇) w = 1/2 [(∂_q̇ M̃) w + (∂_w M̃) q̇ - ∇_q(q̇ᵀ M̃ w)]`` (the Christoffel form, bilinear and
  symmetric in ``(q̇, w)``; ``w = q̇`` gives the bias term ``(d/dt M̃) q̇ - 1/2 ∇_q(q̇ᵀ M̃ q̇)``): directional
  derivatives of ``M̃`` and the gradient of a scalar bilinear form, all in closed form — no ``∂M̃``
  tensor. :meth:`CompiledLagrangianGP.control_terms` gives ``(M̂, Ĉ(q, q̇) q̇_d, ĝ)`` — the augmented-PD
  feedforward — from one kernel evaluation;
* ``g̃ = σ_G² [w_G ∘ Σ_i k_i α_i - Σ_i k_i t_i u_i]`` plus the anchor's virtual observations.

Per call at one state: a ``(r+1, N) @ (N, 3n)`` product for ``k_i, s_i, t_i`` and their directional
derivatives, one ``(r+1, 3n) @ (3n, N(N+1)/2)`` product against the packed per-sample tensor
(``sym(α_i q̈_iᵀ), sym(α_i q̇_iᵀ), -1/2 q̇_i q̇_iᵀ``, upper triangles) for ``M̃`` and its derivatives, one
matvec with the same tensor for the bilinear form, and one ``(2n, N)`` matvec each way for ``g̃``.
There is one NumPy path per quantity, each tested against the JAX model (which uses ``jax.jacfwd``
for ``∂M̃``). The torque covariance of the elastic energy and of the Rayleigh and black-box
dissipation kernels goes through the JAX model.
Single states ``(N,)`` are the fast path; a leading batch axis is accepted and looped over.

Where numba is importable, the same closed forms run as compiled loops over the training points
(:mod:`._lgp_numba`: the kinetic pass, the gravity, the projector law's GP terms in one call, the
torque covariance with its forward substitution), since at ``N`` = 2–7 and ``n`` of a few hundred
the vectorised NumPy calls cost more in dispatch than in arithmetic. The NumPy methods stay the
reference and the path without numba (``use_numba=False`` or ``DRAKE_PIGP_NO_NUMBA=1``). With a
prior that offers the two-link ``closed_form`` (:class:`~drake_pigp.models.TwoLinkModel`), the whole
projector PD+ law (GP part, prior, projector arithmetic) and the variance-adaptive gain are one
compiled call each (:meth:`CompiledLagrangianGP.fused_projector_law`, :meth:`~CompiledLagrangianGP.fused_adaptive_gain`).
"""

from __future__ import annotations

import math

import numpy as np

from drake_pigp.gp.linalg import posterior_covariance
from drake_pigp.models import _lgp_numba
from drake_pigp.models.lgp_posterior import LagrangianGPPosterior, has_prior_dissipation, prior_potential

__all__ = ["CompiledLagrangianGP"]


def _sym_outer(x, y):
    """``sym(x_i y_iᵀ)`` (n, N, N)."""
    o = np.einsum("ib,ic->ibc", x, y)
    return 0.5 * (o + o.transpose(0, 2, 1))


class _EntryTerms:
    """Posterior-mean pieces of a quadratic-form energy with per-entry SE kernels (NumPy, one state).

    The energy's matrix is ``Ĥ(q) = Σ ∘ Σ_i [k_i ∘ (E1_i + s_i ∘ E2_i + t_i ∘ E3_i)]`` with, per
    entry ``(b, c)``, ``k_i,bc = exp(-1/2 Σ_m W_bc,m d_im²)``, ``s_i,bc = Σ_m W_bc,m q̇_im d_im``,
    ``t_i,bc = Σ_m W_bc,m α_im d_im``, ``d_i = q - q_i`` (kinetic: ``E1 = sym(α q̈ᵀ)``,
    ``E2 = sym(α q̇ᵀ)``, ``E3 = -1/2 q̇ q̇ᵀ``; elastic: ``E1 = sym(α qᵀ)``, ``E2 = 0``,
    ``E3 = 1/2 q_i q_iᵀ``), the per-entry form of :mod:`.lgp`'s closed forms. All entries at once:
    ``(n, N) @ (N, N²)`` products for ``k, s, t`` and their directional derivatives.
    """

    def __init__(self, kernel, Q, V, Al, E):
        N = Q.shape[1]
        self._N = N
        self._Wf = np.asarray(kernel.weights).reshape(N * N, N).T.copy()  # (m, (b, c))
        self._Sigma = np.asarray(kernel.sigma).reshape(-1)
        self._Q, self._V, self._Al = Q, V, Al
        self._E = [None if e is None else e.reshape(e.shape[0], N * N) for e in E]

    def _coefficients(self, q):
        d = q - self._Q
        Wf = self._Wf
        k = np.exp(-0.5 * ((d * d) @ Wf))
        t = (self._Al * d) @ Wf
        E1, E2, E3 = self._E
        R = E1 + t * E3 if E2 is None else E1 + ((self._V * d) @ Wf) * E2 + t * E3
        return d, k, R

    def matrix(self, q):
        _, k, R = self._coefficients(q)
        H = (self._Sigma * np.sum(k * R, axis=0)).reshape(self._N, self._N)
        return 0.5 * (H + H.T)

    def mass_and_christoffel(self, q, v=None, w=None):
        """``M̃(q)`` and with ``v`` also ``C̃(q, q̇) w = 1/2 [(∂_q̇ M̃) w + (∂_w M̃) q̇ - ∇_q (q̇ᵀ M̃ w)]``."""
        N, Wf = self._N, self._Wf
        d, k, R = self._coefficients(q)
        kR = k * R
        M = (self._Sigma * kR.sum(axis=0)).reshape(N, N)
        M = 0.5 * (M + M.T)
        if v is None:
            return M
        ww = v if w is None else w
        _, E2, E3 = self._E

        def directional(y):  # ∂_y M̃
            dk = -k * ((d * y) @ Wf)
            part = dk * R + k * (((self._V * y) @ Wf) * E2 + ((self._Al * y) @ Wf) * E3)
            D = (self._Sigma * part.sum(axis=0)).reshape(N, N)
            return 0.5 * (D + D.T)

        o = np.outer(v, ww)
        Y = self._Sigma * (0.5 * (o + o.T)).reshape(-1)  # Σ ∘ sym(q̇ wᵀ)
        grad = (np.sum(d * (-(kR * Y) @ Wf.T), axis=0) + np.sum(self._V * ((k * E2 * Y) @ Wf.T), axis=0)
                + np.sum(self._Al * ((k * E3 * Y) @ Wf.T), axis=0))
        return M, 0.5 * (directional(v) @ ww + directional(ww) @ v - grad)

    def elastic_energy(self, q):
        """``(Û, ∇Û)`` of ``Û = 1/2 qᵀ Ŝ(q) q``: ``∇Û = Ŝ q + 1/2 Σ_bc q_b q_c ∇Ŝ_bc``."""
        d, k, R = self._coefficients(q)
        N, Wf = self._N, self._Wf
        S = (self._Sigma * np.sum(k * R, axis=0)).reshape(N, N)
        S = 0.5 * (S + S.T)
        Y = self._Sigma * np.outer(q, q).reshape(-1)
        E3 = self._E[2]
        half_grad = 0.5 * (np.sum(d * (-(k * R * Y) @ Wf.T), axis=0) + np.sum(self._Al * ((k * E3 * Y) @ Wf.T), axis=0))
        return 0.5 * q @ S @ q, S @ q + half_grad


class CompiledLagrangianGP:
    """Same protocol as :class:`~drake_pigp.models.LagrangianGP` (``mass_matrix``, ``bias_term``,
    ``gravity``, ...), in NumPy, from precomputed weights of a posterior.

    With numba (``use_numba``), the single-state hot paths -- the kinetic pass (``M̃``, ``C̃ w``), the
    gravity ``g̃`` and the torque covariance -- run as compiled loops (:mod:`._lgp_numba`); the NumPy
    methods below are the reference and the path without numba, the same values to round-off.

    Args:
      posterior: a :class:`.LagrangianGPPosterior` (or a ``LagrangianGP``, whose posterior is taken).
      use_numba: None (default: numba when importable and ``DRAKE_PIGP_NO_NUMBA`` is not set),
        True (numba; an ImportError without it) or False (NumPy only).
    """

    def __init__(self, posterior, *, use_numba=None):
        if not isinstance(posterior, LagrangianGPPosterior):
            posterior = getattr(posterior, "posterior", posterior)
        if not isinstance(posterior, LagrangianGPPosterior):
            raise TypeError(f"posterior: expected a LagrangianGPPosterior, found {type(posterior).__name__}")
        self.posterior = post = posterior
        hp = post.hyperparameters
        self.num_dof = N = post.num_dof
        self.prior = post.prior.compile() if callable(getattr(post.prior, "compile", None)) else post.prior
        self.dissipation_kind = post.dissipation_kind
        self._jax_model = None  # the LagrangianGP of the posterior, for the covariances NumPy lacks (on first use)
        self._solve_L = None  # whitening by the Cholesky factor of the joint Gram (built on first use)
        self._Q, self._V, self._A, self._Al = (np.ascontiguousarray(x) for x in (post.q, post.v, post.vdot, post.alpha))
        n = self._n = post.num_samples
        self._N = N
        self._Sigma = np.asarray(hp.kinetic.sigma)
        # the shared form's SE weights (the per-entry form's arrays are built by _EntryTerms below;
        # its shared-form precomputations run on unit weights and are not used)
        self._wT = np.ones(N) if hp.kinetic.per_entry else np.asarray(hp.kinetic.weights)
        self._wG = np.asarray(hp.potential.weights)
        self._varG = float(hp.potential.variance)
        # diag δ² (zeros without one): part of τ's covariance
        self._discrepancy = np.zeros((N, N)) if hp.discrepancy is None else np.diag(np.asarray(hp.discrepancy) ** 2)
        # the low-speed part δ_s² exp(-q̇² / (2 v_δ²)) of a state-dependent discrepancy (None without one)
        self._low_speed = None if not hp.state_dependent_discrepancy else (
            np.asarray(hp.discrepancy_low_speed) ** 2, -0.5 / np.asarray(hp.discrepancy_velocity) ** 2)
        self._m0I = None if hp.m0 is None else float(hp.m0) * np.eye(N)
        self._anchor = post.anchor
        self._ae = post.alpha_anchor
        self._eq = post.equilibrium
        # the anchor's virtual observations in the gravity: -α_e0 and (with the equilibrium) W_G α_e', α_e'
        self._ae_value, self._ae_grad = -self._ae[0], self._ae[1:]
        self._wG_ae_grad = self._wG * self._ae_grad if self._eq else np.zeros(N)  # (0,) α_e' without equilibrium
        self._SU = None if hp.elastic is None else np.asarray(hp.elastic.sigma)
        self._wU = None if hp.elastic is None else np.asarray(hp.elastic.weights)
        # the seed's per-entry kernels (own SE per entry of M, S): NumPy means, the JAX covariance
        self._per_entry = bool(hp.kinetic.per_entry)
        if self._per_entry:
            self._entry_T = _EntryTerms(hp.kinetic, self._Q, self._V, self._Al,
                                        (_sym_outer(self._Al, self._A), _sym_outer(self._Al, self._V),
                                         -0.5 * np.einsum("ib,ic->ibc", self._V, self._V)))
        if hp.elastic is not None and hp.elastic.per_entry:
            self._entry_U = _EntryTerms(hp.elastic, self._Q, self._V, self._Al,
                                        (_sym_outer(self._Al, self._Q), None,
                                         0.5 * np.einsum("ib,ic->ibc", self._Q, self._Q)))
        else:
            self._entry_U = None
        # precomputed for squared distances: |q - q_i|²_w = qᵀWq - 2 (Wq)·q_i + q_iᵀWq_i
        self._QW = self._Q * self._wT
        self._QWG = self._Q * self._wG
        self._diag_wG = np.diag(self._wG)
        self._QwQ_G = np.sum(self._Q * self._Q * self._wG, axis=1)
        self._hQwQ_T = -0.5 * np.sum(self._Q * self._Q * self._wT, axis=1)
        self._hQwQ_G = -0.5 * self._QwQ_G
        # P = [W q_i; W q̇_i; W α_i] (3n, N), stored transposed; c = [s; t] offsets q_i·W q̇_i, q_i·W α_i
        P = np.vstack([self._QW, self._V * self._wT, self._Al * self._wT])
        self._PT = np.ascontiguousarray(P.T)
        self._cst = np.stack([np.sum(self._V * self._QW, axis=1), np.sum(self._Al * self._QW, axis=1)])
        self._PGT = np.ascontiguousarray(np.vstack([self._QWG, self._Al * self._wG]).T)  # [W_G q_i; W_G α_i]ᵀ (N, 2n)
        self._ctG = np.sum(self._Al * self._QWG, axis=1)
        # T = [α_i q̈_iᵀ; α_i q̇_iᵀ; -1/2 q̇_i q̇_iᵀ] (3n, N, N): M̃ = Σ ∘ sym([k, k s, k t] · T). Only sym(T_i)
        # matters (M̃ is symmetrised, and e pairs T_i with a symmetric matrix): its packed upper triangle.
        T = np.concatenate([np.einsum("ib,ic->ibc", self._Al, self._A), np.einsum("ib,ic->ibc", self._Al, self._V),
                            -0.5 * np.einsum("ib,ic->ibc", self._V, self._V)])
        iu = np.triu_indices(N)
        self._iu_flat = np.ravel_multi_index(iu, (N, N))
        self._T = np.ascontiguousarray((0.5 * (T + T.transpose(0, 2, 1)))[:, iu[0], iu[1]])
        packed = np.empty((N, N), dtype=np.intp)
        packed[iu] = np.arange(iu[0].size)
        packed[iu[1], iu[0]] = np.arange(iu[0].size)
        self._packed_index = packed  # (N, N) -> position in the packed upper triangle
        self._diag_rows = np.arange(N)
        self._halfSigma_packed = 0.5 * self._Sigma * np.where(np.eye(N, dtype=bool), 1.0, 2.0)
        # dissipation: the GP's weights (viscous: one coefficient vector) and the prior's term
        d = hp.dissipation
        self._dissipation = d
        # the torque covariance's training-set factors (NumPy once, not per call)
        self._hV, self._VwT = -0.5 * self._V, self._V * self._wT
        if self.dissipation_kind == "viscous":
            self._viscous_variance = np.asarray(d.variance)
            self._viscous = np.asarray(d.variance) * np.sum(self._V * self._Al, axis=0)
        elif self.dissipation_kind == "viscous_coulomb":
            width = d.coulomb_width  # φ: sign, or tanh(q̇/ε) (ViscousCoulombDissipation.coulomb_feature)
            self._coulomb = np.sign if width is None else (lambda v: np.tanh(v / width))
            self._viscous = np.asarray(d.viscous_variance) * np.sum(self._V * self._Al, axis=0)
            self._viscous_variance = np.asarray(d.viscous_variance)
            self._coulomb_variance, self._coulomb_V = np.asarray(d.coulomb_variance), self._coulomb(self._V)
            self._coulomb_weights = np.asarray(d.coulomb_variance) * np.sum(self._coulomb(self._V) * self._Al, axis=0)
        elif self.dissipation_kind in ("rayleigh", "black_box"):
            self._dSigma, self._dw = np.asarray(d.sigma), np.asarray(d.weights)
            self._VAl = self._V * self._Al
        self._prior_dissipation = self.prior.dissipation if has_prior_dissipation(self.prior, self.dissipation_kind) \
            else None
        # a prior that gives the projector law's terms in one call (a compiled MultibodyModel)
        self._prior_projector_terms = getattr(self.prior, "projector_terms", None)
        if use_numba is None:
            use_numba = _lgp_numba.enabled()
        elif use_numba and not _lgp_numba.available():
            raise ImportError("use_numba=True: numba is not importable (pip install numba)")
        self.use_numba = bool(use_numba)
        self._nb_projector = None
        if self.use_numba:
            self._numba_arrays()
            _lgp_numba.warm_up(per_entry=self._per_entry, covariance=not self._jax_covariance())

    def _numba_arrays(self):
        """The arrays the numba kernels read, as writable C-ordered float copies: the types
        :func:`._lgp_numba.warm_up` compiles for (a read-only array would be another specialization,
        compiled on first use)."""
        def c(x):
            return np.array(x, dtype=float, order="C")

        N, n = self._N, self._n
        self._nb_Q, self._nb_V, self._nb_A, self._nb_Al = c(self._Q), c(self._V), c(self._A), c(self._Al)
        self._nb_WV, self._nb_WAl = c(self._V * self._wT), c(self._Al * self._wT)
        self._nb_T = c(self._T.reshape(3, n, -1))
        self._nb_iu = tuple(np.array(i, dtype=np.intp) for i in np.triu_indices(N))
        self._nb_Sigma, self._nb_wT, self._nb_wG = c(self._Sigma), c(self._wT), c(self._wG)
        self._nb_anchor = c(self._anchor)
        self._nb_ae_grad = c(self._ae_grad) if self._eq else np.zeros(N)
        if self._per_entry:
            et = self._entry_T
            self._nb_entry = (c(np.asarray(self.posterior.hyperparameters.kinetic.weights)),
                              c(et._Sigma.reshape(N, N)), *(c(e.reshape(n, N, N)) for e in et._E))
        zeros = np.zeros(N)
        kind = self.dissipation_kind
        self._nb_visc_var = c(self._viscous_variance) if kind in ("viscous", "viscous_coulomb") else zeros
        self._nb_coul_var = c(self._coulomb_variance) if kind == "viscous_coulomb" else zeros
        self._nb_phi_V = c(self._coulomb_V) if kind == "viscous_coulomb" else np.zeros((n, N))
        self._nb_discrepancy = c(self._discrepancy)
        # projector_terms' GP part in one call: shared kinetic kernel, no elastic energy, viscous or no
        # dissipation, and a prior with projector_terms (a compiled MultibodyModel)
        self._nb_projector = None
        if not self._per_entry and self._SU is None and kind in (None, "viscous") and \
                self._prior_projector_terms is not None:
            self._nb_projector = (self._nb_Q, self._nb_V, self._nb_Al, self._nb_WV, self._nb_WAl, self._nb_wT,
                                  self._nb_Sigma, self._nb_T, *self._nb_iu, self._nb_wG, self._varG, self._nb_anchor,
                                  float(self._ae_value), self._nb_ae_grad, bool(self._eq),
                                  c(self._viscous) if kind == "viscous" else zeros)

    # --- helpers --------------------------------------------------------------------------------
    def _check(self, name, x):
        if type(x) is not np.ndarray or x.dtype != np.float64:
            x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.num_dof,) or x.ndim > 2:
            raise ValueError(f"{name}: expected shape ({self.num_dof},) or (batch, {self.num_dof}), found {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
        return x

    def _single_states(self, args):
        """``args`` stacked as a (len(args), N) float array when each is a finite single state (N,),
        else None (then :meth:`_check` names the culprit): one check instead of one per argument
        on the hot path of a Drake callback."""
        try:
            X = np.array(args, dtype=float)
        except (TypeError, ValueError):
            return None
        if X.shape != (len(args), self.num_dof) or not np.isfinite(X).all():
            return None
        return X

    def _batch(self, fn, names, *args):
        args = [self._check(n, a) for n, a in zip(names, args)]
        if max(a.ndim for a in args) == 1:
            return fn(*args)
        b = args[0].shape[0]
        if any(a.shape != (b, self.num_dof) for a in args):
            raise ValueError(f"{', '.join(names)}: expected matching shapes, found {[a.shape for a in args]}")
        outs = [fn(*row) for row in zip(*args)]
        if isinstance(outs[0], tuple):
            return tuple(np.stack(o) for o in zip(*outs))
        return np.stack(outs)

    def _model(self):
        if self._jax_model is None:
            from drake_pigp.models.lgp import LagrangianGP

            self._jax_model = LagrangianGP(self.posterior)
        return self._jax_model

    # --- GP parts at one state (the one NumPy path of each quantity) ------------------------------
    def _kinetic(self, q, v=None, w=None, X=None):
        """``M̃(q)``, and with ``v`` also ``C̃(q, q̇) w`` (``w = q̇`` when None), in a few BLAS calls.

        One ``X Pᵀ`` product with ``X = [q; q̇; w]`` gives ``k_i`` and ``s_i, t_i`` with their
        directional derivatives (they are affine in the state); one ``coef @ T`` product gives
        ``M̃ = Σ ∘ sym(c · T)`` together with ``∂_q̇ M̃`` and ``∂_w M̃`` (``c`` and its directional
        derivatives). ``C̃(q, q̇) w`` is the Christoffel form, bilinear and symmetric in ``(q̇, w)``::

            C̃(q, q̇) w = 1/2 [(∂_q̇ M̃) w + (∂_w M̃) q̇ - ∇_q (q̇ᵀ M̃ w)],

        whose last term is ``∇_q Σ_i k_i (e1 + s e2 - 1/2 t e3)`` with ``e = T vec(Σ ∘ sym(q̇ wᵀ))``.
        ``X``: ``[q; q̇; w]`` already stacked (r + 1, N), when the caller has it.
        """
        if self.use_numba:
            return self._kinetic_numba(q, v, w)
        if self._per_entry:
            return self._entry_T.mass_and_christoffel(q, v, w)
        n = self._n
        if X is None:
            X = np.array((q,) if v is None else (q, v) if w is None else (q, v, w))  # (r + 1, N)
        r1 = X.shape[0]
        wq = self._wT * q
        Y = (X @ self._PT).reshape(r1, 3, n)  # x·(W q_i), x·(W q̇_i), x·(W α_i)
        k = np.exp(Y[0, 0] + (self._hQwQ_T - 0.5 * (q @ wq)))
        st = Y[0, 1:] - self._cst  # [s; t] (2, n)
        coef = np.empty((r1, 3, n))  # c = [k, k s, k t] and its directional derivatives
        kt = coef[:, 0]
        kt[0] = k
        kt[1:] = (Y[1:, 0] - (X[1:] @ wq)[:, None]) * k
        Y[0, 1:] = 0.0  # rows 1.. of Y[:, 1:] are the derivatives [ds; dt]
        np.multiply(kt[:, None, :], st, out=coef[:, 1:])
        coef[:, 1:] += k * Y[:, 1:]
        R = coef.reshape(r1, 3 * n) @ self._T  # packed upper triangles of sym(c · T)
        S = R[:, self._packed_index] * self._Sigma  # [M̃, ∂_v M̃, ∂_w M̃] (r1, N, N), bitwise symmetric
        if v is None:
            return S[0]
        ww = v if w is None else w
        o = v[:, None] * ww  # vwᵀ
        y = ((o + o.T) * self._halfSigma_packed).take(self._iu_flat)  # Σ ∘ sym(v wᵀ), packed
        ke = (self._T @ y).reshape(3, n) * k  # k ∘ [e1; e2; -e3/2]
        ke[0] += st[0] * ke[1] + st[1] * ke[2]  # c = k (e1 + s e2 - t e3 / 2)
        grad = self._PT @ ke.reshape(-1) - wq * ke[0].sum()  # ∇_q (vᵀ M̃ w)
        return S[0], 0.5 * (S[1] @ ww + S[-1] @ v - grad)

    def _kinetic_numba(self, q, v, w):
        """:meth:`_kinetic` by the numba kernels (``M̃`` alone: at ``q̇ = w = 0``)."""
        vv = np.zeros(self._N) if v is None else v
        ww = vv if w is None else w
        if self._per_entry:
            Wt, Sigma, E1, E2, E3 = self._nb_entry
            M, Cw = _lgp_numba.kinetic_per_entry(q, vv, ww, self._nb_Q, self._nb_V, self._nb_Al, Wt, Sigma, E1, E2,
                                                 E3)
        else:
            M, Cw = _lgp_numba.kinetic_shared(q, vv, ww, self._nb_Q, self._nb_V, self._nb_Al, self._nb_WV, self._nb_WAl,
                                              self._nb_wT, self._nb_Sigma, self._nb_T, *self._nb_iu)
        return M if v is None else (M, Cw)

    def _gravity_gp(self, q):
        """``g̃(q) = ∇Ṽ`` at one configuration (:meth:`_gravity_gp_rows`)."""
        return self._gravity_gp_rows(q[None])[0]

    def _gravity_gp_rows(self, Qs):
        """``g̃ = ∇Ṽ`` at the rows of ``Qs`` (r, N) at once: one ``(r, N) @ (N, 2n)`` product and one
        back (``[W_G q_i; W_G α_i]`` stacked), the anchor's virtual observations, and the elastic
        energy's gradient."""
        if self.use_numba:
            g = _lgp_numba.gravity_rows(np.ascontiguousarray(Qs, dtype=float), self._nb_Q, self._nb_Al, self._nb_wG,
                                        self._varG, self._nb_anchor, float(self._ae_value), self._nb_ae_grad,
                                        bool(self._eq))
            if self._SU is not None:
                g = g + np.stack([self._elastic(x)[1] for x in Qs])
            return g
        n, wG = self._n, self._wG
        wGq = Qs * wG
        a = Qs @ self._PGT  # (r, 2n)
        z = np.empty_like(a)
        kG = np.exp(a[:, :n] + (self._hQwQ_G - 0.5 * (Qs * wGq).sum(axis=1)[:, None]))
        z[:, :n] = kG * (a[:, n:] - self._ctG)
        z[:, n:] = kG
        g = z @ self._PGT.T - wGq * z[:, :n].sum(axis=1)[:, None]
        d = Qs - self._anchor
        ue = d * wG
        ke = np.exp(-0.5 * (ue * d).sum(axis=1))
        ge = ue * self._ae_value
        if self._eq:
            ge = ge + self._wG_ae_grad - ue * (ue @ self._ae_grad)[:, None]
        g = self._varG * (g + ke[:, None] * ge)
        if self._SU is not None:
            g = g + np.stack([self._elastic(x)[1] for x in Qs])
        return g

    def _potential_gp(self, q):
        """``Ṽ(q)``: the data term ``σ_G² Σ_i k_i t_i``, the anchor's virtual observations, the elastic energy."""
        w = self._wG
        wq = w * q
        d2 = q @ wq - 2.0 * (self._Q @ wq) + self._QwQ_G
        k = np.exp(-0.5 * d2)
        U = wq - self._QWG
        t = np.einsum("ij,ij->i", self._Al, U)
        ue = w * (q - self._anchor)
        ke = np.exp(-0.5 * ue @ (q - self._anchor))
        val = k @ t + ke * self._ae[0]
        if self._eq:
            val = val + ke * (ue @ self._ae[1:])
        return self._varG * val + (self._elastic(q)[0] if self._SU is not None else 0.0)

    def _elastic(self, q):
        """``(Û, ∇Û)`` of the elastic energy ``Û = 1/2 Σ_i k_i h_i``,
        ``h_i = (q∘α_i)ᵀΣ_U(q∘q_i) + 1/2 t_i (q∘q_i)ᵀΣ_U(q∘q_i)``."""
        if self._entry_U is not None:
            return self._entry_U.elastic_energy(q)
        w, S, Al, Q = self._wU, self._SU, self._Al, self._Q
        d = q - Q
        U = d * w
        k = np.exp(-0.5 * np.einsum("ij,ij->i", d, U))
        t = np.einsum("ij,ij->i", Al, U)
        A = Al * q
        B = Q * q
        SA = A @ S
        SB = B @ S
        bSb = np.einsum("ij,ij->i", B, SB)
        h = np.einsum("ij,ij->i", A, SB) + 0.5 * t * bSb
        grad_h = Al * SB + Q * SA + 0.5 * (Al * w) * bSb[:, None] + t[:, None] * (Q * SB)
        return 0.5 * (k @ h), 0.5 * (k @ grad_h - (k * h) @ U)

    def _dissipation_gp(self, q, v):
        """``τ̃_f(q, q̇)`` of the dissipation model."""
        kind = self.dissipation_kind
        if kind is None:
            return np.zeros(self._N)
        if kind == "viscous":
            return self._viscous * v
        if kind == "viscous_coulomb":
            return self._viscous * v + self._coulomb_weights * self._coulomb(v)
        if kind == "rayleigh":
            d = q - self._Q
            k = np.exp(-0.5 * np.sum(d * d * self._dw, axis=1))
            A = (self._Al * k[:, None]).T @ self._V
            return (self._dSigma * 0.5 * (A + A.T)) @ v
        d = v - self._V  # black_box
        k = np.exp(-0.5 * np.sum(d * d * self._dw, axis=1))
        return v * (self._dSigma @ (k @ self._VAl))

    # --- with the prior's parts --------------------------------------------------------------------
    def _one_mass(self, q):
        M = self._kinetic(q)
        return M + (self._m0I if self.prior is None else self.prior.mass_matrix(q))

    def _one_bias(self, q, v, w=None):
        """``Ĉ(q, q̇) w``. The prior's ``Ĉ0(q, q̇) w`` is the polarization ``[b0(q, q̇ + w) - b0(q, q̇ - w)] / 4``
        of its bias term (exact for a Christoffel quadratic form ``b0``)."""
        M, Cw = self._kinetic(q, v, w)
        return M, Cw + self._prior_bias(q, v, w)

    def _prior_bias(self, q, v, w):
        if self.prior is None:
            return 0.0
        if w is None:
            return np.asarray(self.prior.bias_term(q, v))
        return 0.25 * (np.asarray(self.prior.bias_term(q, v + w)) - np.asarray(self.prior.bias_term(q, v - w)))

    def _one_gravity(self, q):
        g = self._gravity_gp(q)
        return g if self.prior is None else g + self.prior.gravity(q)

    def _one_terms(self, q, v, w=None):
        """``(M̂, Ĉ(q, q̇) w, ĝ)`` (``w = q̇`` when None) from one kinetic-kernel evaluation."""
        M, Cw = self._kinetic(q, v, w)
        M = M + (self._m0I if self.prior is None else self.prior.mass_matrix(q))
        return M, Cw + self._prior_bias(q, v, w), self._one_gravity(q)

    def _one_dissipation(self, q, v):
        f = self._dissipation_gp(q, v)
        return f if self._prior_dissipation is None else f + np.asarray(self._prior_dissipation(q, v))

    # --- the protocol -----------------------------------------------------------------------------
    def mass_matrix(self, q):
        return self._batch(self._one_mass, ("q",), q)

    def bias_term(self, q, v):
        return self._batch(lambda q, v: self._one_bias(q, v)[1], ("q", "v"), q, v)

    def gravity(self, q):
        return self._batch(self._one_gravity, ("q",), q)

    def dissipation(self, q, v):
        return self._batch(self._one_dissipation, ("q", "v"), q, v)

    def dynamics_terms(self, q, v):
        """``(M̂, Ĉ q̇, ĝ)`` in one pass (shares the kernel evaluation) — the Drake hot path."""
        return self._batch(self._one_terms, ("q", "v"), q, v)

    def control_terms(self, q, v, w):
        """``(M̂(q), Ĉ(q, q̇) w, ĝ(q))`` in one pass: the augmented-PD feedforward's pieces.

        ``Ĉ(q, q̇) w`` (e.g. ``w = q̇_d``) comes from the same kernel evaluation as ``M̂`` (the
        Christoffel form is bilinear in ``(q̇, w)``, see :meth:`_kinetic`); no ``∂M̂`` tensor.
        """
        return self._batch(self._one_terms, ("q", "v", "w"), q, v, w)

    def projector_terms(self, q, v, w, e, edot):
        """The projector-based PD+ law's model terms at one state in one pass:
        ``(M̂(q), Ĉ(q, q̇) w, ĝ(q), ĝ(e), τ̂_f(q, q̇), τ̂_f(q, ė))`` (single states (N,) only).

        One kinetic-kernel evaluation (as :meth:`control_terms`) and one gravity-kernel pass over
        the two configurations ``[q; e]`` (:meth:`_gravity_gp_rows`), instead of separate calls.
        """
        names = ("q", "v", "w", "e", "edot")
        if self._nb_projector:  # the GP part in one numba call, which also checks finiteness
            try:
                X = np.array((q, v, w, e, edot), dtype=float)
            except (TypeError, ValueError):
                X = None
            if X is not None and X.shape == (5, self._N):
                M, Cw, g, d = _lgp_numba.projector_gp(X, *self._nb_projector)
                if M is not None:
                    M0, C0w, g0, g0_e, d0, d0_e = self._prior_projector_terms(*X)
                    if self._prior_dissipation is not None:
                        return M + M0, Cw + C0w, g[0] + g0, g[1] + g0_e, d[0] + d0, d[1] + d0_e
                    return M + M0, Cw + C0w, g[0] + g0, g[1] + g0_e, d[0], d[1]
            X = None
        else:
            X = self._single_states((q, v, w, e, edot))
        if X is None:
            for name, x in zip(names, (q, v, w, e, edot)):
                self._check(name, x)
            raise ValueError("q, v, w, e, edot: expected single states (N,) for projector_terms")
        q, v, w, e, edot = X
        M, Cw = self._kinetic(q, v, w, X=X[:3])
        g = self._gravity_gp_rows(X[[0, 3]])  # [q; e]
        g_q, g_e = g[0], g[1]
        if self._prior_projector_terms is not None:  # the prior's six terms in one call
            M0, C0w, g0, g0_e, d0, d0_e = self._prior_projector_terms(q, v, w, e, edot)
            d, d_e = self._dissipation_gp(q, v), self._dissipation_gp(q, edot)
            if self._prior_dissipation is not None:
                d, d_e = d + d0, d_e + d0_e
            return M + M0, Cw + C0w, g_q + g0, g_e + g0_e, d, d_e
        if self.prior is None:
            M = M + self._m0I
        else:
            M = M + self.prior.mass_matrix(q)
            g_q = g_q + self.prior.gravity(q)
            g_e = g_e + self.prior.gravity(e)
        return (M, Cw + self._prior_bias(q, v, w), g_q, g_e, self._one_dissipation(q, v),
                self._one_dissipation(q, edot))

    def fused_projector_law(self, kp, kd, epsilon, use_dissipation=True):
        """The projector PD+ law without the adaptive gain as one numba call, or None where this model
        cannot fuse it (no numba, a kinetic kernel other than the shared one, an elastic energy, a
        dissipation other than viscous or none, or a prior without the two-link ``closed_form``).

        Returns ``law(x, x_d, vdot_d) -> [tau_static; e + edot]`` (2N,) or None when an input or the
        result is not finite (:func:`._lgp_numba.projector_law`): the same values as
        :class:`drake_pigp.systems.ProjectorPDController`'s generic path over :meth:`projector_terms`
        (to round-off), with the gains ``kp``, ``kd`` (N, N), ``epsilon`` and the damping terms
        (``use_dissipation``) fixed here. ``x``, ``x_d`` (2N,), ``vdot_d`` (N,): float64 arrays.
        """
        closed = getattr(self.prior, "closed_form", None)
        if not self._nb_projector or closed is None or closed[0] != "two_link" or self._N != 2:
            return None
        N = self._N
        kind = self.dissipation_kind
        data = np.ascontiguousarray(np.stack([self._nb_Q, self._nb_V, self._nb_Al, self._nb_WV, self._nb_WAl]))
        T = self._nb_T
        params = _lgp_numba.pack_projector_params(
            N, closed[1], wT=self._nb_wT, Sigma=self._nb_Sigma, wG=self._nb_wG, anchor=self._nb_anchor,
            ae_grad=self._nb_ae_grad, viscous=self._viscous if kind == "viscous" else np.zeros(N),
            kp=kp, kd=kd, var_G=self._varG, ae_value=self._ae_value, equilibrium=bool(self._eq),
            epsilon=epsilon, damping=bool(use_dissipation), prior_damping=self._prior_dissipation is not None)
        return _lgp_numba.bind_projector_law(data, T, params)

    def fused_adaptive_gain(self, k1, k2, k3):
        """The variance-adaptive gain ``K(Sigma) = K_1 - K_1 (K_3 (K_2 + Sigma) K_3 + K_1)^-1 K_1`` at
        this model's torque covariance ``Sigma(q, v, vdot_d)`` as one numba call
        (:func:`._lgp_numba.adaptive_gain`), or None where the covariance is not the numba kernel's
        (no numba, the JAX covariances, Coulomb friction, a state-dependent discrepancy).

        Returns ``gain(x, x_d, vdot_d, out) -> bool``: ``vec(K)`` (row-major) into ``out`` (N*N,),
        False where an input or ``K`` is not finite; ``k1``, ``k2``, ``k3`` (N, N) as in
        :class:`drake_pigp.systems.VarianceAdaptiveGain`.
        """
        if not self.use_numba or self._jax_covariance() or self.dissipation_kind == "viscous_coulomb" \
                or self._low_speed is not None:
            return None
        if self._solve_L is None:  # the Cholesky factor, built by the first covariance
            self.torque_variance(np.zeros(self._N), np.zeros(self._N), np.zeros(self._N))
        k1, k2, k3 = (np.array(k, dtype=float, order="C") for k in (k1, k2, k3))
        args = (self._nb_Q, self._nb_V, self._nb_A, self._nb_wT, self._nb_Sigma, self._nb_wG, self._varG,
                self._nb_visc_var, self._nb_coul_var, self._nb_phi_V, self._nb_anchor, bool(self._eq), self._L,
                self._nb_discrepancy, k1, k2, k3)
        kernel = _lgp_numba.adaptive_gain

        def gain(x, x_d, vdot_d, out):
            return kernel(x, x_d, vdot_d, *args, out)

        return gain

    def coriolis_matrix(self, q, v):
        """``Ĉ(q, q̇)`` (N, N): Christoffel form from the directional derivatives of ``M̃`` along each axis."""
        def one(q, v):
            N = self.num_dof
            C = np.empty((N, N))
            for j in range(N):
                e = np.zeros(N)
                e[j] = 1.0
                C[:, j] = self._kinetic(q, v, e)[1]  # Ĉ(q, q̇) e_j: the j-th column
            if self.prior is not None:
                C = C + np.asarray(self.prior.coriolis_matrix(q, v), dtype=float)
            return C
        return self._batch(one, ("q", "v"), q, v)

    def potential_energy(self, q):
        q = self._check("q", q)
        return prior_potential(self.prior, self._anchor, np.atleast_2d(q)).reshape(q.shape[:-1]) + (
            self._batch(lambda x: np.float64(self._potential_gp(x)), ("q",), q))

    def kinetic_energy(self, q, v):
        return self._batch(lambda q, v: 0.5 * v @ self._one_mass(q) @ v, ("q", "v"), q, v)

    def inverse_dynamics(self, q, v, vdot):
        """``(τ̂, Cov τ)``: :meth:`torque_mean` and :meth:`torque_variance`."""
        return self.torque_mean(q, v, vdot), self.torque_variance(q, v, vdot)

    def torque_mean(self, q, v, vdot):
        """``τ̂ = M̂ q̈ + Ĉ q̇ + ĝ + τ̂_f`` only (NumPy)."""
        def one(q, v, a):
            M, Cv, g = self._one_terms(q, v)
            return M @ a + Cv + g + self._one_dissipation(q, v)
        return self._batch(one, ("q", "v", "vdot"), q, v, vdot)

    def _torque_blocks(self, q, v, a):
        """``Cov(τ(q, v, a), τ(x_j))`` against the training states ``x_j = (Q2, V2, A2)`` as (n2, N, N)
        ``[j, a, b]``: NumPy port, for one query state, of :func:`.lgp_kernels.torque_gram` (kinetic +
        potential + viscous/Coulomb parts; the variable names follow ``kinetic_torque_gram``). The four
        ``Σ(x∘y)`` products are one ``(4 n2, N) @ (N, N)`` matmul, and the Σ-weighted and the five
        rank-one terms of every block two batched ``(N, r) @ (r, N)`` matmuls; the factors of the
        training set alone are precomputed."""
        S, w, N = self._Sigma, self._wT, self._N
        Q2, V2, A2 = self._Q, self._V, self._A
        n2 = Q2.shape[0]
        d = q - Q2
        u = d * w
        k = np.exp(-0.5 * (d * u).sum(axis=1))
        s1 = u @ v
        s2 = (V2 * u).sum(axis=1)
        e5 = V2 @ (v * w) - s1 * s2
        XY = np.empty((4, n2, N))
        np.multiply(A2, a, out=XY[0])
        np.multiply(V2, a, out=XY[1])
        np.multiply(A2, v, out=XY[2])
        np.multiply(V2, v, out=XY[3])
        Saa, Sav, Sva, Svv = (XY.reshape(4 * n2, N) @ S).reshape(4, n2, N)
        c9 = (XY[3] * Svv).sum(axis=1)
        s1c, s2c = s1[:, None], s2[:, None]
        diag = 0.5 * (Saa + Sav * s2c - Sva * s1c + Svv * e5[:, None]) + 0.25 * c9[:, None] * w
        Y = np.empty((n2, N, 2))  # Σ ∘ (y_a aᵀ + y_v vᵀ)
        Y[:, :, 0] = 0.5 * (A2 + V2 * s2c)
        Y[:, :, 1] = 0.5 * (V2 * e5[:, None] - A2 * s1c)
        K = S * (Y @ np.array((a, v)))
        hA = self._hV * Svv
        Ls = np.empty((n2, N, 5))
        Rs = np.empty((n2, 5, N))
        Ls[:, :, 0] = self._hV * Sav - s1c * hA
        Ls[:, :, 1] = hA
        Ls[:, :, 2] = u
        Ls[:, :, 3] = self._VwT - u * s2c
        Ls[:, :, 4] = -0.25 * c9[:, None] * u
        Rs[:, 0] = u
        Rs[:, 1] = v * w
        Rs[:, 2] = 0.5 * v * Sva
        Rs[:, 3] = -0.5 * v * Svv
        Rs[:, 4] = u
        K += Ls @ Rs
        K[:, self._diag_rows, self._diag_rows] += diag
        K *= k[:, None, None]
        # potential: σ_G² (W_G - u uᵀ) k_G
        uG = d * self._wG
        kG = self._varG * np.exp(-0.5 * (d * uG).sum(axis=1))
        K -= (kG[:, None] * uG)[:, :, None] * uG[:, None, :]
        dg = kG[:, None] * self._wG
        kind = self.dissipation_kind
        if kind == "viscous":
            dg = dg + self._viscous_variance * v * V2
        elif kind == "viscous_coulomb":
            dg = dg + self._viscous_variance * v * V2
            dg = dg + self._coulomb_variance * self._coulomb(v) * self._coulomb_V
        K[:, self._diag_rows, self._diag_rows] += dg
        return K

    def _torque_prior_block(self, q, v, a):
        """``k_τ(x, x)`` (N, N) at one state: :meth:`_torque_blocks` at ``d = 0`` in closed form
        (``k = 1``, ``u = 0``, ``s = 0``): ``Σ ∘ (1/2 a aᵀ + 1/2 e v vᵀ) + h (v∘w)ᵀ + (v∘w) h'ᵀ``
        ``+ diag(1/2 (Σ(a∘a) + e Σ(v∘v)) + 1/4 c w) + σ_G² W_G`` (+ dissipation), ``e = vᵀWv``,
        ``h = -1/2 v∘Σ(v∘v)``, ``h' = h``, ``c = (v∘v)ᵀΣ(v∘v)``."""
        S, w = self._Sigma, self._wT
        vw = v * w
        e5 = float(v @ vw)
        Saa = (a * a) @ S
        Svv = (v * v) @ S
        c9 = float((v * v) @ Svv)
        hA = -0.5 * v * Svv
        K = S * (0.5 * (a[:, None] * a) + (0.5 * e5) * (v[:, None] * v)) + hA[:, None] * vw + vw[:, None] * hA
        dg = 0.5 * (Saa + Svv * e5) + 0.25 * c9 * w + self._varG * self._wG
        kind = self.dissipation_kind
        if kind == "viscous":
            dg = dg + self._viscous_variance * v * v
        elif kind == "viscous_coulomb":
            dg = dg + self._viscous_variance * v * v
            dg = dg + self._coulomb_variance * self._coulomb(v) ** 2
        K[self._diag_rows, self._diag_rows] += dg
        return K

    def _one_torque_variance(self, q, v, a):
        if self.use_numba:
            phi_v = self._coulomb(v) if self.dissipation_kind == "viscous_coulomb" else self._nb_coul_var
            cov = _lgp_numba.torque_covariance(
                q, v, a, self._nb_Q, self._nb_V, self._nb_A, self._nb_wT, self._nb_Sigma, self._nb_wG, self._varG,
                self._nb_visc_var, self._nb_coul_var, phi_v, self._nb_phi_V, self._nb_anchor, bool(self._eq),
                self._L, self._nb_discrepancy)
        else:
            cov = self._one_torque_variance_numpy(q, v, a)
        if self._low_speed is not None:
            cov[self._diag_rows, self._diag_rows] += self._low_speed[0] * np.exp(self._low_speed[1] * v * v)
        return cov

    def _one_torque_variance_numpy(self, q, v, a):
        N, n = self._N, self._n
        Kx = self._torque_blocks(q, v, a).transpose(1, 0, 2).reshape(N, n * N)
        ue = self._wG * (q - self._anchor)
        ke = math.exp(-0.5 * float(ue @ (q - self._anchor)))
        Ka = (-self._varG * ke * ue)[:, None]
        if self._eq:
            Ka = np.concatenate([Ka, self._varG * ke * (self._diag_wG - ue[:, None] * ue)], axis=1)
        Kss = self._torque_prior_block(q, v, a)
        Z = self._solve_L(np.concatenate([Kx, Ka], axis=1).T)  # the transpose of a C array is Fortran-ordered
        return posterior_covariance(Kss, Z) + self._discrepancy

    def _jax_covariance(self):
        """Whether the covariances go through the JAX model (the parts this NumPy port lacks)."""
        return (self._SU is not None or self._per_entry
                or self.dissipation_kind not in (None, "viscous", "viscous_coulomb"))

    def torque_prior_variance(self, q, v, vdot):
        """Prior covariance of the GP part of ``τ(q, q̇, q̈)`` (N, N): ``k**``, before any data.

        The posterior :meth:`torque_variance` is at most this (entrywise on the diagonal), so the
        ratio of the two diagonals, in [0, 1], says how much of the prior uncertainty the data left.
        """
        if self._jax_covariance():
            return self._model().torque_prior_variance(q, v, vdot)
        return self._batch(self._torque_prior_block, ("q", "v", "vdot"), q, v, vdot)

    def torque_variance(self, q, v, vdot):
        """Posterior covariance of ``τ(q, q̇, q̈)`` (N, N): ``k** - k*ᵀ (K + Σ_n)⁻¹ k*`` in NumPy.

        ``k*`` is the closed-form cross-covariance with the training torques and the anchor's virtual
        observations, whitened by the model's cached Cholesky factor (one triangular solve with
        ``N`` right-hand sides), plus the model-discrepancy term ``diag δ²`` where the model has one.
        Dissipation kinds other than None/viscous/viscous-Coulomb, the elastic energy and the
        per-entry kernels go through the JAX model.
        """
        if self._jax_covariance():
            return self._model().torque_variance(q, v, vdot)
        X = self._single_states((q, v, vdot)) if self._solve_L is not None else None
        if X is not None:  # the Drake hot path: one finite single state
            return self._one_torque_variance(*X)
        if self._solve_L is None:
            from scipy.linalg.blas import dtrsm

            self._L = np.array(self.posterior.cholesky, dtype=float, order="C")  # numba: writable, row by row
            L = np.asfortranarray(self.posterior.cholesky)  # BLAS trsm: L⁻¹ B, B (n_tot, N) Fortran-ordered
            self._solve_L = lambda B: dtrsm(1.0, L, B, lower=1)
        return self._batch(self._one_torque_variance, ("q", "v", "vdot"), q, v, vdot)

    def forward_dynamics(self, q, v, tau):
        def one(q, v, tau):
            M, Cv, g = self._one_terms(q, v)
            return np.linalg.solve(M, tau - Cv - g - self._one_dissipation(q, v))
        return self._batch(one, ("q", "v", "tau"), q, v, tau)

    def __repr__(self):
        return (f"CompiledLagrangianGP(num_dof={self.num_dof}, num_samples={self._n}, "
                f"dissipation={self.dissipation_kind!r}, prior={type(self.posterior.prior).__name__ if self.prior else None})")
