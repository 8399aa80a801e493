"""``MomentumObserver``: generalized-momentum observer of external joint torques (static or Σ-adaptive).

Seed ``001_4e261a0bf7300cac.txt``, "L-GP-based Momentum Observers" (Evangelisti & Hirche,
IEEE T-RO 40, 2024): with the model's momentum ``p = M^(q) qd``::

    dp^/dt = tau_m - g^(q) + C^(q, qd)^T qd - tau^_f(q, qd) + r,
    r      = K_O (p - p^),                       p^(0) = p(0),

i.e. ``r = K_O [p - p(0) - ∫ (tau_m + C^T qd - g - tau_f + r) dt]``. The continuous state is
``p^`` (N). With an exact model, ``dp/dt = tau_m + tau_ext - g + C^T qd - tau_f`` so
``dr/dt = K_O (tau_ext - r)``: a first-order low pass of the external torque with bandwidth
``K_O``, e.g. ``r(t) = (1 - exp(-K_O t)) tau_ext`` after a step at ``t = 0`` (tested).

**Σ-adaptive gain** (``adaptive=True``). Where the L-GP posterior covariance of the torque
``Σ_τ = model.torque_variance(q, qd, qdd^)`` is large, the model error that leaks into ``r``
is large too, so the gain is lowered there::

    K_O(Σ_τ) = K_0 (I + Σ_τ / σ_ref²)^{-1}

(``σ_ref`` = ``reference_std``, N m: where the posterior std is ``σ_ref`` the gain is halved;
for ``Σ_τ -> 0`` it is ``K_0``). The acceleration at which the covariance is evaluated is the
model's ``qdd^ = forward_dynamics(q, qd, tau_m)``; hence the adaptive observer has direct
feedthrough from ``"tau"`` (declared), the static one only from ``"state"`` -- unless
``gain_update_period`` makes the adaptive gain a periodically updated discrete state (cheaper
when ``Σ_τ`` is expensive; then no feedthrough from ``"tau"`` either). A model without
``torque_variance`` (a parametric ``MultibodyModel``) falls back to the static gain. Our
reading of the slide's ``dr/dt = K_O(Σ_τ)(dp/dt - dp^/dt)``: we keep the algebraic form
``r = K_O(Σ_τ(t)) (p - p^)``, identical for a constant gain and free of the unmeasured ``dp/dt``.

Ports: inputs ``"state"`` ``[q; qd]`` (2N), ``"tau"`` motor torque (N); outputs
``"tau_ext_estimate"`` ``r`` (N), ``"gain"`` (the N diagonal entries of ``K_O`` in use) and
``"status"`` ``[nonfinite_flag, count]``. A non-finite input is reported and the last finite
input held. Call :meth:`set_initial_state` to start ``p^(0) = p(0)`` when the arm is not at rest.
"""

from __future__ import annotations

import warnings

import numpy as np
from pydrake.systems.framework import LeafSystem

from ._protocol import NonFiniteGuard, gain_matrix, resolve_model

__all__ = ["MomentumObserver"]


class MomentumObserver(LeafSystem):
    """Generalized-momentum observer (see the module docstring).

    Args:
      model: model protocol with ``mass_matrix``, ``gravity``, ``coriolis_matrix`` (and
        optionally ``dissipation``, ``torque_variance``, ``compile``).
      gain: ``K_0``, a scalar, (N,) diagonal or (N, N) matrix (1/s).
      adaptive: use the Σ-adaptive gain when the model has ``torque_variance``.
      reference_std: ``σ_ref`` in N m for the adaptive gain (default 0.1).
      gain_update_period: None (default): the adaptive gain is evaluated at every call; a
        period ``T_s`` in s: it is a discrete state updated every ``T_s`` from the inputs (a
        posterior covariance can cost milliseconds), and the outputs then have no direct
        feedthrough from ``"tau"``.
    """

    def __init__(self, model, gain, adaptive=False, *, reference_std=0.1, gain_update_period=None):
        super().__init__()
        self._evaluator, n = resolve_model(model, required=("mass_matrix", "gravity",
                                                            "coriolis_matrix"))
        self._model = model
        self._n = n
        self._k0 = gain_matrix(gain, n, "gain")
        if not np.all(np.linalg.eigvals(self._k0).real > 0):
            raise ValueError(f"gain: expected a positive definite K_O, found eigenvalues "
                             f"{np.linalg.eigvals(self._k0)}")
        reference_std = float(reference_std)
        if not (np.isfinite(reference_std) and reference_std > 0):
            raise ValueError(f"reference_std: expected a positive finite std (N m), found {reference_std}")
        self._inv_ref_var = 1.0 / reference_std**2
        self._variance = getattr(self._evaluator, "torque_variance", None)
        if self._variance is None:
            self._variance = getattr(model, "torque_variance", None)
        if adaptive and self._variance is None:
            warnings.warn(f"MomentumObserver: {type(model).__name__} has no torque_variance; "
                          "adaptive=True falls back to the static gain", stacklevel=2)
        self.adaptive = bool(adaptive) and self._variance is not None
        self._dissipation = getattr(self._evaluator, "dissipation", None)
        self._guard = NonFiniteGuard("MomentumObserver")
        self._last_x = np.zeros(2 * n)
        self._last_tau = np.zeros(n)

        self.DeclareContinuousState(n)
        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._tau_port = self.DeclareVectorInputPort("tau", n)
        prereq = {self.xc_ticket(), self.input_port_ticket(self._state_port.get_index())}
        self._periodic = None
        if self.adaptive and gain_update_period is not None:
            period = float(gain_update_period)
            if not (np.isfinite(period) and period > 0):
                raise ValueError(f"gain_update_period: expected a positive period (s), found {period}")
            self._periodic = self.DeclareDiscreteState(self._k0.reshape(-1))
            self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update_gain)
            prereq.add(self.xd_ticket())
        elif self.adaptive:
            prereq.add(self.input_port_ticket(self._tau_port.get_index()))
        self.DeclareVectorOutputPort("tau_ext_estimate", n, self._calc_estimate,
                                     prerequisites_of_calc=prereq)
        self.DeclareVectorOutputPort("gain", n, self._calc_gain, prerequisites_of_calc=prereq)
        self.DeclareVectorOutputPort(
            "status", 2, self._calc_status,
            prerequisites_of_calc={self.input_port_ticket(self._state_port.get_index()),
                                   self.input_port_ticket(self._tau_port.get_index())})

    @property
    def num_dof(self):
        return self._n

    @property
    def nonfinite_count(self):
        return self._guard.count

    def set_initial_state(self, context, x0):
        """Set ``p^(0) = M^(q0) qd0`` in this observer's ``context`` (so ``r(0) = 0``)."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (2 * self._n,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0: expected finite shape ({2 * self._n},), found {x0.shape}")
        p0 = self._evaluator.mass_matrix(x0[:self._n]) @ x0[self._n:]
        context.SetContinuousState(p0)

    # --- the observer --------------------------------------------------------------------
    def gain_matrix(self, x, tau_m):
        """``K_O`` (N, N) at state ``x`` and motor torque ``tau_m``."""
        if not self.adaptive:
            return self._k0
        n = self._n
        q, qd = x[:n], x[n:]
        qdd = self._evaluator.forward_dynamics(q, qd, tau_m)
        sigma = np.asarray(self._variance(q, qd, qdd), dtype=float).reshape(n, n)
        return self._k0 @ np.linalg.inv(np.eye(n) + self._inv_ref_var * sigma)

    def residual(self, x, tau_m, p_hat):
        """``r = K_O (M^(q) qd - p^)``."""
        n = self._n
        p = self._evaluator.mass_matrix(x[:n]) @ x[n:]
        return self.gain_matrix(x, tau_m) @ (p - p_hat)

    def _inputs(self, context):
        x = self._state_port.Eval(context)
        tau = self._tau_port.Eval(context)
        if self._guard.check(state=x, tau=tau):
            self._last_x, self._last_tau = np.array(x), np.array(tau)
        return self._last_x, self._last_tau

    def _state_input(self, context):
        x = self._state_port.Eval(context)
        return x if np.all(np.isfinite(x)) else self._last_x

    def _current_gain(self, context):
        """``K_O`` in use: ``K_0``, the adaptive gain at the inputs, or its held discrete state."""
        if not self.adaptive:
            return self._k0
        if self._periodic is not None:
            return context.get_discrete_state(self._periodic).get_value().reshape(self._n, self._n)
        return self.gain_matrix(*self._inputs(context))

    def _update_gain(self, context, discrete_state):
        K = self.gain_matrix(*self._inputs(context))
        discrete_state.get_mutable_vector(self._periodic).SetFromVector(K.reshape(-1))

    def _calc_estimate(self, context, output):
        p_hat = context.get_continuous_state_vector().CopyToVector()
        x = self._state_input(context)
        n = self._n
        p = self._evaluator.mass_matrix(x[:n]) @ x[n:]
        output.SetFromVector(self._current_gain(context) @ (p - p_hat))

    def _calc_gain(self, context, output):
        output.SetFromVector(np.diag(self._current_gain(context)).copy())

    def _calc_status(self, context, output):
        x, tau = self._state_port.Eval(context), self._tau_port.Eval(context)
        finite = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(tau)))
        output.SetFromVector([0.0 if finite else 1.0, float(self._guard.count)])

    def DoCalcTimeDerivatives(self, context, derivatives):
        n, ev = self._n, self._evaluator
        x, tau = self._inputs(context)
        p_hat = context.get_continuous_state_vector().CopyToVector()
        q, qd = x[:n], x[n:]
        r = self._current_gain(context) @ (ev.mass_matrix(q) @ qd - p_hat)
        dp_hat = tau - ev.gravity(q) + ev.coriolis_matrix(q, qd).T @ qd + r
        if self._dissipation is not None:
            dp_hat = dp_hat - self._dissipation(q, qd)
        derivatives.get_mutable_vector().SetFromVector(dp_hat)
