"""``AugmentedPDController``: the seed's model-based tracking law for any model of the protocol.

Seed ``001_4e261a0bf7300cac.txt``, "L-GP-based Tracking Control", augmented PD law::

    tau = M^(q) qdd_d + C^(q, qd) qd_d + g^(q) + tau^_f(q, qd_d) - K_p e - K_d edot,
    e = q - q_d,  edot = qd - qd_d.

The learned dissipation ``tau^_f`` is added where the model has ``dissipation``; it is evaluated
at the desired velocity (``dissipation_at="desired"``, default; the error then adds ``D edot``
damping) or at the measured one (``"measured"``). With an exact model the closed loop is
``M edd + (C + K_d [+ D]) edot + K_p e = 0`` (passivity-based; ``e = 0`` is an exponentially
stable solution and, started on the reference, the arm stays on it).

``C^(q, qd) qd_d`` is computed without forming ``C``: for a bias term that is the Christoffel
quadratic form ``b(q, v) = C(q, v) v = Gamma_q(v, v)`` (symmetric in its two slots),
polarization gives ``C(q, a) b = Gamma_q(a, b) = [b(q, a + b) - b(q, a - b)] / 4`` exactly —
two bias-term calls instead of the ``dM/dq`` tensor (``coriolis="polarization"``, default;
with a compiled model's ``dynamics_terms(q, v) -> (M, C v, g)`` the first call also yields ``M``
and ``g`` from one shared kernel evaluation). A model with ``control_terms(q, v, w) ->
(M, C(q, v) w, g)`` (the compiled ``LagrangianGP``) gives all three from one kernel pass.
``coriolis="matrix"`` uses ``model.coriolis_matrix(q, qd) @ qd_d`` instead.

Ports: inputs ``"state"`` ``[q; qd]`` (2N), ``"desired_state"`` ``[q_d; qd_d]`` (2N),
``"desired_acceleration"`` ``qdd_d`` (N); outputs ``"tau"`` (N, direct feedthrough from all three
inputs — a static law) and ``"status"`` ``[nonfinite_flag, count]``. On a non-finite input the
last finite torque is held and reported.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

from ._protocol import NonFiniteGuard, gain_matrix, resolve_model

__all__ = ["AugmentedPDController"]


class AugmentedPDController(LeafSystem):
    """Augmented PD tracking law (see the module docstring).

    Args:
      model: a model with ``mass_matrix``, ``bias_term``, ``gravity`` (optionally
        ``dissipation``, ``coriolis_matrix``, ``compile``), e.g. ``LagrangianGP`` or
        ``MultibodyModel``.
      kp, kd: gains, scalars or (N,) diagonals or (N, N) matrices.
      use_dissipation: add ``model.dissipation`` when the model has it (default True).
      dissipation_at: ``"desired"`` (``tau_f(q, qd_d)``) or ``"measured"`` (``tau_f(q, qd)``).
      coriolis: ``"polarization"`` (two bias-term calls) or ``"matrix"`` (``coriolis_matrix``).
    """

    def __init__(self, model, kp, kd, *, use_dissipation=True, dissipation_at="desired",
                 coriolis="polarization"):
        super().__init__()
        self._evaluator, n = resolve_model(model)
        self._model = model
        self._n = n
        self._kp = gain_matrix(kp, n, "kp")
        self._kd = gain_matrix(kd, n, "kd")
        if dissipation_at not in ("desired", "measured"):
            raise ValueError(f"dissipation_at: expected 'desired' or 'measured', found {dissipation_at!r}")
        if coriolis not in ("polarization", "matrix"):
            raise ValueError(f"coriolis: expected 'polarization' or 'matrix', found {coriolis!r}")
        if coriolis == "matrix" and not callable(getattr(self._evaluator, "coriolis_matrix", None)):
            raise TypeError(f"coriolis='matrix': {type(model).__name__} has no coriolis_matrix")
        self._dissipation = (getattr(self._evaluator, "dissipation", None)
                             if use_dissipation else None)
        self._dissipation_at_desired = dissipation_at == "desired"
        self._polarization = coriolis == "polarization"
        # Optional fast path of compiled models: dynamics_terms(q, v) -> (M, C(q, v) v, g).
        self._terms = getattr(self._evaluator, "dynamics_terms", None)
        # Faster still: control_terms(q, v, w) -> (M, C(q, v) w, g) in one pass (compiled L-GP).
        self._control_terms = getattr(self._evaluator, "control_terms", None)
        self._guard = NonFiniteGuard("AugmentedPDController")
        self._last_tau = np.zeros(n)

        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._desired_port = self.DeclareVectorInputPort("desired_state", 2 * n)
        self._accel_port = self.DeclareVectorInputPort("desired_acceleration", n)
        inputs = {self.input_port_ticket(p.get_index())
                  for p in (self._state_port, self._desired_port, self._accel_port)}
        self.DeclareVectorOutputPort("tau", n, self._calc_tau, prerequisites_of_calc=inputs)
        self.DeclareVectorOutputPort("status", 2, self._calc_status, prerequisites_of_calc=inputs)

    @property
    def num_dof(self):
        return self._n

    @property
    def nonfinite_count(self):
        return self._guard.count

    def control_law(self, x, x_d, qdd_d):
        """The torque ``tau`` (N,) for state ``x``, desired state ``x_d`` and acceleration ``qdd_d``."""
        n, ev = self._n, self._evaluator
        q, qd = x[:n], x[n:]
        q_d, qd_d = x_d[:n], x_d[n:]
        if self._polarization and self._control_terms is not None:
            # One shared kernel pass for (M, C(q, qd) qd_d, g) (bilinear Christoffel form).
            M, c_qd_d, g = self._control_terms(q, qd, qd_d)
            tau = M @ qdd_d + c_qd_d + g
        elif self._polarization and self._terms is not None:
            # One shared kernel pass for (M, b(q, qd + qd_d), g), one more for b(q, qd - qd_d).
            M, b_plus, g = self._terms(q, qd + qd_d)
            tau = M @ qdd_d + 0.25 * (b_plus - ev.bias_term(q, qd - qd_d)) + g
        else:
            if self._polarization:
                c_qd_d = 0.25 * (ev.bias_term(q, qd + qd_d) - ev.bias_term(q, qd - qd_d))
            else:
                c_qd_d = ev.coriolis_matrix(q, qd) @ qd_d
            tau = ev.mass_matrix(q) @ qdd_d + c_qd_d + ev.gravity(q)
        if self._dissipation is not None:
            tau = tau + self._dissipation(q, qd_d if self._dissipation_at_desired else qd)
        return tau - self._kp @ (q - q_d) - self._kd @ (qd - qd_d)

    def _inputs(self, context):
        return (self._state_port.Eval(context), self._desired_port.Eval(context),
                self._accel_port.Eval(context))

    def _calc_tau(self, context, output):
        x, x_d, qdd_d = self._inputs(context)
        if self._guard.check(state=x, desired_state=x_d, desired_acceleration=qdd_d):
            tau = self.control_law(x, x_d, qdd_d)
            if self._guard.check(model_torque=tau):
                self._last_tau = tau
        output.SetFromVector(self._last_tau)

    def _calc_status(self, context, output):
        finite = all(np.all(np.isfinite(a)) for a in self._inputs(context))
        output.SetFromVector([0.0 if finite else 1.0, float(self._guard.count)])
