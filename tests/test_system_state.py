"""State in the Context (issue 11, item 4): the systems remember nothing on the Python object.

* two contexts of one system fed different inputs stay independent, including what each holds
  after a NaN (controller, dynamics block, observer, reference generator);
* a closed loop under an error-controlled integrator gives the same trajectory whether or not
  steps are rejected (tight vs loose accuracy), with and without injected NaN segments;
* Drake's ``MonteCarloSimulation`` over one reused tracking diagram gives, per seed, bitwise the
  results of a freshly built diagram.

Ground truth: solo runs of each context (bitwise), the controller's own law, the two-link
``MultibodyPlant`` under a constant torque, and Drake's ``RandomSimulation`` on fresh diagrams.
"""

import numpy as np
import pytest
from pydrake.common import RandomGenerator
from pydrake.symbolic import Variable
from pydrake.systems.analysis import MonteCarloSimulation, RandomSimulation, Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import VectorLogSink

from _doubles import VarianceModel
from drake_pigp.plants import MultibodyModel, make_two_link_plant
from drake_pigp.systems import AugmentedPDController, LagrangianGPDynamics, MomentumObserver

AMPLITUDE = np.pi / 2
PRIOR = dict(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5))  # diagrams/lgp_tracking


@pytest.fixture(scope="module")
def model():
    return MultibodyModel(make_two_link_plant())


@pytest.fixture(scope="module")
def prior_model():
    return MultibodyModel(make_two_link_plant(**PRIOR))


def _advance(system, context, t):
    """Run ``system`` alone on ``context`` (fixed inputs) to time ``t`` with a fresh Simulator."""
    sim = Simulator(system, context)
    sim.get_mutable_integrator().set_target_accuracy(1e-8)
    sim.AdvanceTo(t)


def _fix(system, context, **inputs):
    for name, value in inputs.items():
        system.GetInputPort(name).FixValue(context, np.asarray(value, dtype=float))


NAN2 = np.r_[np.nan, 0.0]


# --- (a) two contexts of one system are independent -------------------------------------------
def test_controller_contexts_are_independent_and_hold_their_own_torque(model):
    ctrl = AugmentedPDController(model, 10.0, 10.0)
    x_d, vdot_d = np.r_[0.1, 0.4, -0.3, 0.2], np.r_[0.7, -1.2]
    x_a, x_b = np.r_[0.3, -0.2, 0.5, 1.1], np.r_[-0.6, 0.9, -0.4, 0.0]
    ctx_a, ctx_b = ctrl.CreateDefaultContext(), ctrl.CreateDefaultContext()
    _fix(ctrl, ctx_a, state=x_a, desired_state=x_d, desired_acceleration=vdot_d)
    _fix(ctrl, ctx_b, state=x_b, desired_state=x_d, desired_acceleration=vdot_d)
    _advance(ctrl, ctx_a, 0.01)
    _advance(ctrl, ctx_b, 0.01)
    tau_a, tau_b = ctrl.control_law(x_a, x_d, vdot_d), ctrl.control_law(x_b, x_d, vdot_d)
    assert np.abs(tau_a - tau_b).min() > 0.5  # different inputs, different torques
    # A goes blind; B keeps its finite input (and is advanced after A)
    _fix(ctrl, ctx_a, state=np.r_[np.nan, x_a[1:]])
    _advance(ctrl, ctx_a, 0.02)
    _advance(ctrl, ctx_b, 0.02)
    np.testing.assert_array_equal(ctrl.GetOutputPort("tau").Eval(ctx_a), tau_a)  # A holds its own
    np.testing.assert_array_equal(ctrl.GetOutputPort("tau").Eval(ctx_b), tau_b)
    status_a, status_b = ctrl.GetOutputPort("status").Eval(ctx_a), ctrl.GetOutputPort("status").Eval(ctx_b)
    assert status_a[0] == 1.0 and status_a[1] >= 1 and ctrl.nonfinite_count(ctx_a) == status_a[1]
    np.testing.assert_array_equal(status_b, [0.0, 0.0])
    # B goes blind too: it holds B's torque, not A's
    _fix(ctrl, ctx_b, desired_acceleration=NAN2)
    _advance(ctrl, ctx_b, 0.03)
    np.testing.assert_array_equal(ctrl.GetOutputPort("tau").Eval(ctx_b), tau_b)
    np.testing.assert_array_equal(ctrl.GetOutputPort("tau").Eval(ctx_a), tau_a)


def _dynamics_run(system, context, segments):
    """Advance ``system`` on ``context`` through ``[(t_end, tau), ...]``; returns the states."""
    out = []
    for t_end, tau in segments:
        system.GetInputPort("tau").FixValue(context, tau)
        _advance(system, context, t_end)
        out.append(context.get_continuous_state_vector().CopyToVector())
    return out


def test_dynamics_contexts_are_independent_and_hold_their_own_torque(model):
    dyn = LagrangianGPDynamics(model)
    x0 = np.r_[0.5, -0.3, 0.0, 1.0]
    tau_a, tau_b = np.r_[0.3, -0.2], np.r_[-1.0, 0.8]
    seq_a = [(0.1, tau_a), (0.2, NAN2)]           # A: NaN after 0.1 s
    seq_b = [(0.1, tau_b), (0.2, tau_b)]
    ctx_a, ctx_b = dyn.CreateDefaultContext(), dyn.CreateDefaultContext()
    for ctx in (ctx_a, ctx_b):
        ctx.SetContinuousState(x0)
    interleaved = {"a": [], "b": []}
    for (ta, ua), (tb, ub) in zip(seq_a, seq_b):  # advance A, then B, segment by segment
        interleaved["a"] += _dynamics_run(dyn, ctx_a, [(ta, ua)])
        interleaved["b"] += _dynamics_run(dyn, ctx_b, [(tb, ub)])
    # solo runs, each on a system of its own: bitwise the same
    for key, seq in (("a", seq_a), ("b", seq_b)):
        solo = LagrangianGPDynamics(model)
        ctx = solo.CreateDefaultContext()
        ctx.SetContinuousState(x0)
        for got, expected in zip(interleaved[key], _dynamics_run(solo, ctx, seq)):
            np.testing.assert_array_equal(got, expected)
    # A's NaN segment ran on A's held torque: it equals A under its constant torque throughout
    const = LagrangianGPDynamics(model)
    ctx = const.CreateDefaultContext()
    ctx.SetContinuousState(x0)
    np.testing.assert_array_equal(interleaved["a"][-1], _dynamics_run(const, ctx, [(0.1, tau_a), (0.2, tau_a)])[-1])
    assert np.abs(interleaved["a"][-1] - interleaved["b"][-1]).max() > 1e-2
    assert dyn.nonfinite_count(ctx_a) >= 1 and dyn.nonfinite_count(ctx_b) == 0
    np.testing.assert_array_equal(dyn.GetOutputPort("status").Eval(ctx_b), [0.0, 0.0])
    # ground truth: the two-link MultibodyPlant under the constant torque (RK3 at 1e-8 both)
    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    diagram = builder.Build()
    sim = Simulator(diagram)
    plant_ctx = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    plant.SetPositionsAndVelocities(plant_ctx, x0)
    plant.get_actuation_input_port().FixValue(plant_ctx, tau_a)
    sim.get_mutable_integrator().set_target_accuracy(1e-8)
    sim.AdvanceTo(0.2)
    np.testing.assert_allclose(interleaved["a"][-1], plant.GetPositionsAndVelocities(plant_ctx), atol=1e-6)


def _observer_run(obs, context, segments):
    """Advance the observer through ``[(t_end, x, tau), ...]``; returns ``(r, p^)`` per segment."""
    out = []
    for t_end, x, tau in segments:
        _fix(obs, context, state=x, tau=tau)
        _advance(obs, context, t_end)
        out.append((obs.GetOutputPort("tau_ext_estimate").Eval(context).copy(),
                    context.get_continuous_state_vector().CopyToVector()))
    return out


@pytest.mark.parametrize("adaptive", [False, True])
def test_observer_contexts_are_independent_and_hold_their_own_estimate(model, adaptive):
    def make():
        if adaptive:  # the gain, offset and filter states are Context state too
            return MomentumObserver(VarianceModel(model), 5.0, adaptive=True, reference_std=0.5,
                                    acceleration_time_constant=0.05)
        return MomentumObserver(model, [2.0, 3.0])

    x_a, x_b = np.r_[0.7, 0.2, 0.3, 0.4], np.r_[-0.4, 0.6, -0.2, 0.1]
    tau_a, tau_b = np.r_[0.5, -0.3], np.r_[-0.2, 1.1]
    nan_x = np.r_[np.nan, x_a[1:]]
    seq_a = [(0.05, x_a, tau_a), (0.1, x_a, NAN2), (0.15, nan_x, tau_a), (0.2, nan_x, tau_a)]
    seq_b = [(0.05, x_b, tau_b), (0.1, x_b, tau_b), (0.15, x_b, tau_b), (0.2, x_b, tau_b)]
    obs = make()
    ctx_a, ctx_b = obs.CreateDefaultContext(), obs.CreateDefaultContext()
    got = {"a": [], "b": []}
    for sa, sb in zip(seq_a, seq_b):
        got["a"] += _observer_run(obs, ctx_a, [sa])
        got["b"] += _observer_run(obs, ctx_b, [sb])
    for key, seq in (("a", seq_a), ("b", seq_b)):
        solo = make()
        expected = _observer_run(solo, solo.CreateDefaultContext(), seq)
        for (r, z), (r_e, z_e) in zip(got[key], expected):
            np.testing.assert_array_equal(r, r_e)
            np.testing.assert_array_equal(z, z_e)
    # the NaN torque on A (0.05-0.1 s) ran on A's held torque: as if tau_a had stayed on
    ref = make()
    ctx_ref = ref.CreateDefaultContext()
    same = _observer_run(ref, ctx_ref, [(0.05, x_a, tau_a), (0.1, x_a, tau_a)])
    np.testing.assert_array_equal(got["a"][1][0], same[1][0])
    # under the NaN state (0.1-0.2 s) A's estimate holds while its momentum integration goes on
    np.testing.assert_array_equal(got["a"][3][0], got["a"][2][0])
    assert np.abs(got["a"][3][1] - got["a"][2][1]).max() > 1e-4
    assert obs.nonfinite_count(ctx_a) >= 3 and obs.nonfinite_count(ctx_b) == 0
    assert np.abs(got["a"][-1][0] - got["b"][-1][0]).max() > 1e-2
    if adaptive:  # B's gain is its own (from its own inputs), not A's held one
        gain_a, gain_b = (obs.GetOutputPort("gain").Eval(c) for c in (ctx_a, ctx_b))
        np.testing.assert_allclose(gain_b, 5.0 / (1 + (0.1 + x_b[0] ** 2) / 0.25), rtol=1e-12)
        assert np.abs(gain_a - gain_b).max() > 0.1


def test_reference_generator_contexts_are_independent_and_skip_a_nan_measurement():
    from drake_pigp.gp import GaussianProcess, SquaredExponential
    from drake_pigp.systems import GPReferenceGenerator

    t = np.linspace(0.0, 2.0, 9)
    Y = np.sin(t)[:, None]
    gen = GPReferenceGenerator([GaussianProcess(SquaredExponential(lengthscale=0.5), noise=1e-2)], t, Y, horizon=3,
                               period=0.1, update_period=0.25, update_offset=2.0)
    ctx_a, ctx_b = gen.CreateDefaultContext(), gen.CreateDefaultContext()
    for ctx, y in ((ctx_a, [1.0]), (ctx_b, [-1.0])):
        ctx.SetTime(1.99)
        gen.GetInputPort("measurement").FixValue(ctx, y)
    _advance(gen, ctx_a, 2.1)           # one update at 2.0 each
    _advance(gen, ctx_b, 2.1)
    assert gen.window_data(ctx_a)[1][-1, 0] == 1.0 and gen.window_data(ctx_b)[1][-1, 0] == -1.0
    ref_a = gen.GetOutputPort("reference").Eval(ctx_a).copy()
    gen.GetInputPort("measurement").FixValue(ctx_a, [np.nan])
    _advance(gen, ctx_a, 2.3)           # the update at 2.25 sees NaN: skipped, no raise
    _advance(gen, ctx_b, 2.3)
    window_a = gen.window_data(ctx_a)
    assert window_a[0][-1] == 2.0 and window_a[1][-1, 0] == 1.0
    assert gen.window_data(ctx_b)[0][-1] == 2.25
    np.testing.assert_array_equal(gen.GetOutputPort("data_status").Eval(ctx_a), [1.0, 0.0])
    np.testing.assert_array_equal(gen.GetOutputPort("data_status").Eval(ctx_b), [2.0, 0.0])
    status = gen.GetOutputPort("status").Eval(ctx_a)
    assert status[0] == 1.0 and status[1] >= 1
    np.testing.assert_array_equal(gen.GetOutputPort("status").Eval(ctx_b), [0.0, 0.0])
    ctx_a.SetTime(2.1)  # the reference is a function of (time, window): A's window is unchanged
    np.testing.assert_array_equal(gen.GetOutputPort("reference").Eval(ctx_a), ref_a)


# --- (b) a closed loop does not depend on rejected steps ----------------------------------------
class NanSegments(LeafSystem):
    """Passes its input through, except NaN on the open time intervals ``segments``.

    Open intervals: at a segment's start the input is still finite, so the controller's per-step
    event latches the torque at that instant whatever the integrator's steps; its timed publish
    events make every segment end a step boundary (segment ends on multiples of a dyadic
    ``boundary_period``, so that the event times equal them exactly).
    """

    def __init__(self, size, segments, boundary_period):
        super().__init__()
        self.segments = tuple(segments)
        self._u = self.DeclareVectorInputPort("u", size)
        self.DeclareVectorOutputPort("y", size, self._calc,
                                     prerequisites_of_calc={self.time_ticket(),
                                                            self.input_port_ticket(self._u.get_index())})
        self.DeclarePeriodicPublishEvent(boundary_period, 0.0, lambda context: None)

    def _calc(self, context, output):
        t = context.get_time()
        u = self._u.Eval(context)
        output.SetFromVector(np.full(u.shape, np.nan) if any(a < t < b for a, b in self.segments) else u)


class SineReference(LeafSystem):
    """``q_d = pi/2 sin t`` on both joints (diagrams/lgp_tracking.py)."""

    def __init__(self):
        super().__init__()
        self.DeclareVectorOutputPort("desired_state", 4, self._state, prerequisites_of_calc={self.time_ticket()})
        self.DeclareVectorOutputPort("desired_acceleration", 2, self._accel,
                                     prerequisites_of_calc={self.time_ticket()})

    def _state(self, context, out):
        t = context.get_time()
        out.SetFromVector(np.r_[AMPLITUDE * np.sin(t) * np.ones(2), AMPLITUDE * np.cos(t) * np.ones(2)])

    def _accel(self, context, out):
        out.SetFromVector(-AMPLITUDE * np.sin(context.get_time()) * np.ones(2))


def tracking_diagram(model, *, state_nan=(), accel_nan=(), log_period=1 / 16, random_start=False):
    """The two-link plant + ``AugmentedPDController(model)`` + the sine reference, with NaN
    segments on the measured state and on the desired acceleration. Returns
    ``(diagram, plant, ctrl, x_log, tau_log)``."""
    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    if random_start:  # RandomGenerator -> initial joint angles, through SetRandomContext
        for k, name in enumerate(("joint1", "joint2")):
            u = Variable(f"u{k}", Variable.Type.RANDOM_UNIFORM)
            plant.GetJointByName(name).set_random_angle_distribution(np.pi / 4 + 0.5 * (u - 0.5))
    ctrl = builder.AddSystem(AugmentedPDController(model, 10.0, 10.0))
    ctrl.set_name("ctrl")
    ref = builder.AddSystem(SineReference())
    x_nan = builder.AddSystem(NanSegments(4, state_nan, log_period))
    a_nan = builder.AddSystem(NanSegments(2, accel_nan, log_period))
    builder.Connect(plant.get_state_output_port(), x_nan.get_input_port())
    builder.Connect(x_nan.get_output_port(), ctrl.GetInputPort("state"))
    builder.Connect(ref.GetOutputPort("desired_state"), ctrl.GetInputPort("desired_state"))
    builder.Connect(ref.GetOutputPort("desired_acceleration"), a_nan.get_input_port())
    builder.Connect(a_nan.get_output_port(), ctrl.GetInputPort("desired_acceleration"))
    builder.Connect(ctrl.GetOutputPort("tau"), plant.get_actuation_input_port())
    x_log = builder.AddSystem(VectorLogSink(4, publish_period=log_period))
    tau_log = builder.AddSystem(VectorLogSink(2, publish_period=log_period))
    builder.Connect(plant.get_state_output_port(), x_log.get_input_port())
    builder.Connect(ctrl.GetOutputPort("tau"), tau_log.get_input_port())
    return builder.Build(), plant, ctrl, x_log, tau_log


def _simulate(model, accuracy, duration, **nan):
    diagram, plant, ctrl, x_log, tau_log = tracking_diagram(model, **nan)
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(ctx), np.r_[np.pi / 4, np.pi / 4, 0, 0])
    integrator = sim.get_mutable_integrator()  # Drake's default: error-controlled RK3
    integrator.set_target_accuracy(accuracy)
    sim.AdvanceTo(duration)
    ctrl_ctx = ctrl.GetMyContextFromRoot(ctx)
    return {"t": x_log.FindLog(ctx).sample_times().copy(), "x": x_log.FindLog(ctx).data().copy(),
            "tau": tau_log.FindLog(ctx).data().copy(),
            "rejected": integrator.get_num_step_shrinkages_from_error_control(),
            "steps": integrator.get_num_steps_taken(),
            "status": ctrl.GetOutputPort("status").Eval(ctrl_ctx).copy()}


LOOSE, TIGHT, DURATION = 1e-3, 1e-7, 2.0
NAN_SEGMENTS = dict(state_nan=[(0.5, 0.75)], accel_nan=[(1.25, 1.5)])  # multiples of 1/16 s


@pytest.fixture(scope="module")
def loops(prior_model):
    return {(acc, nan): _simulate(prior_model, acc, DURATION, **(NAN_SEGMENTS if nan else {}))
            for acc in (LOOSE, TIGHT) for nan in (False, True)}


@pytest.mark.parametrize("nan", [False, True])
def test_closed_loop_does_not_depend_on_rejected_steps(loops, nan):
    loose, tight = loops[(LOOSE, nan)], loops[(TIGHT, nan)]
    np.testing.assert_array_equal(loose["t"], tight["t"])  # the log's publish times
    # the loose integrator rejects steps and takes far fewer of them
    assert loose["rejected"] > 0 and tight["steps"] > 5 * loose["steps"]
    # What the rejected trial steps evaluated left no trace: the trajectories agree to the loose
    # target accuracy (measured: 1.4e-4 rad without NaN). Each NaN segment's end is a jump of the
    # right-hand side (held -> live torque) that error control resolves to its tolerance only,
    # once per jump: measured 1.3e-3 with the two segments, hence 2x the accuracy there.
    np.testing.assert_allclose(loose["x"], tight["x"], rtol=0, atol=(2 if nan else 1) * LOOSE)


def test_nan_segments_hold_the_torque_latched_at_their_start(loops):
    for acc in (LOOSE, TIGHT):
        run = loops[(acc, True)]
        t, tau = run["t"], run["tau"]
        for a, b in NAN_SEGMENTS["state_nan"] + NAN_SEGMENTS["accel_nan"]:
            start = np.flatnonzero(t == a)[0]
            inside = (t > a + 1e-9) & (t < b - 1e-9)
            assert inside.sum() >= 2
            # bitwise the torque of the law at the segment's start (latched by the per-step event)
            np.testing.assert_array_equal(tau[:, inside], np.repeat(tau[:, [start]], inside.sum(), axis=1))
        # both segments counted (>= 1 step each); the flag is down at the end
        assert run["status"][0] == 0.0 and run["status"][1] >= 2
        # the NaN segments changed the trajectory (far beyond the integration error)
        assert np.abs(run["x"] - loops[(acc, False)]["x"]).max() > 100 * LOOSE


# --- (c) Monte-Carlo over a reused diagram = fresh diagrams --------------------------------------
def test_monte_carlo_over_a_reused_diagram_equals_fresh_diagrams(prior_model):
    nan = dict(state_nan=[(-1.0, 0.0625), (0.3125, 0.4375)], accel_nan=[(0.625, 0.75)])  # NaN from t = 0 on
    final_time, records = 1.0, []

    def make_simulator_for(diagram):
        def make_simulator(generator):
            sim = Simulator(diagram)  # a fresh Context of the same diagram
            sim.get_mutable_integrator().set_target_accuracy(1e-4)
            return sim
        return make_simulator

    def output(system, context):
        ctrl = system.GetSubsystemByName("ctrl")
        ctrl_ctx = ctrl.GetMyContextFromRoot(context)
        held = np.concatenate([np.zeros(0)] + [ctrl_ctx.get_discrete_state(i).get_value()
                                               for i in range(ctrl_ctx.num_discrete_state_groups())])
        records.append((context.get_continuous_state_vector().CopyToVector(),
                        ctrl.GetOutputPort("status").Eval(ctrl_ctx).copy(), held))
        return float(records[-1][0][0])

    def build():
        return tracking_diagram(prior_model, random_start=True, **nan)[0]

    reused = build()
    results = MonteCarloSimulation(make_simulator_for(reused), output, final_time, 3, RandomGenerator(7))
    reused_records = list(records)
    assert len(results) == 3
    starts = set()
    for k, result in enumerate(results):
        records.clear()
        fresh = RandomSimulation(make_simulator_for(build()), output, final_time, result.generator_snapshot)
        assert fresh == result.output  # bitwise
        x, status, held = records[0]
        x_r, status_r, held_r = reused_records[k]
        np.testing.assert_array_equal(x_r, x)
        np.testing.assert_array_equal(status_r, status)
        np.testing.assert_array_equal(held_r, held)
        assert status[1] >= 3  # each run counts its own NaN steps from 0 (>= 1 per segment)
        starts.add(result.output)
    assert len(starts) == 3  # the seeds drew different initial states
