"""The contact test's calibration: ``drake_pigp.models.observer_calibration`` (NumPy) and
``drake_pigp.systems.replay`` (a static ``MomentumObserver`` replaying a record)."""

import numpy as np
import pytest

from drake_pigp.models.observer_calibration import contact_free_second_moment, variance_for_gain


def test_second_moment_is_the_mean_of_squares_after_the_start_up():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 3.0, 0.01)
    r = 0.2 + rng.standard_normal((t.size, 3)) * [0.1, 0.5, 2.0]
    C0 = contact_free_second_moment(r, t, skip=1.0)
    keep = t >= 1.0
    np.testing.assert_array_equal(C0, np.diag(np.mean(r[keep] ** 2, axis=0)))
    # about zero, bias included: not the sample covariance
    assert np.all(np.diag(C0) > np.var(r[keep], axis=0))
    with pytest.raises(ValueError, match="skip"):
        contact_free_second_moment(r, t, skip=5.0)
    with pytest.raises(ValueError, match="residual, t"):
        contact_free_second_moment(r, t[:-1])


def test_variance_for_gain_inverts_the_adaptive_gain_law():
    sigma_ref, k0 = np.array([0.05, 0.1, 0.2]), 20.0
    target = np.array([5.0, 12.0, 25.0])  # the last above K_0: no variance can raise the gain
    S = variance_for_gain(sigma_ref, k0, target)
    D_inv = np.diag(1.0 / sigma_ref)
    gain = k0 * np.linalg.inv(np.eye(3) + D_inv @ S @ D_inv)  # MomentumObserver's K_0 (I + D^-1 Σ D^-1)^-1
    np.testing.assert_allclose(np.diag(gain), [5.0, 12.0, 20.0], rtol=1e-14)
    assert S[2, 2] == 0.0 and np.count_nonzero(S - np.diag(np.diag(S))) == 0
    with pytest.raises(ValueError, match="target_gain"):
        variance_for_gain(sigma_ref, k0, [1.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def two_link_record():
    """A slow excitation of the unit two-link, its exact motor torque plus a constant offset ``d``."""
    from drake_pigp.models.excitation import random_fourier_trajectory
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    model = MultibodyModel(make_two_link_plant())
    traj = random_fourier_trajectory(2, num_harmonics=3, base_frequency=1.0, position_amplitude=0.3, rng=0)
    t = np.arange(0.0, 3.0, 1e-3)
    q, v, vdot = traj(t)
    offset = np.array([1.0, -0.5])
    tau = model.inverse_dynamics(q, v, vdot)[0] + offset
    return model, t, np.hstack([q, v]), tau, offset


def test_calibration_on_a_biased_record_is_the_bias_squared(two_link_record):
    """With the exact model, a motor-torque offset ``d`` reads as the external torque ``-d``:
    ``r -> -d`` at the rate ``K_0`` (``dr/dt = K_0 (tau_ext - r)``), so after 1 s (20 time
    constants) ``C_0 = diag(d^2)`` up to the replay's discretisation: holding the samples for 1 ms
    lags the torque by half a sample, an error ``e`` of at most ``|d tau/dt| dt / 2`` ~ 2e-3 N m here
    that oscillates with the motion, so ``mean (d + e)^2 = d^2 + 2 d mean(e) + mean(e^2)`` is within
    1e-3 relative of ``d^2``."""
    from drake_pigp.systems.replay import contact_free_residual_covariance

    model, t, x, tau, offset = two_link_record
    C0 = contact_free_residual_covariance(model, t, x, tau, 20.0, dt=1e-3, skip=1.0)
    np.testing.assert_allclose(np.diag(C0), offset**2, rtol=1e-3)
    assert np.count_nonzero(C0 - np.diag(np.diag(C0))) == 0


def test_calibration_is_the_second_moment_of_the_replayed_residual(two_link_record):
    from drake_pigp.systems import MomentumObserver
    from drake_pigp.systems.replay import contact_free_residual_covariance, replay_observers

    model, t, x, tau, _ = two_link_record
    logs = replay_observers({"static": MomentumObserver(model, 20.0)}, t, x, tau, dt=1e-3)
    times, r = logs["static"]["tau_ext_estimate"]
    assert r.shape[0] == 2 and times[0] == 0.0
    r = r.T[:len(t)]
    expected = contact_free_second_moment(r, t[:len(r)], 1.0)
    np.testing.assert_array_equal(contact_free_residual_covariance(model, t, x, tau, 20.0, dt=1e-3, skip=1.0),
                                  expected)
    with pytest.raises(ValueError, match="state, tau"):
        replay_observers({}, t, x[:, :2], tau, dt=1e-3)
