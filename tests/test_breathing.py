"""Breathing compensation: Lujan model, the irregular patient, the trackability-constrained GP
reference with safe data updates, angle-rate maps, the coupled MPC in a short closed loop."""

import numpy as np
import pytest
from pydrake.math import RollPitchYaw

from diagrams.breathing_compensation import (A_MAX, P_BOX, V_MAX, rpy_rate_matrix,
                                             rpy_rate_matrix_dot)
from drake_pigp.models.breathing import (DEFAULT_PATIENT, HARD_PATIENT, IrregularBreathingPatient,
                                         lujan, lujan_derivative)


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


def test_hard_patient_has_drift_irregular_breaths_and_a_pause():
    P = HARD_PATIENT
    starts, periods, depths = P.breath_starts, P.breath_periods, P.breath_depths
    during = (starts >= 0) & (starts < P.duration)
    assert P.duration >= 120.0 and during.sum() >= 28          # >= 2 min, ~30 breaths
    # drift: the period grows and the depth shrinks along the intervention (linear trends)
    T, a = periods[during], depths[during]
    assert T[-6:].mean() - T[:6].mean() > 0.4
    assert a[:6].mean() - a[-6:].mean() > 0.05
    # irregular: breath-to-breath scatter around the trend of about period_jitter (8 %)
    trend = P.period_start + (P.period_end - P.period_start) * np.clip(starts[during] / P.duration, 0, 1)
    assert 0.04 < np.std(T / trend - 1.0) < 0.12
    # the pause: 6 s during which only the baseline drift moves (exhale: cos term zero)
    t0, t1 = P.pause
    assert np.isclose(t1 - t0, P.pause_duration) and 40.0 < t0 < 90.0
    t = np.linspace(t0 + 0.01, t1 - 0.01, 500)
    drift = np.array([ax.drift for ax in P.axes])
    z = P.clean(t)
    np.testing.assert_allclose(z - z[0], (t - t[0])[:, None] * drift, atol=1e-9)
    # continuous with continuous velocity (PCHIP phase and depth): no jumps between 1 ms samples
    tt = np.arange(-5.0, P.duration, 1e-3)
    zz = P.clean(tt)
    assert np.max(np.abs(np.diff(zz[:, 2]))) < 2e-5          # < 20 um per ms (peak 15 mm/s)
    vv = np.diff(zz[:, 2]) / 1e-3
    assert np.max(np.abs(np.diff(vv))) < 1e-3                # < 1 mm/s change per ms
    # seeded: the same seed gives the same patient, another seed another schedule
    again = IrregularBreathingPatient(axes=P.axes)
    np.testing.assert_array_equal(again.clean(tt[::100]), P.clean(tt[::100]))
    other = IrregularBreathingPatient(axes=P.axes, seed=1)
    assert not np.allclose(other.breath_periods[:10], periods[:10])
    with pytest.raises(ValueError, match="t: expected times"):
        P.clean([P.start - 1.0])


def test_dense_feasibility_check_catches_a_peak_between_grid_points():
    """Hand case: a sinusoidal reference whose velocity peak lies between the coarse grid points."""
    from drake_pigp.gp import GaussianProcess, Periodic
    from drake_pigp.models.reference import ReferenceLearningProblem, integrator_chain_flatness

    from diagrams.breathing_compensation import dense_grid

    T, amp = 4.0, 0.01
    w = 2 * np.pi / T
    t = np.linspace(0.0, 8.0, 200, endpoint=False)
    y = amp * np.sin(w * t)
    gp = GaussianProcess(Periodic(period=T, lengthscale=2.0, variance=amp ** 2), noise=1e-7)
    v_max = 0.95 * amp * w
    coarse = T / 8 + np.arange(4) * T / 4          # velocity there: |cos(pi/4 + k pi/2)| = 0.707
    problem = ReferenceLearningProblem(gp, t, y[:, None], integrator_chain_flatness(1, 2), coarse,
                                       x_bounds=([-1.0, -v_max], [1.0, v_max]), coverage=T)
    theta = problem.theta0
    assert problem.violations(theta)["max"] == 0.0
    dense = dense_grid(problem)
    assert dense.size == 10 * coarse.size
    expected = np.max(np.abs(amp * w * np.cos(w * dense))) - v_max  # closed form on that grid
    found = problem.violations(theta, dense)
    assert expected > 0.03 * amp * w
    assert found["x"] == pytest.approx(expected, abs=1e-6 * amp * w)


@pytest.fixture(scope="module")
def online_reference():
    """Hand-set hyperparameters (no learning), the first 8 s window of the online record."""
    from diagrams import breathing_compensation as bc

    P = HARD_PATIENT
    base = P.clean(np.array([0.0]))[0]
    t, _, Y = P.record(bc.OFFLINE_DURATION, bc.ONLINE_RATE, seed=100, t0=-bc.OFFLINE_DURATION)
    problem = bc.reference_problem(t, Y - base, period=3.5, lengthscale=1.0, noise_fraction=0.03)
    fit = bc.reference_with_hyperparameters(problem, problem.theta0, with_cost=False)
    t_on, _, y_on = P.record(12.0, bc.ONLINE_RATE, seed=0, t0=-bc.WINDOW)
    return dict(problem=problem, fit=fit, t=t_on, y=y_on - base, W=int(bc.WINDOW * bc.ONLINE_RATE))


def _generator(ref, **kw):
    from diagrams import breathing_compensation as bc
    from drake_pigp.models.reference import integrator_chain_flatness
    from drake_pigp.systems import GPReferenceGenerator

    before = ref["t"] <= 1e-12
    W = ref["W"]
    return GPReferenceGenerator(ref["fit"].gps, ref["t"][before][-W:], ref["y"][before][-W:],
                                horizon=bc.HORIZON, period=bc.PERIOD,
                                flatness=integrator_chain_flatness(6, 2), window=W,
                                update_period=1.0 / bc.ONLINE_RATE,
                                update_offset=1.0 / bc.ONLINE_RATE, **kw)


def test_safe_update_that_would_make_the_reference_infeasible_is_rejected(online_reference):
    from diagrams import breathing_compensation as bc

    ref = online_reference
    grid = bc.dense_grid(ref["problem"]) - ref["problem"].grid.min()
    gen = _generator(ref, safe_bounds=bc.trackability_boxes(), safe_grid=grid)
    ctx = gen.CreateDefaultContext()
    i = int(np.flatnonzero(ref["t"] > 1e-12)[0])
    X0, Y0 = gen.window_data(ctx)
    # a regular sample keeps the reference trackable: accepted, the window moves on
    assert gen.add_data(ctx, ref["t"][i], ref["y"][i])
    X1, Y1 = gen.window_data(ctx)
    assert X1[-1] == ref["t"][i] and np.array_equal(X1[:-1], X0[1:])
    # a 6 mm jump in z (a glitch or a cough): the updated reference would need more than V_MAX
    spike = ref["y"][i + 1].copy()
    spike[2] += 0.006
    Xn = np.concatenate([X1[1:], [ref["t"][i + 1]]])
    Yn = np.concatenate([Y1[1:], spike[None]])
    _, alpha = gen.window_factors(Xn, Yn)
    D, xs, us = gen._evaluate(ref["t"][i + 1] + grid, Xn, alpha)
    yb, xb, ub = bc.trackability_boxes()
    assert xb.violation(np.asarray(xs)) > 1e-3            # it would be infeasible ...
    assert not gen.add_data(ctx, ref["t"][i + 1], spike)  # ... so it is rejected
    X2, Y2 = gen.window_data(ctx)
    np.testing.assert_array_equal(X2, X1)                 # the previous reference is kept
    np.testing.assert_array_equal(Y2, Y1)
    np.testing.assert_array_equal(gen.GetOutputPort("data_status").Eval(ctx), [1.0, 1.0])
    # the state lives in the Context: a fresh context is untouched
    np.testing.assert_array_equal(gen.GetOutputPort("data_status").Eval(gen.CreateDefaultContext()),
                                  [0.0, 0.0])


def test_error_check_rejects_an_update_that_predicts_recent_data_worse(online_reference):
    from diagrams import breathing_compensation as bc

    ref = online_reference
    gen = _generator(ref, error_check=bc.RECENT, error_tolerance=bc.RECENT_TOLERANCE)
    ctx = gen.CreateDefaultContext()
    i = int(np.flatnonzero(ref["t"] > 1e-12)[0])
    assert gen.add_data(ctx, ref["t"][i], ref["y"][i])
    # a 5 mm outlier in x: with it in the window, the leave-one-out predictions of the RECENT
    # samples before it get worse than the current reference's
    outlier = ref["y"][i + 1].copy()
    outlier[0] += 0.005
    assert not gen.add_data(ctx, ref["t"][i + 1], outlier)
    assert gen.add_data(ctx, ref["t"][i + 1], ref["y"][i + 1])
    np.testing.assert_array_equal(gen.GetOutputPort("data_status").Eval(ctx), [2.0, 1.0])


def test_recent_error_is_the_leave_one_out_error_and_std_port_the_posterior_std(online_reference):
    """Closed-form leave-one-out (R&W eq. 5.12) against refits without each sample; the
    ``reference_std`` port against the library's posterior variance."""
    from diagrams import breathing_compensation as bc

    ref = online_reference
    gen = _generator(ref, std_output=True)
    ctx = gen.CreateDefaultContext()
    X, Y = gen.window_data(ctx)
    Ls, alphas = gen.window_factors(X, Y)
    count = 4

    def brute_force(skip):
        """Refit without each sample (NumPy solves on the kernel's Gram matrix)."""
        total = 0.0
        for j, gp in enumerate(gen.gps):
            K = np.asarray(gp.kernel.gram(X)) + float(gp.noise) ** 2 * np.eye(X.size)
            r = Y[:, j] - float(gp.mean.constant)
            for i in range(X.size - count - skip, X.size - skip):
                keep = np.arange(X.size) != i
                mu = K[i, keep] @ np.linalg.solve(K[np.ix_(keep, keep)], r[keep])
                total += (r[i] - mu) ** 2 / float(gp.noise) ** 2
        return total

    assert gen.recent_error(Ls, alphas, count) == pytest.approx(brute_force(0), rel=1e-6)
    assert gen.recent_error(Ls, alphas, count, skip=1) == pytest.approx(brute_force(1), rel=1e-6)
    # std port at t = 0.02 s (before the first update): the table of the initial window
    ctx.SetTime(0.02)
    std = gen.GetOutputPort("reference_std").Eval(ctx).reshape(bc.HORIZON + 1, 6)
    t_u = 1.0 / bc.ONLINE_RATE - 1.0 / bc.ONLINE_RATE
    start = int(round((0.02 - t_u) / bc.PERIOD))
    ts = t_u + bc.PERIOD * (start + np.arange(bc.HORIZON + 1))
    for j, gp in enumerate(gen.gps):
        _, var = gp.condition(X, Y[:, j]).predict(ts)
        np.testing.assert_allclose(std[:, j], np.sqrt(np.asarray(var)), rtol=1e-6)


def test_coupled_mpc_meets_the_coupling_constraint_in_a_short_run(online_reference):
    from diagrams import breathing_compensation as bc

    ref = online_reference
    learned = dict(fit=ref["fit"], problem=ref["problem"], theta_ml=ref["problem"].theta0, seconds=0.0)
    figures, logs = bc.run(duration=0.2, learned=learned, log=lambda msg: None)
    assert figures["mpc_steps"] == 50  # 0.2 s at 4 ms
    assert 0.0 < figures["data_update_median_ms"] <= figures["data_update_p99_ms"] < 1e4  # 2 updates
    assert figures["violations"] == 0 and figures["failed_solves"] == 0
    assert figures["fallback_steps"] == 0
    # the coupling rows: the shaft within r - margin of the REFERENCE entry point (what the MPC
    # imposes on its predicted stages; the measured state differs from stage 1 by the arm's
    # model error, here < 1 um) and within r of the TRUE entry point (no violation)
    np.testing.assert_allclose(logs["t"], logs["t_ref"])
    off_ref = bc.skin_offsets(logs["L"], logs["X"][:, :6], logs["ref0"][:, :6])
    assert np.all(off_ref <= bc.SKIN_RADIUS - logs["margins"] + 1e-6)
    assert figures["coupling_violations"] == 0
    assert np.all(logs["margins"] > 0)                      # cautious: the std tightens the rows
    assert np.all(np.abs(logs["u"]) <= A_MAX + 1e-12)


def test_arm_follows_the_task_acceleration_on_the_discrete_plant_with_joint_damping():
    """The needle's task acceleration over one MPC period (4 plant steps of 1 ms) against the
    commanded one: exact up to the Euler steps' kinematics with ``h D vdot_d`` added; without it
    Drake's implicit joint damping takes a visible share of the light wrist's acceleration."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from diagrams import breathing_compensation as bc
    from drake_pigp.plants import joint_damping, make_iiwa14_plant
    from drake_pigp.systems import add_inverse_dynamics_actuation

    _, NeedleTaskSpace = bc._make_systems()
    a = np.array([0.0, 0.0, -0.1, -0.066, 0.0, 0.0])   # z braking, yaw braking (m/s^2, rad/s^2)

    def measured(implicit_damping):
        builder = DiagramBuilder()
        plant = builder.AddSystem(make_iiwa14_plant(friction=True, time_step=1e-3))
        task = builder.AddSystem(NeedleTaskSpace(plant, plant.GetFrameByName("iiwa_link_7"),
                                                 bc.NEEDLE_OFFSET, bc.Q_NOMINAL))
        add_inverse_dynamics_actuation(builder, plant, task.GetOutputPort("vdot_desired"), 1e-3,
                                       implicit_damping=implicit_damping)
        src = builder.AddSystem(ConstantVectorSource(a))
        builder.Connect(src.get_output_port(), task.GetInputPort("task_acceleration"))
        builder.Connect(plant.get_state_output_port(), task.GetInputPort("plant_state"))
        sim = Simulator(builder.Build())
        ctx = sim.get_mutable_context()
        pc = plant.GetMyMutableContextFromRoot(ctx)
        plant.SetPositions(pc, bc.Q_NOMINAL)
        J = task.kinematics(np.concatenate([bc.Q_NOMINAL, np.zeros(7)]))[4]
        # a breathing-like needle velocity: 12 mm/s down, 1.5 deg/s of yaw
        V = np.concatenate([task.R0 @ [0.0, 0.0, bc.V_MAX[3]], [0.0, 0.0, 0.012]])
        plant.SetVelocities(pc, np.linalg.pinv(J) @ V)
        tc = task.GetMyContextFromRoot(ctx)
        x0 = task.GetOutputPort("task_state").Eval(tc).copy()
        sim.AdvanceTo(bc.PERIOD)
        return (task.GetOutputPort("task_state").Eval(tc)[6:] - x0[6:]) / bc.PERIOD

    np.testing.assert_array_equal(joint_damping(make_iiwa14_plant(friction=True)), 0.5)
    np.testing.assert_allclose(measured(True), a, atol=1e-4 * np.abs(a).max())
    without = measured(False)
    assert abs(without[3] - a[3]) > 0.1 * abs(a[3])   # the yaw brakes > 10 % less


def test_an_empty_tightened_band_is_left_untightened_and_reported():
    """Margins ``Phi^-1(level) std(n^T L y)``; one at or past the skin radius would leave no
    feasible shaft position: that pair of rows is not tightened and the status port says so."""
    import scipy.stats

    from diagrams import breathing_compensation as bc

    CoupledMpcState, _ = bc._make_systems()
    L = bc.lateral_map(np.eye(3))
    system = CoupledMpcState(L, bc.LEVEL)
    ctx = system.CreateDefaultContext()
    N1 = bc.HORIZON + 1
    system.GetInputPort("task_state").FixValue(ctx, np.zeros(12))
    system.GetInputPort("reference_derivatives").FixValue(ctx, np.zeros(3 * N1 * 6))
    z = scipy.stats.norm.ppf(bc.LEVEL)
    # x only (row 0 = x + depth B: std of x alone): 0.5 r in x, 1.2 r in y
    std = np.zeros((N1, 6))
    std[:, 0], std[:, 1] = 0.5 * bc.SKIN_RADIUS / z, 1.2 * bc.SKIN_RADIUS / z
    system.GetInputPort("reference_std").FixValue(ctx, std.ravel())
    m = system.GetOutputPort("mpc_state").Eval(ctx)[18:]
    np.testing.assert_allclose(m, [0.5 * bc.SKIN_RADIUS, 0.0], rtol=1e-12)
    np.testing.assert_array_equal(system.GetOutputPort("tightening_status").Eval(ctx), [0.0, 1.0])
    # mean only: never tightened, nothing dropped
    mean_only = CoupledMpcState(L, None)
    ctx2 = mean_only.CreateDefaultContext()
    mean_only.GetInputPort("reference_std").FixValue(ctx2, std.ravel())
    np.testing.assert_array_equal(mean_only.GetOutputPort("tightening_status").Eval(ctx2),
                                  [0.0, 0.0])


def test_coupled_ocp_solvers_agree_on_a_constrained_closed_loop():
    """The coupled breathing OCP (blocks of 60 and 30 inputs) along 40 steps of its own model,
    the needle chasing an x reference faster than its velocity box with the entry point 0.4 mm
    off, so that the velocity box and the coupling rows are active: DAQP, OSQP set up once per
    block (``osqp_persistent``) and OSQP through Drake (set up per solve), each warm-started
    from its own shifted plan, against a tight Clarabel solve. DAQP ends on an exact KKT point:
    rows met to 1e-12 and its cost not above Clarabel's (their plans differ by ~1e-6 along a
    direction the cost barely sees, 1e-13); the OSQP paths (eps 3e-7) give first inputs within
    the issue's 1e-4 (ADMM stops anywhere inside its tolerance: the two OSQP paths' errors
    differ by a factor of up to 5 from step to step, either way)."""
    from diagrams import breathing_compensation as bc
    from drake_pigp.control import CondensedQP

    R0 = np.array([[-1.0, 0.0, -0.0084], [0.0, 1.0, 0.0], [0.0084, 0.0, -1.0]])  # ~the nominal
    ocp = bc.coupled_mpc_problem(R0)
    A, B = ocp.dynamics.affine[:2]
    L, N, h = bc.lateral_map(R0), bc.HORIZON, bc.PERIOD
    tight = {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11, "tol_ktratio": 1e-9}
    exact = CondensedQP(ocp, "clarabel", tight)
    names = ("daqp", "osqp_persistent", "osqp")
    strategies = [CondensedQP(ocp, name, None if name == "daqp" else bc.OSQP_OPTIONS)
                  for name in names]
    assert [len(b["inputs"]) for b in exact.blocks] == [2, 2, 1, 1]
    w, amp = 2 * np.pi, 0.002         # x: 12.6 mm/s peak against the 10 mm/s box

    def derivatives(t):               # x and y reference positions, velocities, accelerations
        return np.array([[amp * np.sin(w * t), 0.5 * amp * np.sin(0.7 * w * t)],
                         [amp * w * np.cos(w * t), 0.35 * amp * w * np.cos(0.7 * w * t)],
                         [-amp * w * w * np.sin(w * t),
                          -0.245 * amp * w * w * np.sin(0.7 * w * t)]])

    x = np.zeros(20)
    x[0], x[6], x[7] = -0.0005, 0.0099, derivatives(0.0)[1, 1]
    guesses = [None] * len(names)
    u0_err, cost_gap, row_excess, active = np.zeros(len(names)), -np.inf, -np.inf, np.zeros(2)
    for k in range(40):
        ts = k * h + h * np.arange(N + 1)
        ref = np.zeros((N + 1, ocp.num_outputs))
        for i, t in enumerate(ts):
            ref[i, [0, 1, 6, 7]] = derivatives(t)[:2].ravel(order="F")[[0, 2, 1, 3]]
        for j, D in enumerate(derivatives(k * h)):   # the entry point e = L p_ref and its rates
            x[12 + 2 * j:14 + 2 * j] = L[:, :2] @ D
        x[18:] = 2e-4                                # tightening margins
        c = exact.solve(x, ref)
        sols = [s.solve(x, ref, guess=g) for s, g in zip(strategies, guesses)]
        assert c.success and all(s.success for s in sols), [s.code for s in sols]
        guesses = [(np.vstack([s.states[1:], s.states[-1:]]),
                    np.vstack([s.inputs[1:], s.inputs[-1:]])) for s in sols]
        u0_err = np.maximum(u0_err, [np.abs(s.inputs[0] - c.inputs[0]).max() for s in sols])
        # DAQP against Clarabel: the condensed cost 1/2 U'HU + f'U and the rows
        f = exact._F_x @ x + exact._F_r @ ref.ravel() + exact._f_w
        off = exact._row_off[0] @ x + exact._row_off[1]
        cost = [0.5 * U @ exact._H @ U + f @ U for U in (sols[0].inputs.ravel(), c.inputs.ravel())]
        cost_gap = max(cost_gap, cost[0] - cost[1])
        GU = exact._row_G @ sols[0].inputs.ravel()
        row_excess = max(row_excess, np.max(GU - (exact._row_hi - off)),
                         np.max(exact._row_lo - off - GU))
        y = c.states[1:] @ ocp.output_map.matrix.T   # coupling rows: |n'(L x - e)| + m <= r
        active = np.maximum(active, [np.abs(c.states[1:, 6]).max() / bc.V_MAX[0],
                                     np.max(np.abs(y[:, 12:14] - x[18:])) + x[18]])
        x = A @ x + B @ c.inputs[0]
    assert active[0] >= 1.0 - 1e-9 and active[1] >= bc.SKIN_RADIUS - 1e-9, active  # not vacuous
    assert row_excess <= 1e-12 and cost_gap <= 1e-12, (row_excess, cost_gap)
    assert u0_err[0] < 1e-5 and u0_err[1] < 1e-4 and u0_err[2] < 1e-4, u0_err
