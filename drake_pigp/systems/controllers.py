"""``AugmentedPDController``: the seed's model-based tracking law for any model of the protocol.

Seed ``001_4e261a0bf7300cac.txt``, "L-GP-based Tracking Control", augmented PD law::

    tau = M^(q) vdot_d + C^(q, v) v_d + g^(q) + tau^_f(q, v_d) - K_p e - K_d edot,
    e = q - q_d,  edot = v - v_d.

The learned dissipation ``tau^_f`` is added where the model has ``dissipation``; it is evaluated
at the desired velocity (``dissipation_at="desired"``, default; the error then adds ``D edot``
damping) or at the measured one (``"measured"``). With an exact model the closed loop is
``M eddot + (C + K_d [+ D]) edot + K_p e = 0`` (passivity-based; ``e = 0`` is an exponentially
stable solution and, started on the reference, the arm stays on it).

``C^(q, v) v_d`` is computed without forming ``C``: for a bias term that is the Christoffel
quadratic form ``b(q, v) = C(q, v) v = Gamma_q(v, v)`` (symmetric in its two slots),
polarization gives ``C(q, a) b = Gamma_q(a, b) = [b(q, a + b) - b(q, a - b)] / 4`` exactly —
two bias-term calls instead of the ``dM/dq`` tensor (``coriolis="polarization"``, default;
with a compiled model's ``dynamics_terms(q, v) -> (M, C v, g)`` the first call also yields ``M``
and ``g`` from one shared kernel evaluation). A model with ``control_terms(q, v, w) ->
(M, C(q, v) w, g)`` (the compiled ``LagrangianGP``) gives all three from one kernel pass.
``coriolis="matrix"`` uses ``model.coriolis_matrix(q, v) @ v_d`` instead.

Ports: inputs ``"state"`` ``[q; v]`` (2N), ``"desired_state"`` ``[q_d; v_d]`` (2N),
``"desired_acceleration"`` ``vdot_d`` (N); outputs ``"tau"`` (N, direct feedthrough from all three
inputs — a static law) and ``"status"`` ``[nonfinite, count]``. Non-finite inputs follow the
package's policy (:mod:`drake_pigp.systems._protocol`): the last finite torque is held (the law
at the last finite inputs, stored in the Context at every simulator step) and reported.
"""

from __future__ import annotations

from pydrake.systems.framework import LeafSystem

from ._protocol import ModelTerms, NonFinitePolicy, gain_matrix, renamed_keywords, resolve_model

__all__ = ["AugmentedPDController", "add_inverse_dynamics_actuation"]


class AugmentedPDController(LeafSystem):
    """Augmented PD tracking law (see the module docstring).

    Args:
      model: a model with ``mass_matrix``, ``bias_term``, ``gravity`` (optionally
        ``dissipation``, ``coriolis_matrix``, ``compile``), e.g. ``LagrangianGP`` or
        ``MultibodyModel``.
      kp, kd: gains, scalars or (N,) diagonals or (N, N) matrices (kept as (N, N) ``kp``, ``kd``).
      use_dissipation: add ``model.dissipation`` when the model has it (default True).
      dissipation_at: ``"desired"`` (``tau_f(q, v_d)``) or ``"measured"`` (``tau_f(q, v)``).
      coriolis: ``"polarization"`` (two bias-term calls) or ``"matrix"`` (``coriolis_matrix``).

    Context: the last finite inputs (discrete-state groups named like the input ports, the torque
    held while an input is non-finite is the law at them) and ``nonfinite_count``, updated by the
    per-step event of the non-finite-input policy.
    """

    def __init__(self, model, kp, kd, *, use_dissipation=True, dissipation_at="desired",
                 coriolis="polarization"):
        super().__init__()
        self._evaluator, n = resolve_model(model)
        self.model = model
        self._n = n
        self.kp = gain_matrix(kp, n, "kp")
        self.kd = gain_matrix(kd, n, "kd")
        if dissipation_at not in ("desired", "measured"):
            raise ValueError(f"dissipation_at: expected 'desired' or 'measured', found {dissipation_at!r}")
        if coriolis not in ("polarization", "matrix"):
            raise ValueError(f"coriolis: expected 'polarization' or 'matrix', found {coriolis!r}")
        if coriolis == "matrix" and not callable(getattr(self._evaluator, "coriolis_matrix", None)):
            raise TypeError(f"coriolis='matrix': {type(model).__name__} has no coriolis_matrix")
        self.use_dissipation = bool(use_dissipation)
        self.dissipation_at = dissipation_at
        self.coriolis = coriolis
        self._dissipation = (getattr(self._evaluator, "dissipation", None)
                             if use_dissipation else None)
        self._model_terms = ModelTerms(self._evaluator)  # (M, C(q, v) v_d, g), cheapest path

        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._desired_port = self.DeclareVectorInputPort("desired_state", 2 * n)
        self._accel_port = self.DeclareVectorInputPort("desired_acceleration", n)
        self._policy = NonFinitePolicy(self, [self._state_port, self._desired_port, self._accel_port])
        self._tau = self._policy.hold_law("tau", n, self.control_law)
        self.DeclareVectorOutputPort("tau", n, self._calc_tau, prerequisites_of_calc=self._tau.tickets)
        self._policy.declare_status_port()

    @property
    def num_dof(self):
        return self._n

    def nonfinite_count(self, context):
        """The steps with a non-finite input (or model torque) so far in this system's ``context``."""
        return self._policy.count(context)

    @renamed_keywords(qdd_d="vdot_d")
    def control_law(self, x, x_d, vdot_d):
        """The torque ``tau`` (N,) for state ``x``, desired state ``x_d`` and acceleration ``vdot_d``."""
        n, ev = self._n, self._evaluator
        q, v = x[:n], x[n:]
        q_d, v_d = x_d[:n], x_d[n:]
        if self.coriolis == "polarization":
            M, c_v_d, g = self._model_terms(q, v, v_d)
            tau = M @ vdot_d + c_v_d + g
        else:
            tau = ev.mass_matrix(q) @ vdot_d + ev.coriolis_matrix(q, v) @ v_d + ev.gravity(q)
        if self._dissipation is not None:
            tau = tau + self._dissipation(q, v_d if self.dissipation_at == "desired" else v)
        return tau - self.kp @ (q - q_d) - self.kd @ (v - v_d)

    def _calc_tau(self, context, output):
        output.SetFromVector(self._tau.value(context))


def add_inverse_dynamics_actuation(builder, plant, vdot_desired, time_step, implicit_damping=True):
    """Drive ``plant`` to the accelerations on the output port ``vdot_desired``: Drake's
    ``InverseDynamicsController`` (feedforward only) on the plant's state, plus, on a discrete
    plant (``time_step > 0``), ``h D vdot_d``. Returns the controller.

    Drake's discrete plant integrates the joint damping ``D`` implicitly,
    ``(M + h D)(v+ - v) = h (tau - C v + g - D v+)``, while the inverse dynamics compensate it
    explicitly (``tau_ID = M vdot_d + C v - g + D v``); with ``tau_ID`` alone the plant reaches
    ``v+ - v = h (M + h D)^-1 M vdot_d``, and ``tau_ID + h D vdot_d`` gives ``h vdot_d`` exactly.
    ``implicit_damping=False`` leaves the term out (tests). ``D``:
    :func:`drake_pigp.plants.joint_damping`.
    """
    import numpy as np
    from pydrake.systems.controllers import InverseDynamicsController
    from pydrake.systems.primitives import Adder, MatrixGain

    from ..plants.adapter import joint_damping

    nq = plant.num_positions()
    idc = builder.AddSystem(InverseDynamicsController(plant, np.zeros(nq), np.zeros(nq), np.zeros(nq), True))
    builder.Connect(vdot_desired, idc.get_input_port_desired_acceleration())
    builder.Connect(plant.get_state_output_port(), idc.get_input_port_estimated_state())
    builder.Connect(plant.get_state_output_port(), idc.get_input_port_desired_state())
    if time_step > 0 and implicit_damping:
        damping = builder.AddSystem(MatrixGain(time_step * np.diag(joint_damping(plant))))
        actuation = builder.AddSystem(Adder(2, nq))
        builder.Connect(vdot_desired, damping.get_input_port())
        builder.Connect(idc.get_output_port_control(), actuation.get_input_port(0))
        builder.Connect(damping.get_output_port(), actuation.get_input_port(1))
        builder.Connect(actuation.get_output_port(), plant.get_actuation_input_port())
    else:
        builder.Connect(idc.get_output_port_control(), plant.get_actuation_input_port())
    return idc
