"""``drake_pigp.plants.friction`` (the Stribeck-Coulomb law, a model with it) and the
``JointFriction`` system that applies it to a plant."""

import math

import numpy as np
import pytest

from drake_pigp.plants import MultibodyModel, make_two_link_plant
from drake_pigp.plants.friction import ModelWithFriction, StribeckCoulombFriction


def test_stribeck_coulomb_law_against_hand_computed_values():
    law = StribeckCoulombFriction(coulomb=[1.5, 0.4], width=0.02, stribeck=[2.2, 0.6], stribeck_velocity=0.1)
    # joint 1 at v = v_s: (1.5 + 0.7 e^-1) tanh(5); joint 2 at v = -2 v_s: -(0.4 + 0.2 e^-4) tanh(10)
    expected = [(1.5 + 0.7 * math.exp(-1.0)) * math.tanh(5.0), -(0.4 + 0.2 * math.exp(-4.0)) * math.tanh(10.0)]
    np.testing.assert_allclose(law.torque([0.1, -0.2]), expected, rtol=1e-15)
    np.testing.assert_allclose(law.torque([0.1, -0.2]), [1.7573560338943, -0.4036631261137], rtol=1e-12)
    # no friction at rest, odd in v, the Coulomb level far from the Stribeck velocity
    np.testing.assert_array_equal(law.torque([0.0, 0.0]), [0.0, 0.0])
    v = np.array([[0.03, -0.7], [1.3, 0.05]])
    np.testing.assert_allclose(law.torque(-v), -law.torque(v), rtol=0, atol=0)
    np.testing.assert_allclose(law.torque([50.0, -50.0]), [1.5, -0.4], rtol=1e-15)


def test_plain_coulomb_when_no_stribeck_level():
    law = StribeckCoulombFriction(coulomb=0.8, width=0.05)
    np.testing.assert_allclose(law.torque(np.array([0.05, -0.1])), 0.8 * np.tanh([1.0, -2.0]), rtol=1e-15)


@pytest.mark.parametrize("kwargs, match", [
    (dict(coulomb=-1.0, width=0.02), "coulomb"),
    (dict(coulomb=1.0, width=0.0), "width"),
    (dict(coulomb=1.0, width=[0.02, 0.03]), "width"),
    (dict(coulomb=1.0, width=0.02, stribeck=np.nan), "stribeck"),
    (dict(coulomb=1.0, width=0.02, stribeck_velocity=-0.1), "stribeck_velocity"),
    (dict(coulomb=[1.0, 2.0], width=0.02, stribeck=[1.0, 2.0, 3.0]), "stribeck"),
])
def test_bad_friction_parameters_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StribeckCoulombFriction(**kwargs)


@pytest.fixture(scope="module")
def two_link_with_friction():
    law = StribeckCoulombFriction([0.5, 0.3], 0.02, [0.8, 0.4], 0.1)
    base = MultibodyModel(make_two_link_plant())
    return base, law, law.wrap(base)


def test_model_with_friction_adds_the_law_to_the_protocol(two_link_with_friction):
    base, law, model = two_link_with_friction
    assert isinstance(model, ModelWithFriction) and model.num_dof == 2
    q, v, vdot = np.array([0.3, -0.5]), np.array([0.07, -1.2]), np.array([0.4, 2.0])
    np.testing.assert_array_equal(model.mass_matrix(q), base.mass_matrix(q))
    np.testing.assert_array_equal(model.gravity(q), base.gravity(q))
    np.testing.assert_allclose(model.dissipation(q, v), base.dissipation(q, v) + law.torque(v), rtol=1e-15)
    tau, cov = model.inverse_dynamics(q, v, vdot)
    np.testing.assert_allclose(tau, base.inverse_dynamics(q, v, vdot)[0] + law.torque(v), rtol=1e-14)
    np.testing.assert_array_equal(cov, np.zeros((2, 2)))
    # forward dynamics inverts inverse dynamics with the friction in both
    np.testing.assert_allclose(model.forward_dynamics(q, v, tau), vdot, rtol=1e-10, atol=1e-12)
    # a compiled model keeps the friction
    compiled = model.compile()
    assert isinstance(compiled, ModelWithFriction)
    np.testing.assert_allclose(compiled.inverse_dynamics(q, v, vdot)[0], tau, rtol=1e-12)


def test_joint_friction_system_applies_minus_the_law():
    from drake_pigp.systems.friction import JointFriction

    law = StribeckCoulombFriction([0.5, 0.3], 0.02, [0.8, 0.4], 0.1)
    system = JointFriction(law, 2)
    context = system.CreateDefaultContext()
    x = np.array([0.3, -0.5, 0.07, -1.2])
    system.get_input_port().FixValue(context, x)
    np.testing.assert_array_equal(system.get_output_port().Eval(context), -law.torque(x[2:]))
    with pytest.raises(TypeError, match="friction"):
        JointFriction(object(), 2)
