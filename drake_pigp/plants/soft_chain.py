"""A soft arm as a planar chain of many rigid links, and its piecewise-constant-curvature reduction.

Seed ``001_4e261a0bf7300cac.txt`` ("L-GP-based Control: Soft Robotics"): the soft robot of
Della Santina et al. (2020), "Model-based dynamic feedback control of a planar soft robot:
trajectory tracking and interaction control" (IEEE ICRA), discretised into ``N_FEM = 100``
rigid links with joint stiffness ``k_FEM = 10 N m/rad`` and joint damping ``d_FEM = 1 N m s/rad``.

Choices made here (the seed does not state them):

* total length ``L = 1 m`` and mass ``m = 1 kg``, split evenly: link ``j`` is a thin uniform rod
  of mass ``m/100`` and length ``L/100`` (COM at its middle, central inertia ``m_j l_j^2 / 12``);
* the arm moves in the world x-z plane, every joint rotates about world +y, ``q = 0`` is the arm
  straight along world -z (the convention of :mod:`drake_pigp.plants.two_link`);
* **no gravity** by default (the arm lies on a horizontal plane, as in Della Santina's planar
  experiments), so the only potential is the elastic one ``U = 1/2 k sum_j q_j^2`` and ``q = 0``
  is the unique equilibrium; ``gravity > 0`` acts in-plane along world -z;
* every joint carries a ``RevoluteSpring`` (stiffness ``k``, rest angle 0) and viscous joint
  damping ``d``, and an actuator, so the plant's actuation input is the vector of joint torques.

Piecewise-constant-curvature (PCC) reduction to ``n_s = 4`` segments of ``n_j = 25`` joints:

    q_r,i = sum_{j in segment i} q_j            (the segment's total bending angle)
    q_j   = q_r,i / n_j  for j in segment i     (curvature constant along the segment)

i.e. ``q = J q_r`` with ``J = dq/dq_r`` (``100 x 4``, entries ``1/n_j``) and ``q_r = P q`` with the
0/1 summation matrix ``P = n_j J^T`` (``P J = I``). By the virtual work ``tau_r^T dq_r = tau^T dq``
the reduced generalized force of joint torques ``tau`` is ``tau_r = J^T tau``; a reduced torque
``tau_r`` is applied to the chain as the uniform joint torque ``tau_j = tau_r,i`` on every joint of
segment ``i`` (then ``J^T tau = tau_r`` exactly). The PCC (Galerkin) reduced model of the chain is
``M_r(q_r) = J^T M(J q_r) J``, elastic ``K_r = (k / n_j) I`` and damping ``D_r = (d / n_j) I``.
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Cylinder
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    RevoluteJoint,
    RevoluteSpring,
    RotationalInertia,
    SpatialInertia,
)

__all__ = ["make_soft_chain_plant", "LinearPCCModel", "PiecewiseConstantCurvature", "PCCGalerkinModel"]


def _positive(value, name, allow_zero=False):
    value = float(value)
    ok = np.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected a finite value {bound}, found {value}")
    return value


def make_soft_chain_plant(
    num_links=100,
    length=1.0,
    mass=1.0,
    stiffness=10.0,
    damping=1.0,
    gravity=0.0,
    *,
    builder=None,
    time_step=0.0,
    name="soft_chain",
):
    """Build the soft arm as a finalized planar chain ``MultibodyPlant`` (module docstring).

    Args:
      num_links: number of rigid links / revolute joints (default 100, the seed's ``N_FEM``).
      length: total length ``L`` in m, split evenly over the links.
      mass: total mass in kg, split evenly over the links.
      stiffness: joint stiffness ``k`` in N m/rad (``RevoluteSpring``, rest angle 0).
      damping: viscous joint damping ``d`` in N m s/rad.
      gravity: in-plane gravity magnitude along world -z in m/s^2 (default 0: horizontal plane).
      builder: optional ``DiagramBuilder``; the plant is then added with a ``SceneGraph`` and the
        links get visual geometry (for ``--meshcat``).
      time_step: 0 for a continuous plant; > 0 for a discrete plant (Drake then treats the joint
        damping implicitly, which is what makes the stiff 100-link chain cheap to simulate).
      name: model instance name.

    Returns:
      the finalized plant; joint ``j`` is named ``joint{j}``, all joints are actuated in order.
    """
    if isinstance(num_links, bool) or not isinstance(num_links, (int, np.integer)) or num_links < 1:
        raise ValueError(f"num_links: expected an integer >= 1, found {num_links!r}")
    length = _positive(length, "length")
    mass = _positive(mass, "mass")
    stiffness = _positive(stiffness, "stiffness", allow_zero=True)
    damping = _positive(damping, "damping", allow_zero=True)
    gravity = _positive(gravity, "gravity", allow_zero=True)

    if builder is None:
        plant = MultibodyPlant(time_step=time_step)
        scene_graph = None
    else:
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=time_step)
    instance = plant.AddModelInstance(name)

    m_link = mass / num_links
    l_link = length / num_links
    i_perp = m_link * l_link**2 / 12.0
    axis = np.array([0.0, 1.0, 0.0])
    parent_frame = plant.world_frame()
    for j in range(num_links):
        inertia = SpatialInertia.MakeFromCentralInertia(
            mass=m_link,
            p_PScm_E=np.array([0.0, 0.0, -0.5 * l_link]),
            I_SScm_E=RotationalInertia(i_perp, i_perp, 0.0),
        )
        body = plant.AddRigidBody(f"link{j}", instance, inertia)
        if j > 0:
            parent_frame = plant.AddFrame(
                FixedOffsetFrame(
                    f"joint{j}_parent",
                    parent_frame,
                    RigidTransform(np.array([0.0, 0.0, -l_link])),
                    instance,
                )
            )
        joint = plant.AddJoint(
            RevoluteJoint(f"joint{j}", parent_frame, body.body_frame(), axis, damping=damping)
        )
        plant.AddForceElement(RevoluteSpring(joint, 0.0, stiffness))
        plant.AddJointActuator(f"motor{j}", joint)
        if scene_graph is not None:
            shade = 0.25 + 0.6 * j / max(num_links - 1, 1)
            plant.RegisterVisualGeometry(
                body,
                RigidTransform(np.array([0.0, 0.0, -0.5 * l_link])),
                Cylinder(0.02, l_link),
                f"link{j}_visual",
                np.array([0.9, shade, 0.2, 1.0]),
            )
        parent_frame = body.body_frame()

    plant.mutable_gravity_field().set_gravity_vector(np.array([0.0, 0.0, -gravity]))
    plant.Finalize()
    return plant


class PiecewiseConstantCurvature:
    """The PCC map between a chain's joint coordinates and ``num_segments`` bending angles.

    ``q_r = P q`` (sum of the joint angles of each segment) and ``q = J q_r`` (the segment angle
    spread evenly over its joints), ``J = P^T / n_j``, ``P J = I`` (module docstring). Every method
    accepts a single vector or a batch with a leading axis.
    """

    def __init__(self, num_links=100, num_segments=4):
        if isinstance(num_links, bool) or not isinstance(num_links, (int, np.integer)):
            raise TypeError(f"num_links: expected an int, found {type(num_links).__name__}")
        if isinstance(num_segments, bool) or not isinstance(num_segments, (int, np.integer)):
            raise TypeError(f"num_segments: expected an int, found {type(num_segments).__name__}")
        if num_segments < 1 or num_links < num_segments or num_links % num_segments:
            raise ValueError(
                f"num_links ({num_links}) must be a positive multiple of num_segments ({num_segments})"
            )
        self.num_links = int(num_links)
        self.num_segments = int(num_segments)
        self.joints_per_segment = self.num_links // self.num_segments
        segment_of_joint = np.arange(self.num_links) // self.joints_per_segment
        self.P = (segment_of_joint[None, :] == np.arange(self.num_segments)[:, None]).astype(float)
        self.J = self.P.T / self.joints_per_segment

    def _check(self, x, size, name):
        x = np.asarray(x, dtype=float)
        if x.ndim not in (1, 2) or x.shape[-1] != size:
            raise ValueError(f"{name}: expected shape ({size},) or (n, {size}), found {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{name}: expected finite values")
        return x

    def reduce(self, q):
        """Segment angles ``q_r = P q`` from joint angles (or velocities, accelerations) ``q``."""
        return self._check(q, self.num_links, "q") @ self.P.T

    def expand(self, q_r):
        """PCC joint angles ``q = J q_r`` (or velocities, accelerations) from segment angles."""
        return self._check(q_r, self.num_segments, "q_r") @ self.J.T

    def reduce_state(self, x):
        """``[q_r; v_r]`` from the chain state ``[q; v]`` (``2 num_links``)."""
        x = self._check(x, 2 * self.num_links, "x")
        n = self.num_links
        return np.concatenate([self.reduce(x[..., :n]), self.reduce(x[..., n:])], axis=-1)

    def expand_state(self, x_r):
        """PCC chain state ``[J q_r; J v_r]`` from ``[q_r; v_r]`` (``2 num_segments``)."""
        x_r = self._check(x_r, 2 * self.num_segments, "x_r")
        s = self.num_segments
        return np.concatenate([self.expand(x_r[..., :s]), self.expand(x_r[..., s:])], axis=-1)

    def joint_torques(self, tau_r):
        """Joint torques ``tau_j = tau_r,i`` (uniform over segment i), so ``J^T tau = tau_r``."""
        return self._check(tau_r, self.num_segments, "tau_r") @ self.P

    def reduce_torques(self, tau):
        """Reduced generalized force ``tau_r = J^T tau`` of joint torques ``tau`` (virtual work)."""
        return self._check(tau, self.num_links, "tau") @ self.J

    def reduced_stiffness(self, stiffness=10.0):
        """``K_r = J^T (k I) J = (k / n_j) I`` (elastic energy ``1/2 q_r^T K_r q_r`` on PCC shapes)."""
        return (float(stiffness) / self.joints_per_segment) * np.eye(self.num_segments)

    def reduced_damping(self, damping=1.0):
        """``D_r = J^T (d I) J = (d / n_j) I``."""
        return (float(damping) / self.joints_per_segment) * np.eye(self.num_segments)

    def reduced_mass_matrix(self, plant, context, q_r):
        """Galerkin PCC mass matrix ``M_r = J^T M(J q_r) J`` of ``plant`` (sets ``context``'s q)."""
        q_r = self._check(q_r, self.num_segments, "q_r")
        if q_r.ndim != 1:
            raise ValueError(f"q_r: expected a single state ({self.num_segments},), found {q_r.shape}")
        plant.SetPositions(context, self.expand(q_r))
        return self.J.T @ plant.CalcMassMatrix(context) @ self.J


class PCCGalerkinModel:
    """The PCC (Galerkin) reduced model of a soft chain, in the model protocol (float NumPy).

    On the PCC shapes ``q = J q_r`` the chain's Lagrangian gives (virtual work, ``J`` constant)::

        M_r(q_r) = J^T M(J q_r) J,   C_r(q_r, v_r) = J^T C(J q_r, J v_r) J,
        g_r(q_r) = K_r q_r (+ J^T g(J q_r) with gravity),   tau_f,r = D_r v_r.

    ``C_r`` is the Christoffel matrix of ``M_r`` (``dM_r/dt - 2 C_r = J^T (dM/dt - 2C) J`` is skew).
    Drake gives ``C(q, v) v`` (``CalcBiasTerm``); the matrix follows *exactly* by polarisation of
    that quadratic form (the Christoffel symbols are symmetric in their last two indices, so
    ``C(v) w = C(w) v`` and ``C(v) w = 1/2 [b(v + w) - b(v) - b(w)]`` with ``b(v) = C(v) v``).

    The chain's own dynamics are not exactly PCC (uniform segment torques bend it into arcs only
    statically), so this is a *prior*, not the ground truth: the L-GP learns the rest.
    """

    def __init__(self, num_links=100, num_segments=4, stiffness=10.0, damping=1.0, **plant_kwargs):
        self.pcc = PiecewiseConstantCurvature(num_links, num_segments)
        self.plant = make_soft_chain_plant(num_links, stiffness=stiffness, damping=damping, **plant_kwargs)
        self.context = self.plant.CreateDefaultContext()
        self.K = self.pcc.reduced_stiffness(stiffness)
        self.D = self.pcc.reduced_damping(damping)
        self.num_dof = int(num_segments)
        self._J = self.pcc.J

    def _set(self, q_r, v_r=None):
        q_r = np.asarray(q_r, dtype=float)
        if q_r.shape != (self.num_dof,) or not np.all(np.isfinite(q_r)):
            raise ValueError(f"q_r: expected a finite ({self.num_dof},) vector, found shape {q_r.shape}")
        self.plant.SetPositions(self.context, self._J @ q_r)
        if v_r is not None:
            self.plant.SetVelocities(self.context, self._J @ np.asarray(v_r, dtype=float))

    def _bias(self, v_r):
        self.plant.SetVelocities(self.context, self._J @ v_r)
        return self._J.T @ self.plant.CalcBiasTerm(self.context)

    def mass_matrix(self, q):
        self._set(q)
        return self._J.T @ self.plant.CalcMassMatrix(self.context) @ self._J

    def bias_term(self, q, v):
        self._set(q, v)
        return self._J.T @ self.plant.CalcBiasTerm(self.context)

    def coriolis_matrix(self, q, v):
        self._set(q)
        v = np.asarray(v, dtype=float)
        b_v = self._bias(v)
        C = np.empty((self.num_dof, self.num_dof))
        for j in range(self.num_dof):
            e = np.zeros(self.num_dof)
            e[j] = 1.0
            C[:, j] = 0.5 * (self._bias(v + e) - b_v - self._bias(e))
        return C

    def gravity(self, q):
        self._set(q)
        g = -self._J.T @ self.plant.CalcGravityGeneralizedForces(self.context)
        return self.K @ np.asarray(q, dtype=float) + g

    def dissipation(self, q, v):
        return self.D @ np.asarray(v, dtype=float)

    def inverse_dynamics(self, q, v, vdot):
        tau = self.mass_matrix(q) @ vdot + self.bias_term(q, v) + self.gravity(q) + self.dissipation(q, v)
        return tau, np.zeros((self.num_dof, self.num_dof))

    def forward_dynamics(self, q, v, tau):
        rhs = np.asarray(tau, dtype=float) - self.bias_term(q, v) - self.gravity(q) - self.dissipation(q, v)
        return np.linalg.solve(self.mass_matrix(q), rhs)


class LinearPCCModel:
    """The PCC model of the chain linearised at the straight arm (model protocol, NumPy evaluation).

    ``M0 = J^T M(0) J`` (constant), ``C0 = 0``, ``g0(q) = K_r q`` and ``tau_f0 = D_r v`` with the PCC
    stiffness ``K_r = (k / n_j) I`` and damping ``D_r = (d / n_j) I`` (module docstring). Exact for
    small bends; where the segments bend far, the true inertia differs strongly (the arm curls),
    which :class:`PCCGalerkinModel` follows and this model does not.

    Args: as :class:`PCCGalerkinModel`.
    """

    def __init__(self, num_links=100, num_segments=4, stiffness=10.0, damping=1.0, **plant_kwargs):
        pcc = PiecewiseConstantCurvature(num_links, num_segments)
        plant = make_soft_chain_plant(num_links, stiffness=stiffness, damping=damping, **plant_kwargs)
        self.M0 = pcc.reduced_mass_matrix(plant, plant.CreateDefaultContext(), np.zeros(int(num_segments)))
        self.K = pcc.reduced_stiffness(stiffness)
        self.D = pcc.reduced_damping(damping)
        self.num_dof = int(num_segments)
        self._zero = np.zeros(self.num_dof)

    def mass_matrix(self, q):
        return self.M0.copy()

    def bias_term(self, q, v):
        return self._zero.copy()

    def coriolis_matrix(self, q, v):
        return np.zeros((self.num_dof, self.num_dof))

    def gravity(self, q):
        return self.K @ np.asarray(q, dtype=float)

    def potential_energy(self, q):
        q = np.asarray(q, dtype=float)
        return 0.5 * q @ self.K @ q

    def dissipation(self, q, v):
        return self.D @ np.asarray(v, dtype=float)

    def inverse_dynamics(self, q, v, vdot):
        tau = self.M0 @ vdot + self.gravity(q) + self.dissipation(q, v)
        return tau, np.zeros((self.num_dof, self.num_dof))

    def forward_dynamics(self, q, v, tau):
        return np.linalg.solve(self.M0, np.asarray(tau) - self.gravity(q) - self.dissipation(q, v))
