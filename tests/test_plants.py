"""Plants and the MultibodyModel adapter against closed forms and Drake's own computations."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import MultibodyForces_

from drake_pigp.plants import (
    MultibodyModel,
    make_iiwa14_plant,
    make_two_link_plant,
    two_link_closed_form,
)

angles = st.lists(st.floats(-np.pi, np.pi), min_size=2, max_size=2).map(np.array)
rates = st.lists(st.floats(-3.0, 3.0), min_size=2, max_size=2).map(np.array)


@pytest.fixture(scope="module")
def two_link():
    return MultibodyModel(make_two_link_plant())


@pytest.fixture(scope="module")
def iiwa():
    return MultibodyModel(make_iiwa14_plant())


@settings(max_examples=25, deadline=None)
@given(q=angles, masses=st.tuples(st.floats(0.2, 3.0), st.floats(0.2, 3.0)),
       lengths=st.tuples(st.floats(0.2, 2.0), st.floats(0.2, 2.0)))
def test_two_link_matches_closed_form(q, masses, lengths):
    model = MultibodyModel(make_two_link_plant(masses, lengths, gravity=10.0))
    M, g = two_link_closed_form(q, masses, lengths, gravity=10.0)
    # Closed form vs Drake's articulated-body algebra: agreement to round-off (~1e-15 relative).
    np.testing.assert_allclose(model.mass_matrix(q), M, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model.gravity(q), g, rtol=1e-12, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(q=angles, v=rates)
def test_two_link_coriolis_closed_form(two_link, q, v):
    # Unit two-link: h = -m2 l1 lc2 sin q2, C = [[h v2, h (v1 + v2)], [-h v1, 0]].
    h = -1.0 * 1.0 * 0.5 * np.sin(q[1])
    C = np.array([[h * v[1], h * (v[0] + v[1])], [-h * v[0], 0.0]])
    np.testing.assert_allclose(two_link.coriolis_matrix(q, v), C, atol=1e-12)
    np.testing.assert_allclose(two_link.bias_term(q, v), C @ v, atol=1e-12)


def test_two_link_hangs_down_and_damps(two_link):
    np.testing.assert_allclose(two_link.gravity(np.zeros(2)), 0.0, atol=1e-14)
    v = np.array([0.7, -1.3])
    # Joint damping 1 N m s/rad: tau_f = +D v (torque spent on the damper).
    np.testing.assert_allclose(two_link.dissipation(np.array([0.3, 0.2]), v), v, atol=1e-14)
    plant = make_two_link_plant(damping=(0.3, 2.0))
    np.testing.assert_allclose(MultibodyModel(plant).dissipation(np.zeros(2), v),
                               [0.3 * 0.7, -2.0 * 1.3], atol=1e-14)
    # The tip of the arm at q = 0 hangs 2 m below the shoulder.
    ctx = plant.CreateDefaultContext()
    X = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("link2"))
    np.testing.assert_allclose(X.translation(), [0, 0, -1.0], atol=1e-14)


@pytest.mark.parametrize("which", ["two_link", "iiwa"])
def test_coriolis_christoffel_properties(which, request):
    model = request.getfixturevalue(which)
    rng = np.random.default_rng(3)
    n = model.num_dof
    for _ in range(5):
        q, v = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
        C = model.coriolis_matrix(q, v)
        # C v is exactly Drake's bias term (same algebra, round-off only).
        np.testing.assert_allclose(C @ v, model.bias_term(q, v), atol=1e-12)
        # dM/dt from central finite differences of M along v: O(h^2) ~ 1e-9 truncation.
        h = 1e-5
        dM_fd = (model.mass_matrix(q + h * v) - model.mass_matrix(q - h * v)) / (2 * h)
        dM = model.mass_matrix_derivative(q, v)
        np.testing.assert_allclose(dM, dM_fd, atol=1e-8)
        # Passivity: dM/dt - 2C skew-symmetric (exact AutoDiff derivatives: round-off only).
        S = dM - 2 * C
        assert np.abs(S + S.T).max() < 1e-9


@pytest.mark.parametrize("which", ["two_link", "iiwa"])
def test_dynamics_match_drake(which, request):
    model = request.getfixturevalue(which)
    plant = model.plant
    n = model.num_dof
    ctx = plant.CreateDefaultContext()
    rng = np.random.default_rng(7)
    for _ in range(5):
        q, v, tau = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(-5, 5, n)
        plant.SetPositions(ctx, q)
        plant.SetVelocities(ctx, v)
        plant.get_actuation_input_port().FixValue(ctx, tau)
        vdot_drake = plant.EvalTimeDerivatives(ctx).get_vector().CopyToVector()[n:]
        vdot = model.forward_dynamics(q, v, tau)
        np.testing.assert_allclose(vdot, vdot_drake, rtol=1e-9, atol=1e-9)
        # Inverse dynamics: Drake's CalcInverseDynamics plus the force elements.
        forces = MultibodyForces_[float](plant)
        plant.CalcForceElementsContribution(ctx, forces)
        tau_drake = plant.CalcInverseDynamics(ctx, vdot, forces)
        tau_model, cov = model.inverse_dynamics(q, v, vdot)
        np.testing.assert_allclose(tau_model, tau_drake, atol=1e-9)
        np.testing.assert_allclose(tau_model, tau, atol=1e-9)
        assert cov.shape == (n, n) and not cov.any()
        # Decomposition tau = M vdot + C v + g + tau_f.
        recomposed = (model.mass_matrix(q) @ vdot + model.bias_term(q, v) + model.gravity(q)
                      + model.dissipation(q, v))
        np.testing.assert_allclose(recomposed, tau, atol=1e-9)
        np.testing.assert_allclose(model.gravity(q), -plant.CalcGravityGeneralizedForces(ctx),
                                   atol=1e-12)


@pytest.mark.parametrize("which", ["two_link", "iiwa"])
def test_forward_dynamics_jacobian_vs_finite_differences(which, request):
    model = request.getfixturevalue(which)
    n = model.num_dof
    rng = np.random.default_rng(11)
    q, v, tau = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)
    jac = model.forward_dynamics_jacobian(q, v, tau)
    h = 1e-6
    for arg, J in enumerate(jac):
        fd = np.zeros((n, n))
        for k in range(n):
            args_p = [q.copy(), v.copy(), tau.copy()]
            args_m = [q.copy(), v.copy(), tau.copy()]
            args_p[arg][k] += h
            args_m[arg][k] -= h
            fd[:, k] = (model.forward_dynamics(*args_p) - model.forward_dynamics(*args_m)) / (2 * h)
        # Central differences: truncation O(h^2 f''') plus round-off O(eps/h) ~ 1e-9 relative.
        np.testing.assert_allclose(J, fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_iiwa_geometry_and_parameters():
    plant = make_iiwa14_plant()
    assert plant.num_positions() == 7 and plant.num_actuators() == 7
    ctx = plant.CreateDefaultContext()
    # At q = 0 the arm stands straight up: joint offsets along z sum to 1.261 m at link 7.
    X = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("iiwa_link_7"))
    np.testing.assert_allclose(X.translation(), [0, 0, 1.261], atol=1e-12)
    moving = sum(plant.GetBodyByName(f"iiwa_link_{i}").default_mass() for i in range(1, 8))
    np.testing.assert_allclose(moving, 25.61, atol=1e-12)
    # Scaling every link's mass and inertia by s scales M(q) and g(q) by s exactly.
    q = np.array([0.3, -0.5, 0.2, 1.1, -0.4, 0.6, 0.1])
    base, scaled = MultibodyModel(plant), MultibodyModel(make_iiwa14_plant(scale=1.3))
    # Round-off only: relative 1e-12 with an absolute floor 1e-14 * ||M|| for near-zero entries.
    M = base.mass_matrix(q)
    np.testing.assert_allclose(scaled.mass_matrix(q), 1.3 * M, rtol=1e-12,
                               atol=1e-14 * np.abs(M).max())
    np.testing.assert_allclose(scaled.gravity(q), 1.3 * base.gravity(q), rtol=1e-12, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(base.mass_matrix(q)) > 0)
    v = np.ones(7)
    np.testing.assert_allclose(base.dissipation(q, v), 0.5 * v, atol=1e-14)
    no_friction = MultibodyModel(make_iiwa14_plant(friction=False))
    np.testing.assert_allclose(no_friction.dissipation(q, v), 0.0, atol=1e-14)


def test_batched_inputs(two_link):
    q = np.array([[0.1, 0.2], [0.3, -0.4], [1.0, 2.0]])
    v = np.ones((3, 2))
    np.testing.assert_allclose(two_link.mass_matrix(q)[1], two_link.mass_matrix(q[1]))
    np.testing.assert_allclose(two_link.bias_term(q, v)[2], two_link.bias_term(q[2], v[2]))
    tau, cov = two_link.inverse_dynamics(q, v, v)
    assert tau.shape == (3, 2) and cov.shape == (3, 2, 2)


def test_bad_input_is_refused(two_link):
    with pytest.raises(ValueError, match="q: expected shape"):
        two_link.mass_matrix(np.zeros(3))
    with pytest.raises(ValueError, match="v: expected finite"):
        two_link.bias_term(np.zeros(2), np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="tau"):
        two_link.forward_dynamics(np.zeros(2), np.zeros(2), np.zeros(4))
    with pytest.raises(ValueError, match="batch"):
        two_link.bias_term(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(TypeError, match="plant"):
        MultibodyModel("not a plant")
    with pytest.raises(ValueError, match="finalized"):
        MultibodyModel(MultibodyPlant(0.0))
    with pytest.raises(ValueError, match="masses"):
        make_two_link_plant(masses=(1.0, -1.0))
    with pytest.raises(ValueError, match="scale"):
        make_iiwa14_plant(scale=np.ones(3))


@pytest.mark.parametrize("which", ["two_link", "iiwa"])
def test_compiled_evaluator_matches(which, request):
    model = request.getfixturevalue(which)
    fast = model.compile()
    rng = np.random.default_rng(5)
    n = model.num_dof
    for _ in range(3):
        q, v, a = rng.uniform(-2, 2, (3, n))
        np.testing.assert_allclose(fast.mass_matrix(q), model.mass_matrix(q), atol=1e-14)
        np.testing.assert_allclose(fast.gravity(q), model.gravity(q), atol=1e-13)
        np.testing.assert_allclose(fast.bias_term(q, v), model.bias_term(q, v), atol=1e-13)
        np.testing.assert_allclose(fast.dissipation(q, v), model.dissipation(q, v), atol=1e-14)
        # Polarized Christoffel matrix vs the AutoDiffXd one: round-off only.
        np.testing.assert_allclose(fast.coriolis_matrix(q, v), model.coriolis_matrix(q, v),
                                   atol=1e-12)
        np.testing.assert_allclose(fast.forward_dynamics(q, v, a), model.forward_dynamics(q, v, a),
                                   atol=1e-12)
        np.testing.assert_allclose(fast.inverse_dynamics(q, v, a)[0],
                                   model.inverse_dynamics(q, v, a)[0], atol=1e-12)


@pytest.mark.parametrize("include", [True, False])
def test_inverse_dynamics_jacobian_vs_finite_differences(iiwa, include):
    rng = np.random.default_rng(2)
    q, v, a = rng.uniform(-1, 1, (3, 7))
    Jq, Jv = iiwa.inverse_dynamics_jacobian(q, v, a, include_dissipation=include)

    def tau(q, v):
        out = iiwa.inverse_dynamics(q, v, a)[0]
        return out if include else out - iiwa.dissipation(q, v)

    h = 1e-6
    fq = np.column_stack([(tau(q + h * e, v) - tau(q - h * e, v)) / (2 * h) for e in np.eye(7)])
    fv = np.column_stack([(tau(q, v + h * e) - tau(q, v - h * e)) / (2 * h) for e in np.eye(7)])
    # Central differences, h = 1e-6: ~1e-9 truncation + round-off on entries of size ~10.
    np.testing.assert_allclose(Jq, fq, atol=1e-7)
    np.testing.assert_allclose(Jv, fv, atol=1e-7)


def test_spring_elements_count_as_potential_forces():
    # A soft-chain-like pair: RevoluteSpring (k) + joint damping. g(q) must hold the spring
    # torque k q (conservative), tau_f only the damping; the compiled evaluator agrees.
    from pydrake.multibody.plant import MultibodyPlant
    from pydrake.multibody.tree import RevoluteJoint, RevoluteSpring, RotationalInertia, SpatialInertia

    plant = MultibodyPlant(0.0)
    body = plant.AddRigidBody("link", SpatialInertia.MakeFromCentralInertia(
        1.0, np.array([0.0, 0.0, -0.5]), RotationalInertia(0.1, 0.1, 0.01)))
    joint = plant.AddJoint(RevoluteJoint("joint", plant.world_frame(), body.body_frame(),
                                         np.array([0.0, 1.0, 0.0]), damping=0.7))
    plant.AddJointActuator("motor", joint)
    plant.AddForceElement(RevoluteSpring(joint, 0.0, 10.0))
    plant.Finalize()
    model = MultibodyModel(plant)
    assert not model.only_joint_damping
    fast = model.compile()
    q, v = np.array([0.4]), np.array([1.5])
    spring_and_gravity = 10.0 * 0.4 + 1.0 * 9.81 * 0.5 * np.sin(0.4)
    for m in (model, fast):
        np.testing.assert_allclose(m.gravity(q), [spring_and_gravity], rtol=1e-12)
        np.testing.assert_allclose(m.dissipation(q, v), [0.7 * 1.5], rtol=1e-12)
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    plant.SetVelocities(ctx, v)
    plant.get_actuation_input_port().FixValue(ctx, [0.3])
    vdot = plant.EvalTimeDerivatives(ctx).get_vector().CopyToVector()[1:]
    np.testing.assert_allclose(fast.forward_dynamics(q, v, np.array([0.3])), vdot, rtol=1e-12)


def test_model_takes_parameters_from_a_context():
    """``MultibodyModel(plant, context)``: rotor inertias and joint damping set in a context (the
    simulated "real" iiwa of the momentum-observer diagram) are in M, the dynamics, the compiled
    evaluator and the AutoDiffXd mass-matrix derivative; the plant's time derivatives agree."""
    from pydrake.multibody.tree import JointActuatorIndex, JointIndex

    plant = make_iiwa14_plant(friction=True, damping=np.full(7, 0.5))
    ctx = plant.CreateDefaultContext()
    armature = np.array([0.4, 0.4, 0.2, 0.2, 0.1, 0.05, 0.05])
    for i in range(7):
        actuator = plant.get_joint_actuator(JointActuatorIndex(i))
        actuator.SetRotorInertia(ctx, armature[i])
        actuator.SetGearRatio(ctx, 1.0)
    damping = np.linspace(0.3, 0.9, 7)
    for i in range(plant.num_joints()):
        joint = plant.get_joint(JointIndex(i))
        if joint.num_velocities():
            joint.SetDampingVector(ctx, [damping[joint.velocity_start()]])
    default, model = MultibodyModel(plant), MultibodyModel(plant, ctx)
    fast = model.compile()
    np.testing.assert_allclose(model.joint_damping, damping, rtol=1e-15)
    rng = np.random.default_rng(3)
    for _ in range(3):
        q, v, tau = rng.uniform(-1.5, 1.5, (3, 7))
        # the reflected inertia I_a (gear ratio 1) adds to the diagonal of M, exactly
        np.testing.assert_allclose(model.mass_matrix(q) - default.mass_matrix(q), np.diag(armature),
                                   atol=1e-12)
        plant.SetPositions(ctx, q)
        plant.SetVelocities(ctx, v)
        plant.get_actuation_input_port().FixValue(ctx, tau)
        vdot = plant.EvalTimeDerivatives(ctx).get_vector().CopyToVector()[7:]
        for m in (model, fast):
            np.testing.assert_allclose(m.forward_dynamics(q, v, tau), vdot, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(fast.mass_matrix(q), model.mass_matrix(q), atol=1e-14)
        # dM/dq is that of the default plant: the rotor inertia is constant in q
        np.testing.assert_allclose(model.mass_matrix_derivative(q, v),
                                   default.mass_matrix_derivative(q, v), atol=1e-12)
    with pytest.raises(ValueError, match="context"):
        MultibodyModel(plant, make_iiwa14_plant().CreateDefaultContext())


def test_set_rotor_inertia_adds_the_reflected_inertia_to_the_mass_matrix():
    from drake_pigp.plants import set_rotor_inertia

    plant = make_iiwa14_plant()
    context = plant.CreateDefaultContext()
    q = np.linspace(-0.5, 0.7, 7)
    plant.SetPositions(context, q)
    M0 = plant.CalcMassMatrix(context)
    armature = np.array([0.4, 0.4, 0.2, 0.2, 0.1, 0.05, 0.05])
    set_rotor_inertia(plant, context, armature)
    np.testing.assert_allclose(plant.CalcMassMatrix(context) - M0, np.diag(armature), atol=1e-14)
    # a gear ratio reflects the rotor inertia with its square
    set_rotor_inertia(plant, context, armature, gear_ratio=2.0)
    np.testing.assert_allclose(plant.CalcMassMatrix(context) - M0, 4.0 * np.diag(armature), atol=1e-13)
    # the model takes it from the context
    np.testing.assert_allclose(MultibodyModel(plant, context).mass_matrix(q) - M0, 4.0 * np.diag(armature),
                               atol=1e-13)
    with pytest.raises(ValueError, match="rotor_inertia"):
        set_rotor_inertia(plant, context, armature[:3])
