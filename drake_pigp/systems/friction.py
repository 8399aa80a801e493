"""``JointFriction``: a friction law as the generalized force a ``MultibodyPlant`` feels.

Drake's joints carry viscous damping only; a drive's Coulomb or Stribeck friction
(:mod:`drake_pigp.plants.friction`) enters a continuous plant through its
``applied_generalized_force`` input port. This system computes that force from the plant's
state: ``tau = -friction.torque(v)`` (the friction opposes the motion; the protocol's
``tau_f = +friction.torque(v)`` is the torque spent on it).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import LeafSystem

__all__ = ["JointFriction"]


class JointFriction(LeafSystem):
    """Input ``"state"`` ``[q; v]`` (2N), output ``"tau"`` ``= -friction.torque(v)`` (N).

    Stateless; the output depends on the input only (direct feedthrough), so connect it from a
    plant's state output, whose value does not depend on the plant's inputs.

    Args:
      friction: an object with ``torque(v)`` returning (N,), e.g.
        :class:`drake_pigp.plants.friction.StribeckCoulombFriction`.
      num_dof: N, the number of generalized velocities (= positions).
    """

    def __init__(self, friction, num_dof):
        super().__init__()
        if not callable(getattr(friction, "torque", None)):
            raise TypeError(f"friction: expected an object with torque(v), found {type(friction).__name__}")
        n = int(num_dof)
        if n < 1:
            raise ValueError(f"num_dof: expected >= 1, found {num_dof}")
        self.friction = friction
        self.num_dof = n
        self._state = self.DeclareVectorInputPort("state", 2 * n)
        self.DeclareVectorOutputPort("tau", n, self._calc_tau,
                                     prerequisites_of_calc={self.input_port_ticket(self._state.get_index())})

    def _calc_tau(self, context, output):
        v = self._state.Eval(context)[self.num_dof:]
        output.SetFromVector(-np.asarray(self.friction.torque(v), dtype=float))
