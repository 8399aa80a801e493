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
    assert "resim_rms" in data and "resim_rms_prior" in data
    for key in ("train_torque_rms", "heldout_torque_rms_lgp", "resim_rms_prior", "control_rms_pd",
                "control_rms_prior", "fit_time_s"):
        assert data[key] is not None and np.isfinite(data[key])
    # the learned model explains the step's torques far better than the linear prior it starts from
    assert data["heldout_torque_rms_lgp"] < 0.5 * data["heldout_torque_rms_prior"]
    assert (tmp_path / "soft_robot_resimulation.png").exists()
    assert (tmp_path / "soft_robot_control.png").exists()
