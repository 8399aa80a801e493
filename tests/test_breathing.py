"""Breathing compensation: Lujan model, GP reference evaluator, angle-rate maps, smoke run."""

import numpy as np
import pytest
from pydrake.math import RollPitchYaw

from diagrams.breathing_compensation import (A_MAX, P_BOX, V_MAX, PeriodicMeanEvaluator,
                                             rpy_rate_matrix, rpy_rate_matrix_dot)
from drake_pigp.models.breathing import DEFAULT_PATIENT, lujan, lujan_derivative


def test_lujan_model_and_its_derivative():
    t = np.linspace(0, 8, 2001)
    z = lujan(t, z0=1.0, b=0.3, tau=4.0, n=3, phi=0.2)
    # exhale position z0 is the maximum, z0 - b the minimum, period tau
    assert np.isclose(z.max(), 1.0, atol=1e-6) and np.isclose(z.min(), 0.7, atol=1e-6)
    np.testing.assert_allclose(lujan(t + 4.0, 1.0, 0.3, 4.0, 3, 0.2), z, atol=1e-12)
    # closed-form derivative against central differences (h = 1e-6: error ~1e-10)
    h = 1e-6
    fd = (lujan(t + h, 1.0, 0.3, 4.0, 3, 0.2) - lujan(t - h, 1.0, 0.3, 4.0, 3, 0.2)) / (2 * h)
    np.testing.assert_allclose(lujan_derivative(t, 0.3, 4.0, 3, 0.2), fd, atol=1e-7)
    with pytest.raises(ValueError, match="integer n"):
        lujan(t, 0.0, 1.0, 4.0, 1.5)


def test_patient_records_are_reproducible_and_noisy():
    t, clean, meas = DEFAULT_PATIENT.record(10.0, 25.0, seed=3)
    t2, clean2, meas2 = DEFAULT_PATIENT.record(10.0, 25.0, seed=3)
    assert t.shape == (250,) and clean.shape == (250, 6)
    np.testing.assert_array_equal(meas, meas2)
    noise = np.array([ax.noise for ax in DEFAULT_PATIENT.axes])
    np.testing.assert_allclose((meas - clean).std(0) / noise, 1.0, atol=0.2)  # 250 samples


def test_rpy_rate_matrix_matches_drake_and_its_derivative_is_consistent():
    rng = np.random.default_rng(0)
    for _ in range(5):
        rpy = rng.uniform(-1.0, 1.0, 3)
        rpy_dot = rng.normal(size=3)
        w = RollPitchYaw(rpy).CalcAngularVelocityInParentFromRpyDt(rpy_dot)
        np.testing.assert_allclose(rpy_rate_matrix(rpy) @ rpy_dot, w, atol=1e-12)
        h = 1e-6
        fd = (rpy_rate_matrix(rpy + h * rpy_dot) - rpy_rate_matrix(rpy - h * rpy_dot)) / (2 * h)
        np.testing.assert_allclose(rpy_rate_matrix_dot(rpy, rpy_dot), fd, atol=1e-8)


def test_numpy_reference_evaluator_matches_the_library_posterior():
    from drake_pigp.gp import GaussianProcess, Periodic

    t, _, meas = DEFAULT_PATIENT.record(8.0, 25.0, seed=1)
    gp = GaussianProcess(Periodic(period=4.0, lengthscale=0.8, variance=1.0), noise=0.05)
    ev = PeriodicMeanEvaluator(gp, scale=0.004)
    ev.condition(t, meas[:, 2])
    post = gp.condition(t, (meas[:, 2] - ev.offset) / 0.004)
    ts = np.linspace(8.0, 8.12, 31)
    mean, rate = ev.mean_and_rate(ts)
    lib = np.asarray(post.predict_derivatives(ts, order=1))
    np.testing.assert_allclose(mean, ev.offset + 0.004 * lib[0], atol=1e-12)
    np.testing.assert_allclose(rate, 0.004 * lib[1], atol=1e-10)


def test_short_closed_loop_runs_and_holds_the_boxes():
    from diagrams.breathing_compensation import run

    figures, logs = run(duration=0.4, offline_duration=16.0, log=lambda msg: None)
    assert figures["mpc_steps"] == 100  # 0.4 s at 4 ms
    assert figures["violations"] == 0
    assert figures["max_state_excess"] <= 1e-6 and figures["max_input_excess"] <= 0.0
    assert figures["failed_solves"] == 0 and figures["fallback_steps"] == 0
    # starting on the patient, 0.4 s in: the needle stays within ~1 mm / 0.1 deg of the motion
    for key in ("e_x_mm", "e_y_mm", "e_z_mm"):
        assert figures[key] < 1.0, (key, figures[key])
    for key in ("e_A_deg", "e_B_deg", "e_C_deg"):
        assert figures[key] < 0.1, (key, figures[key])
    assert np.all(np.abs(logs["u"]) <= A_MAX + 1e-12)
    assert np.all(np.abs(logs["X"]) <= np.concatenate([P_BOX, V_MAX]) + 1e-6)
