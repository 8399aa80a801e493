"""The tracking-error bound of the augmented PD law (drake_pigp.models.error_bound.tracking_error_bound).

Ground truth: the closed-form steady state of a linear 1-DoF loop under constant and sinusoidal
disturbances, and closed loops of the unit two-link (MultibodyPlant) under a bounded torque error,
integrated by scipy; the bound's helpers against the closed-form two-link inertia.
"""

import numpy as np
import pytest
import scipy.integrate

from drake_pigp.models.error_bound import (coriolis_gain, mass_matrix_bounds, tracking_error_bound)
from drake_pigp.plants import MultibodyModel, make_two_link_plant


def test_bound_dominates_the_linear_steady_states_and_scales_with_delta():
    # m ë + k_d ė + k_p e = Δτ: a constant Δ gives e = Δ / k_p; a sinusoid of frequency ω gives
    # ‖[e, ė]‖ = |H(jω)| sqrt(1 + ω²) Δ on its crest (H = 1 / (k_p - m ω² + j k_d ω)).
    m, kp, kd, delta = 1.3, 10.0, 11.0, 0.4
    bound = tracking_error_bound(delta, [[kp]], [[kd]], m, m, 0.0)
    w = np.logspace(-3, 3, 4000)
    worst = np.max(delta * np.sqrt(1 + w ** 2) / np.abs(kp - m * w ** 2 + 1j * kd * w))
    assert bound.ultimate >= worst >= delta / kp
    assert bound.ultimate < 30 * worst  # conservative, not vacuous
    twice = tracking_error_bound(2 * delta, [[kp]], [[kd]], m, m, 0.0)
    assert twice.ultimate == pytest.approx(2 * bound.ultimate, rel=1e-12)
    assert tracking_error_bound(0.0, [[kp]], [[kd]], m, m, 0.0).ultimate == 0.0


def test_arguments_are_checked():
    with pytest.raises(ValueError, match="delta_tau"):
        tracking_error_bound(-1.0, np.eye(2), np.eye(2), 1.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="kp"):
        tracking_error_bound(1.0, -np.eye(2), np.eye(2), 1.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="mass_min"):
        tracking_error_bound(1.0, np.eye(2), np.eye(2), 3.0, 2.0, 0.0)
    with pytest.raises(ValueError, match="coriolis_bound"):
        tracking_error_bound(1.0, np.eye(2), np.eye(2), 1.0, 2.0, -1.0)


def test_helpers_against_the_two_link_closed_form():
    model = MultibodyModel(make_two_link_plant())
    q = np.stack([np.zeros(181), np.linspace(-np.pi, np.pi, 181)], axis=1)
    lm, lM = mass_matrix_bounds(model, q)
    # unit rods (central inertia m l²/12): M = [[a + 2b cos q2, d + b cos q2], [d + b cos q2, d]],
    # a = 1/12 + 1/4 + 1/12 + 1 + 1/4 = 5/3, b = 1/2, d = 1/12 + 1/4 = 1/3
    a, b, d = 5 / 3, 0.5, 1 / 3
    eig = np.array([np.linalg.eigvalsh([[a + 2 * b * c, d + b * c], [d + b * c, d]]) for c in np.cos(q[:, 1])])
    assert lm == pytest.approx(eig.min(), rel=1e-9) and lM == pytest.approx(eig.max(), rel=1e-9)
    kc = coriolis_gain(model, q)
    rng = np.random.default_rng(0)
    for _ in range(50):  # ‖C(q, v)‖ ≤ k_c ‖v‖ at random states
        x, v = q[rng.integers(len(q))], rng.standard_normal(2)
        assert np.linalg.norm(model.coriolis_matrix(x, v), 2) <= kc * np.linalg.norm(v) * (1 + 1e-12)


def test_two_link_under_a_bounded_torque_error_stays_inside_the_envelope():
    # The exact augmented-PD loop plus a torque error Δτ(t) of norm Δ̄ (a rotating vector and a
    # slowly varying one): M ë + (C + K_d + D) ė + K_p e = Δτ, integrated by scipy's RK45.
    model = MultibodyModel(make_two_link_plant())
    kp, kd, damping, delta = 10.0 * np.eye(2), 10.0 * np.eye(2), np.eye(2), 0.5
    q_grid = np.stack([np.zeros(91), np.linspace(-np.pi, np.pi, 91)], axis=1)
    lm, lM = mass_matrix_bounds(model, q_grid)
    kc = coriolis_gain(model, q_grid)
    a = np.pi / 2

    def rhs(t, x, w):
        q, v = x[:2], x[2:]
        q_d, v_d, vdot_d = a * np.sin(t) * np.ones(2), a * np.cos(t) * np.ones(2), -a * np.sin(t) * np.ones(2)
        tau = (model.mass_matrix(q) @ vdot_d + model.coriolis_matrix(q, v) @ v_d + model.gravity(q)
               + model.dissipation(q, v_d) - kp @ (q - q_d) - kd @ (v - v_d)
               + delta * np.array([np.cos(w * t), np.sin(w * t)]))
        return np.r_[v, model.forward_dynamics(q, v, tau)]

    x0 = np.array([np.pi / 4, np.pi / 4, 0.0, 0.0])
    for w in (0.3, 3.0):
        t = np.linspace(0.0, 8.0, 401)
        sol = scipy.integrate.solve_ivp(rhs, (0.0, 8.0), x0, t_eval=t, args=(w,), rtol=1e-8, atol=1e-10)
        q, v = sol.y[:2], sol.y[2:]
        z = np.linalg.norm(np.vstack([q - a * np.sin(t), v - a * np.cos(t)]), axis=0)
        v_max = np.linalg.norm(v, axis=0).max()  # the region: ‖v‖ ≤ v_max (checked a posteriori)
        bound = tracking_error_bound(delta, kp, kd + damping, lm, lM, kc * v_max)
        envelope = bound.envelope(t, z[0])
        assert np.all(z <= envelope), (w, np.max(z / envelope))
        assert z[t >= 6].max() <= bound.ultimate
        assert envelope[-1] >= bound.ultimate * (1 - 1e-12)  # the envelope's θ < 1 stay above the limit
        assert z[t >= 6].max() > 1e-3  # the disturbance is felt: the test is not trivially met
