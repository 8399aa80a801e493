"""Energy-shaping swing-up (drake_pigp.systems.energy) against closed forms and Drake's plant."""

import json

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Linearize, VectorLogSink

from drake_pigp.plants import MultibodyModel, make_two_link_plant
from drake_pigp.systems.energy import EnergyShapingController, upright_lqr, wrap_angle

Q_UP = np.array([np.pi, 0.0])


@pytest.fixture(scope="module")
def exact():
    return MultibodyModel(make_two_link_plant())


def _simulate(controller, x0, duration, accuracy=1e-4):
    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    ctrl = builder.AddSystem(controller)
    builder.Connect(plant.get_state_output_port(), ctrl.GetInputPort("state"))
    builder.Connect(ctrl.GetOutputPort("tau"), plant.get_actuation_input_port())
    log = builder.AddSystem(VectorLogSink(4))
    builder.Connect(plant.get_state_output_port(), log.get_input_port())
    simulator = Simulator(builder.Build())
    simulator.get_mutable_integrator().set_target_accuracy(accuracy)
    context = simulator.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context), x0)
    simulator.AdvanceTo(duration)
    data = log.FindLog(context)
    return data.sample_times(), data.data(), ctrl.GetMyContextFromRoot(context)


def _trapezoid_cumulative(t, y):
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(t))])


def test_multibody_model_energies_match_closed_forms(exact):
    q, v = np.array([0.4, -1.1]), np.array([0.7, -2.0])
    assert exact.kinetic_energy(q, v) == pytest.approx(0.5 * v @ exact.mass_matrix(q) @ v, rel=1e-12)
    # Uniform rods, COM at l/2: V(q*) - V(0) = m1 g l1 + m2 g (2 l1 + l2) = 10 + 30 J.
    assert exact.potential_energy(Q_UP) - exact.potential_energy(np.zeros(2)) == pytest.approx(40.0, rel=1e-12)
    # dV/dq = gravity(q) (central differences of V; tests may difference).
    h = 1e-6
    grad = [(exact.potential_energy(q + h * e) - exact.potential_energy(q - h * e)) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(grad, exact.gravity(q), atol=1e-6)
    compiled = exact.compile()
    assert compiled.potential_energy(q) == pytest.approx(exact.potential_energy(q), rel=1e-14)
    assert compiled.kinetic_energy(q, v) == pytest.approx(exact.kinetic_energy(q, v), rel=1e-14)


def test_shaped_energy_follows_the_closed_form_without_damper(exact):
    """d_s = 0: E_s(t) - E* = (E_s(0) - E*) exp(-k_E ∫ v_1² dt) on a simulated trajectory."""
    k_energy = 0.3
    ctrl = EnergyShapingController(exact, k_energy, 20.0, 0.0, switch_level=1e-12)  # never switches
    t, x, _ = _simulate(ctrl, np.array([0.2, -0.1, 0.3, 0.2]), 1.0, accuracy=1e-7)
    gap = np.array([ctrl.shaped_energy(x[:, k]) for k in range(t.size)]) - ctrl.upright_energy
    predicted = gap[0] * np.exp(-k_energy * _trapezoid_cumulative(t, x[2] ** 2))
    assert gap[-1] > 0.5 * gap[0]  # the pump did work (from about -39 J)
    np.testing.assert_allclose(gap, predicted, rtol=1e-4)


def test_shaped_energy_rate_with_damper_matches_power_balance(exact):
    """d/dt (E_s - E*) = -k_E (E_s - E*) v_1² - d_s v_2², integrated along the trajectory."""
    k_energy, d_align = 0.3, 3.0
    ctrl = EnergyShapingController(exact, k_energy, 20.0, d_align, switch_level=1e-12)
    t, x, _ = _simulate(ctrl, np.array([0.2, -0.1, 0.3, 0.2]), 2.0, accuracy=1e-7)
    gap = np.array([ctrl.shaped_energy(x[:, k]) for k in range(t.size)]) - ctrl.upright_energy
    rate = -k_energy * gap * x[2] ** 2 - d_align * x[3] ** 2
    np.testing.assert_allclose(gap - gap[0], _trapezoid_cumulative(t, rate), atol=1e-4 * abs(gap[0]))


def test_lqr_linearisation_matches_drake_plant_and_stabilises(exact):
    Q, R = np.diag([10.0, 10.0, 1.0, 1.0]), np.eye(2)
    K, S, tau0 = upright_lqr(exact, Q, R)
    np.testing.assert_allclose(tau0, 0.0, atol=1e-12)  # the upright is an equilibrium of gravity
    plant = make_two_link_plant()  # ground truth: Drake's own linearisation of the MultibodyPlant
    context = plant.CreateDefaultContext()
    plant.SetPositionsAndVelocities(context, np.r_[Q_UP, 0.0, 0.0])
    plant.get_actuation_input_port().FixValue(context, tau0)
    lin = Linearize(plant, context, input_port_index=plant.get_actuation_input_port().get_index(),
                    output_port_index=plant.get_state_output_port().get_index())
    A, B = lin.A(), lin.B()
    eig = np.linalg.eigvals(A - B @ K)
    assert np.max(eig.real) < 0
    # K is the Riccati solution of (A, B): S is symmetric PD and K = R⁻¹ Bᵀ S.
    np.testing.assert_allclose(K, np.linalg.solve(R, B.T @ S), rtol=1e-6, atol=1e-8)
    residual = A.T @ S + S @ A - S @ B @ np.linalg.solve(R, B.T @ S) + Q
    np.testing.assert_allclose(residual, 0.0, atol=1e-6 * np.abs(S).max())


def test_mode_latches_in_the_context(exact):
    ctrl = EnergyShapingController(exact, 0.3, 20.0, 3.0, switch_level=5.0)
    near_top, bottom = np.array([np.pi - 0.02, 0.01, 0.0, 0.0]), np.array([0.1, 0.0, 0.2, 0.0])
    a, b = ctrl.CreateDefaultContext(), ctrl.CreateDefaultContext()
    ctrl.get_input_port(0).FixValue(a, near_top)
    ctrl.get_input_port(0).FixValue(b, bottom)
    assert ctrl.mode(a) == ctrl.mode(b) == 0
    np.testing.assert_allclose(ctrl.GetOutputPort("tau").Eval(a), ctrl.swing_law(near_top))
    ctrl.ExecuteForcedEvents(a)
    ctrl.ExecuteForcedEvents(b)
    assert ctrl.mode(a) == 1 and ctrl.mode(b) == 0  # independent contexts
    np.testing.assert_allclose(ctrl.GetOutputPort("tau").Eval(a), ctrl.balance_law(near_top))
    np.testing.assert_allclose(ctrl.GetOutputPort("mode").Eval(a), [1.0])
    ctrl.get_input_port(0).FixValue(a, bottom)  # latched: leaving the basin keeps the LQR
    ctrl.ExecuteForcedEvents(a)
    assert ctrl.mode(a) == 1
    np.testing.assert_allclose(ctrl.GetOutputPort("tau").Eval(a), ctrl.balance_law(bottom))


def test_nonfinite_state_holds_last_torque(exact):
    ctrl = EnergyShapingController(exact, 0.3, 20.0, 3.0)
    context = ctrl.CreateDefaultContext()
    x = np.array([0.1, 0.0, 0.2, 0.0])
    ctrl.get_input_port(0).FixValue(context, x)
    ctrl.ExecuteForcedEvents(context)
    ctrl.get_input_port(0).FixValue(context, np.array([np.nan, 0.0, 0.2, 0.0]))
    ctrl.ExecuteForcedEvents(context)
    np.testing.assert_allclose(ctrl.GetOutputPort("tau").Eval(context), ctrl.swing_law(x))
    np.testing.assert_allclose(ctrl.GetOutputPort("status").Eval(context), [1.0, 1.0])
    assert ctrl.mode(context) == 0


def test_swing_up_of_exact_model_succeeds(exact):
    ctrl = EnergyShapingController(exact, 0.3, 20.0, 3.0, switch_level=5.0)
    t, x, ctx = _simulate(ctrl, np.array([0.15, -0.1, 0.3, -0.2]), 8.0)
    err = np.linalg.norm(np.vstack([wrap_angle(x[:2] - Q_UP[:, None]), x[2:]]), axis=0)
    assert ctrl.mode(ctx) == 1
    assert np.all(err[t >= 7.0] < 1e-2)


def test_bad_arguments_raise(exact):
    with pytest.raises(ValueError, match="k_energy"):
        EnergyShapingController(exact, 0.0)
    with pytest.raises(ValueError, match="d_align"):
        EnergyShapingController(exact, 0.3, 1.0, -1.0)
    with pytest.raises(ValueError, match="Q, R"):
        upright_lqr(exact, np.eye(3), np.eye(2))


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi / 2, 0.1]),
                               [np.pi, np.pi, -np.pi / 2, 0.1])


def test_quick_diagram_writes_the_keys(tmp_path):
    from diagrams import energy_swing_up

    path = energy_swing_up.main(["--quick", "--duration", "8", "--out", str(tmp_path)])
    figures = json.loads(path.read_text())
    for m in ("exact", "param", "lgp"):
        for key in ("success_rate", "time_to_upright_median", "energy_error_rms", "upright_energy_error",
                    "switch_rate", "lqr_closed_loop_max_real", "final_error_median"):
            assert f"{key}_{m}" in figures
    assert figures["success_rate_exact"] == 1.0
    assert (tmp_path / "energy_swing_up.png").exists()
