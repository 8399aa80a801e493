"""Drake systems: LagrangianGPDynamics, AugmentedPDController, MomentumObserver.

Ground truth: Drake's MultibodyPlant (the unit two-link), closed forms of the error dynamics and
of the observer's first-order lag, and finite differences for the AutoDiffXd Jacobians.
"""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import LinearQuadraticRegulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, Linearize, VectorLogSink

from _doubles import SineReference, VarianceModel
from drake_pigp.plants import MultibodyModel, make_two_link_plant
from drake_pigp.systems import AugmentedPDController, LagrangianGPDynamics, MomentumObserver


@pytest.fixture(scope="module")
def model():
    return MultibodyModel(make_two_link_plant())


@pytest.fixture(scope="module")
def closed_form_model():
    """The same arm in closed form (``TwoLinkModel``, equal to ``model`` to 1e-12:
    tests/test_two_link_model.py): the long observer loops below evaluate it ~10^5 times, where
    the ``MultibodyPlant`` adapter's Coriolis matrix costs most of their time."""
    from drake_pigp.models import TwoLinkModel

    return TwoLinkModel()


# --- AugmentedPDController ---------------------------------------------------------------------


def _tracking_loop(controller_model, x0, duration, accuracy):
    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    ctrl = builder.AddSystem(AugmentedPDController(controller_model, 10.0, 10.0))
    ref = builder.AddSystem(SineReference())
    builder.Connect(plant.get_state_output_port(), ctrl.GetInputPort("state"))
    builder.Connect(ref.GetOutputPort("desired_state"), ctrl.GetInputPort("desired_state"))
    builder.Connect(ref.GetOutputPort("desired_acceleration"),
                    ctrl.GetInputPort("desired_acceleration"))
    builder.Connect(ctrl.GetOutputPort("tau"), plant.get_actuation_input_port())
    log = builder.AddSystem(VectorLogSink(4))
    builder.Connect(plant.get_state_output_port(), log.get_input_port())
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(ctx), x0)
    sim.get_mutable_integrator().set_target_accuracy(accuracy)
    sim.AdvanceTo(duration)
    data = log.FindLog(ctx)
    t, x = data.sample_times(), data.data()
    err = x[:2] - np.pi / 2 * np.sin(t)
    return t, err


def test_exact_model_tracks_to_1e6(model):
    # Exact model: M edd + (C + Kd + D) edot + Kp e = 0, so started on the reference the arm
    # stays on it; what remains is integration error (target accuracy 1e-8 -> measured ~3e-10).
    t, err = _tracking_loop(model, np.r_[0.0, 0.0, np.pi / 2, np.pi / 2], 4.0, 1e-8)
    assert t[-1] == pytest.approx(4.0)
    assert np.abs(err).max() < 1e-6


def test_exact_model_converges_from_offset(model):
    # From x0 = [pi/4, pi/4, 0, 0] the error decays (Kp = Kd = 10: time constant ~ 1 s).
    t, err = _tracking_loop(model, np.r_[np.pi / 4, np.pi / 4, 0, 0], 8.0, 1e-6)
    e0 = np.abs(err[:, 0]).max()
    late = np.abs(err[:, t > 7.0]).max()
    assert late < 1e-2 * e0


def test_control_law_closed_form(model):
    ctrl = AugmentedPDController(model, kp=np.diag([3.0, 4.0]), kd=[5.0, 6.0])
    ctx = ctrl.CreateDefaultContext()
    x, x_d, a = np.r_[0.3, -0.2, 0.5, 1.1], np.r_[0.1, 0.4, -0.3, 0.2], np.r_[0.7, -1.2]
    ctrl.GetInputPort("state").FixValue(ctx, x)
    ctrl.GetInputPort("desired_state").FixValue(ctx, x_d)
    ctrl.GetInputPort("desired_acceleration").FixValue(ctx, a)
    q, v = x[:2], x[2:]
    expected = (model.mass_matrix(q) @ a + model.coriolis_matrix(q, v) @ x_d[2:]
                + model.gravity(q) + model.dissipation(q, x_d[2:])
                - np.diag([3.0, 4.0]) @ (q - x_d[:2]) - np.diag([5.0, 6.0]) @ (v - x_d[2:]))
    tau = ctrl.GetOutputPort("tau").Eval(ctx)
    # Polarization of the bias term equals the Christoffel matrix product (round-off only).
    np.testing.assert_allclose(tau, expected, atol=1e-12)
    matrix = AugmentedPDController(model, np.diag([3.0, 4.0]), [5.0, 6.0], coriolis="matrix")
    np.testing.assert_allclose(matrix.control_law(x, x_d, a), expected, atol=1e-12)
    np.testing.assert_allclose(ctrl.GetOutputPort("status").Eval(ctx), [0.0, 0.0])


def test_controller_feedthrough_sizes_and_nonfinite(model, caplog):
    ctrl = AugmentedPDController(model, 10.0, 10.0)
    for i in range(3):
        assert ctrl.HasDirectFeedthrough(i, ctrl.GetOutputPort("tau").get_index())
    ctx = ctrl.CreateDefaultContext()
    with pytest.raises(RuntimeError, match="size=4.*'state'"):
        ctrl.GetInputPort("state").FixValue(ctx, np.zeros(3))
    x, x_d, a = np.r_[0.3, -0.2, 0.5, 1.1], np.zeros(4), np.zeros(2)
    ctrl.GetInputPort("state").FixValue(ctx, x)
    ctrl.GetInputPort("desired_state").FixValue(ctx, x_d)
    ctrl.GetInputPort("desired_acceleration").FixValue(ctx, a)
    good = ctrl.GetOutputPort("tau").Eval(ctx).copy()
    # the held torque is Context state, latched by the policy's per-step (here: forced) event
    np.testing.assert_array_equal(ctrl.GetOutputPort("status").Eval(ctx), [0.0, 0.0])
    ctrl.ExecuteForcedEvents(ctx)
    with caplog.at_level(logging.WARNING, logger="drake_pigp.systems"):
        ctrl.GetInputPort("state").FixValue(ctx, np.r_[np.nan, 0, 0, 0])
        held = ctrl.GetOutputPort("tau").Eval(ctx)
        np.testing.assert_array_equal(held, good)
        np.testing.assert_array_equal(ctrl.GetOutputPort("status").Eval(ctx), [1.0, 0.0])  # flag now
        ctrl.ExecuteForcedEvents(ctx)  # a step starting with the NaN: counted, the held torque kept
    np.testing.assert_array_equal(ctrl.GetOutputPort("tau").Eval(ctx), good)
    np.testing.assert_array_equal(ctrl.GetOutputPort("status").Eval(ctx), [1.0, 1.0])
    assert ctrl.nonfinite_count(ctx) == 1
    assert "non-finite" in caplog.text
    with pytest.raises(ValueError, match="kp"):
        AugmentedPDController(model, np.ones(3), 1.0)
    with pytest.raises(TypeError, match="model"):
        AugmentedPDController(object(), 1.0, 1.0)


# --- LagrangianGPDynamics ----------------------------------------------------------------------

states = st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6).map(np.array)


@settings(max_examples=20, deadline=None)
@given(z=states)
def test_dynamics_derivatives_equal_forward_dynamics(model, z):
    sys = LagrangianGPDynamics(model, external_torque=True)
    ctx = sys.CreateDefaultContext()
    x, tau = z[:4], z[4:]
    ctx.SetContinuousState(x)
    sys.GetInputPort("tau").FixValue(ctx, tau)
    sys.GetInputPort("tau_ext").FixValue(ctx, np.r_[0.5, -0.25])
    xdot = sys.EvalTimeDerivatives(ctx).CopyToVector()
    np.testing.assert_allclose(xdot[:2], x[2:], atol=0)
    np.testing.assert_allclose(xdot[2:], model.forward_dynamics(x[:2], x[2:], tau + [0.5, -0.25]),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sys.GetOutputPort("state").Eval(ctx), x)


def test_dynamics_matches_plant_simulation(model):
    # Simulating the learned-model system with the exact model reproduces the plant itself.
    def run(system, tau_port, state_port, set_x0):
        builder = DiagramBuilder()
        s = builder.AddSystem(system)
        u = builder.AddSystem(ConstantVectorSource(np.r_[0.3, -0.2]))
        builder.Connect(u.get_output_port(), tau_port(s))
        diagram = builder.Build()
        sim = Simulator(diagram)
        set_x0(s, diagram, sim.get_mutable_context())
        sim.get_mutable_integrator().set_target_accuracy(1e-10)
        sim.AdvanceTo(2.0)
        return state_port(s).Eval(s.GetMyContextFromRoot(sim.get_context()))

    x0 = np.r_[0.5, -0.3, 0.0, 1.0]
    x_model = run(LagrangianGPDynamics(model), lambda s: s.GetInputPort("tau"),
                  lambda s: s.GetOutputPort("state"),
                  lambda s, d, c: s.GetMyMutableContextFromRoot(c).SetContinuousState(x0))
    x_plant = run(make_two_link_plant(), lambda s: s.get_actuation_input_port(),
                  lambda s: s.get_state_output_port(),
                  lambda s, d, c: s.SetPositionsAndVelocities(s.GetMyMutableContextFromRoot(c), x0))
    # Same ODE, two error-controlled integrations at 1e-10: agreement to ~1e-7.
    np.testing.assert_allclose(x_model, x_plant, atol=1e-6)


def test_dynamics_feedthrough_size_and_nonfinite(model):
    sys = LagrangianGPDynamics(model, external_torque=True)
    state = sys.GetOutputPort("state").get_index()
    assert not sys.HasDirectFeedthrough(sys.GetInputPort("tau").get_index(), state)
    assert not sys.HasDirectFeedthrough(sys.GetInputPort("tau_ext").get_index(), state)
    ctx = sys.CreateDefaultContext()
    with pytest.raises(RuntimeError, match="size=2.*'tau'"):
        sys.GetInputPort("tau").FixValue(ctx, np.zeros(3))
    ctx.SetContinuousState(np.r_[0.1, 0.2, 0.3, 0.4])
    sys.GetInputPort("tau").FixValue(ctx, np.r_[1.0, 2.0])
    sys.GetInputPort("tau_ext").FixValue(ctx, np.zeros(2))
    good = sys.EvalTimeDerivatives(ctx).CopyToVector().copy()
    sys.ExecuteForcedEvents(ctx)  # latch the last finite torque (the per-step event in a Simulator)
    sys.GetInputPort("tau").FixValue(ctx, np.r_[np.inf, 2.0])
    np.testing.assert_array_equal(sys.EvalTimeDerivatives(ctx).CopyToVector(), good)
    sys.ExecuteForcedEvents(ctx)
    np.testing.assert_array_equal(sys.GetOutputPort("status").Eval(ctx), [1.0, 1.0])
    # without the hold (for Linearize & co.): no discrete state, and a non-finite torque raises
    bare = LagrangianGPDynamics(model, hold_nonfinite_input=False)
    assert bare.num_discrete_state_groups() == 0
    bare_ctx = bare.CreateDefaultContext()
    bare.GetInputPort("tau").FixValue(bare_ctx, np.r_[np.nan, 0.0])
    np.testing.assert_array_equal(bare.GetOutputPort("status").Eval(bare_ctx), [1.0, 0.0])
    with pytest.raises(ValueError, match="tau: expected finite"):
        bare.EvalTimeDerivatives(bare_ctx)


def _fd_jacobians(model, x, u, h=1e-6):
    def f(x, u):
        return np.r_[x[2:], model.forward_dynamics(x[:2], x[2:], u)]

    A = np.column_stack([(f(x + h * e, u) - f(x - h * e, u)) / (2 * h) for e in np.eye(4)])
    B = np.column_stack([(f(x, u + h * e) - f(x, u - h * e)) / (2 * h) for e in np.eye(2)])
    return A, B


@pytest.mark.parametrize("x0", [np.r_[np.pi, 0.0, 0.0, 0.0], np.r_[0.4, -0.7, 0.3, 0.2]])
def test_autodiff_linearize_matches_finite_differences(model, x0):
    sys = LagrangianGPDynamics(model, hold_nonfinite_input=False)  # Linearize: continuous state only
    ctx = sys.CreateDefaultContext()
    ctx.SetContinuousState(x0)
    u0 = np.r_[0.2, -0.1]
    sys.GetInputPort("tau").FixValue(ctx, u0)
    lin = Linearize(sys, ctx, input_port_index=sys.GetInputPort("tau").get_index(),
                    output_port_index=sys.GetOutputPort("state").get_index(),
                    equilibrium_check_tolerance=np.inf)
    A, B = _fd_jacobians(model, x0, u0)
    # Central differences with h = 1e-6: error ~1e-9 on entries of size ~10-50.
    np.testing.assert_allclose(lin.A(), A, atol=1e-6)
    np.testing.assert_allclose(lin.B(), B, atol=1e-6)


def test_lqr_on_learned_dynamics_stabilises_upright(model):
    sys = LagrangianGPDynamics(model, hold_nonfinite_input=False)
    ctx = sys.CreateDefaultContext()
    ctx.SetContinuousState(np.r_[np.pi, 0.0, 0.0, 0.0])  # upright: g(pi, 0) = 0, an equilibrium
    sys.GetInputPort("tau").FixValue(ctx, np.zeros(2))
    lqr = LinearQuadraticRegulator(sys, ctx, np.eye(4), np.eye(2),
                                   input_port_index=sys.GetInputPort("tau").get_index())
    lin = Linearize(sys, ctx, input_port_index=sys.GetInputPort("tau").get_index(),
                    output_port_index=sys.GetOutputPort("state").get_index())
    K = -lqr.D()
    closed = lin.A() + lin.B() @ (-K)
    assert np.all(np.linalg.eigvals(lin.A()).real.max() > 0)  # upright is unstable open loop
    assert np.linalg.eigvals(closed).real.max() < 0


class JaxPendulum:
    """A one-link pendulum written in JAX: exercises the JAX Jacobian branch."""

    num_dof = 1

    def forward_dynamics_jax(self, q, v, tau):
        return (tau - 0.3 * v - 9.81 * jnp.sin(q)) / 2.0

    def forward_dynamics(self, q, v, tau):
        return np.asarray(self.forward_dynamics_jax(jnp.asarray(q), jnp.asarray(v),
                                                    jnp.asarray(tau)))


def test_autodiff_uses_jax_jacobian():
    jax.config.update("jax_enable_x64", True)
    sys = LagrangianGPDynamics(JaxPendulum(), hold_nonfinite_input=False)
    ctx = sys.CreateDefaultContext()
    ctx.SetContinuousState(np.r_[0.4, 0.0])
    sys.GetInputPort("tau").FixValue(ctx, np.r_[9.81 * np.sin(0.4)])
    lin = Linearize(sys, ctx)
    np.testing.assert_allclose(lin.A(), [[0, 1], [-9.81 * np.cos(0.4) / 2, -0.15]], atol=1e-12)
    np.testing.assert_allclose(lin.B(), [[0], [0.5]], atol=1e-12)


# --- MomentumObserver --------------------------------------------------------------------------


def _observer_simulator(observers, tau_ext_source):
    """The two-link plant under a constant motor torque and ``tau_ext_source`` (a Drake source),
    observed by every system in ``observers``; returns the ``Simulator`` (1e-9 accuracy)."""
    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    motor = builder.AddSystem(ConstantVectorSource(np.r_[0.5, -0.3]))
    ext = builder.AddSystem(tau_ext_source)
    builder.Connect(motor.get_output_port(), plant.get_actuation_input_port())
    builder.Connect(ext.get_output_port(), plant.get_applied_generalized_force_input_port())
    for obs in observers:
        builder.AddSystem(obs)
        builder.Connect(motor.get_output_port(), obs.GetInputPort("tau"))
        builder.Connect(plant.get_state_output_port(), obs.GetInputPort("state"))
    sim = Simulator(builder.Build())
    ctx = sim.get_mutable_context()
    x0 = np.r_[0.3, -0.4, 0.5, 0.0]
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(ctx), x0)
    for obs in observers:
        obs.set_initial_state(obs.GetMyMutableContextFromRoot(ctx), x0)
    sim.get_mutable_integrator().set_target_accuracy(1e-9)
    return sim


def _observer_loop(observer, tau_ext, duration, sample_times):
    sim = _observer_simulator([observer], ConstantVectorSource(tau_ext))
    ctx = sim.get_mutable_context()
    out = []
    for t in sample_times:
        sim.AdvanceTo(t)
        out.append(observer.GetOutputPort("tau_ext_estimate").Eval(observer.GetMyContextFromRoot(ctx)).copy())
    return np.array(out)


def test_observer_step_response_is_first_order_lag(model):
    tau_ext = np.r_[1.5, -0.8]
    k = 6.0
    times = np.array([0.1, 0.25, 0.5, 1.0, 2.5])
    r = _observer_loop(MomentumObserver(model, k), tau_ext, times[-1], times)
    expected = (1 - np.exp(-k * times))[:, None] * tau_ext
    # Exact model: dr/dt = K (tau_ext - r) exactly; the residual is integration error (~1e-8).
    np.testing.assert_allclose(r, expected, atol=1e-6)
    # Steady state: the constant external torque is recovered (e^{-15} ~ 3e-7 lag left).
    np.testing.assert_allclose(r[-1], tau_ext, atol=1e-6)


def test_observer_feedthrough_and_nonfinite(model):
    obs = MomentumObserver(model, [2.0, 3.0])
    est = obs.GetOutputPort("tau_ext_estimate").get_index()
    assert obs.HasDirectFeedthrough(obs.GetInputPort("state").get_index(), est)
    assert not obs.HasDirectFeedthrough(obs.GetInputPort("tau").get_index(), est)
    ctx = obs.CreateDefaultContext()
    with pytest.raises(RuntimeError, match="size=2.*'tau'"):
        obs.GetInputPort("tau").FixValue(ctx, np.zeros(5))
    x = np.r_[0.1, 0.2, 0.3, 0.4]
    obs.GetInputPort("state").FixValue(ctx, x)
    obs.GetInputPort("tau").FixValue(ctx, np.zeros(2))
    ctx.SetContinuousState(np.r_[0.05, -0.02])
    p = model.mass_matrix(x[:2]) @ x[2:]
    r = obs.GetOutputPort("tau_ext_estimate").Eval(ctx)
    np.testing.assert_allclose(r, np.diag([2.0, 3.0]) @ (p - [0.05, -0.02]), atol=1e-14)
    good = obs.EvalTimeDerivatives(ctx).CopyToVector().copy()
    obs.ExecuteForcedEvents(ctx)  # latch the last finite inputs and estimate
    obs.GetInputPort("tau").FixValue(ctx, np.r_[np.nan, 0.0])
    np.testing.assert_array_equal(obs.EvalTimeDerivatives(ctx).CopyToVector(), good)
    obs.ExecuteForcedEvents(ctx)
    np.testing.assert_array_equal(obs.GetOutputPort("status").Eval(ctx), [1.0, 1.0])
    # a non-finite "state": the estimate holds its last finite value
    obs.GetInputPort("state").FixValue(ctx, np.r_[np.nan, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(obs.GetOutputPort("tau_ext_estimate").Eval(ctx), r)
    with pytest.raises(ValueError, match="gain"):
        MomentumObserver(model, -1.0)


class AccelerationVarianceModel(VarianceModel):
    """Σ_τ = (0.1 + vdot_1²) I: the variance grows with the acceleration, as an L-GP's does."""

    def torque_variance(self, q, v, vdot):
        return (0.1 + vdot[0] ** 2) * np.eye(2)


def test_acceleration_time_constant_filters_the_acceleration_of_sigma(model):
    """``acceleration_time_constant=tau``: Σ_τ at ``a_k = a_{k-1} + alpha (vdot^_k - a_{k-1})``,
    ``alpha = 1 - exp(-T / tau)``, started at the first update's ``vdot^``. Ground truth: the
    model's forward dynamics and the gain law, by hand."""
    vm = AccelerationVarianceModel(model)
    k0, ref, period, tc = 5.0, 0.5, 0.01, 0.05
    alpha = 1.0 - np.exp(-period / tc)
    x = np.r_[0.7, 0.2, 0.3, 0.4]
    tau1, tau2 = np.r_[0.5, -0.3], np.r_[12.0, 1.0]
    vdot1, vdot2 = model.forward_dynamics(x[:2], x[2:], tau1), model.forward_dynamics(x[:2], x[2:], tau2)
    for tcs, expected in ((tc, vdot1 + alpha * (vdot2 - vdot1)), (None, vdot2)):
        obs = MomentumObserver(vm, k0, adaptive=True, reference_std=ref, acceleration="model",
                               gain_update_period=period, acceleration_time_constant=tcs)
        ctx = obs.CreateDefaultContext()
        obs.GetInputPort("state").FixValue(ctx, x)
        obs.GetInputPort("tau").FixValue(ctx, tau1)
        ctx.SetDiscreteState(obs.EvalUniquePeriodicDiscreteUpdate(ctx))
        np.testing.assert_allclose(obs.GetOutputPort("gain").Eval(ctx),
                                   k0 / (1 + (0.1 + vdot1[0] ** 2) / ref**2), rtol=1e-12)
        obs.GetInputPort("tau").FixValue(ctx, tau2)
        ctx.SetDiscreteState(obs.EvalUniquePeriodicDiscreteUpdate(ctx))
        np.testing.assert_allclose(obs.GetOutputPort("gain").Eval(ctx),
                                   k0 / (1 + (0.1 + expected[0] ** 2) / ref**2), rtol=1e-12)
    assert abs(vdot2[0] - vdot1[0]) > 1.0  # the two differ enough for the test to mean something
    with pytest.raises(ValueError, match="acceleration_time_constant: expected a positive"):
        MomentumObserver(vm, k0, adaptive=True, reference_std=ref, acceleration_time_constant=0.0)


def test_adaptive_gain_formula_and_fallback(model):
    obs = MomentumObserver(VarianceModel(model), 5.0, adaptive=True, reference_std=0.5)
    assert obs.adaptive
    est = obs.GetOutputPort("tau_ext_estimate").get_index()
    # the sample-and-hold gain is a discrete state: no feedthrough from "tau"
    assert not obs.HasDirectFeedthrough(obs.GetInputPort("tau").get_index(), est)
    ctx = obs.CreateDefaultContext()
    x = np.r_[0.7, 0.2, 0.3, 0.4]
    obs.GetInputPort("state").FixValue(ctx, x)
    obs.GetInputPort("tau").FixValue(ctx, np.zeros(2))
    ctx.SetDiscreteState(obs.EvalUniquePeriodicDiscreteUpdate(ctx))
    # K_O = K_0 (I + D^-1 Σ D^-1)^{-1} = 5 / (1 + (0.1 + 0.49) / 0.25) per joint.
    np.testing.assert_allclose(obs.GetOutputPort("gain").Eval(ctx),
                               5.0 / (1 + 0.59 / 0.25) * np.ones(2), rtol=1e-12)
    with pytest.warns(UserWarning, match="falls back"):
        static = MomentumObserver(model, 5.0, adaptive=True)
    assert not static.adaptive
    with pytest.raises(ValueError, match="reference_std"):
        MomentumObserver(VarianceModel(model), 5.0, adaptive=True, reference_std=-1.0)
    with pytest.raises(ValueError, match="training inputs"):  # "auto" needs a learned model's data
        MomentumObserver(VarianceModel(model), 5.0, adaptive=True)
    # With σ_ref = 1e3 N m, Σ/σ_ref² < 1e-5 along the run: the adaptive observer reproduces
    # the static first-order lag to ~1e-5 relative.
    times = np.array([0.2, 0.6])
    r = _observer_loop(MomentumObserver(VarianceModel(model), 5.0, adaptive=True,
                                        reference_std=1e3), np.r_[1.0, 0.5], 0.6, times)
    np.testing.assert_allclose(r, (1 - np.exp(-5.0 * times))[:, None] * np.r_[1.0, 0.5],
                               atol=1e-5)


def test_adaptive_observer_recovers_constant_torque_under_varying_gain(closed_form_model):
    model = closed_form_model
    # σ_ref = 0.5: the gain varies between ~1.4 and ~3.5 1/s with q_1 along the run; between
    # updates dr/dt = K_k (tau_ext - r) exactly, so r -> tau_ext with rate >= ~1.4 1/s:
    # after 8 s the lag left is <= e^{-11} ~ 2e-5 of |tau_ext|.
    tau_ext = np.r_[1.0, -0.5]
    obs = MomentumObserver(VarianceModel(model), 5.0, adaptive=True, reference_std=0.5)
    r = _observer_loop(obs, tau_ext, 8.0, np.array([8.0]))
    np.testing.assert_allclose(r[-1], tau_ext, atol=1e-4)


@pytest.mark.parametrize("acceleration", ["residual", "model"])
def test_adaptive_gain_is_evaluated_at_the_static_residuals_acceleration(model, acceleration):
    """``acceleration="residual"``: Σ_τ at ``FD(q, v, tau_m + r_0)`` with the static-gain residual
    ``r_0 = K_0 (p - p^_0)``; ``"model"``: at ``FD(q, v, tau_m)``."""
    obs = MomentumObserver(AccelerationVarianceModel(model), 5.0, adaptive=True, reference_std=0.5,
                           acceleration=acceleration)
    ctx = obs.CreateDefaultContext()
    x, tau_m = np.r_[0.7, 0.2, 0.3, 0.4], np.r_[0.4, -0.1]
    obs.GetInputPort("state").FixValue(ctx, x)
    obs.GetInputPort("tau").FixValue(ctx, tau_m)
    p = model.mass_matrix(x[:2]) @ x[2:]
    r0 = np.r_[2.0, -1.0]
    if acceleration == "residual":
        ctx.SetContinuousState(np.r_[p, p - r0 / 5.0])  # r = 0, r_0 = K_0 (p - p^_0) = (2, -1)
        vdot = model.forward_dynamics(x[:2], x[2:], tau_m + r0)
    else:
        assert obs.num_continuous_states() == 2
        ctx.SetContinuousState(p)
        vdot = model.forward_dynamics(x[:2], x[2:], tau_m)
    ctx.SetDiscreteState(obs.EvalUniquePeriodicDiscreteUpdate(ctx))
    np.testing.assert_allclose(obs.GetOutputPort("gain").Eval(ctx),
                               5.0 / (1 + (0.1 + vdot[0] ** 2) / 0.25) * np.ones(2), rtol=1e-12)
    # the estimate output is the adaptive residual only (r = 0 here: p^ = p)
    np.testing.assert_allclose(obs.GetOutputPort("tau_ext_estimate").Eval(ctx), 0.0, atol=1e-14)
    with pytest.raises(ValueError, match="acceleration"):
        MomentumObserver(AccelerationVarianceModel(model), 5.0, adaptive=True, reference_std=0.5,
                         acceleration="measured")


def test_adaptive_residual_is_continuous_across_a_gain_change(model):
    obs = MomentumObserver(VarianceModel(model), 5.0, adaptive=True, reference_std=0.5)
    ctx = obs.CreateDefaultContext()
    x = np.r_[0.7, 0.2, 0.3, 0.4]
    obs.GetInputPort("state").FixValue(ctx, x)
    obs.GetInputPort("tau").FixValue(ctx, np.zeros(2))
    ctx.SetContinuousState(np.r_[0.05, -0.02, 0.05, -0.02])  # p - p^ != 0 (then p^_0)
    port = obs.GetOutputPort("tau_ext_estimate")
    e = model.mass_matrix(x[:2]) @ x[2:] - np.r_[0.05, -0.02]
    r0 = port.Eval(ctx).copy()
    np.testing.assert_allclose(r0, 5.0 * e, atol=1e-14)  # K_0 (p - p^) before the first update
    for q1 in (0.7, 0.0, 1.5):  # three gain changes (K = 5 -> 1.49 -> 2.86 -> 0.49 per joint)
        x[0] = q1
        obs.GetInputPort("state").FixValue(ctx, x)
        r_before = port.Eval(ctx).copy()
        gain_before = obs.GetOutputPort("gain").Eval(ctx).copy()
        ctx.SetDiscreteState(obs.EvalUniquePeriodicDiscreteUpdate(ctx))
        gain_after = obs.GetOutputPort("gain").Eval(ctx)
        assert np.all(np.abs(gain_after - gain_before) > 0.3)  # the gain did change
        # r = K (p - p^) - o is continuous: the offset absorbs (K_new - K_old)(p - p^)
        np.testing.assert_allclose(port.Eval(ctx), r_before, atol=1e-13)
        # ... while the algebraic form K(t)(p - p^) would have jumped
        e_now = model.mass_matrix(x[:2]) @ x[2:] - np.r_[0.05, -0.02]
        assert np.abs(gain_after * e_now - gain_before * e_now).max() > 0.05


def test_direct_collocation_on_learned_dynamics(model):
    from pydrake.planning import DirectCollocation
    from pydrake.solvers import Solve

    sys = LagrangianGPDynamics(model, hold_nonfinite_input=False)
    dc = DirectCollocation(sys, sys.CreateDefaultContext(), num_time_samples=11,
                           minimum_time_step=0.05, maximum_time_step=0.05,
                           input_port_index=sys.GetInputPort("tau").get_index())
    prog = dc.prog()
    xf = np.r_[0.3, -0.2, 0.0, 0.0]
    prog.AddBoundingBoxConstraint(np.zeros(4), np.zeros(4), dc.initial_state())
    prog.AddBoundingBoxConstraint(xf, xf, dc.final_state())
    u = dc.input()
    dc.AddRunningCost(u[0] * u[0] + u[1] * u[1])
    result = Solve(prog)
    assert result.is_success()
    x_traj = dc.ReconstructStateTrajectory(result)
    u_traj = dc.ReconstructInputTrajectory(result)
    np.testing.assert_allclose(x_traj.value(0.5).ravel(), xf, atol=1e-8)
    # The Hermite state spline takes the dynamics' derivative at the knots: residual at solver
    # feasibility tolerance (~1e-6) against the model's forward dynamics.
    for t in dc.GetSampleTimes(result):
        x, u = x_traj.value(t).ravel(), u_traj.value(t).ravel()
        f = np.r_[x[2:], model.forward_dynamics(x[:2], x[2:], u)]
        np.testing.assert_allclose(x_traj.EvalDerivative(t, 1).ravel(), f, atol=1e-5)


# --- with a (cheaply fitted) Lagrangian GP ------------------------------------------------------


@pytest.fixture(scope="module")
def lgp(model):
    from drake_pigp.models import LagrangianGP

    jax.config.update("jax_enable_x64", True)
    rng = np.random.default_rng(0)
    q, v, a = rng.uniform(-2, 2, (3, 12, 2))
    tau = model.inverse_dynamics(q, v, a)[0]
    prior = MultibodyModel(make_two_link_plant(masses=(1.5, 0.5), lengths=(1.5, 0.5),
                                               damping=(0.5, 1.5)))
    # A few optimiser iterations suffice: these tests check the systems, not the fit.
    return LagrangianGP.fit(q, v, a, tau, prior=prior, dissipation="viscous", seed=0,
                            restarts=1, maxiter=3)


def test_lgp_dynamics_autodiff_matches_finite_differences(lgp):
    sys = LagrangianGPDynamics(lgp, hold_nonfinite_input=False)
    ctx = sys.CreateDefaultContext()
    x0, u0 = np.r_[0.3, -0.4, 0.5, 0.2], np.r_[1.0, -0.5]
    ctx.SetContinuousState(x0)
    sys.GetInputPort("tau").FixValue(ctx, u0)
    fast = lgp.compile()
    np.testing.assert_allclose(sys.EvalTimeDerivatives(ctx).CopyToVector()[2:],
                               lgp.forward_dynamics(x0[:2], x0[2:], u0), rtol=1e-10, atol=1e-10)
    lin = Linearize(sys, ctx, equilibrium_check_tolerance=np.inf)
    A, B = _fd_jacobians(fast, x0, u0)
    # JAX (GP part) + Drake AutoDiffXd (prior) through the implicit function theorem vs
    # central differences (h = 1e-6) of the compiled NumPy model: ~1e-8 on entries ~40.
    np.testing.assert_allclose(lin.A(), A, atol=1e-6)
    np.testing.assert_allclose(lin.B(), B, atol=1e-6)


def test_lgp_controller_and_adaptive_observer(lgp):
    x, x_d, a = np.r_[0.3, -0.2, 0.5, 1.1], np.r_[0.1, 0.4, -0.3, 0.2], np.r_[0.7, -1.2]
    fast = AugmentedPDController(lgp, 10.0, 10.0)  # compiled dynamics_terms + polarization
    matrix = AugmentedPDController(lgp, 10.0, 10.0, coriolis="matrix")
    np.testing.assert_allclose(fast.control_law(x, x_d, a), matrix.control_law(x, x_d, a),
                               atol=1e-10)
    obs = MomentumObserver(lgp, 5.0, adaptive=True, reference_std=0.1)
    assert obs.adaptive
    ctx = obs.CreateDefaultContext()
    obs.set_initial_state(ctx, x)  # p^ = p^_0 = p: r = r_0 = 0
    obs.GetInputPort("state").FixValue(ctx, x)
    obs.GetInputPort("tau").FixValue(ctx, np.r_[1.0, 0.5])
    ctx.SetDiscreteState(obs.EvalUniquePeriodicDiscreteUpdate(ctx))
    gain = obs.GetOutputPort("gain").Eval(ctx)
    # K_O = K_0 (I + Σ/σ²)^{-1}: Σ ⪰ 0 so every gain lies in (0, K_0].
    assert np.all(gain > 0) and np.all(gain <= 5.0 + 1e-12)
    K = obs.gain_matrix(x, np.r_[1.0, 0.5])
    np.testing.assert_allclose(gain, np.diag(K), rtol=1e-12)
    # ("auto" is tested in test_adaptive_auto_reference_is_the_median_prior_std_...)
    vdot = lgp.forward_dynamics(x[:2], x[2:], np.r_[1.0, 0.5])
    sigma = lgp.torque_variance(x[:2], x[2:], vdot)
    np.testing.assert_allclose(K, 5.0 * np.linalg.inv(np.eye(2) + sigma / 0.01), rtol=1e-10)


def test_adaptive_gain_periodic_update(model):
    obs = MomentumObserver(VarianceModel(model), 5.0, adaptive=True, reference_std=0.5,
                           gain_update_period=0.01)
    est = obs.GetOutputPort("tau_ext_estimate").get_index()
    # The held gain removes the feedthrough from "tau" (only "state" and the states remain).
    assert not obs.HasDirectFeedthrough(obs.GetInputPort("tau").get_index(), est)
    assert obs.HasDirectFeedthrough(obs.GetInputPort("state").get_index(), est)
    ctx = obs.CreateDefaultContext()
    x = np.r_[0.7, 0.2, 0.3, 0.4]
    obs.GetInputPort("state").FixValue(ctx, x)
    obs.GetInputPort("tau").FixValue(ctx, np.zeros(2))
    np.testing.assert_allclose(obs.GetOutputPort("gain").Eval(ctx), [5.0, 5.0])  # K_0 until updated
    update = obs.EvalUniquePeriodicDiscreteUpdate(ctx)
    ctx.SetDiscreteState(update)
    np.testing.assert_allclose(obs.GetOutputPort("gain").Eval(ctx),
                               5.0 / (1 + 0.59 / 0.25) * np.ones(2), rtol=1e-12)
    with pytest.raises(ValueError, match="gain_update_period"):
        MomentumObserver(VarianceModel(model), 5.0, adaptive=True, reference_std=0.5, gain_update_period=0.0)


def test_torque_prior_variance_is_the_kernel_and_bounds_the_posterior(lgp):
    """``torque_prior_variance`` (compiled NumPy) is the closed-form torque kernel k_τ(x, x) of
    :mod:`lgp_kernels`, and the posterior variance is below it on the diagonal."""
    from drake_pigp.models.lgp_kernels import torque_gram

    fast = lgp.compile()
    rng = np.random.default_rng(4)
    for _ in range(3):
        q, v, a = rng.uniform(-2, 2, (3, 2))
        prior = fast.torque_prior_variance(q, v, a)
        kernel = np.asarray(torque_gram(lgp.hyperparameters, (q[None], v[None], a[None]),
                                        (q[None], v[None], a[None])))
        np.testing.assert_allclose(prior, kernel, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(lgp.torque_prior_variance(q, v, a), prior, rtol=1e-10, atol=1e-12)
        post = fast.torque_variance(q, v, a)
        assert np.all(np.diag(post) <= np.diag(prior) * (1 + 1e-9))
        assert np.all(np.linalg.eigvalsh(prior) > -1e-10)


def test_adaptive_auto_reference_is_the_median_prior_std_at_the_training_inputs(lgp):
    obs = MomentumObserver(lgp, 5.0, adaptive=True)  # reference_std="auto"
    fast = lgp.compile()
    tq, tv, ta = lgp.training_inputs()
    tr = {"q": tq, "v": tv, "a": ta}
    stds = np.sqrt([np.diag(fast.torque_prior_variance(q, v, a))
                    for q, v, a in zip(tr["q"], tr["v"], tr["a"])])
    # the 12 training inputs are fewer than the 64 it samples: the median over all of them
    np.testing.assert_allclose(obs.reference_std, np.median(stds, axis=0), rtol=1e-12)
    # at a training input the posterior is far below the prior, so the gain stays near K_0
    K = obs.gain_matrix(np.r_[tr["q"][0], tr["v"][0]], lgp.inverse_dynamics(tr["q"][0], tr["v"][0], tr["a"][0])[0])
    assert np.all(np.diag(K) > 0.5 * 5.0)


class ConstantVarianceModel(VarianceModel):
    """Σ_τ = 0.01 I (N m)^2 everywhere (contact-test test)."""

    def torque_variance(self, q, v, vdot):
        return 0.01 * np.eye(2)


def test_contact_test_restores_the_static_gain_and_joins_the_static_residual(closed_form_model):
    """With ``residual_covariance``, a residual the model's uncertainty does not explain switches
    the adaptive observer to ``K_0`` and onto the static residual; without contact the Σ-adaptive
    gain is back. Ground truth: a static observer in the same diagram and the closed-form lag."""
    from pydrake.systems.primitives import TrajectorySource

    model = closed_form_model
    from pydrake.trajectories import PiecewisePolynomial

    tau_ext, k0 = np.r_[1.5, -0.8], 5.0
    # tau_ext on for 1 <= t < 3 s
    pulse = PiecewisePolynomial.ZeroOrderHold([0.0, 1.0, 3.0, 6.0], np.c_[0 * tau_ext, tau_ext, 0 * tau_ext,
                                                                          0 * tau_ext])
    # σ_ref = 0.05: adaptive gain K_0 / (1 + 0.01 / 0.05^2) = 1 per joint without contact
    observers = {
        "static": MomentumObserver(model, k0),
        "tested": MomentumObserver(ConstantVarianceModel(model), k0, adaptive=True, reference_std=0.05,
                                   residual_covariance=1e-4, gain_update_period=0.01),
        "untested": MomentumObserver(ConstantVarianceModel(model), k0, adaptive=True, reference_std=0.05,
                                     gain_update_period=0.01),
        "boosted": MomentumObserver(ConstantVarianceModel(model), k0, adaptive=True, reference_std=0.05,
                                    residual_covariance=1e-4, gain_update_period=0.01, contact_gain=4 * k0),
    }
    sim = _observer_simulator(list(observers.values()), TrajectorySource(pulse))
    ctx = sim.get_mutable_context()
    tested = observers["tested"]
    assert tested.contact_threshold == pytest.approx(13.8155, abs=1e-4)  # chi2_2(0.999)

    def read(name, port):
        obs = observers[name]
        return obs.GetOutputPort(port).Eval(obs.GetMyContextFromRoot(ctx)).copy()

    sim.AdvanceTo(0.9)  # free motion, exact model: r_0 ~ 1e-8, no contact, the lowered gain
    assert read("tested", "contact")[0] == 0.0
    np.testing.assert_allclose(read("tested", "gain"), [1.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(read("tested", "tau_ext_estimate"), 0.0, atol=1e-6)
    # with contact_gain = 4 K_0: the onset is the first 10 ms update with d^2 > 13.8, t_d = 1.05 s
    # (|r_0(1.05)| = 1.7 (1 - e^{-0.25}) = 0.376 > 0.3735); r joins r_0 there and then
    # dr/dt = 4 K_0 (tau_ext - r): r = tau_ext (1 - e^{-0.25} e^{-20 (t - 1.05)})
    t_d = 1.05
    assert np.linalg.norm((1 - np.exp(-k0 * (t_d - 1.0))) * tau_ext) ** 2 / 0.0101 > tested.contact_threshold
    assert np.linalg.norm((1 - np.exp(-k0 * (t_d - 0.01 - 1.0))) * tau_ext) ** 2 / 0.0101 < tested.contact_threshold
    sim.AdvanceTo(1.2)
    np.testing.assert_allclose(read("boosted", "gain"), [4 * k0, 4 * k0], rtol=1e-12)
    np.testing.assert_allclose(read("boosted", "tau_ext_estimate"),
                               (1 - np.exp(-k0 * (t_d - 1.0) - 4 * k0 * (1.2 - t_d))) * tau_ext, atol=1e-6)
    # d^2 = |r_0|^2 / 0.0101 > 13.8 once |r_0| > 0.37 N m: ~50 ms after the onset (|tau_ext| = 1.7)
    for t in (1.5, 2.9):
        sim.AdvanceTo(t)
        assert read("tested", "contact")[0] == 1.0
        np.testing.assert_allclose(read("tested", "gain"), [k0, k0], rtol=1e-12)
        static = read("static", "tau_ext_estimate")
        np.testing.assert_allclose(static, (1 - np.exp(-k0 * (t - 1.0))) * tau_ext, atol=1e-6)
        np.testing.assert_allclose(read("tested", "tau_ext_estimate"), static, atol=1e-6)
    # without the test the lowered gain (1/s) lags: r = (1 - e^{-(t - 1)}) tau_ext
    np.testing.assert_allclose(read("untested", "tau_ext_estimate"), (1 - np.exp(-1.9)) * tau_ext, atol=1e-3)
    np.testing.assert_allclose(read("boosted", "gain"), [4 * k0, 4 * k0], rtol=1e-12)
    np.testing.assert_allclose(read("boosted", "tau_ext_estimate"),
                               (1 - np.exp(-k0 * (t_d - 1.0) - 4 * k0 * (2.9 - t_d))) * tau_ext, atol=1e-6)
    sim.AdvanceTo(3.5)  # released at 3 s: |r_0| = 1.7 e^{-5 (t - 3)} = 0.14, d^2 = 2.0 > chi2_2(0.5) = 1.39
    assert read("tested", "contact")[0] == 1.0  # the hysteresis: still following r_0
    np.testing.assert_allclose(read("tested", "tau_ext_estimate"), read("static", "tau_ext_estimate"), atol=1e-6)
    sim.AdvanceTo(4.5)
    assert read("tested", "contact")[0] == 0.0
    np.testing.assert_allclose(read("tested", "gain"), [1.0, 1.0], rtol=1e-12)
    # released at the first update with |r_0| <= sqrt(1.39 * 0.0101) = 0.118, t_e >= 3.54 s; then
    # dr/dt = -r (gain 1, no contact): |r(4.5)| <= 0.118 e^{-0.96} = 0.045, along tau_ext
    r = read("tested", "tau_ext_estimate")
    assert np.linalg.norm(r) <= 0.046
    # the boosted one is released with r_0 (t_e >= 3.54 s), having decayed at 4 K_0 = 20 /s since 3 s:
    # |r(t_e)| <= 1.7 e^{-20 * 0.54} < 1e-4, and |r| only shrinks after (gain 1, no contact)
    assert read("boosted", "contact")[0] == 0.0
    np.testing.assert_allclose(read("boosted", "gain"), [1.0, 1.0], rtol=1e-12)
    assert np.linalg.norm(read("boosted", "tau_ext_estimate")) < 1e-4
    np.testing.assert_allclose(r / np.linalg.norm(r), tau_ext / np.linalg.norm(tau_ext), atol=1e-3)


def test_contact_test_rejects_bad_arguments(model):
    vm = ConstantVarianceModel(model)
    with pytest.raises(ValueError, match="residual_covariance.*adaptive=True"):
        MomentumObserver(model, 5.0, residual_covariance=1e-4)
    with pytest.raises(ValueError, match=r"residual_covariance: expected a symmetric positive definite \(2, 2\)"):
        MomentumObserver(vm, 5.0, adaptive=True, reference_std=0.1, residual_covariance=np.zeros(3))
    with pytest.raises(ValueError, match="residual_covariance: expected"):
        MomentumObserver(vm, 5.0, adaptive=True, reference_std=0.1, residual_covariance=-1.0)
    with pytest.raises(ValueError, match="contact_confidence"):
        MomentumObserver(vm, 5.0, adaptive=True, reference_std=0.1, residual_covariance=1e-4,
                         contact_confidence=1.0)
    with pytest.raises(ValueError, match="release_confidence"):
        MomentumObserver(vm, 5.0, adaptive=True, reference_std=0.1, residual_covariance=1e-4,
                         release_confidence=0.9999)
    with pytest.raises(ValueError, match="contact_gain: .*needs the contact test"):
        MomentumObserver(vm, 5.0, adaptive=True, reference_std=0.1, contact_gain=20.0)
    with pytest.raises(ValueError, match="contact_gain: expected a positive definite"):
        MomentumObserver(vm, 5.0, adaptive=True, reference_std=0.1, residual_covariance=1e-4, contact_gain=-2.0)
    with pytest.raises(ValueError, match="'residual' needs residual_covariance"):
        MomentumObserver(vm, 5.0, adaptive=True, reference_std="residual")
    obs = MomentumObserver(vm, 5.0, adaptive=True, reference_std="residual",
                           residual_covariance=np.array([4e-4, 9e-4]))
    np.testing.assert_allclose(obs.reference_std, [0.02, 0.03], rtol=1e-12)
    assert obs.HasOutputPort("contact") and not MomentumObserver(vm, 5.0, adaptive=True,
                                                                  reference_std=0.1).HasOutputPort("contact")
