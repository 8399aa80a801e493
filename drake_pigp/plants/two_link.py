"""The seed's unit two-link arm as a Drake ``MultibodyPlant``.

Seed ``001_4e261a0bf7300cac.txt`` ("Two-link: Additional Dissipation", "L-GP-based Tracking
Control"): two uniform rods of mass ``m = 1 kg`` and length ``l = 1 m`` under gravity
``g = 10 m/s^2`` with viscous joint damping ``1 N m s/rad``.

Geometry: the arm moves in the world x-z plane; both joints rotate about the world +y axis;
``q = 0`` is hanging straight down (a stable equilibrium); ``q_2`` is measured relative to link 1.
Each link is a thin rod with its centre of mass at ``l/2`` and central inertia ``m l^2 / 12``
about the axes perpendicular to the rod. The closed forms (with ``l_c = l/2``, ``I = m l^2/12``)::

    M11 = m1 lc1^2 + I1 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos q2) + I2
    M12 = m2 (lc2^2 + l1 lc2 cos q2) + I2,      M22 = m2 lc2^2 + I2
    g1  = (m1 lc1 + m2 l1) g sin q1 + m2 lc2 g sin(q1 + q2),   g2 = m2 lc2 g sin(q1 + q2)

are checked against Drake in ``tests/test_plants.py``.
"""

from __future__ import annotations

import numpy as np
from pydrake.geometry import Cylinder, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    RevoluteJoint,
    RotationalInertia,
    SpatialInertia,
)

from drake_pigp.models.two_link import two_link_parameters
from drake_pigp.plants._params import per_joint

__all__ = ["make_two_link_plant", "two_link_closed_form"]


def make_two_link_plant(
    masses=(1.0, 1.0),
    lengths=(1.0, 1.0),
    gravity=10.0,
    damping=(1.0, 1.0),
    *,
    builder=None,
    time_step=0.0,
    name="two_link",
):
    """Build the planar two-link arm of uniform rods (finalized ``MultibodyPlant``).

    Args:
      masses: link masses ``(m1, m2)`` in kg (> 0).
      lengths: link lengths ``(l1, l2)`` in m (> 0); COM at ``l/2``, inertia ``m l^2/12``.
      gravity: magnitude of gravity in m/s^2 along world -z (>= 0).
      damping: viscous joint damping ``(d1, d2)`` in N m s/rad (>= 0), ``tau_d = -d v``.
      builder: optional ``DiagramBuilder``; when given, the plant is added to it with a
        ``SceneGraph`` (``AddMultibodyPlantSceneGraph``) and the links get visual geometry
        (for ``--meshcat``). Otherwise a stand-alone plant is returned.
      time_step: 0 (default) for a continuous plant.
      name: model instance name.

    Returns:
      the finalized plant; both joints are actuated, actuator order = joint order, so the
      actuation input is the generalized force ``tau`` (N m).
    """
    m, length, d, gravity = two_link_parameters(masses, lengths, gravity, damping,
                                                lambda value, name: per_joint(value, name, 2))

    if builder is None:
        plant = MultibodyPlant(time_step=time_step)
        scene_graph = None
    else:
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=time_step)
    instance = plant.AddModelInstance(name)

    parent_frame = plant.world_frame()
    X_parent_joint = RigidTransform()
    axis = np.array([0.0, 1.0, 0.0])
    for i in range(2):
        lc = 0.5 * length[i]
        inertia_perp = m[i] * length[i] ** 2 / 12.0
        # Thin rod along the link's -z axis (hanging down at q = 0).
        M_BBo_B = SpatialInertia.MakeFromCentralInertia(
            mass=m[i],
            p_PScm_E=np.array([0.0, 0.0, -lc]),
            I_SScm_E=RotationalInertia(inertia_perp, inertia_perp, 0.0),
        )
        body = plant.AddRigidBody(f"link{i + 1}", instance, M_BBo_B)
        joint = plant.AddJoint(
            RevoluteJoint(
                f"joint{i + 1}",
                plant.AddFrame(
                    FixedOffsetFrame(f"joint{i + 1}_parent", parent_frame, X_parent_joint, instance)
                )
                if i > 0
                else parent_frame,
                body.body_frame(),
                axis,
                damping=float(d[i]),
            )
        )
        plant.AddJointActuator(f"motor{i + 1}", joint)
        if scene_graph is not None:
            plant.RegisterVisualGeometry(
                body,
                RigidTransform(np.array([0.0, 0.0, -lc])),
                Cylinder(0.04, length[i]),
                f"link{i + 1}_visual",
                np.array([0.9, 0.45, 0.1, 1.0]) if i == 0 else np.array([0.2, 0.4, 0.9, 1.0]),
            )
            plant.RegisterVisualGeometry(
                body, RigidTransform(), Sphere(0.06), f"joint{i + 1}_visual",
                np.array([0.3, 0.3, 0.3, 1.0]),
            )
        parent_frame = body.body_frame()
        X_parent_joint = RigidTransform(np.array([0.0, 0.0, -length[i]]))

    plant.mutable_gravity_field().set_gravity_vector(np.array([0.0, 0.0, -gravity]))
    plant.Finalize()
    return plant


def two_link_closed_form(q, masses=(1.0, 1.0), lengths=(1.0, 1.0), gravity=10.0):
    """Closed-form ``M(q)`` (2, 2) and ``g(q)`` (2,) of :func:`make_two_link_plant` (module docstring)."""
    m1, m2 = per_joint(masses, "masses", 2)
    l1, l2 = per_joint(lengths, "lengths", 2)
    q = np.asarray(q, dtype=float)
    lc1, lc2 = 0.5 * l1, 0.5 * l2
    i1, i2 = m1 * l1**2 / 12.0, m2 * l2**2 / 12.0
    c2 = np.cos(q[1])
    m11 = m1 * lc1**2 + i1 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i2
    m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    m22 = m2 * lc2**2 + i2
    s12 = np.sin(q[0] + q[1])
    g1 = (m1 * lc1 + m2 * l1) * gravity * np.sin(q[0]) + m2 * lc2 * gravity * s12
    g2 = m2 * lc2 * gravity * s12
    return np.array([[m11, m12], [m12, m22]]), np.array([g1, g2])
