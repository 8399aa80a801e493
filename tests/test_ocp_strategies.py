"""The OCP as data and its solver strategies, without Drake's systems framework."""

import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from drake_pigp.control import (
    Box,
    CondensedQP,
    Ellipsoid,
    FullNLP,
    LinearDynamics,
    NonlinearDynamics,
    OptimalControlProblem,
    RealTimeIteration,
    SparseQP,
    choose_strategy,
    discretize_dynamics,
)

H = 0.1
A_DI = np.array([[1.0, H], [0.0, 1.0]])
B_DI = np.array([[0.5 * H * H], [H]])
TIGHT_CLARABEL = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}


def constrained_double_integrator(**kw):
    return OptimalControlProblem(LinearDynamics(A_DI, B_DI), 20, H, np.diag([1.0, 0.1]), [[0.01]],
                                 x_bounds=([-np.inf, -0.5], [np.inf, 0.5]), u_bounds=(-1.0, 1.0),
                                 **kw)


def unicycle(x, u):
    """Seed "Physics-Informed MPC for Mobile Robots": x1' = u1 sin x3, x2' = u1 cos x3, x3' = u2."""
    return jnp.array([u[0] * jnp.sin(x[2]), u[0] * jnp.cos(x[2]), u[1]])


def unicycle_ocp(dynamics=None):
    dyn = dynamics or discretize_dynamics(unicycle, 3, 2, H, rk4_substeps=2)
    return OptimalControlProblem(dyn, 10, H, np.eye(2) * 10, np.eye(2) * 0.01,
                                 output_map=lambda x: x[:2], u_bounds=([0.0, -2.0], [2.0, 2.0]))


def reachable_reference(ocp):
    """Positions of the model driven at u = (1, 0.5) from (0, 0, 0.3): trackable without
    saturation, so that the tracking residual is small at the optimum."""
    xs = [np.array([0.0, 0.0, 0.3])]
    for _ in range(ocp.horizon):
        xs.append(ocp.dynamics.step(xs[-1], np.array([1.0, 0.5])))
    return np.array(xs)[:, :2]


# --------------------------------------------------------------------------- the problem as data
def test_problem_is_validated_immutable_data():
    ocp = constrained_double_integrator()
    assert (ocp.num_states, ocp.num_inputs, ocp.num_outputs, ocp.horizon) == (2, 1, 2, 20)
    assert isinstance(ocp.x_bounds, Box) and ocp.is_linear_quadratic
    # P defaults to the DARE solution of the model and weights
    P = scipy.linalg.solve_discrete_are(A_DI, B_DI, np.diag([1.0, 0.1]), [[0.01]])
    np.testing.assert_allclose(ocp.P, P, rtol=1e-10)
    with pytest.raises(AttributeError, match="immutable"):
        ocp.horizon = 5
    with pytest.raises(ValueError, match="read-only"):
        ocp.Q[0, 0] = 2.0
    with pytest.raises(AttributeError, match="immutable"):
        ocp.dynamics.A = np.eye(2)
    shorter = ocp.replace(horizon=5)
    assert shorter.horizon == 5 and ocp.horizon == 20
    cases = [
        (dict(horizon=0), r"horizon: expected an integer >= 1, found 0"),
        (dict(period=-0.1), r"period: expected a finite number > 0, found -0.1"),
        (dict(Q=np.eye(3)), r"Q: expected shape \(2, 2\).*found \(3, 3\)"),
        (dict(R=[[-1.0]]), r"R: expected a positive semidefinite matrix"),
        (dict(x_bounds=([0.0, 1.0], [0.0, 0.0])), r"x_bounds: expected lower <= upper.*\[1\]"),
        (dict(u_bounds=([0.0, 1.0], [1.0, 2.0])),
         r"u_bounds: expected lower and upper of shape \(1,\)"),
        (dict(terminal_set=("cube", 1.0)), r"terminal_set: expected None, a Box"),
        (dict(dynamics=(A_DI, np.ones((3, 1)))), r"B: expected shape \(2, nu\), found \(3, 1\)"),
        (dict(dynamics="A"), r"dynamics: expected a function"),
        (dict(num_states=3), r"num_states: expected 2 \(the dynamics'\), found 3"),
    ]
    for change, message in cases:
        with pytest.raises((ValueError, TypeError), match=message):
            ocp.replace(**change)
    with pytest.raises(TypeError, match="replace: expected arguments among"):
        ocp.replace(horizn=5)


def test_a_function_plugs_in_as_dynamics_and_affine_ones_are_recognised():
    """A JAX function of an affine map is the same problem as its (A, B, c); a nonlinear one is
    not affine. What a learned prediction model has to be to plug in: a map (x, u) -> x_next."""
    c = np.array([0.0, 0.01])
    fn = NonlinearDynamics(lambda x, u: jnp.asarray(A_DI) @ x + jnp.asarray(B_DI) @ u + c, 2, 1)
    A, B, c_found = fn.affine
    np.testing.assert_allclose(A, A_DI, atol=1e-15)
    np.testing.assert_allclose(B, B_DI, atol=1e-15)
    np.testing.assert_allclose(c_found, c, atol=1e-15)
    assert discretize_dynamics(unicycle, 3, 2, H).affine is None
    x0, ref = np.array([0.4, -0.2]), np.zeros((21, 2))
    sols = [CondensedQP(OptimalControlProblem(d, 20, H, [1.0, 0.1], [[0.01]],
                                              u_bounds=(-1.0, 1.0))).solve(x0, ref)
            for d in (fn, LinearDynamics(A_DI, B_DI, c))]
    np.testing.assert_allclose(sols[0].inputs, sols[1].inputs, atol=1e-12)


def test_solve_arguments_are_checked():
    strategy = CondensedQP(constrained_double_integrator())
    with pytest.raises(ValueError, match=r"reference: expected shape \(21, 2\) \(or 42 values\)"):
        strategy.solve(np.zeros(2), np.zeros(5))
    with pytest.raises(ValueError, match=r"x0: expected finite values"):
        strategy.solve(np.array([np.nan, 0.0]), np.zeros(42))
    with pytest.raises(ValueError, match=r"guess: expected None or a pair"):
        strategy.solve(np.zeros(2), np.zeros(42), guess=np.zeros(3))
    with pytest.raises(ValueError, match=r"solver: expected one of \('osqp', 'clarabel', "
                                         r"'osqp_persistent', 'daqp'\), found 'ipopt'"):
        CondensedQP(constrained_double_integrator(), solver="ipopt")
    with pytest.raises(ValueError, match="CondensedQP needs affine dynamics"):
        CondensedQP(unicycle_ocp())
    with pytest.raises(ValueError, match="SparseQP needs affine dynamics"):
        SparseQP(unicycle_ocp())
    ellipse = constrained_double_integrator(terminal_set=Ellipsoid(np.eye(2), np.zeros(2), 0.1))
    with pytest.raises(ValueError, match="use solver='clarabel'"):
        SparseQP(ellipse)
    assert isinstance(choose_strategy(ellipse, solver="clarabel"), SparseQP)


# --------------------------------------------------------------------------- the QP strategies
# Clarabel at 1e-12 solves each QP to ~1e-10 in these O(1) units: the two formulations of one
# OCP then agree to 1e-8 on the whole plan.
@pytest.mark.parametrize("x0", [[1.2, 0.0], [1.0, 0.45], [-1.0, 0.5]])
def test_condensed_and_sparse_give_the_same_plan_on_a_constrained_ocp(x0):
    ocp = constrained_double_integrator(terminal_set=Box([-0.6, -0.3], [0.6, 0.3]))
    condensed = CondensedQP(ocp, "clarabel", TIGHT_CLARABEL, unconstrained_first=False)
    sparse = SparseQP(ocp, "clarabel", TIGHT_CLARABEL)
    ref = np.zeros((21, 2))
    a, b = condensed.solve(np.array(x0), ref), sparse.solve(np.array(x0), ref)
    assert a.success and b.success
    np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-8)
    np.testing.assert_allclose(a.states, b.states, atol=1e-8)
    # not vacuous: a bound is active in the plan (input box, velocity box or terminal box)
    active = [np.abs(a.inputs).max() - 1.0, np.abs(a.states[1:, 1]).max() - 0.5,
              *(np.abs(a.states[-1]) - [0.6, 0.3])]
    assert np.isclose(max(active), 0.0, atol=1e-8), active


def test_unconstrained_first_equals_osqp_when_no_constraint_is_active():
    """From a state where no bound is touched, the shortcut's one linear solve skips OSQP and is
    OSQP's answer (at tight tolerances: its ADMM stops at eps), a tight Clarabel solve's, and the
    LQR law (DARE terminal weight)."""
    ocp = constrained_double_integrator()
    shortcut = CondensedQP(ocp, unconstrained_first=True)
    osqp = CondensedQP(ocp, solver_options={"eps_abs": 1e-10, "eps_rel": 1e-10},
                       unconstrained_first=False)
    clarabel = CondensedQP(ocp, "clarabel", TIGHT_CLARABEL, unconstrained_first=False)
    x0, ref = np.array([0.05, 0.0]), np.zeros((21, 2))
    a, b, c = (s.solve(x0, ref) for s in (shortcut, osqp, clarabel))
    assert (a.qp_solves, a.iterations) == (0, 0) and b.qp_solves == 1 and b.iterations > 0
    assert np.abs(a.states[1:, 1]).max() < 0.5 and np.abs(a.inputs).max() < 1.0
    np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-7)
    np.testing.assert_allclose(a.inputs, c.inputs, atol=1e-9)
    P = scipy.linalg.solve_discrete_are(A_DI, B_DI, np.diag([1.0, 0.1]), [[0.01]])
    K = np.linalg.solve(0.01 + B_DI.T @ P @ B_DI, B_DI.T @ P @ A_DI)
    np.testing.assert_allclose(a.inputs[0], -K @ x0, rtol=1e-9)


def _solve_in_turn(strategy, states, ref):
    """Solve from each state in turn, each warm-started by the previous solution; returns the
    last solution as a guess ``(states, inputs)``."""
    guess = None
    for x in states:
        sol = strategy.solve(np.array(x), ref, guess=guess)
        guess = (sol.states, sol.inputs)
    return guess


def test_a_strategy_keeps_no_step_to_step_state():
    """The same arguments give the same solution whatever was solved before (the warm start
    comes in through ``guess`` only)."""
    ocp = constrained_double_integrator()
    ref = np.zeros((21, 2))
    used, fresh = CondensedQP(ocp), CondensedQP(ocp)
    _solve_in_turn(used, ([3.0, 0.0], [2.9, -0.3], [-1.0, 0.5]), ref)
    x0 = np.array([2.0, 0.2])
    a, b = used.solve(x0, ref), fresh.solve(x0, ref)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    assert a.qp_solves == 1  # constrained: OSQP ran, from the same (cold) start in both


# --------------------------------------------------------------------------- set-up-once QP solvers
def _closed_loop(strategies, steps, x0, tight):
    """``steps`` MPC steps on the constrained double integrator from ``x0``, each strategy fed
    its own shifted plan as the guess (what the controller's Context holds); the plans per
    step against a tight Clarabel solve of the same OCP."""
    ref, x = np.zeros((21, 2)), np.array(x0, float)
    guesses = [None] * len(strategies)
    errors, active = [], 0.0
    for _ in range(steps):
        exact = tight.solve(x, ref)
        sols = [s.solve(x, ref, guess=g) for s, g in zip(strategies, guesses)]
        assert exact.success and all(sol.success for sol in sols), [sol.code for sol in sols]
        errors.append([np.abs(sol.inputs - exact.inputs).max() for sol in sols])
        active = max(active, np.abs(exact.inputs).max(), 2.0 * np.abs(exact.states[1:, 1]).max())
        guesses = [(np.vstack([sol.states[1:], sol.states[-1:]]),
                    np.vstack([sol.inputs[1:], sol.inputs[-1:]])) for sol in sols]
        x = A_DI @ x + B_DI @ sols[0].inputs[0]
    return np.array(errors), active


def test_persistent_osqp_solves_what_drakes_osqp_solves_to_solver_tolerance():
    """OSQP set up once and updated per step (``solver="osqp_persistent"``) against OSQP through
    Drake (set up per solve) and a tight Clarabel solve, on the closed loop of a constrained OCP
    with the input box and the velocity box active: at eps 1e-10 both OSQP paths are within 1e-7
    of Clarabel on every plan; at the default settings (eps 1e-6, polished) within the issue's
    1e-4 (measured 3.7e-5 and 1.6e-5)."""
    ocp = constrained_double_integrator()
    tight = CondensedQP(ocp, "clarabel", TIGHT_CLARABEL, unconstrained_first=False)
    eps = {"eps_abs": 1e-10, "eps_rel": 1e-10}
    errors, active = _closed_loop(
        [CondensedQP(ocp, "osqp_persistent", eps, unconstrained_first=False),
         CondensedQP(ocp, "osqp", eps, unconstrained_first=False)], 25, [3.0, 0.0], tight)
    assert active >= 1.0 - 1e-8          # a box is active (|u| = 1 or |v| = 0.5) along the run
    assert errors.max() < 1e-7, errors.max(axis=0)
    errors, _ = _closed_loop([CondensedQP(ocp, "osqp_persistent", unconstrained_first=False),
                              CondensedQP(ocp, "osqp", unconstrained_first=False)], 25,
                             [3.0, 0.0], tight)
    assert errors.max() < 1e-4, errors.max(axis=0)


def test_persistent_osqp_result_depends_on_the_guess_not_on_what_it_solved_before():
    """The workspace is a cache: a used one and a fresh one give the same bits for the same
    arguments, a cold start or a guess that is not its own last plan (its dual start is then
    zero, and rho is back at its setting); an infeasible OCP reports Drake's OSQP code, and the
    workspace then solves the next OCP as a fresh one does."""
    ocp = constrained_double_integrator(terminal_set=Box([-0.6, -0.3], [0.6, 0.3]))
    ref = np.zeros((21, 2))
    used, fresh = (CondensedQP(ocp, "osqp_persistent", unconstrained_first=False)
                   for _ in range(2))
    guess = _solve_in_turn(used, ([1.2, 0.0], [1.1, -0.3], [-1.0, 0.5]), ref)
    x0 = np.array([1.0, 0.45])
    a, b = used.solve(x0, ref), fresh.solve(x0, ref)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    assert a.qp_solves == 1 and a.iterations == b.iterations
    a, b = used.solve(x0, ref, guess=guess), fresh.solve(x0, ref, guess=guess)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    # the terminal box is out of reach from x = 3 (velocity <= 0.5 for 2 s): infeasible
    drake = CondensedQP(ocp, "osqp", unconstrained_first=False).solve(np.array([3.0, 0.0]), ref)
    failed = used.solve(np.array([3.0, 0.0]), ref)
    assert drake.code == failed.code == -2 and not failed.success   # kInfeasibleConstraints
    a, b = used.solve(x0, ref), CondensedQP(ocp, "osqp_persistent",
                                            unconstrained_first=False).solve(x0, ref)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    with pytest.raises(ValueError, match=r"solver: expected one of \('osqp', 'clarabel'\)"):
        SparseQP(ocp, solver="osqp_persistent")


def test_daqp_solves_the_constrained_ocp_exactly_and_reports_infeasibility():
    """DAQP (dual active set, cold on every solve) on the closed loop of the constrained OCP:
    within 1e-8 of a tight Clarabel solve on every plan (an active-set method ends on the exact
    KKT point of its working set; Clarabel's own 1e-12 gap leaves ~1e-10), so the plan is a
    function of the arguments only; an unreachable terminal box gives Drake's infeasible code."""
    ocp = constrained_double_integrator(terminal_set=Box([-0.6, -0.3], [0.6, 0.3]))
    tight = CondensedQP(ocp, "clarabel", TIGHT_CLARABEL, unconstrained_first=False)
    daqp = CondensedQP(ocp, "daqp", unconstrained_first=False)
    errors, active = _closed_loop([daqp], 25, [1.2, 0.0], tight)
    assert active >= 1.0 - 1e-8 and errors.max() < 1e-8, errors.max()
    ref = np.zeros((21, 2))
    failed = daqp.solve(np.array([3.0, 0.0]), ref)
    assert failed.code == -2 and failed.qp_solves == 1    # kInfeasibleConstraints
    drake = CondensedQP(ocp, "osqp", unconstrained_first=False).solve(np.array([3.0, 0.0]), ref)
    assert drake.code == failed.code


# --------------------------------------------------------------------------- RTI and the NLP
def test_rti_converges_to_the_full_nlp_solution_in_a_few_iterations():
    """RTI's iterates, each the previous one's solution as the guess, are Gauss-Newton SQP
    steps: from a cold start (u = 0) they reach the NLP's solution (IPOPT) in a few
    iterations on a small-residual tracking problem, with at least tenfold gains per step."""
    ocp = unicycle_ocp()
    x0, ref = np.array([0.03, -0.03, 0.4]), reachable_reference(ocp)
    nlp = FullNLP(ocp).solve(x0, ref)
    assert nlp.success
    rti = RealTimeIteration(ocp, initial_iterations=1)
    guess, errors = None, []
    for _ in range(8):
        sol = rti.solve(x0, ref, guess=guess)
        assert sol.success and sol.qp_solves == 1
        errors.append(np.abs(sol.inputs - nlp.inputs).max())
        guess = (sol.states, sol.inputs)
    # both stop at ~1e-8 (IPOPT tol 1e-8, OSQP polished): 1e-6 after eight iterations
    assert errors[-1] < 1e-6, errors
    assert errors[1] < 0.1 * errors[0] and errors[5] < 1e-3 * errors[1], errors
    # without a guess, RTI runs its initial iterations in one call and lands there too
    sol = RealTimeIteration(ocp, initial_iterations=8).solve(x0, ref)
    assert sol.qp_solves == 8
    np.testing.assert_allclose(sol.inputs, nlp.inputs, atol=1e-6)


def test_a_numpy_model_with_its_jacobian_plugs_in_like_a_jax_one():
    """A prediction model that is not JAX (a compiled NumPy evaluator, say) plugs in with its
    Jacobian: RTI and the NLP give the JAX model's solution."""
    def f(x, u):  # explicit Euler unicycle, NumPy
        return x + H * np.array([u[0] * np.sin(x[2]), u[0] * np.cos(x[2]), u[1]])

    def jacobian(x, u):
        A = np.eye(3)
        A[0, 2] += H * u[0] * np.cos(x[2])
        A[1, 2] -= H * u[0] * np.sin(x[2])
        B = H * np.array([[np.sin(x[2]), 0.0], [np.cos(x[2]), 0.0], [0.0, 1.0]])
        return A, B

    numpy_model = NonlinearDynamics(f, 3, 2, jacobian=jacobian)
    jax_model = NonlinearDynamics(lambda x, u: x + H * unicycle(x, u), 3, 2)
    assert numpy_model.affine is None
    x0 = np.array([0.03, -0.03, 0.4])
    ref = reachable_reference(unicycle_ocp(jax_model))
    for make in (lambda o: RealTimeIteration(o, "clarabel", initial_iterations=8),
                 lambda o: FullNLP(o, solver_options={"tol": 1e-12, "acceptable_iter": 0})):
        a = make(unicycle_ocp(numpy_model)).solve(x0, ref)
        b = make(unicycle_ocp(jax_model)).solve(x0, ref)
        assert a.success and b.success
        # the same problem up to rounding, solved tightly (Clarabel's 1e-8 per QP; IPOPT at 1e-12
        # without its "acceptable" early stop, which otherwise leaves ~2e-7 here)
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-7)


def test_choose_strategy_follows_the_auto_rules():
    lin = constrained_double_integrator()
    assert isinstance(choose_strategy(lin), CondensedQP)
    assert isinstance(choose_strategy(lin, formulation="sparse"), SparseQP)
    assert isinstance(choose_strategy(unicycle_ocp()), RealTimeIteration)
    assert isinstance(choose_strategy(unicycle_ocp(), method="nlp"), FullNLP)
    unstable = OptimalControlProblem(LinearDynamics([[1.2]], [[1.0]]), 10, H, [[1.0]], [[1.0]])
    assert isinstance(choose_strategy(unstable), SparseQP)
    with pytest.raises(ValueError, match="method: expected 'auto', 'qp', 'rti' or 'nlp'"):
        choose_strategy(lin, method="ddp")


def test_the_control_package_does_not_import_the_systems_framework():
    code = ("import sys, drake_pigp.control\n"
            "print(sorted(m for m in sys.modules if m.startswith('pydrake.systems')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_osqp_workspace_takes_new_matrix_values_on_its_pattern():
    """``OsqpWorkspace.solve(P=, A=)``: new values on the set-up pattern give what a workspace
    set up on them gives (to OSQP's eps 1e-10 here, and the closed form of the box-free
    optimum when no row is active); another pattern is refused."""
    from drake_pigp.control.osqp_workspace import OsqpWorkspace

    P0, A0 = np.array([[2.0, 0.5], [0.5, 1.0]]), np.array([[1.0, 1.0], [1.0, 0.0]])
    q, lo, hi = np.array([1.0, -1.0]), np.array([-1.0, -0.2]), np.array([0.5, 0.2])
    eps = {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": 1}
    ws = OsqpWorkspace(P0, A0, q, lo, hi, eps)
    P1, A1 = np.array([[3.0, 0.2], [0.2, 2.0]]), np.array([[1.0, 2.0], [0.5, 0.0]])
    code, x, _, _ = ws.solve(q, lo, hi, P=P1, A=A1)
    code_f, x_f, _, _ = OsqpWorkspace(P1, A1, q, lo, hi, eps).solve(q, lo, hi)
    assert code == code_f == 0
    np.testing.assert_allclose(x, x_f, atol=1e-9)
    assert abs((A1 @ x)[0] - hi[0]) < 1e-9          # the first row is active
    wide = np.full(2, 10.0)
    code, x, _, _ = ws.solve(q, -wide, wide, P=P1, A=A1)
    np.testing.assert_allclose(x, -np.linalg.solve(P1, q), atol=1e-9)
    with pytest.raises(ValueError, match="A: expected the set-up sparsity pattern"):
        ws.solve(q, lo, hi, A=np.array([[1.0, 0.0], [1.0, 0.0]]))
