"""The soft-robot study: step data of the 100-link chain, PCC reduction, L-GP, resimulation, control."""

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def step_data():
    from diagrams import soft_robot as sr

    return sr.step_training_data(3.0, 24, seed=0)


def test_step_response_settles_to_the_static_pcc_bend(step_data):
    from diagrams import soft_robot as sr

    step, train = step_data
    assert train["q"].shape == (24, 4) and train["tau"].shape == (24, 4)
    # equidistant t_k = k T / 24, k = 1..24 (t = 0 left out)
    np.testing.assert_allclose(np.diff(train["t"]), 3.0 / 24, atol=1.5e-3)
    # the noise is the seed's 0.01 N m (24 x 4 draws: the sample std is within 30 % of it)
    assert np.std(train["tau"] - train["tau_true"]) == pytest.approx(sr.NOISE, rel=0.3)
    # static equilibrium of a uniform 1 N m joint torque: each joint bends 1/k = 0.1 rad, so each
    # segment 25 * 0.1 = 2.5 rad; after 3 s the (damped) oscillation is within 0.15 rad of it.
    np.testing.assert_allclose(step["x_r"][-1, :4], 2.5, atol=0.15)


def test_linear_pcc_prior_is_the_straight_arm_model():
    from diagrams import soft_robot as sr

    prior = sr.LinearPCCModel()
    np.testing.assert_allclose(prior.M0, prior.M0.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(prior.M0) > 0)
    q = np.array([0.1, -0.2, 0.3, 0.4])
    np.testing.assert_allclose(prior.gravity(q), 0.4 * q, atol=1e-15)  # K_r = 10/25
    tau, _ = prior.inverse_dynamics(q, q, q)
    np.testing.assert_allclose(prior.forward_dynamics(q, q, tau), q, atol=1e-10)


def test_diagram_smoke(tmp_path):
    from diagrams import soft_robot as sr

    sr.main(["--duration", "1.0", "--step-duration", "1.0", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "soft_robot.json").read_text())
    for key in ("resim_rms", "resim_rms_prior", "resim_rms_linear", "train_torque_rms", "heldout_torque_rms_lgp",
                "control_rms_lgp", "control_rms_prior", "control_rms_pd", "fit_time_s"):
        assert data[key] is not None and np.isfinite(data[key]), key
    # M^ stays positive definite along the whole logged step (the bounded kinetic GP on the PD
    # Galerkin prior); its smallest eigenvalue stays within a factor 2 of the prior's (the bound
    # lets the GP move M^ by about half the prior's smallest eigenvalue)
    assert data["mass_matrix_pd_fraction"] == 1.0
    assert data["mass_matrix_min_eig"] > 0.5 * data["prior_mass_matrix_min_eig"]
    # the learned model resimulates the whole step ...
    assert data["resim_time_reached_s"] == pytest.approx(1.0)
    # ... closer than its prior and far closer than the linear PCC model (measured 0.13 / 0.32 /
    # 0.84 rad), and within 10 % of the 2.5 rad bend each segment settles to
    assert data["resim_rms"] < data["resim_rms_prior"] < data["resim_rms_linear"]
    assert data["resim_rms"] < 0.1 * 2.5
    # the learned model explains the step's torques far better than its priors
    assert data["heldout_torque_rms_lgp"] < 0.5 * data["heldout_torque_rms_prior"]
    assert data["heldout_torque_rms_prior"] < data["heldout_torque_rms_linear"]
    # model-based tracking beats model-free PD on the chain (measured 0.07 vs 0.34 rad)
    assert data["control_rms_lgp"] < 0.5 * data["control_rms_pd"]
    assert (tmp_path / "soft_robot_resimulation.png").exists()
    assert (tmp_path / "soft_robot_control.png").exists()
