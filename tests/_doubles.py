"""Test doubles shared by several test modules (pytest puts this folder on ``sys.path``)."""

import numpy as np
from pydrake.systems.framework import LeafSystem


class VarianceModel:
    """A model of the protocol plus a made-up posterior covariance Σ_τ = (0.1 + q_1²) I, for the
    Σ-adaptive observer's tests."""

    def __init__(self, model):
        self.num_dof = 2
        for name in ("mass_matrix", "bias_term", "gravity", "dissipation", "coriolis_matrix",
                     "forward_dynamics"):
            setattr(self, name, getattr(model, name))

    def torque_variance(self, q, v, vdot):
        return (0.1 + q[0] ** 2) * np.eye(2)


class SineReference(LeafSystem):
    """q_d = a sin t on both joints: outputs "desired_state" and "desired_acceleration"."""

    def __init__(self, amplitude=np.pi / 2):
        super().__init__()
        self.a = amplitude
        self.DeclareVectorOutputPort("desired_state", 4, self._state,
                                     prerequisites_of_calc={self.time_ticket()})
        self.DeclareVectorOutputPort("desired_acceleration", 2, self._accel,
                                     prerequisites_of_calc={self.time_ticket()})

    def _state(self, context, out):
        t = context.get_time()
        out.SetFromVector(np.r_[self.a * np.sin(t) * np.ones(2), self.a * np.cos(t) * np.ones(2)])

    def _accel(self, context, out):
        out.SetFromVector(-self.a * np.sin(context.get_time()) * np.ones(2))


def inverse_dynamics_samples(model, n, rng, box=1.0, noise=0.0):
    """``(q, v, vdot, tau)``: ``n`` states uniform in ``[-box, box]`` and the model's torques plus
    Gaussian noise of std ``noise`` (the L-GP tests' training and test data)."""
    q, v, a = (rng.uniform(-box, box, (n, model.num_dof)) for _ in range(3))
    tau = np.stack([model.inverse_dynamics(*x)[0] for x in zip(q, v, a)])
    return q, v, a, tau + noise * rng.standard_normal(tau.shape)
