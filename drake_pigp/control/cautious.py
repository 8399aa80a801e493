"""Cautious MPC (Hewing, Kabzan and Zeilinger 2019): RTI with the state box tightened by the
learned model's propagated uncertainty.

Each step linearises the prediction model about the guess (the previous plan shifted, as in
:class:`~drake_pigp.control.RealTimeIteration`), takes the model's torque covariance
``Σ_τ,k = Σ_τ(x̄_k, ū_k)`` (an L-GP's posterior covariance of the torque at
``(q̄_k, v̄_k, a(q̄_k, v̄_k, ū_k))``; :meth:`~drake_pigp.control.ModelDynamics.torque_covariance`),
maps it to the additive state disturbance of the discrete step through the step's Jacobian with
respect to the torque,

    Σ_w,k = B_k Σ_τ,k B_kᵀ,   B_k = ∂Φ_h/∂τ (x̄_k, ū_k)

(a torque error ``δτ`` held over the period enters the discrete map exactly as an input change
``δu`` does, so this is the first-order effect of the model's torque error over the period,
the integrator's own chain rule included), propagates ``Σ_{k+1} = A_k Σ_k A_kᵀ + Σ_w,k`` from
``Σ_0`` (zero for an exact measurement, else the measurement's covariance) and tightens each state-box row at stage ``k = 1..N`` by
``Φ⁻¹(level) sqrt(Σ_k[j, j])`` (:func:`~drake_pigp.control.tightening.tighten_box`), set in
place on the program's state box (``set_bounds``). The QP is then RTI's. The covariance is
evaluated about the guess, not optimised over (the paper's "cautious" constraints with the
variance of the previous plan; an uncertainty cost is not included).

Intersample (``intersample=True``): the box holds at the sample times, the plant moves between
them. Over a period the position is ``q(t_k + s) = q_k + s v_k + s² a / 2`` for an acceleration
``a`` held over it, whose excess over the chord between ``q_k`` and ``q_{k+1}`` is
``a s (h - s) / 2 ≤ h² |a| / 8``. With ``a_k = (v̄_{k+1} - v̄_k) / h`` the plan's acceleration
over stage ``k`` (joint ``j``), each position row ``j`` at stage ``k = 1..N`` is tightened further by
``h² max(|a_{k-1,j}|, |a_{k,j}|) / 8`` (the intervals on either side of the sample; stage ``N``
has only the first), a deterministic margin added to the probabilistic one. The system's
state is ``x = [q; v]`` with ``nq = nx / 2`` positions (a ``ModelDynamics``).
"""

from __future__ import annotations

import numpy as np

from .rti import RealTimeIteration
from .tightening import _level, propagate_covariance, tighten_box

__all__ = ["CautiousRealTimeIteration"]


class CautiousRealTimeIteration(RealTimeIteration):
    """RTI on the OCP with its state box tightened per stage at ``level`` (module docstring).

    Args:
        ocp: an :class:`~drake_pigp.control.OptimalControlProblem` whose dynamics have
            ``torque_covariance(X, U)`` (a :class:`~drake_pigp.control.ModelDynamics`) and
            whose ``x_bounds`` is bounded.
        level: one-sided per-row satisfaction probability in (0, 1).
        solver, solver_options, initial_iterations: :class:`RealTimeIteration`'s.
        torque_noise_covariance: ``(nu, nu)`` a known input (process) noise covariance added to
            the model's ``Σ_τ`` at every stage (``None``: none).
        initial_covariance: ``(nx, nx)`` ``Σ_0``, the measurement's error covariance (``None``:
            zeros, a noise-free measurement).
        intersample: add the intersample margin ``h² |a| / 8`` to the position rows (module
            docstring).

    Nothing is kept between steps (the margins depend on the guess only); :meth:`tightened_bounds`
    gives the bounds for any plan.
    """

    def __init__(self, ocp, level=0.95, solver=None, solver_options=None, initial_iterations=10, *,
                 torque_noise_covariance=None, initial_covariance=None, intersample=False):
        super().__init__(ocp, solver, solver_options, initial_iterations=initial_iterations)
        nu = ocp.num_inputs
        if torque_noise_covariance is None:
            noise = np.zeros((nu, nu))
        else:
            noise = np.asarray(torque_noise_covariance, dtype=float)
            if noise.shape != (nu, nu) or not np.all(np.isfinite(noise)) or \
                    np.linalg.eigvalsh(0.5 * (noise + noise.T)).min() < -1e-12:
                raise ValueError(f"torque_noise_covariance: expected a finite PSD ({nu}, {nu}) matrix, found "
                                 f"shape {noise.shape}")
        self.torque_noise_covariance = noise
        nx = ocp.num_states
        S0 = np.zeros((nx, nx)) if initial_covariance is None else np.asarray(initial_covariance, dtype=float)
        if S0.shape != (nx, nx) or not np.all(np.isfinite(S0)) or np.linalg.eigvalsh(0.5 * (S0 + S0.T)).min() < -1e-12:
            raise ValueError(f"initial_covariance: expected a finite PSD ({nx}, {nx}) matrix, found shape {S0.shape}")
        self.initial_covariance = S0
        if not callable(getattr(ocp.dynamics, "torque_covariance", None)):
            raise TypeError("ocp: expected dynamics with torque_covariance(X, U) (a ModelDynamics), found "
                            f"{type(ocp.dynamics).__name__}")
        if not ocp.x_bounds.is_bounded:
            raise ValueError("ocp: the cautious MPC tightens x_bounds; expected a bounded state box, found none")
        self.level = _level(level)
        if not isinstance(intersample, (bool, np.bool_)):
            raise TypeError(f"intersample: expected a bool, found {type(intersample).__name__}")
        self.intersample = bool(intersample)

    def state_covariances(self, Xg, Ug, A=None, B=None, torque_covariance=None):
        """``Σ_0..Σ_N`` (N+1, nx, nx) along the plan ``(Xg, Ug)`` (``A``, ``B`` its Jacobians and
        ``torque_covariance`` the model's ``Σ_τ,k`` (N, nu, nu) at its stages, computed when not
        given)."""
        dyn = self.ocp.dynamics
        if A is None or B is None:
            A, B, _ = dyn.linearize(Xg[:-1], Ug)
        if torque_covariance is None:
            torque_covariance = dyn.torque_covariance(Xg[:-1], Ug)
        S_tau = torque_covariance + self.torque_noise_covariance
        W = np.einsum("kij,kjl,kml->kim", B, S_tau, B)
        return propagate_covariance(A, W, self.initial_covariance)

    def tightened_bounds(self, Xg, Ug, A=None, B=None, torque_covariance=None):
        """``(lower, upper)`` (N, nx) of the state box on ``x_1..x_N`` for the plan ``(Xg, Ug)``
        (the optional arguments: :meth:`state_covariances`')."""
        S = self.state_covariances(Xg, Ug, A, B, torque_covariance)
        lo, hi = tighten_box(self.ocp.x_bounds.lower, self.ocp.x_bounds.upper, S[1:], self.level)
        if not self.intersample:
            return lo, hi
        extra = self.intersample_margins(Xg)
        nq = extra.shape[1]
        lo_q, hi_q = lo[:, :nq] + extra, hi[:, :nq] - extra
        crossed = lo_q > hi_q
        with np.errstate(invalid="ignore"):  # -inf + inf on unbounded rows: never crossed, never used
            mid = 0.5 * (lo[:, :nq] + hi[:, :nq])
        lo[:, :nq] = np.where(crossed, mid, lo_q)  # infinite bounds stay infinite
        hi[:, :nq] = np.where(crossed, mid, hi_q)
        return lo, hi

    def intersample_margins(self, Xg):
        """``h² max(|a_{k-1}|, |a_k|) / 8`` (N, nq) for the positions at stages ``1..N`` of the plan
        ``Xg`` (N+1, nx), ``a_k = (v̄_{k+1} - v̄_k) / h`` (module docstring)."""
        Xg = np.asarray(Xg, dtype=float)
        nq, h = Xg.shape[1] // 2, float(self.ocp.period)
        excess = h * h * np.abs(np.diff(Xg[:, nq:], axis=0) / h) / 8.0  # per interval k = 0..N-1
        return np.maximum(excess, np.vstack([excess[1:], np.zeros((1, nq))]))

    def _linearize(self, Xg, Ug):
        """RTI's linearisation and the model's ``Σ_τ,k`` at the same stage points, the forward
        dynamics evaluated once for both (:meth:`~drake_pigp.control.ModelDynamics.linearize_with_torque_covariance`
        where the dynamics have it)."""
        dyn = self.ocp.dynamics
        both = getattr(dyn, "linearize_with_torque_covariance", None)
        if both is None:
            return dyn.linearize(Xg[:-1], Ug), dyn.torque_covariance(Xg[:-1], Ug)
        A, B, X1, S_tau = both(Xg[:-1], Ug)
        return (A, B, X1), S_tau

    def _update_constraints(self, guess, A, B, torque_covariance):
        """The state box tightened along the linearisation about ``guess`` (:meth:`tightened_bounds`,
        with the torque covariance of :meth:`_linearize`), set in place on the program's
        state-bound constraint."""
        lo, hi = self.tightened_bounds(*guess, A, B, torque_covariance)
        self.program.state_bounds.evaluator().set_bounds(lo.ravel(), hi.ravel())
