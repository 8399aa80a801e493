"""A 7-DoF KUKA LBR iiwa 14 arm as a Drake ``MultibodyPlant``, built programmatically.

No iiwa model loads offline from the Drake wheel, so the arm is assembled from the inertial
parameters and joint origins published in Drake's ``iiwa14_no_collision.urdf``
(``drake_models/iiwa_description``): link masses, centres of mass, rotational inertias about
the COM (all in the link frame), joint origins ``(rpy, xyz)`` in the parent link frame, every
joint about its local +z axis, viscous joint damping 0.5 N m s/rad. The base link
(``iiwa_link_0``) is welded to the world. Gravity is 9.81 m/s^2 along -z.

The "manufacturer model with parameter error" of the momentum-observer study is the same call
with ``scale`` (a per-link factor on mass and inertia) and/or other ``damping``.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    RevoluteJoint,
    RotationalInertia,
    SpatialInertia,
)

from drake_pigp.plants._params import per_joint

__all__ = ["IIWA14_LINKS", "IIWA14_JOINTS", "IIWA14_POSITION_LIMITS", "make_iiwa14_plant"]

_HALF_PI = 1.570796326794897
_PI = 3.141592653589793

#: Links 1..7: (mass kg, COM xyz m in the link frame, (ixx, iyy, izz, ixy, ixz, iyz) kg m^2 about the COM).
IIWA14_LINKS = (
    (5.76, (0.0, -0.03, 0.12), (0.033, 0.0333, 0.0123, 0.0, 0.0, 0.0)),
    (6.35, (0.0003, 0.059, 0.042), (0.0305, 0.0304, 0.011, 0.0, 0.0, 0.0)),
    (3.5, (0.0, 0.03, 0.13), (0.025, 0.0238, 0.0076, 0.0, 0.0, 0.0)),
    (3.5, (0.0, 0.067, 0.034), (0.017, 0.0164, 0.006, 0.0, 0.0, 0.0)),
    (3.5, (0.0001, 0.021, 0.076), (0.01, 0.0087, 0.00449, 0.0, 0.0, 0.0)),
    (1.8, (0.0, 0.0006, 0.0004), (0.0049, 0.0047, 0.0036, 0.0, 0.0, 0.0)),
    (1.2, (0.0, 0.0, 0.02), (0.001, 0.001, 0.001, 0.0, 0.0, 0.0)),
)

#: Joints 1..7: origin (rpy, xyz) of the joint frame in the parent link frame; axis is local +z.
IIWA14_JOINTS = (
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.1575)),
    ((_HALF_PI, 0.0, _PI), (0.0, 0.0, 0.2025)),
    ((_HALF_PI, 0.0, _PI), (0.0, 0.2045, 0.0)),
    ((_HALF_PI, 0.0, 0.0), (0.0, 0.0, 0.2155)),
    ((-_HALF_PI, _PI, 0.0), (0.0, 0.1845, 0.0)),
    ((_HALF_PI, 0.0, 0.0), (0.0, 0.0, 0.2155)),
    ((-_HALF_PI, _PI, 0.0), (0.0, 0.081, 0.0)),
)

#: Joint position limits (rad), for reference only: a continuous plant does not enforce them.
IIWA14_POSITION_LIMITS = np.array([2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239,
                                   2.96705972839, 2.09439510239, 3.05432619099])

_BASE_LINK = (5.0, (-0.1, 0.0, 0.07), (0.05, 0.06, 0.03, 0.0, 0.0, 0.0))


def make_iiwa14_plant(friction=True, scale=None, *, damping=None, gravity=9.81,
                      builder=None, time_step=0.0, name="iiwa14"):
    """Build the KUKA iiwa 14 (7 revolute joints, finalized ``MultibodyPlant``).

    Args:
      friction: if True, viscous joint friction ``tau_d = -d v`` with ``d`` from ``damping``
        (default 0.5 N m s/rad per joint, as in Drake's URDF); if False, no joint damping.
      scale: None, a scalar or (7,) per-link factors multiplying each moving link's mass and
        rotational inertia (COMs unchanged) — a "manufacturer model with parameter error".
      damping: scalar or (7,) viscous coefficients (N m s/rad) used when ``friction`` is True.
      gravity: magnitude along world -z (m/s^2).
      builder: optional ``DiagramBuilder``; when given the plant is added with a ``SceneGraph``.
      time_step: 0 (default) for a continuous plant.

    Returns:
      the finalized plant; 7 actuators in joint order, so the actuation input is ``tau``.
    """
    factors = per_joint(scale, "scale", 7, default=1.0)
    if np.any(factors <= 0):
        raise ValueError(f"scale: expected positive factors, found {factors}")
    d = per_joint(damping, "damping", 7, default=0.5) if friction else np.zeros(7)
    if np.any(d < 0):
        raise ValueError(f"damping: expected non-negative values, found {d}")

    if builder is None:
        plant = MultibodyPlant(time_step=time_step)
    else:
        plant, _ = AddMultibodyPlantSceneGraph(builder, time_step=time_step)
    instance = plant.AddModelInstance(name)

    def inertia(mass, com, moments, factor):
        ixx, iyy, izz, ixy, ixz, iyz = (factor * np.asarray(moments)).tolist()
        return SpatialInertia.MakeFromCentralInertia(
            mass=factor * mass, p_PScm_E=np.asarray(com, dtype=float),
            I_SScm_E=RotationalInertia(ixx, iyy, izz, ixy, ixz, iyz))

    base = plant.AddRigidBody("iiwa_link_0", instance, inertia(*_BASE_LINK, 1.0))
    plant.WeldFrames(plant.world_frame(), base.body_frame())
    parent = base
    for i, ((mass, com, moments), (rpy, xyz)) in enumerate(zip(IIWA14_LINKS, IIWA14_JOINTS)):
        body = plant.AddRigidBody(f"iiwa_link_{i + 1}", instance,
                                  inertia(mass, com, moments, factors[i]))
        X_PJ = RigidTransform(RollPitchYaw(*rpy), np.asarray(xyz, dtype=float))
        frame = plant.AddFrame(FixedOffsetFrame(f"iiwa_joint_{i + 1}_parent",
                                                parent.body_frame(), X_PJ, instance))
        joint = plant.AddJoint(RevoluteJoint(f"iiwa_joint_{i + 1}", frame, body.body_frame(),
                                             np.array([0.0, 0.0, 1.0]), damping=float(d[i])))
        plant.AddJointActuator(f"iiwa_motor_{i + 1}", joint)
        parent = body
    plant.mutable_gravity_field().set_gravity_vector(np.array([0.0, 0.0, -float(gravity)]))
    plant.Finalize()
    return plant
