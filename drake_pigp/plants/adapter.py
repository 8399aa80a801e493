"""``MultibodyModel``: the model protocol of the project, evaluated by a ``MultibodyPlant``.

The model protocol is what every model of the project (parametric, learned, this adapter)
offers and every system consumes: ``num_dof``, ``mass_matrix(q)``, ``bias_term(q, v)``,
``gravity(q)``, ``dissipation(q, v)``, ``coriolis_matrix(q, v)``, ``potential_energy(q)``,
``kinetic_energy(q, v)``, ``inverse_dynamics(q, v, vdot)``
returning ``(tau, cov)`` (``cov`` zeros for a parametric model), ``forward_dynamics(q, v, tau)``
and optionally ``compile()`` (a cheap evaluator for Drake callbacks). It uses the convention of
the seed and of Drake::

    tau = M(q) vdot + C(q, v) v + g(q) + tau_f(q, v)

with Drake's ``M vdot + C v = tau_g + tau + tau_elements`` so ``g = -tau_g`` and ``tau_f`` is the
torque spent on the dissipative force elements (joint damping): ``tau_f = -tau_damping = +D v``.

* ``gravity(q)`` is the potential force ``dV/dq``: ``-CalcGravityGeneralizedForces`` minus the
  force elements (``CalcForceElementsContribution``) at ``v = 0``, i.e. gravity plus any
  conservative element such as a ``RevoluteSpring``; for a plant without springs it is exactly
  ``-CalcGravityGeneralizedForces``.
* ``dissipation(q, v)`` is the negated velocity-dependent remainder of the force elements
  (joint damping), so that the decomposition above is exact.
* ``coriolis_matrix(q, v)`` is the Christoffel form ``C_ij = sum_k Gamma_ijk v_k`` with
  ``Gamma_ijk = 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i)``; ``dM/dq`` comes from Drake's
  ``AutoDiffXd`` plant (``CalcMassMatrix`` with derivatives w.r.t. ``q``), so ``C v`` equals
  ``CalcBiasTerm`` and ``dM/dt - 2 C`` is skew-symmetric (both tested).

All methods take single states (1-D arrays); a leading batch axis is accepted and looped over.

:func:`set_rotor_inertia` puts reflected rotor inertias into a plant context, for
``MultibodyModel(plant, context)`` and for simulations.
"""

from __future__ import annotations

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JointActuatorIndex, JointIndex, MultibodyForces_

__all__ = ["MultibodyModel", "joint_damping", "set_rotor_inertia"]


def set_rotor_inertia(plant, context, rotor_inertia, gear_ratio=1.0):
    """Reflected rotor inertias in ``context``: ``M(q) += diag(rho^2 I_r)`` on the actuated joints.

    Drake adds each actuator's ``rotor_inertia`` times ``gear_ratio^2`` to the diagonal entry of
    its joint in ``CalcMassMatrix`` (the armature of a geared drive). One entry per actuator, in
    actuator order.

    Args:
      plant: a finalized ``MultibodyPlant``.
      context: a context of ``plant`` (modified).
      rotor_inertia: (num_actuators,) ``I_r`` in kg m^2, >= 0.
      gear_ratio: scalar or (num_actuators,) ``rho`` (default 1: ``I_r`` is the reflected inertia).
    """
    inertia = np.asarray(rotor_inertia, dtype=float)
    n = plant.num_actuators()
    if inertia.shape != (n,) or not np.all(np.isfinite(inertia) & (inertia >= 0)):
        raise ValueError(f"rotor_inertia: expected ({n},) finite values >= 0 (one per actuator), "
                         f"found {inertia!r}")
    ratio = np.broadcast_to(np.asarray(gear_ratio, dtype=float), (n,))
    for i in range(n):
        actuator = plant.get_joint_actuator(JointActuatorIndex(i))
        actuator.SetRotorInertia(context, float(inertia[i]))
        actuator.SetGearRatio(context, float(ratio[i]))


def _check(name, x, n):
    if type(x) is not np.ndarray or x.dtype != np.float64:
        x = np.asarray(x, dtype=float)
    if x.shape != (n,) and (x.ndim != 2 or x.shape[1] != n):
        raise ValueError(f"{name}: expected shape ({n},) or (batch, {n}), found {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: expected finite values, found non-finite entries")
    return x


def _batched(*names):
    """Decorator: validate the named arguments and loop a single-state method over a batch axis."""

    def wrap(fn):
        def method(self, *args):
            if len(args) != len(names):
                raise TypeError(f"{fn.__name__}: expected arguments {names}, found {len(args)}")
            n = self.num_dof
            arrs = [_check(name, a, n) for name, a in zip(names, args)]
            ndims = {a.ndim for a in arrs}
            if ndims == {1}:
                return fn(self, *arrs)
            batch = arrs[0].shape[0]
            if ndims != {2} or any(a.shape[0] != batch for a in arrs):
                raise ValueError(f"{', '.join(names)}: expected all ({n},) or all "
                                 f"(batch, {n}), found {[a.shape for a in arrs]}")
            outs = [fn(self, *row) for row in zip(*arrs)]
            if isinstance(outs[0], tuple):
                return tuple(np.stack(o) for o in zip(*outs))
            return np.stack(outs)

        method.__name__ = fn.__name__
        method.__doc__ = fn.__doc__
        return method

    return wrap


def joint_damping(plant, context=None):
    """The joints' viscous damping coefficients ``D`` (one per generalized velocity) of ``plant``, from
    ``context`` (default: the plant's default context)."""
    context = plant.CreateDefaultContext() if context is None else context
    D = np.zeros(plant.num_velocities())
    for i in range(plant.num_joints()):
        joint = plant.get_joint(JointIndex(i))
        if joint.num_velocities():
            start = joint.velocity_start()
            D[start:start + joint.num_velocities()] = joint.GetDampingVector(context)
    return D


class MultibodyModel:
    """The model protocol (``mass_matrix``, ``bias_term``, ``gravity``, ...) of a ``MultibodyPlant``.

    ``MultibodyModel(plant)`` wraps a finalized continuous plant whose generalized positions and
    velocities coincide (revolute/prismatic joints: ``num_positions == num_velocities``). The
    plant may carry wrong parameters: that is how the project builds parametric baselines.
    Evaluation uses one private context per scalar type (not thread-safe).

    ``context``: a context of ``plant`` whose *parameters* the model uses instead of the plant's
    defaults -- e.g. reflected rotor inertias (:func:`set_rotor_inertia`, which
    ``CalcMassMatrix`` adds to ``M``), masses or joint damping set in a
    simulation's context. It is copied (its state is ignored); later changes to it are not seen.
    """

    def __init__(self, plant: MultibodyPlant, context=None):
        if not isinstance(plant, MultibodyPlant):
            raise TypeError(f"plant: expected a pydrake MultibodyPlant, found {type(plant).__name__}")
        if not plant.is_finalized():
            raise ValueError("plant: expected a finalized MultibodyPlant, found one not finalized")
        if plant.num_positions() != plant.num_velocities():
            raise ValueError("plant: expected num_positions == num_velocities (no quaternion "
                             f"floating joints), found {plant.num_positions()} and {plant.num_velocities()}")
        self.plant = plant
        self.num_dof = plant.num_velocities()
        if context is None:
            self._context = plant.CreateDefaultContext()
        else:
            try:
                plant.ValidateContext(context)
            except (RuntimeError, TypeError) as err:
                raise ValueError(f"context: expected a context of this plant, found one that is "
                                 f"not ({err})") from err
            self._context = context.Clone()
        self._forces = MultibodyForces_[float](plant)
        self._ad_plant = plant.ToAutoDiffXd()
        self._ad_context = self._ad_plant.CreateDefaultContext()
        self._ad_context.SetTimeStateAndParametersFrom(self._context)
        self._n = self.num_dof
        self._zero = np.zeros(self._n)
        # Joint damping coefficients per velocity, and whether the plant has no force element
        # besides gravity (then tau_f = D v exactly; the compiled evaluator uses this shortcut).
        self.joint_damping = joint_damping(plant, self._context)
        self.only_joint_damping = plant.num_force_elements() == 1

    # --- internals -------------------------------------------------------------------------
    def _set(self, q, v=None):
        self.plant.SetPositions(self._context, q)
        self.plant.SetVelocities(self._context, self._zero if v is None else v)

    def _force_elements(self):
        self.plant.CalcForceElementsContribution(self._context, self._forces)
        return self._forces.generalized_forces().copy()

    def _mass_matrix_gradient(self, q):
        """``dM/dq`` as an (N, N, N) array ``[i, j, k] = dM_ij / dq_k`` (Drake AutoDiffXd)."""
        n = self._n
        self._ad_plant.SetPositions(self._ad_context, InitializeAutoDiff(q).reshape(-1))
        self._ad_plant.SetVelocities(self._ad_context, np.zeros(n, dtype=object) + AutoDiffXd(0.0))
        M_ad = self._ad_plant.CalcMassMatrix(self._ad_context)
        grad = ExtractGradient(M_ad.reshape(-1))  # (N*N, N)
        return grad.reshape(n, n, n)

    # --- the protocol ----------------------------------------------------------------------
    @_batched("q")
    def mass_matrix(self, q):
        """``M(q)`` (N, N), symmetric positive definite (``CalcMassMatrix``)."""
        self._set(q)
        return self.plant.CalcMassMatrix(self._context)

    @_batched("q", "v")
    def bias_term(self, q, v):
        """``C(q, v) v`` (N,) (``CalcBiasTerm``)."""
        self._set(q, v)
        return self.plant.CalcBiasTerm(self._context)

    @_batched("q")
    def gravity(self, q):
        """``g(q) = dV/dq`` (N,): ``-CalcGravityGeneralizedForces`` minus the force elements at ``v = 0`` (springs)."""
        self._set(q)
        return -self.plant.CalcGravityGeneralizedForces(self._context) - self._force_elements()

    @_batched("q")
    def potential_energy(self, q):
        """``V(q)`` [J] (``CalcPotentialEnergy``: gravity and conservative force elements), ``dV/dq = gravity(q)``."""
        self._set(q)
        return float(self.plant.CalcPotentialEnergy(self._context))

    @_batched("q", "v")
    def kinetic_energy(self, q, v):
        """``T(q, v) = 1/2 vᵀ M(q) v`` [J] (``CalcKineticEnergy``)."""
        self._set(q, v)
        return float(self.plant.CalcKineticEnergy(self._context))

    @_batched("q", "v")
    def dissipation(self, q, v):
        """``tau_f(q, v)`` (N,): torque spent on joint damping, ``tau_f = D v`` (adds to tau)."""
        self._set(q, v)
        f_v = self._force_elements()
        self.plant.SetVelocities(self._context, self._zero)
        f_0 = self._force_elements()
        return -(f_v - f_0)

    @_batched("q", "v")
    def coriolis_matrix(self, q, v):
        """Christoffel ``C(q, v)`` (N, N): ``C_ij = sum_k 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) v_k``."""
        dM = self._mass_matrix_gradient(q)  # [i, j, k] = dM_ij/dq_k
        term1 = dM @ v  # sum_k dM_ij/dq_k v_k
        term2 = np.einsum("ikj,k->ij", dM, v)  # sum_k dM_ik/dq_j v_k
        term3 = np.einsum("jki,k->ij", dM, v)  # sum_k dM_jk/dq_i v_k
        return 0.5 * (term1 + term2 - term3)

    @_batched("q", "v")
    def mass_matrix_derivative(self, q, v):
        """``dM/dt = sum_k dM/dq_k v_k`` (N, N)."""
        return self._mass_matrix_gradient(q) @ v

    @_batched("q", "v", "vdot")
    def inverse_dynamics(self, q, v, vdot):
        """``tau = M vdot + C v + g + tau_f`` (N,) and its covariance (zeros: a parametric model)."""
        self._set(q, v)
        M = self.plant.CalcMassMatrix(self._context)
        tau = (M @ vdot + self.plant.CalcBiasTerm(self._context)
               - self.plant.CalcGravityGeneralizedForces(self._context) - self._force_elements())
        return tau, np.zeros((self._n, self._n))

    @_batched("q", "v", "tau")
    def forward_dynamics(self, q, v, tau):
        """``vdot = M^{-1} (tau - C v - g - tau_f)`` (N,)."""
        self._set(q, v)
        M = self.plant.CalcMassMatrix(self._context)
        rhs = (tau - self.plant.CalcBiasTerm(self._context)
               + self.plant.CalcGravityGeneralizedForces(self._context) + self._force_elements())
        return np.linalg.solve(M, rhs)

    def forward_dynamics_jacobian(self, q, v, tau):
        """Jacobians ``(d vdot/dq, d vdot/dv, d vdot/dtau)``, each (N, N), by Drake's AutoDiffXd."""
        n = self._n
        q = _check("q", q, n)
        v = _check("v", v, n)
        tau = _check("tau", tau, n)
        x = InitializeAutoDiff(np.concatenate([q, v, tau])).reshape(-1)
        p, c = self._ad_plant, self._ad_context
        p.SetPositions(c, x[:n])
        p.SetVelocities(c, x[n:2 * n])
        forces = MultibodyForces_[AutoDiffXd](p)
        p.CalcForceElementsContribution(c, forces)
        rhs = (x[2 * n:] - p.CalcBiasTerm(c) + p.CalcGravityGeneralizedForces(c)
               + forces.generalized_forces())
        M = p.CalcMassMatrix(c)
        # vdot = M^{-1} rhs; d vdot = M^{-1} (d rhs - dM vdot)
        M_val = ExtractValue(M)
        rhs_val = ExtractValue(rhs).reshape(-1)
        vdot = np.linalg.solve(M_val, rhs_val)
        d_rhs = ExtractGradient(rhs)  # (N, 3N)
        dM = ExtractGradient(M.reshape(-1)).reshape(n, n, 3 * n)
        J = np.linalg.solve(M_val, d_rhs - np.einsum("ijk,j->ik", dM, vdot))
        return J[:, :n], J[:, n:2 * n], J[:, 2 * n:]

    def inverse_dynamics_jacobian(self, q, v, vdot, include_dissipation=True):
        """``(d tau/dq, d tau/dv)`` of ``tau = M vdot + C v + g [+ tau_f]`` at fixed ``vdot``, each (N, N).

        By Drake's AutoDiffXd. ``include_dissipation=False`` drops ``tau_f`` (as a conservative
        model, or an L-GP prior without dissipation, would).
        """
        n = self._n
        q, v, vdot = _check("q", q, n), _check("v", v, n), _check("vdot", vdot, n)
        if q.ndim != 1 or v.ndim != 1 or vdot.ndim != 1:
            raise ValueError("q, v, vdot: expected single states (N,) for the Jacobian")
        x = InitializeAutoDiff(np.concatenate([q, v])).reshape(-1)
        p, c = self._ad_plant, self._ad_context
        p.SetPositions(c, x[:n])
        p.SetVelocities(c, x[n:])
        forces = MultibodyForces_[AutoDiffXd](p)
        tau = p.CalcMassMatrix(c) @ vdot + p.CalcBiasTerm(c) - p.CalcGravityGeneralizedForces(c)
        if not include_dissipation:
            p.SetVelocities(c, np.array([AutoDiffXd(0.0)] * n))
        p.CalcForceElementsContribution(c, forces)
        J = ExtractGradient(tau - forces.generalized_forces())
        return J[:, :n], J[:, n:]

    def compile(self):
        """A fast evaluator with the same protocol for Drake callbacks.

        Single 1-D float states only, no input validation, its own plant context. Its
        ``coriolis_matrix`` uses polarization of the bias term,
        ``C(q, v) e_j = [b(q, v + e_j) - b(q, v - e_j)] / 4`` (exact: ``b = C v`` is the
        Christoffel quadratic form, symmetric in its two slots), 2N ``CalcBiasTerm`` calls that
        are cheaper than the AutoDiffXd ``dM/dq``. ``forward_dynamics_jacobian`` and
        ``mass_matrix_derivative``, ``inverse_dynamics_jacobian`` delegate to this model.
        """
        return _CompiledMultibodyModel(self)

    def __repr__(self):
        return f"MultibodyModel(num_dof={self.num_dof})"


class _CompiledMultibodyModel:
    """``MultibodyModel.compile()``: the protocol without validation (trusted 1-D float inputs)."""

    def __init__(self, model: MultibodyModel):
        self._model = model
        self.plant = plant = model.plant
        self.num_dof = model.num_dof
        self._context = model._context.Clone()  # the model's parameters (rotor inertia, ...)
        self._forces = MultibodyForces_[float](plant)
        self._zero = np.zeros(self.num_dof)
        self._eye = np.eye(self.num_dof)
        self._damping = model.joint_damping.copy()
        self._simple = model.only_joint_damping
        self.mass_matrix_derivative = model.mass_matrix_derivative
        self.forward_dynamics_jacobian = model.forward_dynamics_jacobian
        self.inverse_dynamics_jacobian = model.inverse_dynamics_jacobian

    def _elements(self):
        """Generalized force of the force elements (joint damping, springs) at the context's state."""
        if self._simple:
            return -self._damping * self.plant.GetVelocities(self._context)
        self.plant.CalcForceElementsContribution(self._context, self._forces)
        return self._forces.generalized_forces()

    def mass_matrix(self, q):
        self.plant.SetPositions(self._context, q)
        return self.plant.CalcMassMatrix(self._context)

    def bias_term(self, q, v):
        self.plant.SetPositions(self._context, q)
        self.plant.SetVelocities(self._context, v)
        return self.plant.CalcBiasTerm(self._context)

    def coriolis_matrix(self, q, v):
        p, c = self.plant, self._context
        p.SetPositions(c, q)
        C = np.empty((self.num_dof, self.num_dof))
        for j, e in enumerate(self._eye):
            p.SetVelocities(c, v + e)
            plus = p.CalcBiasTerm(c)
            p.SetVelocities(c, v - e)
            C[:, j] = 0.25 * (plus - p.CalcBiasTerm(c))
        return C

    def gravity(self, q):
        self.plant.SetPositions(self._context, q)
        if self._simple:
            return -self.plant.CalcGravityGeneralizedForces(self._context)
        self.plant.SetVelocities(self._context, self._zero)
        return -self.plant.CalcGravityGeneralizedForces(self._context) - self._elements()

    def projector_terms(self, q, v, w, e, edot):
        """``(M(q), C(q, v) w, g(q), g(e), tau_f(q, v), tau_f(q, edot))``: the projector-based PD+
        law's model terms (the compiled L-GP's ``projector_terms``), the same values as the separate
        calls (``C(q, v) w`` by polarization), with the positions set twice instead of five times."""
        if not self._simple:
            return (self.mass_matrix(q), 0.25 * (self.bias_term(q, v + w) - self.bias_term(q, v - w)),
                    self.gravity(q), self.gravity(e), self.dissipation(q, v), self.dissipation(q, edot))
        p, c = self.plant, self._context
        p.SetPositions(c, q)
        p.SetVelocities(c, v + w)
        plus = p.CalcBiasTerm(c)
        p.SetVelocities(c, v - w)
        c_w = 0.25 * (plus - p.CalcBiasTerm(c))
        M = p.CalcMassMatrix(c)
        g = -p.CalcGravityGeneralizedForces(c)
        p.SetPositions(c, e)
        return M, c_w, g, -p.CalcGravityGeneralizedForces(c), self._damping * v, self._damping * edot

    def potential_energy(self, q):
        self.plant.SetPositions(self._context, q)
        return float(self.plant.CalcPotentialEnergy(self._context))

    def kinetic_energy(self, q, v):
        self.plant.SetPositions(self._context, q)
        self.plant.SetVelocities(self._context, v)
        return float(self.plant.CalcKineticEnergy(self._context))

    def dissipation(self, q, v):
        if self._simple:
            return self._damping * v
        self.plant.SetPositions(self._context, q)
        self.plant.SetVelocities(self._context, v)
        f_v = self._elements().copy()
        self.plant.SetVelocities(self._context, self._zero)
        return self._elements() - f_v  # tau_f = -(f(v) - f(0))

    def inverse_dynamics(self, q, v, vdot):
        p, c = self.plant, self._context
        p.SetPositions(c, q)
        p.SetVelocities(c, v)
        tau = (p.CalcMassMatrix(c) @ vdot + p.CalcBiasTerm(c)
               - p.CalcGravityGeneralizedForces(c) - self._elements())
        return tau, np.zeros((self.num_dof, self.num_dof))

    def forward_dynamics(self, q, v, tau):
        p, c = self.plant, self._context
        p.SetPositions(c, q)
        p.SetVelocities(c, v)
        rhs = tau - p.CalcBiasTerm(c) + p.CalcGravityGeneralizedForces(c) + self._elements()
        return np.linalg.solve(p.CalcMassMatrix(c), rhs)
