"""Joint friction laws that a link-parameter model does not contain (NumPy, no Drake).

Seed ``001_4e261a0bf7300cac.txt`` ("L-GP-based Momentum Observers"): the drives of a real arm add
friction beside the links' viscous damping. The Stribeck-Coulomb law of one joint, as the torque
the friction takes from the drive (it adds to ``tau`` in the model protocol
``tau = M vdot + C v + g + tau_f``)::

    tau_fc(v) = (F_c + (F_s - F_c) exp(-(v / v_s)^2)) tanh(v / eps)

with Coulomb level ``F_c``, static (breakaway) level ``F_s``, Stribeck velocity ``v_s`` and the
width ``eps`` of the smooth sign (Olsson, Åström, Canudas de Wit, Gäfvert and Lischinsky 1998,
"Friction models and friction compensation", Eur. J. Control 4(3), eq. (2) with the tanh sign).
``F_s = F_c`` is a plain smooth Coulomb friction.

* :class:`StribeckCoulombFriction` -- the law, per joint.
* :class:`ModelWithFriction` -- a model of the protocol with the law added to its dissipation
  (parametric baselines and the exact model of a simulated arm whose drives have this friction).

In a simulation the law enters a plant as a generalized force: see
:class:`drake_pigp.systems.friction.JointFriction`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ModelWithFriction", "StribeckCoulombFriction"]


def _per_joint(name, value, allow_zero=True):
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.ndim != 1 or not np.all(np.isfinite(arr)) or np.any(arr < 0 if allow_zero else arr <= 0):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected finite per-joint values {bound} (scalar or (N,)), found {value!r}")
    return arr


def _positive_scalar(name, value):
    if np.ndim(value) != 0 or not (np.isfinite(float(value)) and float(value) > 0):
        raise ValueError(f"{name}: expected a finite scalar > 0, found {value!r}")
    return float(value)


class StribeckCoulombFriction:
    """``tau_fc(v) = (F_c + (F_s - F_c) exp(-(v / v_s)^2)) tanh(v / eps)`` per joint (module docstring).

    Args:
      coulomb: ``F_c`` (N m), scalar or (N,), >= 0.
      width: ``eps`` (rad/s) of the smooth sign ``tanh(v / eps)``, > 0.
      stribeck: ``F_s`` (N m), scalar or (N,), >= 0; None (default): ``F_c`` (no Stribeck peak).
      stribeck_velocity: ``v_s`` (rad/s), > 0.
    """

    def __init__(self, coulomb, width, stribeck=None, stribeck_velocity=0.1):
        self.coulomb = _per_joint("coulomb", coulomb)
        self.stribeck = self.coulomb if stribeck is None else _per_joint("stribeck", stribeck)
        if self.stribeck.shape != self.coulomb.shape and self.coulomb.size != 1 and self.stribeck.size != 1:
            raise ValueError(f"stribeck: expected the shape of coulomb {self.coulomb.shape}, "
                             f"found {self.stribeck.shape}")
        self.width = _positive_scalar("width", width)
        self.stribeck_velocity = _positive_scalar("stribeck_velocity", stribeck_velocity)

    def torque(self, v):
        """``tau_fc(v)``, the shape of ``v`` ((N,) or (batch, N)), in N m."""
        v = np.asarray(v, dtype=float)
        level = self.coulomb + (self.stribeck - self.coulomb) * np.exp(-(v / self.stribeck_velocity) ** 2)
        return level * np.tanh(v / self.width)

    def wrap(self, model):
        """``model`` with this friction added to its dissipation: a :class:`ModelWithFriction`."""
        return ModelWithFriction(model, self)

    def __repr__(self):
        return (f"StribeckCoulombFriction(coulomb={self.coulomb}, width={self.width:g}, "
                f"stribeck={self.stribeck}, stribeck_velocity={self.stribeck_velocity:g})")


class ModelWithFriction:
    """The model protocol of ``model`` with a friction law added to its dissipation.

    ``dissipation = model.dissipation(q, v) + friction.torque(v)``, ``inverse_dynamics`` adds the
    friction torque to ``tau`` (covariance unchanged), ``forward_dynamics`` subtracts it from the
    applied ``tau``; ``mass_matrix``, ``bias_term``, ``gravity`` and ``coriolis_matrix`` are the
    model's. ``compile()`` compiles the model and keeps the friction.

    Args:
      model: a model of the protocol (``num_dof``, ``mass_matrix``, ``bias_term``, ``gravity``,
        ``coriolis_matrix``, ``dissipation``, ``inverse_dynamics``, ``forward_dynamics``).
      friction: an object with ``torque(v)``, e.g. :class:`StribeckCoulombFriction`.
    """

    def __init__(self, model, friction):
        if not callable(getattr(friction, "torque", None)):
            raise TypeError(f"friction: expected an object with torque(v), found {type(friction).__name__}")
        self.model = model
        self.friction = friction
        self.num_dof = model.num_dof

    def mass_matrix(self, q):
        return self.model.mass_matrix(q)

    def bias_term(self, q, v):
        return self.model.bias_term(q, v)

    def gravity(self, q):
        return self.model.gravity(q)

    def coriolis_matrix(self, q, v):
        return self.model.coriolis_matrix(q, v)

    def dissipation(self, q, v):
        return self.model.dissipation(q, v) + self.friction.torque(v)

    def inverse_dynamics(self, q, v, vdot):
        tau, cov = self.model.inverse_dynamics(q, v, vdot)
        return tau + self.friction.torque(v), cov

    def forward_dynamics(self, q, v, tau):
        return self.model.forward_dynamics(q, v, np.asarray(tau) - self.friction.torque(v))

    def compile(self):
        """The compiled model (if it compiles) with the same friction."""
        compile_model = getattr(self.model, "compile", None)
        return ModelWithFriction(compile_model() if callable(compile_model) else self.model, self.friction)

    def __repr__(self):
        return f"ModelWithFriction({self.model!r}, {self.friction!r})"
