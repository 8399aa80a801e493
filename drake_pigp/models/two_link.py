"""The planar two-link arm of uniform rods in closed form, with the model protocol (no Drake).

The same arm as :func:`drake_pigp.plants.make_two_link_plant` (seed ``001_4e261a0bf7300cac.txt``:
rods of mass ``m_i`` and length ``l_i``, centre of mass at ``l_c = l/2``, inertia ``I = m l^2/12``
about it, joints about the same horizontal axis, ``q = 0`` hanging down, ``q_2`` relative to link
1, viscous joint damping ``D = diag(d)``), as a parametric model that evaluates in a few flops
instead of nine ``MultibodyPlant`` calls. With the constants::

    a1 = m1 lc1^2 + I1 + m2 (l1^2 + lc2^2) + I2,   a2 = m2 l1 lc2,   a3 = m2 lc2^2 + I2,
    b1 = (m1 lc1 + m2 l1) g,                       b2 = m2 lc2 g,

the textbook Euler-Lagrange terms (e.g. Spong, Hutchinson & Vidyasagar, "Robot Modeling and
Control", sec. 6.4, the planar elbow manipulator) are::

    M(q) = [[a1 + 2 a2 cos q2, a3 + a2 cos q2], [a3 + a2 cos q2, a3]]
    C(q, v) = h [[v2, v1 + v2], [-v1, 0]],  h = -a2 sin q2      (Christoffel form)
    g(q) = [b1 sin q1 + b2 sin(q1 + q2), b2 sin(q1 + q2)] = dV/dq,
    V(q) = -b1 cos q1 - b2 cos(q1 + q2),   tau_f(q, v) = D v,

and ``C(q, v) w = h [v2 w1 + v1 w2 + v2 w2, -v1 w1]`` (bilinear and symmetric in ``(v, w)``).
``V`` has Drake's zero (``CalcPotentialEnergy``: the height of the centres of mass). The tests
check every method against ``MultibodyModel(make_two_link_plant(...))``.

:class:`TwoLinkModel` offers the protocol of :class:`drake_pigp.plants.MultibodyModel`
(``mass_matrix``, ``bias_term``, ``gravity``, ``dissipation``, ``coriolis_matrix``,
``mass_matrix_derivative``, ``potential_energy``, ``kinetic_energy``, ``inverse_dynamics``,
``forward_dynamics``; single states (2,) or a leading batch axis), ``compile()`` (the same for
trusted single states, unvalidated), the one-pass ``control_terms``/``projector_terms`` of the controllers, and
``closed_form`` (``("two_link", [a1, a2, a3, b1, b2, d1, d2])``) through which a compiled L-GP with
this prior fuses the projector law into one numba call (:func:`._lgp_numba.projector_law`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["TwoLinkModel"]


def _pair(value, name):
    arr = np.broadcast_to(np.asarray(value, dtype=float), (2,)).copy() if np.ndim(value) == 0 else \
        np.asarray(value, dtype=float)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected a finite scalar or (2,), found {value!r}")
    return arr


def two_link_parameters(masses, lengths, gravity, damping, as_pair):
    """The two-link's parameters checked: ``(masses, lengths, damping)`` as (2,) arrays through
    ``as_pair(value, name)`` and ``gravity`` as a float; masses and lengths positive, damping and
    gravity non-negative (one check for :class:`TwoLinkModel` and ``plants.make_two_link_plant``)."""
    m, length, d = as_pair(masses, "masses"), as_pair(lengths, "lengths"), as_pair(damping, "damping")
    if np.any(m <= 0):
        raise ValueError(f"masses: expected positive values, found {m}")
    if np.any(length <= 0):
        raise ValueError(f"lengths: expected positive values, found {length}")
    if np.any(d < 0):
        raise ValueError(f"damping: expected non-negative values, found {d}")
    gravity = float(gravity)
    if not (np.isfinite(gravity) and gravity >= 0):
        raise ValueError(f"gravity: expected a finite magnitude >= 0, found {gravity}")
    return m, length, d, gravity


class TwoLinkModel:
    """The planar two-link arm of uniform rods in closed form (module docstring).

    Args:
      masses: ``(m1, m2)`` kg (> 0). lengths: ``(l1, l2)`` m (> 0). gravity: ``g`` m/s^2 (>= 0).
      damping: ``(d1, d2)`` N m s/rad (>= 0), the joints' viscous damping.
    Defaults: the seed's unit arm, the same as :func:`drake_pigp.plants.make_two_link_plant`.
    """

    num_dof = 2

    def __init__(self, masses=(1.0, 1.0), lengths=(1.0, 1.0), gravity=10.0, damping=(1.0, 1.0)):
        m, length, d, gravity = two_link_parameters(masses, lengths, gravity, damping, _pair)
        self.masses, self.lengths, self.gravity_magnitude, self.joint_damping = m, length, gravity, d
        (m1, m2), (l1, l2) = m, length
        lc1, lc2 = 0.5 * l1, 0.5 * l2
        i1, i2 = m1 * l1 ** 2 / 12.0, m2 * l2 ** 2 / 12.0
        self._a1 = m1 * lc1 ** 2 + i1 + m2 * (l1 ** 2 + lc2 ** 2) + i2
        self._a2 = m2 * l1 * lc2
        self._a3 = m2 * lc2 ** 2 + i2
        self._b1 = (m1 * lc1 + m2 * l1) * gravity
        self._b2 = m2 * lc2 * gravity
        self._d1, self._d2 = float(d[0]), float(d[1])
        self.closed_form = ("two_link", np.array([self._a1, self._a2, self._a3, self._b1, self._b2,
                                                  self._d1, self._d2]))

    # --- single states (trusted 1-D floats) ------------------------------------------------------
    def _mass(self, q):
        c2 = math.cos(q[1])
        m12 = self._a3 + self._a2 * c2
        return np.array(((self._a1 + 2.0 * self._a2 * c2, m12), (m12, self._a3)))

    def _coriolis_product(self, q, v, w):
        """``C(q, v) w = h [v2 w1 + v1 w2 + v2 w2, -v1 w1]``, ``h = -a2 sin q2``."""
        h = -self._a2 * math.sin(q[1])
        return np.array((h * (v[1] * w[0] + v[0] * w[1] + v[1] * w[1]), -h * v[0] * w[0]))

    def _gravity(self, q):
        s12 = self._b2 * math.sin(q[0] + q[1])
        return np.array((self._b1 * math.sin(q[0]) + s12, s12))

    def _damping(self, v):
        return np.array((self._d1 * v[0], self._d2 * v[1]))

    def _coriolis(self, q, v):
        h = -self._a2 * math.sin(q[1])
        return np.array(((h * v[1], h * (v[0] + v[1])), (-h * v[0], 0.0)))

    def _mass_dot(self, q, v):
        """``dM/dt = -a2 sin q2 v2 [[2, 1], [1, 0]]``."""
        x = -self._a2 * math.sin(q[1]) * v[1]
        return np.array(((2.0 * x, x), (x, 0.0)))

    def _potential(self, q):
        return -self._b1 * math.cos(q[0]) - self._b2 * math.cos(q[0] + q[1])

    # --- the protocol ------------------------------------------------------------------------------
    def _batch(self, fn, names, *args):
        arrs = []
        for name, a in zip(names, args):
            if type(a) is not np.ndarray or a.dtype != np.float64:
                a = np.asarray(a, dtype=float)
            if a.shape[-1:] != (2,) or a.ndim > 2:
                raise ValueError(f"{name}: expected shape (2,) or (batch, 2), found {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{name}: expected finite values, found non-finite entries")
            arrs.append(a)
        if all(a.ndim == 1 for a in arrs):
            return fn(*arrs)
        if any(a.ndim != 2 or a.shape != arrs[0].shape for a in arrs):
            raise ValueError(f"{', '.join(names)}: expected all (2,) or all (batch, 2), "
                             f"found {[a.shape for a in arrs]}")
        outs = [fn(*row) for row in zip(*arrs)]
        if isinstance(outs[0], tuple):
            return tuple(np.stack(o) for o in zip(*outs))
        return np.stack(outs)

    def mass_matrix(self, q):
        """``M(q)`` (2, 2)."""
        return self._batch(self._mass, ("q",), q)

    def bias_term(self, q, v):
        """``C(q, v) v`` (2,)."""
        return self._batch(lambda q, v: self._coriolis_product(q, v, v), ("q", "v"), q, v)

    def gravity(self, q):
        """``g(q) = dV/dq`` (2,)."""
        return self._batch(self._gravity, ("q",), q)

    def dissipation(self, q, v):
        """``tau_f = D v`` (2,): the torque the joints' damping takes."""
        return self._batch(lambda q, v: self._damping(v), ("q", "v"), q, v)

    def coriolis_matrix(self, q, v):
        """Christoffel ``C(q, v)`` (2, 2); ``dM/dt - 2 C`` is skew-symmetric."""
        return self._batch(self._coriolis, ("q", "v"), q, v)

    def mass_matrix_derivative(self, q, v):
        """``dM/dt`` (2, 2) along ``v``."""
        return self._batch(self._mass_dot, ("q", "v"), q, v)

    def potential_energy(self, q):
        """``V(q)`` J (Drake's zero)."""
        return self._batch(lambda q: np.float64(self._potential(q)), ("q",), q)

    def kinetic_energy(self, q, v):
        """``1/2 v^T M(q) v`` J."""
        return self._batch(lambda q, v: np.float64(0.5 * v @ self._mass(q) @ v), ("q", "v"), q, v)

    def inverse_dynamics(self, q, v, vdot):
        """``(M vdot + C v + g + D v, zeros)``: the torque and its covariance (a parametric model)."""
        def one(q, v, a):
            tau = self._mass(q) @ a + self._coriolis_product(q, v, v) + self._gravity(q) + self._damping(v)
            return tau, np.zeros((2, 2))
        return self._batch(one, ("q", "v", "vdot"), q, v, vdot)

    def forward_dynamics(self, q, v, tau):
        """``vdot = M^-1 (tau - C v - g - D v)``."""
        def one(q, v, tau):
            rhs = tau - self._coriolis_product(q, v, v) - self._gravity(q) - self._damping(v)
            return np.linalg.solve(self._mass(q), rhs)
        return self._batch(one, ("q", "v", "tau"), q, v, tau)

    def compile(self):
        """The protocol for trusted single float states (2,), without the validation and batching of
        these methods (as ``MultibodyModel.compile()``): what a Drake callback and a compiled L-GP's
        prior call on every evaluation. The same values."""
        return _CompiledTwoLinkModel(self)

    def fused_projector_law(self, kp, kd, epsilon, use_dissipation=True):
        """The projector PD+ law of this model alone as one numba call (None without numba): the
        compiled L-GP's kernel (:func:`._lgp_numba.projector_law`) with no training points and a zero
        GP, so only this closed form remains. Returns ``law(x, x_d, vdot_d) -> [tau_static; e + edot]``
        (None where not finite) with ``law.with_gain``, as ``CompiledLagrangianGP.fused_projector_law``."""
        from drake_pigp.models import _lgp_numba

        if not _lgp_numba.enabled():
            return None
        N, z = 2, np.zeros(2)
        params = _lgp_numba.pack_projector_params(
            N, self.closed_form[1], wT=z, Sigma=np.zeros((N, N)), wG=z, anchor=z, ae_grad=z, viscous=z, kp=kp,
            kd=kd, var_G=0.0, ae_value=0.0, equilibrium=False, epsilon=epsilon, damping=bool(use_dissipation),
            prior_damping=True)
        _lgp_numba.warm_up(covariance=False)
        return _lgp_numba.bind_projector_law(np.zeros((5, 0, N)), np.zeros((3, 0, N * (N + 1) // 2)), params)

    # --- the controllers' one-pass terms (single states) ---------------------------------------------
    def control_terms(self, q, v, w):
        """``(M(q), C(q, v) w, g(q))`` (the augmented PD law's feedforward)."""
        return self._batch(lambda q, v, w: (self._mass(q), self._coriolis_product(q, v, w), self._gravity(q)),
                           ("q", "v", "w"), q, v, w)

    def projector_terms(self, q, v, w, e, edot):
        """``(M(q), C(q, v) w, g(q), g(e), D v, D edot)``: the projector PD+ law's model terms
        (trusted single float states, as the compiled L-GP's prior calls them)."""
        return (self._mass(q), self._coriolis_product(q, v, w), self._gravity(q), self._gravity(e),
                self._damping(v), self._damping(edot))

    def __repr__(self):
        def pair(a):
            return tuple(float(x) for x in a)

        return (f"TwoLinkModel(masses={pair(self.masses)}, lengths={pair(self.lengths)}, "
                f"gravity={self.gravity_magnitude}, damping={pair(self.joint_damping)})")


class _CompiledTwoLinkModel:
    """``TwoLinkModel.compile()``: the protocol on trusted single float states (2,), no validation."""

    num_dof = 2

    def __init__(self, model: TwoLinkModel):
        m = self._model = model
        self.closed_form = m.closed_form
        self.mass_matrix, self.gravity, self.coriolis_matrix = m._mass, m._gravity, m._coriolis
        self.mass_matrix_derivative = m._mass_dot
        self.projector_terms, self.fused_projector_law = m.projector_terms, m.fused_projector_law

    def bias_term(self, q, v):
        return self._model._coriolis_product(q, v, v)

    def dissipation(self, q, v):
        return self._model._damping(v)

    def potential_energy(self, q):
        return self._model._potential(q)

    def kinetic_energy(self, q, v):
        return 0.5 * v @ self._model._mass(q) @ v

    def control_terms(self, q, v, w):
        m = self._model
        return m._mass(q), m._coriolis_product(q, v, w), m._gravity(q)

    def inverse_dynamics(self, q, v, vdot):
        m = self._model
        tau = m._mass(q) @ vdot + m._coriolis_product(q, v, v) + m._gravity(q) + m._damping(v)
        return tau, np.zeros((2, 2))

    def forward_dynamics(self, q, v, tau):
        m = self._model
        return np.linalg.solve(m._mass(q), tau - m._coriolis_product(q, v, v) - m._gravity(q) - m._damping(v))

    def __repr__(self):
        return f"{self._model!r}.compile()"
