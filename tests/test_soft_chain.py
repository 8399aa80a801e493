"""The 100-link soft chain plant and its piecewise-constant-curvature (PCC) reduction.

Ground truth here is closed form: a straight planar chain of uniform rods has an exactly known
mass matrix, the springs' energy on a PCC shape is ``1/2 (k/n_j) |q_r|^2``, and the PCC map is
linear with ``P J = I``.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from drake_pigp.plants.adapter import MultibodyModel
from drake_pigp.plants.soft_chain import PiecewiseConstantCurvature, make_soft_chain_plant

PCC = PiecewiseConstantCurvature(100, 4)
finite = st.floats(-3.0, 3.0, allow_nan=False)


@pytest.fixture(scope="module")
def chain():
    plant = make_soft_chain_plant()
    return plant, plant.CreateDefaultContext(), MultibodyModel(plant)


def straight_chain_mass_matrix(n=100, length=1.0, mass=1.0):
    """``M(0)`` of a straight chain of uniform rods (closed form, all joint axes parallel).

    ``M_jk = sum_{l >= max(j,k)} m_l (l - j + 1/2) h (l - k + 1/2) h + m_l h^2 / 12``.
    """
    h, m = length / n, mass / n
    idx = np.arange(n)
    M = np.zeros((n, n))
    for link in range(n):
        arm = np.where(idx <= link, (link - idx + 0.5) * h, 0.0)
        upstream = (idx <= link).astype(float)
        M += m * np.outer(arm, arm) + (m * h**2 / 12.0) * np.outer(upstream, upstream)
    return M


def test_plant_sizes_and_names(chain):
    plant, _, _ = chain
    assert plant.num_positions() == plant.num_velocities() == plant.num_actuators() == 100
    assert plant.GetJointByName("joint99").num_velocities() == 1


def test_straight_mass_matrix_matches_closed_form(chain):
    plant, context, _ = chain
    plant.SetPositions(context, np.zeros(100))
    M = plant.CalcMassMatrix(context)
    # float64 sums of 100 terms of size <= 1: 1e-12 absolute is round-off level.
    np.testing.assert_allclose(M, straight_chain_mass_matrix(), atol=1e-12)
    # a uniform rod of 1 kg, 1 m rotating about its end: m L^2 / 3.
    assert M[0, 0] == pytest.approx(1.0 / 3.0, abs=1e-12)


@settings(max_examples=20, deadline=None)
@given(arrays(float, 4, elements=finite))
def test_spring_energy_and_reduced_forces_on_pcc_shapes(chain, q_r):
    plant, context, model = chain
    q = PCC.expand(q_r)
    plant.SetPositions(context, q)
    K_r = PCC.reduced_stiffness(10.0)
    # each joint of segment i is bent q_r,i / 25: U = 25 * 1/2 * 10 * (q_r,i/25)^2.
    assert plant.CalcPotentialEnergy(context) == pytest.approx(0.5 * q_r @ K_r @ q_r, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(PCC.reduce_torques(model.gravity(q)), K_r @ q_r, atol=1e-12)
    v_r = q_r[::-1].copy()
    D_r = PCC.reduced_damping(1.0)
    np.testing.assert_allclose(PCC.reduce_torques(model.dissipation(q, PCC.expand(v_r))), D_r @ v_r, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(arrays(float, 4, elements=finite), arrays(float, 4, elements=finite))
def test_pcc_map_round_trip_and_virtual_work(q_r, v_r):
    np.testing.assert_allclose(PCC.reduce(PCC.expand(q_r)), q_r, atol=1e-12)
    np.testing.assert_allclose(PCC.reduce_state(PCC.expand_state(np.r_[q_r, v_r])), np.r_[q_r, v_r], atol=1e-12)
    tau = PCC.joint_torques(q_r)  # uniform joint torques per segment
    np.testing.assert_allclose(PCC.reduce_torques(tau), q_r, atol=1e-12)
    # power is invariant under the map: tau_r . v_r = tau . (J v_r)
    assert PCC.reduce_torques(tau) @ v_r == pytest.approx(tau @ PCC.expand(v_r), abs=1e-10)


def test_batched_map_and_reduced_mass_matrix(chain):
    plant, context, _ = chain
    q_r = np.array([[0.1, 0.2, 0.3, 0.4], [-1.0, 0.0, 1.0, 2.0]])
    assert PCC.expand(q_r).shape == (2, 100)
    np.testing.assert_allclose(PCC.reduce(PCC.expand(q_r)), q_r, atol=1e-12)
    M_r = PCC.reduced_mass_matrix(plant, context, np.zeros(4))
    np.testing.assert_allclose(M_r, PCC.J.T @ straight_chain_mass_matrix() @ PCC.J, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(M_r) > 0)


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="q_r"):
        PCC.expand(np.zeros(5))
    with pytest.raises(ValueError, match="q"):
        PCC.reduce(np.full(100, np.nan))
    with pytest.raises(ValueError, match="num_links"):
        PiecewiseConstantCurvature(10, 4)
    with pytest.raises(ValueError, match="stiffness"):
        make_soft_chain_plant(num_links=4, stiffness=-1.0)
    with pytest.raises(ValueError, match="num_links"):
        make_soft_chain_plant(num_links=0)


@pytest.fixture(scope="module")
def galerkin():
    from drake_pigp.plants.soft_chain import PCCGalerkinModel

    return PCCGalerkinModel(100, 4)


@settings(max_examples=8, deadline=None)
@given(arrays(float, 4, elements=finite), arrays(float, 4, elements=finite))
def test_galerkin_model_is_the_chain_on_pcc_shapes(galerkin, chain, q_r, v_r):
    plant, context, full = chain
    q, v = PCC.expand(q_r), PCC.expand(v_r)
    J = PCC.J
    # M_r = J^T M J, b_r = J^T C(q, J v_r) J v_r, g_r = K_r q_r, tau_f,r = D_r v_r (virtual work)
    M = galerkin.mass_matrix(q_r)
    np.testing.assert_allclose(M, J.T @ full.mass_matrix(q) @ J, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    np.testing.assert_allclose(galerkin.bias_term(q_r, v_r), J.T @ full.bias_term(q, v), atol=1e-10)
    np.testing.assert_allclose(galerkin.gravity(q_r), 0.4 * q_r, atol=1e-12)  # K_r = k / 25, no gravity
    np.testing.assert_allclose(galerkin.dissipation(q_r, v_r), 0.04 * v_r, atol=1e-15)
    # the polarised Christoffel matrix: C v = b, and dM/dt - 2C skew (dM/dt by central differences
    # along v_r; step 1e-5 gives ~1e-10 truncation error on entries of order 0.1)
    C = galerkin.coriolis_matrix(q_r, v_r)
    np.testing.assert_allclose(C @ v_r, galerkin.bias_term(q_r, v_r), atol=1e-10)
    h = 1e-5
    Mdot = (galerkin.mass_matrix(q_r + h * v_r) - galerkin.mass_matrix(q_r - h * v_r)) / (2 * h)
    N = Mdot - 2 * C
    np.testing.assert_allclose(N, -N.T, atol=1e-7 * max(1.0, np.abs(Mdot).max()))
    # forward and inverse dynamics are inverse to each other
    tau, _ = galerkin.inverse_dynamics(q_r, v_r, v_r)
    np.testing.assert_allclose(galerkin.forward_dynamics(q_r, v_r, tau), v_r, rtol=1e-6, atol=1e-6)


def test_galerkin_model_refuses_bad_states(galerkin):
    with pytest.raises(ValueError, match="q_r"):
        galerkin.mass_matrix(np.zeros(3))
    with pytest.raises(ValueError, match="q_r"):
        galerkin.mass_matrix(np.array([0.0, np.nan, 0.0, 0.0]))


def test_linear_pcc_prior_is_the_straight_arm_model():
    from drake_pigp.plants.soft_chain import LinearPCCModel

    prior = LinearPCCModel()
    np.testing.assert_allclose(prior.M0, prior.M0.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(prior.M0) > 0)
    q = np.array([0.1, -0.2, 0.3, 0.4])
    np.testing.assert_allclose(prior.gravity(q), 0.4 * q, atol=1e-15)  # K_r = 10/25
    tau, _ = prior.inverse_dynamics(q, q, q)
    np.testing.assert_allclose(prior.forward_dynamics(q, q, tau), q, atol=1e-10)
