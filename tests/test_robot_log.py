"""``drake_pigp.plants.robot_log``: the simulated 1 kHz log and the Savitzky-Golay derivatives.

Ground truth: the simulated state and acceleration (the plant's own), ``MultibodyPlant`` inverse
dynamics with the drives' friction, and the filter's closed-form response to a sinusoid and to white
noise (its coefficients from ``scipy.signal.savgol_coeffs``). One 2-s log per module.
"""

import numpy as np
import pytest

from drake_pigp.plants.robot_log import (
    DRIVE_ROTOR_INERTIA,
    DRIVE_VISCOUS,
    RobotLog,
    SavitzkyGolay,
    Sensors,
    cached_robot_log,
    drive_friction,
    log_excitation,
    simulate_robot_log,
)

DT = 1e-3
DURATION = 2.0
SEED = 3


@pytest.fixture(scope="module")
def log():
    return simulate_robot_log(DURATION, SEED)


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_log_shapes_and_times(log):
    assert log.num_samples == int(DURATION / DT) + 1 and log.num_dof == 7
    half = SavitzkyGolay().half_window
    np.testing.assert_allclose(log.t, (half + np.arange(log.num_samples)) * DT, atol=1e-9)
    for name in ("q", "v", "vdot", "tau", "q_true", "v_true", "vdot_true", "tau_true"):
        assert getattr(log, name).shape == (log.num_samples, 7)


def test_logged_rows_satisfy_the_arms_dynamics(log):
    """``tau_true = M vdot + C v + g + D v + tau_fc(v)`` at every logged row (the continuous plant's
    acceleration at the logged instant): MultibodyPlant with the drives' rotor inertia and friction."""
    from drake_pigp.plants import MultibodyModel, make_iiwa14_plant, set_rotor_inertia

    plant = make_iiwa14_plant(friction=True, damping=DRIVE_VISCOUS)
    context = plant.CreateDefaultContext()
    set_rotor_inertia(plant, context, DRIVE_ROTOR_INERTIA)
    truth = drive_friction().wrap(MultibodyModel(plant, context))
    rows = np.arange(0, log.num_samples, 97)
    tau = truth.inverse_dynamics(log.q_true[rows], log.v_true[rows], log.vdot_true[rows])[0]
    np.testing.assert_allclose(tau, log.tau_true[rows], atol=1e-9)


def test_tracking_follows_the_excitation(log):
    """The controller tracks the excitation to well under its amplitude (the arm moves as planned)."""
    q_d = log_excitation(SEED)(log.t)[0]
    assert np.max(np.abs(log.q_true - q_d)) < 0.05


def test_savgol_bias_on_a_sinusoid_is_the_closed_form():
    """On ``A sin(w t)`` the estimate's error away from the ends peaks at ``A |H_d(w) - (i w)^d|``
    (the filter's frequency response); for the default filter at 1 Hz it is below 1e-4 of the
    derivative's amplitude, at 2 Hz below 1e-3."""
    sg = SavitzkyGolay()
    t = np.arange(0.0, 2.0, DT)
    w, amplitude = 2 * np.pi * 1.0, 0.7
    q = amplitude * np.sin(w * t)[:, None]
    v, vdot = sg.derivatives(q, DT)
    inner = slice(sg.half_window, -sg.half_window)
    for d, estimate, exact in ((1, v, amplitude * w * np.cos(w * t)), (2, vdot, -amplitude * w**2 * np.sin(w * t))):
        bound = sg.sinusoid_error(w, DT, d, amplitude)[0]
        error = np.max(np.abs(estimate[inner, 0] - exact[inner]))
        assert error <= bound * (1 + 1e-6) + 1e-9
        assert error >= 0.95 * bound  # the bound is attained (two periods hold its peak)
        assert bound < 1e-4 * amplitude * w**d
        assert sg.sinusoid_error(2 * w, DT, d, amplitude)[0] < 1e-3 * amplitude * (2 * w) ** d


def test_savgol_noise_is_the_closed_form_gain(log):
    """The estimates' noise part (filter of the encoder reading minus filter of the true position) has
    the std ``sigma sqrt(sum c_k^2)`` of a linear filter on white noise, ``sigma^2`` the encoder's
    noise variance plus the quantisation's ``step^2 / 12`` (within 10 %)."""
    sg, sensors = SavitzkyGolay(), Sensors()
    sigma = np.hypot(sensors.encoder_noise, sensors.encoder_resolution / np.sqrt(12))
    v_clean, vdot_clean = sg.derivatives(log.q_true, DT)
    for d, estimate, clean in ((1, log.v, v_clean), (2, log.vdot, vdot_clean)):
        inner = slice(sg.half_window, -sg.half_window)  # the clean filter's own ends are not centred
        assert _rms((estimate - clean)[inner]) == pytest.approx(sigma * sg.noise_gain(DT, d), rel=0.1)


def test_estimated_derivatives_are_close_to_the_truth(log):
    """Velocity error below 0.2 % of the velocity's RMS and acceleration error below 5 % of the
    acceleration's RMS: the noise gain above plus the bias of the friction-shaped motion."""
    assert _rms(log.v - log.v_true) < 2e-3 * _rms(log.v_true)
    assert _rms(log.vdot - log.vdot_true) < 5e-2 * _rms(log.vdot_true)
    assert _rms(log.q - log.q_true) < 3e-5
    assert _rms(log.tau - log.tau_true) == pytest.approx(Sensors().torque_noise, rel=0.1)


def test_log_is_reproducible_by_seed(log):
    again = simulate_robot_log(DURATION, SEED)
    for name in ("t", "q", "v", "vdot", "tau", "q_true", "v_true", "vdot_true", "tau_true"):
        np.testing.assert_array_equal(getattr(again, name), getattr(log, name))


def test_saved_log_loads_back_exactly(log, tmp_path):
    path = tmp_path / "log.npz"
    log.save(path)
    back = RobotLog.load(path)
    for name in ("t", "q", "v", "vdot", "tau", "q_true", "v_true", "vdot_true", "tau_true"):
        np.testing.assert_array_equal(getattr(back, name), getattr(log, name))
    assert back.info == log.info
    # the cache finds it under the same settings without simulating
    assert cached_robot_log(path, DURATION, SEED).info == log.info


def test_corrupt_and_foreign_files_are_rejected(tmp_path):
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="corrupt"):
        RobotLog.load(corrupt)
    with pytest.raises(ValueError, match="corrupt"):
        cached_robot_log(corrupt, DURATION, SEED)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, q=np.zeros((3, 7)))
    with pytest.raises(ValueError, match="not a RobotLog"):
        RobotLog.load(foreign)


def test_subsample_draws_distinct_rows_in_time_order(log):
    a, b = log.subsample(50, rng=1), log.subsample(50, rng=1)
    np.testing.assert_array_equal(a.q, b.q)
    assert np.all(np.diff(a.t) > 0)
    assert set(a.t) <= set(log.t)
    with pytest.raises(ValueError, match="n: expected"):
        log.subsample(log.num_samples + 1)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="window_length"):
        SavitzkyGolay(window_length=100)
    with pytest.raises(ValueError, match="polyorder"):
        SavitzkyGolay(window_length=11, polyorder=1)
    with pytest.raises(ValueError, match="torque_noise"):
        Sensors(torque_noise=-1.0)
    with pytest.raises(ValueError, match="duration"):
        simulate_robot_log(0.0)
    with pytest.raises(ValueError, match="band"):
        log_excitation(0, period=1.0, band=(0.1, 0.5))
