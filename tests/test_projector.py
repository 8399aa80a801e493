"""Projector-based PD+ and the variance-adaptive gain (drake_pigp.systems.projector).

Ground truth: closed forms of the gain ``K(Sigma)`` and of the projector term, the law assembled by
hand from Drake's MultibodyPlant pieces (``coriolis_matrix``, ``gravity``, ``dissipation``), and
exact-model closed loops on the unit two-link (an exponential decay of ``||[e, edot]||``).
"""

import logging

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from _doubles import SineReference
from drake_pigp.plants import MultibodyModel, make_two_link_plant
from drake_pigp.systems import ProjectorPDController, VarianceAdaptiveGain
from drake_pigp.systems.projector import projected_compensation

EPS = 1e-3


@pytest.fixture(scope="module")
def model():
    return MultibodyModel(make_two_link_plant())


# --- the variance-adaptive gain ----------------------------------------------------------------


def _scalar_gain(s, k1=100.0, k2=0.02, k0=1.0):
    k3sq = 1.0 / (k2 * (1.0 / k0 - 1.0 / k1))
    return 1.0 / (1.0 / k1 + 1.0 / (k3sq * (k2 + s)))


def test_gain_limits_closed_form():
    gain = VarianceAdaptiveGain(2)
    np.testing.assert_allclose(gain.k3, (0.02 * (1 - 1 / 100)) ** -0.5 * np.eye(2), rtol=1e-14)
    # Sigma = 0: K = (1/100 + 1/(K_3^2 K_2))^-1 = (1/100 + 0.99)^-1 = 1, exactly up to round-off
    np.testing.assert_allclose(gain.gain(np.zeros((2, 2))), np.eye(2), rtol=1e-13, atol=1e-13)
    # Sigma -> oo: K -> K_1 = 100 I; at s = 1e10 the closed form is 100 - 100^2 / (k3^2 s + ...)
    big = gain.gain(1e10 * np.eye(2))
    np.testing.assert_allclose(big, _scalar_gain(1e10) * np.eye(2), rtol=1e-12)
    assert abs(big[0, 0] - 100.0) < 1e-5
    # in between: monotone in s, the closed form for Sigma = s I
    values = [gain.gain(s * np.eye(2))[0, 0] for s in (0.0, 1e-3, 1e-2, 0.1, 1.0, 10.0)]
    np.testing.assert_allclose(values, [_scalar_gain(s) for s in (0.0, 1e-3, 1e-2, 0.1, 1.0, 10.0)],
                               rtol=1e-12)
    assert np.all(np.diff(values) > 0)


def test_gain_equals_the_inverse_form_for_a_full_covariance():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((3, 3))
    cov = A @ A.T * 0.05
    gain = VarianceAdaptiveGain(3, k1=np.diag([50.0, 100.0, 200.0]), k2=0.01, k0=2.0)
    k1, k2, k3 = gain.k1, gain.k2, gain.k3
    expected = np.linalg.inv(np.linalg.inv(k1) + np.linalg.inv(k3 @ (k2 + cov) @ k3))
    np.testing.assert_allclose(gain.gain(cov), expected, rtol=1e-11)
    np.testing.assert_allclose(gain.gain(np.zeros((3, 3))), 2.0 * np.eye(3), rtol=1e-12)
    x = rng.standard_normal(3)
    np.testing.assert_allclose(gain.apply(cov, x), expected @ x, rtol=1e-11)
    with pytest.raises(ValueError, match="k0"):
        VarianceAdaptiveGain(2, k1=1.0, k0=2.0)


# --- the projector term --------------------------------------------------------------------------


def test_projector_hand_cases():
    e = np.array([1.0, 0.0])
    # e parallel to g, e^T g > 0: the component along e is left to the plant (up to eps)
    np.testing.assert_allclose(projected_compensation(e, np.array([2.0, 0.0])),
                               [2.0 - 2.0 / (EPS + 1.0), 0.0], rtol=1e-15)
    # e^T g < 0: compensated in full
    np.testing.assert_array_equal(projected_compensation(e, np.array([-2.0, 0.0])), [-2.0, 0.0])
    # the orthogonal part is always compensated; e^T g = 0 (H = 1/2) changes nothing
    np.testing.assert_allclose(projected_compensation(e, np.array([2.0, 3.0])),
                               [2.0 - 2.0 / (EPS + 1.0), 3.0], rtol=1e-15)
    np.testing.assert_array_equal(projected_compensation(e, np.array([0.0, 3.0])), [0.0, 3.0])
    # a general direction: f - (e^T f) e / (eps + |e|^2)
    e2, f = np.array([0.3, -0.4]), np.array([1.0, -2.0])
    np.testing.assert_allclose(projected_compensation(e2, f), f - (e2 @ f) * e2 / (EPS + 0.25), rtol=1e-15)
    # e = 0: nothing projected
    np.testing.assert_array_equal(projected_compensation(np.zeros(2), f), f)


def _law_by_hand(model, x, x_d, a, kp, kd, extra_gain=0.0):
    q, v, q_d, v_d = x[:2], x[2:], x_d[:2], x_d[2:]
    e, de = q - q_d, v - v_d
    g, d = model.gravity(q), model.dissipation(q, v)

    def proj(x, f):
        s = x @ f
        h = 1.0 if s > 0 else 0.0
        return f - h * s * x / (EPS + x @ x)

    return (model.mass_matrix(q) @ a + model.coriolis_matrix(q, v) @ v_d
            + proj(e, g) - model.gravity(e) - kp @ e
            + proj(de, d) - model.dissipation(q, de) - kd @ de
            - extra_gain * (e + de))


@pytest.mark.parametrize("case", ["helps", "hurts"])
def test_control_law_against_hand_assembly(model, case):
    kp, kd = np.diag([3.0, 4.0]), np.diag([5.0, 6.0])
    q = np.array([0.6, 0.3])
    g = model.gravity(q)
    # e along +g (e^T g > 0: projected) or along -g (compensated in full); likewise edot vs d
    sign = 1.0 if case == "helps" else -1.0
    e = sign * 0.2 * g / np.linalg.norm(g)
    v = np.array([0.5, -0.4])
    de = sign * 0.3 * v / np.linalg.norm(v)  # d = D v with D = I: edot^T d has the sign of `sign`
    x = np.r_[q, v]
    x_d = np.r_[q - e, v - de]
    a = np.array([0.7, -1.2])
    assert np.sign(e @ g) == sign and np.sign(de @ model.dissipation(q, v)) == sign
    ctrl = ProjectorPDController(model, kp, kd)
    ctx = ctrl.CreateDefaultContext()
    ctrl.GetInputPort("state").FixValue(ctx, x)
    ctrl.GetInputPort("desired_state").FixValue(ctx, x_d)
    ctrl.GetInputPort("desired_acceleration").FixValue(ctx, a)
    expected = _law_by_hand(model, x, x_d, a, kp, kd)
    np.testing.assert_allclose(ctrl.GetOutputPort("tau").Eval(ctx), expected, atol=1e-12)
    terms = ctrl.feedback_terms(x, x_d, a)
    if case == "hurts":  # nothing projected: full gravity compensation minus g(e)
        np.testing.assert_allclose(terms["gravity"], g - model.gravity(e), atol=1e-13)
    else:  # the part of g along e is left to the plant
        np.testing.assert_allclose(terms["gravity"], g - (e @ g) * e / (EPS + e @ e) - model.gravity(e),
                                   atol=1e-13)
    # the adaptive variant on a parametric model: Sigma = 0, so K = I is added to Kp and Kd
    adaptive = ProjectorPDController(model, kp, kd, adaptive_gain=True)
    np.testing.assert_allclose(adaptive.control_law(x, x_d, a),
                               _law_by_hand(model, x, x_d, a, kp, kd, extra_gain=1.0), atol=1e-11)


class _ConstantCovarianceModel:
    """A MultibodyModel whose torque covariance is ``s I`` everywhere (records where it is asked)."""

    def __init__(self, model, s):
        self._m, self.s, self.num_dof, self.asked = model, s, model.num_dof, []

    def __getattr__(self, name):
        return getattr(self._m, name)

    def compile(self):
        return self

    def torque_variance(self, q, v, vdot):
        self.asked.append(np.array(vdot))
        return self.s * np.eye(2)


def test_adaptive_law_adds_the_closed_form_gain(model):
    kp, kd = 10.0 * np.eye(2), 10.0 * np.eye(2)
    x, x_d, a = np.r_[0.3, -0.2, 0.5, 1.1], np.r_[0.1, 0.4, -0.3, 0.2], np.r_[0.7, -1.2]
    for s in (0.0, 0.05, 1e9):
        fake = _ConstantCovarianceModel(model, s)
        ctrl = ProjectorPDController(fake, kp, kd, adaptive_gain=True)
        np.testing.assert_allclose(ctrl.control_law(x, x_d, a),
                                   _law_by_hand(model, x, x_d, a, kp, kd, extra_gain=_scalar_gain(s)),
                                   atol=1e-9)
        np.testing.assert_array_equal(fake.asked[-1], a)  # variance_at="desired": at vdot_d
    fake = _ConstantCovarianceModel(model, 0.05)
    pred = ProjectorPDController(fake, kp, kd, adaptive_gain=True, variance_at="predicted")
    tau = pred.control_law(x, x_d, a)
    np.testing.assert_array_equal(fake.asked[0], np.zeros(2))  # first pass at vdot = 0
    # the second pass at the model's acceleration under the first pass's torque (= tau here: s const.)
    np.testing.assert_allclose(fake.asked[1], model.forward_dynamics(x[:2], x[2:], tau), rtol=1e-10)


def test_feedthrough_nonfinite_and_arguments(model, caplog):
    ctrl = ProjectorPDController(model, 10.0, 10.0, adaptive_gain=True)
    for i in range(3):
        assert ctrl.HasDirectFeedthrough(i, ctrl.GetOutputPort("tau").get_index())
    ctx = ctrl.CreateDefaultContext()
    x = np.r_[0.3, -0.2, 0.5, 1.1]
    ctrl.GetInputPort("state").FixValue(ctx, x)
    ctrl.GetInputPort("desired_state").FixValue(ctx, np.zeros(4))
    ctrl.GetInputPort("desired_acceleration").FixValue(ctx, np.zeros(2))
    good = ctrl.GetOutputPort("tau").Eval(ctx).copy()
    ctrl.ExecuteForcedEvents(ctx)
    with caplog.at_level(logging.WARNING, logger="drake_pigp.systems"):
        ctrl.GetInputPort("state").FixValue(ctx, np.r_[np.nan, 0, 0, 0])
        np.testing.assert_array_equal(ctrl.GetOutputPort("tau").Eval(ctx), good)
        np.testing.assert_array_equal(ctrl.GetOutputPort("status").Eval(ctx), [1.0, 0.0])
        ctrl.ExecuteForcedEvents(ctx)
    np.testing.assert_array_equal(ctrl.GetOutputPort("status").Eval(ctx), [1.0, 1.0])
    assert ctrl.nonfinite_count(ctx) == 1 and "non-finite" in caplog.text
    with pytest.raises(ValueError, match="epsilon"):
        ProjectorPDController(model, 1.0, 1.0, epsilon=0.0)
    with pytest.raises(ValueError, match="variance_at"):
        ProjectorPDController(model, 1.0, 1.0, variance_at="measured")
    with pytest.raises(TypeError, match="adaptive_gain"):
        ProjectorPDController(model, 1.0, 1.0, adaptive_gain=5.0)
    with pytest.raises(ValueError, match="kd"):
        ProjectorPDController(model, 1.0, np.ones(3))


# --- exact-model closed loops --------------------------------------------------------------------


def _closed_loop(ctrl, x0, duration, accuracy=1e-7):
    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    builder.AddSystem(ctrl)
    ref = builder.AddSystem(SineReference())
    builder.Connect(plant.get_state_output_port(), ctrl.GetInputPort("state"))
    builder.Connect(ref.GetOutputPort("desired_state"), ctrl.GetInputPort("desired_state"))
    builder.Connect(ref.GetOutputPort("desired_acceleration"), ctrl.GetInputPort("desired_acceleration"))
    builder.Connect(ctrl.GetOutputPort("tau"), plant.get_actuation_input_port())
    log = builder.AddSystem(VectorLogSink(4))
    builder.Connect(plant.get_state_output_port(), log.get_input_port())
    sim = Simulator(builder.Build())
    ctx = sim.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(ctx), x0)
    sim.get_mutable_integrator().set_target_accuracy(accuracy)
    sim.AdvanceTo(duration)
    data = log.FindLog(ctx)
    t, x = data.sample_times(), data.data()
    a = np.pi / 2
    err = np.vstack([x[:2] - a * np.sin(t), x[2:] - a * np.cos(t)])
    return t, np.linalg.norm(err, axis=0)


@pytest.mark.parametrize("adaptive", [False, True])
def test_exact_model_converges_exponentially(model, adaptive):
    ctrl = ProjectorPDController(model, 10.0, 10.0, adaptive_gain=adaptive or None)
    t, norm = _closed_loop(ctrl, np.array([np.pi / 4, np.pi / 4, 0.0, 0.0]), 8.0)
    # log ||[e, edot]|| against t over [1, 6] s (past the first swing, above the integration
    # error): a straight line of negative slope, i.e. an exponential decay.
    window = (t >= 1.0) & (t <= 6.0)
    slope, intercept = np.polyfit(t[window], np.log(norm[window]), 1)
    assert slope < -0.5, slope
    residual = np.log(norm[window]) - (slope * t[window] + intercept)
    assert np.abs(residual).max() < 1.0  # the decay stays within e^±1 of the fitted exponential
    assert norm[0] > 1.0 and norm[t >= 7.0].max() < 1e-2 * norm[0]


def test_exact_model_started_on_the_reference_stays_on_it(model):
    ctrl = ProjectorPDController(model, 10.0, 10.0)
    t, norm = _closed_loop(ctrl, np.array([0.0, 0.0, np.pi / 2, np.pi / 2]), 4.0, accuracy=1e-8)
    assert norm.max() < 1e-6


def test_sample_and_hold_gain_lives_in_the_context(model):
    # gain_update_period: K(Sigma) is sampled by a periodic event into the Context; the torque is
    # the law with that held gain, and equals the continuous law right after an update.
    fake = _ConstantCovarianceModel(model, 0.05)
    ctrl = ProjectorPDController(fake, 10.0, 10.0, adaptive_gain=True, gain_update_period=0.01)
    ctx = ctrl.CreateDefaultContext()
    x, x_d, a = np.r_[0.3, -0.2, 0.5, 1.1], np.r_[0.1, 0.4, -0.3, 0.2], np.r_[0.7, -1.2]
    for port, value in (("state", x), ("desired_state", x_d), ("desired_acceleration", a)):
        ctrl.GetInputPort(port).FixValue(ctx, value)
    # before any update the gain is K(0) = I
    np.testing.assert_allclose(ctrl.GetOutputPort("gain").Eval(ctx), np.eye(2).reshape(-1), atol=1e-13)
    ctrl.ExecuteForcedEvents(ctx)  # the policy's event: the inputs are latched
    np.testing.assert_allclose(ctrl.GetOutputPort("tau").Eval(ctx), ctrl.control_law(x, x_d, a, gain=1.0),
                               atol=1e-10)
    # the periodic update (its first at t = 0, under a Simulator): the gain becomes K(0.05 I)
    Simulator(ctrl, ctx).AdvanceTo(0.005)
    np.testing.assert_allclose(ctrl.GetOutputPort("gain").Eval(ctx), _scalar_gain(0.05) * np.eye(2).reshape(-1),
                               rtol=1e-12)
    np.testing.assert_allclose(ctrl.GetOutputPort("tau").Eval(ctx), ctrl.control_law(x, x_d, a), atol=1e-9)
    with pytest.raises(ValueError, match="gain_update_period"):
        ProjectorPDController(model, 1.0, 1.0, gain_update_period=0.01)
    # a closed loop with the held gain tracks like the continuous one (exact model: K = I throughout)
    held = ProjectorPDController(model, 10.0, 10.0, adaptive_gain=True, gain_update_period=0.01)
    cont = ProjectorPDController(model, 10.0, 10.0, adaptive_gain=True)
    x0 = np.array([np.pi / 4, np.pi / 4, 0.0, 0.0])
    t1, n1 = _closed_loop(held, x0, 3.0)
    t2, n2 = _closed_loop(cont, x0, 3.0)
    assert abs(np.interp(3.0, t1, n1) - np.interp(3.0, t2, n2)) < 1e-4 * n1[0]


def test_projected_compensation_propagates_nan():
    # the shortcut for x^T f <= 0 (f unchanged) must not turn a NaN error into a finite torque
    assert np.all(np.isnan(projected_compensation(np.array([np.nan, 0.0]), np.array([1.0, 2.0]))))
    out = projected_compensation(np.zeros(2), np.array([1, 2]))
    assert out.dtype == float and np.array_equal(out, [1.0, 2.0])
