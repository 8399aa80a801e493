"""Test doubles shared by several test modules (pytest puts this folder on ``sys.path``)."""

import numpy as np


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
