"""ModelPredictiveController: LQR equivalence, closed-loop constraints, fallback, RTI, ports."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LinearSystem, LogVectorOutput

from drake_pigp.control import CondensedQP, FullNLP, RealTimeIteration, SparseQP
from drake_pigp.systems.mpc import ModelPredictiveController, MpcStatus

from_dynamics = ModelPredictiveController.from_dynamics  # OCP + strategy + system in one call

H = 0.1
A_DI = np.array([[1.0, H], [0.0, 1.0]])
B_DI = np.array([[0.5 * H * H], [H]])


def double_integrator(x, u):
    return jnp.asarray(A_DI) @ x + jnp.asarray(B_DI) @ u


def unicycle(x, u):
    """Seed "Physics-Informed MPC for Mobile Robots": x1' = u1 sin x3, x2' = u1 cos x3, x3' = u2."""
    return jnp.array([u[0] * jnp.sin(x[2]), u[0] * jnp.cos(x[2]), u[1]])


def kind(mpc):
    """The strategy a controller runs, by the name of the old ``formulation``/``method``."""
    return {CondensedQP: "condensed", SparseQP: "sparse", RealTimeIteration: "rti",
            FullNLP: "nlp"}[type(mpc.strategy)]


def first_update(mpc, x, ref=None, uref=None, context=None):
    """Run the periodic update once from a context with fixed inputs; return the new state."""
    ctx = mpc.CreateDefaultContext() if context is None else context
    mpc.get_input_port(0).FixValue(ctx, x)
    if ref is None:
        ref = np.zeros((mpc.ocp.horizon + 1) * mpc.ocp.num_outputs)
    mpc.GetInputPort("reference").FixValue(ctx, np.ravel(ref))
    if uref is not None:
        mpc.GetInputPort("input_reference").FixValue(ctx, np.ravel(uref))
    values = mpc.EvalUniquePeriodicDiscreteUpdate(ctx)
    return ctx, values


def dlqr_gain(A, B, Q, R):
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


# OSQP stops at eps 1e-6 and polishes: the polished solution solves the KKT system exactly, so
# the first input agrees with the LQR law to ~1e-9 relative; 1e-6 relative leaves room for an
# unpolished (ADMM-only) answer at eps 1e-6.
@settings(max_examples=8, deadline=None)
@given(p0=st.floats(-5, 5), v0=st.floats(-5, 5), r=st.floats(1e-3, 1.0),
       solver=st.sampled_from(["osqp", "clarabel"]), unconstrained_first=st.booleans())
def test_unconstrained_first_input_is_the_lqr_law(p0, v0, r, solver, unconstrained_first):
    Q, R = np.diag([1.0, 0.1]), np.array([[r]])
    mpc = from_dynamics(double_integrator, 2, 1, 15, H, Q, R, solver=solver,
                        unconstrained_first=unconstrained_first)
    assert kind(mpc) in ("condensed", "sparse")
    x = np.array([p0, v0])
    _, values = first_update(mpc, x)
    u = values.get_vector(0).value()
    u_lqr = -dlqr_gain(A_DI, B_DI, Q, R) @ x
    np.testing.assert_allclose(u, u_lqr, rtol=1e-6, atol=1e-6 * (1 + abs(u_lqr[0])))


def test_output_tracking_terminal_weight_is_state_dare():
    """Tracking y = p only: P = DARE(A, B, C'QC, R) on the state; still the LQR law about r."""
    C = np.array([[1.0, 0.0]])
    Q, R = np.array([[2.0]]), np.array([[0.05]])
    mpc = from_dynamics(double_integrator, 2, 1, 10, H, Q, R, output_map=C)
    assert mpc.ocp.P_on_state and mpc.ocp.P.shape == (2, 2)
    r = 0.7
    x = np.array([0.2, -0.3])
    _, values = first_update(mpc, x, ref=np.full(11, r))
    K = dlqr_gain(A_DI, B_DI, C.T @ Q @ C, R)
    u_lqr = -K @ (x - np.array([r, 0.0]))
    np.testing.assert_allclose(values.get_vector(0).value(), u_lqr, rtol=1e-6, atol=1e-7)


def build_closed_loop(x0, vmax=0.5, umax=1.0, N=20, duration=6.0, **kw):
    builder = DiagramBuilder()
    plant = builder.AddSystem(LinearSystem(A_DI, B_DI, np.eye(2), np.zeros((2, 1)), H))
    mpc = builder.AddSystem(from_dynamics(
        double_integrator, 2, 1, N, H, np.diag([1.0, 0.1]), [[0.01]],
        x_bounds=([-np.inf, -vmax], [np.inf, vmax]), u_bounds=(-umax, umax),
        delay_compensation=True, **kw))
    ref = builder.AddSystem(ConstantVectorSource(np.zeros((N + 1) * 2)))
    builder.Connect(plant.get_output_port(), mpc.GetInputPort("state"))
    builder.Connect(ref.get_output_port(), mpc.GetInputPort("reference"))
    builder.Connect(mpc.GetOutputPort("u"), plant.get_input_port())
    logs = {name: LogVectorOutput(port, builder, H) for name, port in
            [("x", plant.get_output_port()), ("u", mpc.GetOutputPort("u")),
             ("status", mpc.GetOutputPort("status")),
             ("plan", mpc.GetOutputPort("predicted_trajectory"))]}
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    plant.GetMyMutableContextFromRoot(ctx).SetDiscreteState(np.asarray(x0, float))
    sim.AdvanceTo(duration)
    return mpc, {k: v.FindLog(ctx).data() for k, v in logs.items()}


@pytest.mark.parametrize("solver,formulation", [("osqp", "condensed"), ("clarabel", "condensed"),
                                                ("osqp", "sparse"), ("clarabel", "sparse")])
def test_constraints_hold_on_every_closed_loop_step(solver, formulation):
    vmax, umax = 0.5, 1.0
    mpc, log = build_closed_loop([3.0, 0.0], vmax, umax, duration=12.0, solver=solver,
                                 formulation=formulation)
    assert kind(mpc) == formulation
    v, u, status = log["x"][1], log["u"][0], log["status"]
    # Done-means bound: violations <= 1e-6 (states), inputs exactly inside (projected).
    assert np.max(np.abs(v)) - vmax <= 1e-6
    assert np.max(np.abs(u)) <= umax
    # the test is not vacuous: both boxes are active during the transient
    assert np.max(np.abs(v)) > vmax - 1e-6 and np.max(np.abs(u)) > umax - 1e-6
    assert np.all(status[MpcStatus.CODE, 1:] == 0) and np.all(status[MpcStatus.FALLBACK] == 0)
    # converges to the origin
    assert np.abs(log["x"][:, -1]).max() < 1e-2


def test_unconstrained_first_is_exact_and_skips_the_qp_solver_only_when_nothing_is_active():
    """The condensed shortcut (a block's unconstrained minimiser, kept when it is feasible) gives
    the optimum of a tight interior-point solve on every OCP of a closed loop, and hands the QP to
    OSQP exactly on the OCPs whose optimal plan touches a bound: the transient from p = 3
    (velocity and input boxes active), not the tail."""
    mpc, log = build_closed_loop([3.0, 0.0], duration=12.0)
    assert kind(mpc) == "condensed" and mpc.strategy.unconstrained_first
    tight = from_dynamics(
        double_integrator, 2, 1, mpc.ocp.horizon, H, np.diag([1.0, 0.1]), [[0.01]],
        x_bounds=([-np.inf, -0.5], [np.inf, 0.5]), u_bounds=(-1.0, 1.0), solver="clarabel",
        unconstrained_first=False,
        solver_options={"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12})
    ref = np.zeros((mpc.ocp.horizon + 1, 2))
    qp_solves, touches = [], []
    for x in log["x"].T:
        sol, sol_t = mpc.strategy.solve(x, ref), tight.strategy.solve(x, ref)
        assert sol.success and sol_t.success
        U, U_t, X_t = sol.inputs, sol_t.inputs, sol_t.states
        # Clarabel at 1e-12 is the optimum to ~1e-10: the shortcut's linear solve matches it to
        # 1e-9; where OSQP ran (eps 1e-6, ADMM residuals ~1e-6 in these O(1) units) 1e-5, ten
        # times under the 1e-4 bar
        qp_solves.append(sol.qp_solves)
        np.testing.assert_allclose(U[0], U_t[0], atol=1e-5 if sol.qp_solves else 1e-9)
        if sol.qp_solves == 0:
            assert sol.iterations == 0
        touches.append(np.any(np.abs(X_t[1:, 1]) > 0.5 - 1e-7) or np.any(np.abs(U_t) > 1 - 1e-7))
    qp_solves, touches = np.array(qp_solves), np.array(touches)
    # a plan that touches a bound cannot be the unconstrained minimiser (generically), and a
    # plan strictly inside every bound is the unconstrained minimiser
    np.testing.assert_array_equal(qp_solves == 1, touches)
    assert touches[:10].all() and not touches[-40:].any()
    # the status port carries the count
    assert np.all(log["status"][MpcStatus.QP_SOLVES, 1:] <= 1)
    assert log["status"][MpcStatus.QP_SOLVES, 1:11].all()


def test_delay_compensation_makes_the_plant_follow_the_plan():
    """With a discrete plant the input computed at t_k acts from t_{k+1}; the controller plans
    from f(x_k, u_applied), so plan stage 0 is exactly the plant's next state."""
    mpc, log = build_closed_loop([1.0, 0.2], duration=2.0)
    plans = log["plan"].reshape(mpc.ocp.horizon + 1, 2, -1)  # (stage, nx, time)
    x = log["x"]
    # loggers publish after the discrete updates of an instant, so the log at t_k holds the plant
    # state x_{k+1} and the plan made at t_k, which starts from f(x_k, u_applied) = x_{k+1}
    np.testing.assert_allclose(plans[0, :, 1:], x[:, 1:], atol=1e-8)  # x0 fixed by lo = hi bounds
    # and the plant then follows the plan's second stage with the plan's first input
    np.testing.assert_allclose(plans[1, :, 1:-1], x[:, 2:], atol=1e-6)


def test_first_input_matches_a_tight_solve_in_a_constrained_transient():
    kw = dict(x_bounds=([-np.inf, -0.5], [np.inf, 0.5]), u_bounds=(-1.0, 1.0))
    fast = from_dynamics(double_integrator, 2, 1, 20, H, np.diag([1, 0.1]), [[0.01]],
                         **kw)
    tight = from_dynamics(double_integrator, 2, 1, 20, H, np.diag([1, 0.1]),
                          [[0.01]], solver="clarabel",
                          solver_options={"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11,
                                          "tol_feas": 1e-11}, **kw)
    worst = 0.0
    for x in ([3.0, 0.0], [1.0, 0.45], [-2.0, 0.5], [0.5, -0.49]):
        u_fast = first_update(fast, np.array(x))[1].get_vector(0).value()
        u_tight = first_update(tight, np.array(x))[1].get_vector(0).value()
        worst = max(worst, abs(u_fast[0] - u_tight[0]))
    assert worst <= 1e-4  # the Done-means figure


def test_infeasible_start_gives_fallback_and_status_not_an_exception():
    kw = dict(x_bounds=([-np.inf, -1.0], [np.inf, 1.0]), u_bounds=(-1.0, 1.0),
              safe_input=[5.0])
    mpc = from_dynamics(double_integrator, 2, 1, 10, H, np.diag([1, 0.1]), [[0.01]],
                        **kw)
    np.testing.assert_allclose(mpc.safe_input, [1.0])  # saturated to the input box
    # v0 = 10 with |v| <= 1 and |u| <= 1: no input sequence reaches the box in 10 steps
    _, values = first_update(mpc, np.array([0.0, 10.0]))
    status = values.get_vector(1).value()
    assert status[MpcStatus.CODE] != 0
    assert status[MpcStatus.FALLBACK] == MpcStatus.SAFE_INPUT
    np.testing.assert_allclose(values.get_vector(0).value(), mpc.safe_input)

    # with a plan from a feasible step, the next failure replays the shifted plan
    ctx, values = first_update(mpc, np.array([0.0, 0.5]))
    plan = values.get_vector(3).value()[:mpc.ocp.horizon]
    ctx.SetDiscreteState(values)
    mpc.get_input_port(0).FixValue(ctx, np.array([0.0, 10.0]))
    values2 = mpc.EvalUniquePeriodicDiscreteUpdate(ctx)
    status2 = values2.get_vector(1).value()
    assert status2[MpcStatus.CODE] != 0 and status2[MpcStatus.FALLBACK] == MpcStatus.SHIFTED_PLAN
    np.testing.assert_allclose(values2.get_vector(0).value(), plan[1])


def test_infeasible_steps_keep_a_simulation_running():
    """A closed loop that starts infeasible keeps going and recovers once feasible again."""
    # the safe input brakes (a user choice: -5 saturated to the box, -1)
    mpc, log = build_closed_loop([0.0, 3.0], vmax=0.5, umax=1.0, N=5, duration=5.0,
                                 safe_input=[-5.0])
    status = log["status"]
    assert np.any(status[MpcStatus.FALLBACK] > 0)  # it did fall back ...
    assert status[MpcStatus.FALLBACK, -1] == 0      # ... and is solving again at the end
    assert np.abs(log["x"][1, -1]) <= 0.5 + 1e-6


def _position_box_mpc(relaxed):
    """Double integrator with a position box |p| <= 1, velocity box |v| <= 0.5, |u| <= 1 (delay
    compensated: the discrete plant below reads the input before the controller updates)."""
    from drake_pigp.control import choose_strategy

    kw = dict(x_bounds=([-1.0, -0.5], [1.0, 0.5]), u_bounds=(-1.0, 1.0), delay_compensation=True)
    mpc = from_dynamics(double_integrator, 2, 1, 10, H, np.diag([1.0, 0.1]), [[0.01]], **kw)
    if not relaxed:
        return mpc
    loose = choose_strategy(mpc.ocp.replace(x_bounds=None))
    return ModelPredictiveController(mpc.ocp, mpc.strategy, relaxed_strategy=loose,
                                     delay_compensation=True)


def test_relaxed_fallback_is_the_relaxed_problems_first_input_and_failures_are_counted():
    """A state outside its box (p = 3 > 1, at rest): no input sequence brings it back in one
    step, so every solve fails; without a plan to shift, the controller applies the first input
    of the problem without the state box (here braking toward the reference p = 0), and
    counts the failed solves on the status port."""
    mpc = _position_box_mpc(relaxed=True)
    x = np.array([3.0, 0.0])
    ctx, values = first_update(mpc, x)
    status = values.get_vector(1).value()
    assert status[MpcStatus.CODE] != 0
    assert status[MpcStatus.FALLBACK] == MpcStatus.RELAXED_PLAN
    assert status[MpcStatus.FALLBACK_COUNT] == 1 and status[MpcStatus.NON_FINITE_COUNT] == 0
    expected = mpc.relaxed_strategy[0].solve(x, np.zeros((11, 2)))
    assert expected.success
    np.testing.assert_allclose(values.get_vector(0).value(), expected.inputs[0], atol=1e-9)
    assert values.get_vector(0).value()[0] < -0.5       # it brakes (the safe input 0 would not)
    # the relaxed plan is not kept as a plan: the next failure solves the relaxed problem again
    assert values.get_vector(3).value()[-1] == 0.0
    ctx.SetDiscreteState(values)
    values = mpc.EvalUniquePeriodicDiscreteUpdate(ctx)
    status = values.get_vector(1).value()
    assert status[MpcStatus.FALLBACK] == MpcStatus.RELAXED_PLAN
    assert status[MpcStatus.FALLBACK_COUNT] == 2
    # a bad relaxed strategy is refused
    from drake_pigp.control import choose_strategy

    other = from_dynamics(double_integrator, 2, 1, 5, H, np.diag([1.0, 0.1]), [[0.01]])
    with pytest.raises(ValueError, match="relaxed_strategy: expected a strategy on a problem"):
        ModelPredictiveController(mpc.ocp, mpc.strategy,
                                  relaxed_strategy=choose_strategy(other.ocp))
    with pytest.raises(TypeError, match="relaxed_strategy: expected None, a drake_pigp"):
        ModelPredictiveController(mpc.ocp, mpc.strategy, relaxed_strategy="osqp")
    # a sequence is tried in order: one that fails (the same constrained problem), then the loose
    tried = ModelPredictiveController(mpc.ocp, mpc.strategy,
                                      relaxed_strategy=[mpc.strategy, mpc.relaxed_strategy[0]],
                                      delay_compensation=True)
    _, values = first_update(tried, x)
    assert values.get_vector(1).value()[MpcStatus.FALLBACK] == MpcStatus.RELAXED_PLAN
    np.testing.assert_allclose(values.get_vector(0).value(), expected.inputs[0], atol=1e-9)


def test_a_state_out_of_its_box_recovers_with_the_relaxed_fallback_not_with_a_safe_input():
    """Closed loop from p = 3 (outside |p| <= 1): with the constant safe input 0 the plant stays
    out of the box for ever (every solve fails); with the relaxed fallback it comes back, and
    the constrained solves succeed again."""

    def loop(relaxed):
        mpc = _position_box_mpc(relaxed)
        builder = DiagramBuilder()
        plant = builder.AddSystem(LinearSystem(A_DI, B_DI, np.eye(2), np.zeros((2, 1)), H))
        builder.AddSystem(mpc)
        ref = builder.AddSystem(ConstantVectorSource(np.zeros(22)))
        builder.Connect(plant.get_output_port(), mpc.GetInputPort("state"))
        builder.Connect(ref.get_output_port(), mpc.GetInputPort("reference"))
        builder.Connect(mpc.GetOutputPort("u"), plant.get_input_port())
        log_x = LogVectorOutput(plant.get_output_port(), builder, H)
        log_s = LogVectorOutput(mpc.GetOutputPort("status"), builder, H)
        sim = Simulator(builder.Build())
        ctx = sim.get_mutable_context()
        plant.GetMyMutableContextFromRoot(ctx).SetDiscreteState(np.array([3.0, 0.0]))
        sim.AdvanceTo(8.0)
        return log_x.FindLog(ctx).data(), log_s.FindLog(ctx).data()

    x, status = loop(relaxed=False)
    assert np.all(status[MpcStatus.FALLBACK, 1:] == MpcStatus.SAFE_INPUT)
    np.testing.assert_allclose(x[0], 3.0)                 # stuck outside its box
    assert status[MpcStatus.FALLBACK_COUNT, -1] == x.shape[1] - 1
    x, status = loop(relaxed=True)
    assert np.all(np.isin(status[MpcStatus.FALLBACK, 1:],
                          [MpcStatus.SOLVED, MpcStatus.RELAXED_PLAN]))
    assert status[MpcStatus.FALLBACK, 1] == MpcStatus.RELAXED_PLAN
    assert np.all(status[MpcStatus.FALLBACK, -10:] == MpcStatus.SOLVED)   # solving again
    assert np.all(status[MpcStatus.CODE, -10:] == 0)
    assert abs(x[0, -1]) < 1e-2
    # the relaxed problem has no state box (the velocity went past 0.5 on the way back); once
    # the solves succeed again, both boxes hold
    solved = np.flatnonzero(status[MpcStatus.FALLBACK] == MpcStatus.SOLVED)
    back = solved[solved > 1][0]
    assert np.all(np.abs(x[0, back + 1:]) <= 1.0 + 1e-6)
    assert np.all(np.abs(x[1, back + 1:]) <= 0.5 + 1e-6)


def test_a_solver_that_raises_is_a_failed_solve_not_an_exception():
    from drake_pigp.control import Strategy

    mpc = _position_box_mpc(relaxed=False)

    class Raising(Strategy):
        solvers = ("osqp",)

        def _solve(self, x0, reference, input_reference, guess):
            raise RuntimeError("the solver crashed")

    broken = ModelPredictiveController(mpc.ocp, Raising(mpc.ocp), safe_input=[0.25])
    _, values = first_update(broken, np.array([0.0, 0.0]))
    status = values.get_vector(1).value()
    assert status[MpcStatus.CODE] != 0 and status[MpcStatus.FALLBACK] == MpcStatus.SAFE_INPUT
    assert status[MpcStatus.FALLBACK_COUNT] == 1
    np.testing.assert_allclose(values.get_vector(0).value(), [0.25])
    assert np.all(np.isfinite(values.get_vector(0).value()))


def test_rti_converges_to_the_nlp_solution_and_tracks():
    kw = dict(output_map=lambda x: x[:2], u_bounds=([0.0, -2.0], [2.0, 2.0]), continuous=True,
              rk4_substeps=2)
    N, h = 10, 0.1
    rti = from_dynamics(unicycle, 3, 2, N, h, np.eye(2) * 10, np.eye(2) * 0.01, **kw)
    assert kind(rti) == "rti"
    x0 = np.array([0.0, 0.0, 0.3])
    t = np.arange(N + 1) * h
    ref = np.stack([np.sin(t), 1 - np.cos(t)], 1) + np.array([0.2, 0.0])
    guess = None
    for _ in range(15):
        sol = rti.strategy.solve(x0, ref, None, guess)
        assert sol.success
        X, U = sol.states, sol.inputs
        guess = (X, U)
    nlp = from_dynamics(unicycle, 3, 2, N, h, np.eye(2) * 10, np.eye(2) * 0.01,
                        method="nlp", **kw)
    sol_n = nlp.strategy.solve(x0, ref, None, (X + 0.01, U))
    assert sol_n.success
    Un = sol_n.inputs
    # both solve the same NLP to ~1e-8 (IPOPT tol 1e-8, OSQP polished): first inputs agree
    np.testing.assert_allclose(U[0], Un[0], atol=1e-5)

    # closed loop: true unicycle integrated finely, RTI one QP per step tracks a circle
    ctx = rti.CreateDefaultContext()
    x = np.array([0.3, -0.2, 0.0])
    errs = []
    for k in range(60):
        tk = k * h + np.arange(N + 1) * h
        ref = np.stack([np.sin(0.5 * tk), 1 - np.cos(0.5 * tk)], 1)
        rti.get_input_port(0).FixValue(ctx, x)
        rti.GetInputPort("reference").FixValue(ctx, ref.ravel())
        values = rti.EvalUniquePeriodicDiscreteUpdate(ctx)
        ctx.SetDiscreteState(values)
        assert values.get_vector(1).value()[MpcStatus.FALLBACK] == 0
        u = values.get_vector(0).value()
        for _ in range(20):  # explicit Euler at h/20 as the "true" plant
            x = x + h / 20 * np.asarray(unicycle(x, u))
        errs.append(np.linalg.norm(x[:2] - ref[1]))
    assert np.mean(errs[-20:]) < 0.02


def test_terminal_sets_hold():
    x0 = np.array([2.0, 0.0])
    box = from_dynamics(double_integrator, 2, 1, 20, H, np.diag([1, 0.1]), [[1.0]],
                        terminal_set=("box", [-0.1, -0.1], [0.1, 0.1]))
    _, values = first_update(box, x0)
    xN = values.get_vector(2).value().reshape(21, 2)[-1]
    assert np.all(np.abs(xN) <= 0.1 + 1e-6) and np.abs(xN).max() > 0.1 - 1e-4  # active
    ell = from_dynamics(double_integrator, 2, 1, 20, H, np.diag([1, 0.1]), [[1.0]],
                        terminal_set=("ellipsoid", np.eye(2), np.zeros(2), 0.1),
                        solver="clarabel")
    _, values = first_update(ell, x0)
    xN = values.get_vector(2).value().reshape(21, 2)[-1]
    assert xN @ xN <= 0.1 ** 2 + 1e-6 and xN @ xN > 0.09 ** 2
    with pytest.raises(ValueError, match="clarabel"):
        from_dynamics(double_integrator, 2, 1, 5, H, np.eye(2), [[1.0]],
                      terminal_set=("ellipsoid", np.eye(2), np.zeros(2), 0.1))


def test_ports_and_no_direct_feedthrough():
    mpc = from_dynamics(double_integrator, 2, 1, 7, H, np.eye(2), [[1.0]],
                        input_reference=True)
    assert mpc.GetInputPort("state").size() == 2
    assert mpc.GetInputPort("reference").size() == 8 * 2
    assert mpc.GetInputPort("input_reference").size() == 7
    assert mpc.GetOutputPort("u").size() == 1
    assert mpc.GetOutputPort("status").size() == MpcStatus.SIZE
    assert mpc.GetOutputPort("predicted_trajectory").size() == 8 * 2
    assert not mpc.HasAnyDirectFeedthrough()
    # the input reference enters the cost: tracking u_ref = 0.3 with R only moves u toward it
    ctx, values = first_update(mpc, np.zeros(2), uref=np.full(7, 0.3))
    assert values.get_vector(0).value()[0] > 0.0


def test_bad_arguments_give_clear_errors():
    with pytest.raises(ValueError, match=r"Q: expected shape \(2, 2\)"):
        from_dynamics(double_integrator, 2, 1, 5, H, np.eye(3), [[1.0]])
    with pytest.raises(ValueError, match=r"dynamics\(x, u\) failed for x of shape \(3,\)"):
        from_dynamics(double_integrator, 3, 1, 5, H, np.eye(3), [[1.0]])
    with pytest.raises(ValueError, match=r"dynamics\(x, u\) must return shape \(2,\)"):
        from_dynamics(lambda x, u: x[:1], 2, 1, 5, H, np.eye(2), [[1.0]])
    with pytest.raises(ValueError, match="u_bounds"):
        from_dynamics(double_integrator, 2, 1, 5, H, np.eye(2), [[1.0]],
                      u_bounds=([1.0], [-1.0]))
    with pytest.raises(ValueError, match="method='qp' needs affine"):
        from_dynamics(unicycle, 3, 2, 5, H, np.eye(3), np.eye(2), method="qp")
    mpc = from_dynamics(double_integrator, 2, 1, 5, H, np.eye(2), [[1.0]])
    ctx = mpc.CreateDefaultContext()
    with pytest.raises(Exception, match="size"):  # Drake names the port's size mismatch
        mpc.GetInputPort("reference").FixValue(ctx, np.zeros(5))
    # a non-finite state is no longer an error (the project's non-finite policy holds the
    # previous input instead): test_non_finite_input_holds_the_input_and_contexts_stay_independent
    with pytest.raises(TypeError, match="strategy: expected"):
        ModelPredictiveController(mpc.ocp, "osqp")
    with pytest.raises(ValueError, match="strategy: expected a strategy built on this ocp"):
        ModelPredictiveController(mpc.ocp.replace(horizon=6), mpc.strategy)


def run_steps(mpc, context, states):
    """Periodic updates of one context fed ``states`` in turn; (u, status, plan) per step, the
    plan the predicted states and the input plan with its [steps since made, valid] entries."""
    out = []
    ref = np.zeros((mpc.ocp.horizon + 1) * 2)
    mpc.GetInputPort("reference").FixValue(context, ref)
    for x in states:
        mpc.get_input_port(0).FixValue(context, x)
        values = mpc.EvalUniquePeriodicDiscreteUpdate(context)
        context.SetDiscreteState(values)
        out.append((values.get_vector(0).value().copy(), values.get_vector(1).value().copy(),
                    np.concatenate([values.get_vector(2).value(), values.get_vector(3).value()])))
    return out


def test_non_finite_input_holds_the_input_and_contexts_stay_independent():
    """Two contexts of one controller, updated in turn (one fed a NaN state), give exactly what
    each gives alone on a fresh controller: the plan, warm start and counters live in the
    Context, the strategy's program is rebuilt identically and fully updated on every solve."""
    kw = dict(x_bounds=([-np.inf, -0.5], [np.inf, 0.5]), u_bounds=(-1.0, 1.0))

    def make():
        return from_dynamics(double_integrator, 2, 1, 20, H, np.diag([1.0, 0.1]), [[0.01]], **kw)

    # a constrained transient (OSQP warm-started from the shifted plan) and a quiet one
    xa = [np.array([3.0, 0.0]), np.array([2.9, -0.4]), np.array([2.8, -0.5]),
          np.array([2.7, -0.5]), np.array([2.6, -0.5])]
    xb = [np.array([-0.2, 0.1]), np.array([-0.19, 0.1]), np.array([np.nan, 0.1]),
          np.array([-0.17, 0.09]), np.array([-0.16, 0.08])]
    fresh_a, fresh_b = make(), make()
    alone_a = run_steps(fresh_a, fresh_a.CreateDefaultContext(), xa)
    alone_b = run_steps(fresh_b, fresh_b.CreateDefaultContext(), xb)
    mpc = make()
    ctx_a, ctx_b = mpc.CreateDefaultContext(), mpc.CreateDefaultContext()
    both_a, both_b = [], []
    for k in range(len(xa)):
        both_a += run_steps(mpc, ctx_a, xa[k:k + 1])
        both_b += run_steps(mpc, ctx_b, xb[k:k + 1])
    for alone, both in ((alone_a, both_a), (alone_b, both_b)):
        for (u1, st1, plan1), (u2, st2, plan2) in zip(alone, both):
            np.testing.assert_array_equal(u1, u2)
            np.testing.assert_array_equal(plan1, plan2)
            timings = [MpcStatus.SOLVE_TIME, MpcStatus.CPU_TIME, MpcStatus.INPUT_TIME,
                       MpcStatus.INPUT_CPU_TIME]
            keep = ~np.isin(np.arange(MpcStatus.SIZE), timings)
            np.testing.assert_array_equal(st1[keep], st2[keep])
    # the NaN step held the previous input and plan, said so, and counted once
    (u1, _, plan1), (u2, st2, plan2), (_, st3, _) = both_b[1:4]
    np.testing.assert_array_equal(u2, u1)
    np.testing.assert_array_equal(plan2[:-2], plan1[:-2])
    assert plan2[-2] == plan1[-2] + 1 and plan2[-1] == 1  # one step older, still valid
    assert st2[MpcStatus.CODE] == MpcStatus.NON_FINITE_INPUT
    assert st2[MpcStatus.FALLBACK] == MpcStatus.HELD_INPUT
    assert st2[MpcStatus.NON_FINITE_COUNT] == 1 and st2[MpcStatus.QP_SOLVES] == 0
    assert st3[MpcStatus.CODE] == 0 and st3[MpcStatus.NON_FINITE_COUNT] == 1  # solving again
    assert all(st[MpcStatus.NON_FINITE_COUNT] == 0 for _, st, _ in both_a)
    # not vacuous: context a's transient needed OSQP (a bound active) on its first steps
    assert both_a[0][1][MpcStatus.QP_SOLVES] == 1
    # a non-finite reference is held the same way
    ctx = mpc.CreateDefaultContext()
    mpc.get_input_port(0).FixValue(ctx, np.zeros(2))
    mpc.GetInputPort("reference").FixValue(ctx, np.full(42, np.inf))
    values = mpc.EvalUniquePeriodicDiscreteUpdate(ctx)
    assert values.get_vector(1).value()[MpcStatus.CODE] == MpcStatus.NON_FINITE_INPUT
    np.testing.assert_array_equal(values.get_vector(0).value(), mpc.initial_input)


# --------------------------------------------------------------------------- condensed fast path
def two_axis(x, u):
    """Two decoupled double integrators, state [p1, p2, v1, v2] (interleaved like the breathing
    model, so that the blocks are not contiguous index ranges)."""
    A = np.block([[np.eye(2), H * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    B = np.vstack([0.5 * H * H * np.eye(2), H * np.eye(2)])
    return jnp.asarray(A) @ x + jnp.asarray(B) @ u


def coupled(x, u):
    """A damped oscillator with an input coupling both states (one block), plus a drift c."""
    A = np.array([[1.0, H], [-0.3 * H, 1.0 - 0.1 * H]])
    return jnp.asarray(A) @ x + jnp.asarray(B_DI) @ u + jnp.array([0.0, 0.01])


@pytest.mark.parametrize("case", ["two_axis", "coupled_output_terminal"])
def test_condensed_equals_the_sparse_program(case):
    """The condensed per-block QP is the same OCP as the sparse (x, u) program: plans agree
    with a tight sparse Clarabel solve in constrained transients (boxes active)."""
    if case == "two_axis":
        dyn, nx, nu, blocks = two_axis, 4, 2, 2
        kw = dict(x_bounds=([-np.inf, -np.inf, -0.5, -0.4], [np.inf, np.inf, 0.5, 0.4]),
                  u_bounds=([-1.0, -0.8], [1.0, 0.8]))
        Q, R = np.diag([1.0, 2.0, 0.1, 0.1]), np.diag([0.01, 0.02])
        starts = [[3.0, -2.0, 0.0, 0.3], [1.0, 0.5, 0.45, -0.35], [-2.0, 0.0, 0.5, 0.0]]
        ref = np.zeros(21 * 4)
    else:
        dyn, nx, nu, blocks = coupled, 2, 1, 1
        kw = dict(output_map=np.array([[1.0, 0.0]]), y_bounds=([-1.0], [1.0]),
                  x_bounds=([-np.inf, -0.6], [np.inf, 0.6]), u_bounds=(-1.0, 1.0),
                  terminal_set=("box", [-0.3, -0.3], [0.3, 0.3]))
        Q, R = np.array([[1.0]]), np.array([[0.01]])
        starts = [[0.8, 0.5], [0.5, -0.6], [-0.8, -0.2]]
        ref = np.linspace(0.5, 0.0, 21)
    args = (dyn, nx, nu, 20, H, Q, R)
    fast = from_dynamics(*args, **kw)
    tight = from_dynamics(*args, solver="clarabel", formulation="sparse",
                          solver_options={"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11,
                                          "tol_feas": 1e-11}, **kw)
    assert kind(fast) == "condensed" and len(fast.strategy.blocks) == blocks
    assert kind(tight) == "sparse"
    active = False
    for x0 in starts:
        x0 = np.array(x0)
        sol_f, sol_t = fast.strategy.solve(x0, ref), tight.strategy.solve(x0, ref)
        assert sol_f.success and sol_t.success
        Xf, Uf, Ut = sol_f.states, sol_f.inputs, sol_t.inputs
        # the bar on the first input; the whole plan to the same figure
        np.testing.assert_allclose(Uf, Ut, atol=1e-4)
        # the predicted states are the model's rollout of the plan, within the boxes
        np.testing.assert_allclose(Xf[0], x0)
        for i in range(20):
            np.testing.assert_allclose(Xf[i + 1], np.asarray(dyn(Xf[i], Uf[i])), atol=1e-12)
        lo, hi = fast.ocp.x_bounds.lower, fast.ocp.x_bounds.upper
        assert np.all(Xf[1:] >= lo - 1e-6) and np.all(Xf[1:] <= hi + 1e-6)
        active |= bool(np.any(np.isclose(np.abs(Uf), fast.ocp.u_bounds.upper, atol=1e-6)))
        if case != "two_axis":
            assert np.all(np.abs(Xf[1:, 0]) <= 1.0 + 1e-6) and np.all(np.abs(Xf[-1]) <= 0.3 + 1e-6)
    assert active  # not vacuous: an input box is active somewhere


def test_decouple_false_and_unstable_models_choose_their_formulation():
    mpc = from_dynamics(two_axis, 4, 2, 10, H, np.eye(4), np.eye(2), decouple=False)
    assert kind(mpc) == "condensed" and len(mpc.strategy.blocks) == 1
    unstable = from_dynamics(lambda x, u: 1.2 * x + u, 1, 1, 10, H, [[1.0]], [[1.0]])
    assert kind(unstable) == "sparse"  # condensing would be ill-conditioned
    with pytest.raises(ValueError, match="formulation"):
        from_dynamics(double_integrator, 2, 1, 5, H, np.eye(2), [[1.0]],
                      formulation="dense")
    with pytest.raises(ValueError, match="condensed"):
        from_dynamics(unicycle, 3, 2, 5, H, np.eye(3), np.eye(2),
                      formulation="condensed")
