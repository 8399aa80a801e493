"""Learned prediction models in the MPC (``ModelDynamics``) and the cautious MPC
(``CautiousRealTimeIteration``, ``drake_pigp.control.tightening``): issue 15, items 1-2."""

import numpy as np
import pytest
import scipy.stats

from drake_pigp.control import (
    CautiousRealTimeIteration, ModelDynamics, OptimalControlProblem, RealTimeIteration, discretize_dynamics,
)
from drake_pigp.control.tightening import propagate_covariance, tighten_box, tightening_margin
from drake_pigp.plants import MultibodyModel, StribeckCoulombFriction, make_two_link_plant

PERIOD = 0.1
HORIZON = 8
Q_LIMIT = 0.5  # upper limit on q1 (rad); the reference asks for more
X_BOUNDS = (np.array([-np.inf, -np.inf, -np.inf, -np.inf]), np.array([Q_LIMIT, np.inf, np.inf, np.inf]))
U_BOUNDS = (-30.0 * np.ones(2), 30.0 * np.ones(2))
WEIGHTS = dict(Q=np.diag([100.0, 100.0, 1.0, 1.0]), R=1e-3 * np.eye(2))


@pytest.fixture(scope="module")
def exact_model():
    return MultibodyModel(make_two_link_plant())


class _ConstantCovariance:
    """A protocol model double: ``MultibodyModel``'s dynamics with the torque covariance
    ``Σ_τ(q, v, vdot) = diag(s²) (1 + |v|²)`` (state dependent, known in closed form)."""

    def __init__(self, model, std):
        self.model, self.std, self.num_dof = model, np.asarray(std, float), model.num_dof

    def forward_dynamics(self, q, v, tau):
        return self.model.forward_dynamics(q, v, tau)

    def forward_dynamics_jacobian(self, q, v, tau):
        return self.model.forward_dynamics_jacobian(q, v, tau)

    def mass_matrix(self, q):
        return self.model.mass_matrix(q)

    def torque_variance(self, q, v, vdot):
        v = np.atleast_2d(v)
        return np.einsum("b,ij->bij", 1.0 + np.sum(v * v, axis=1), np.diag(self.std ** 2))


class _InverseOnly:
    """``MultibodyModel`` without ``forward_dynamics_jacobian``: Jacobians through the implicit
    function theorem from ``inverse_dynamics_jacobian`` (the L-GP's path)."""

    def __init__(self, model):
        self.model, self.num_dof = model, model.num_dof

    def forward_dynamics(self, q, v, tau):
        return self.model.forward_dynamics(q, v, tau)

    def mass_matrix(self, q):
        return self.model.mass_matrix(q)

    def inverse_dynamics_jacobian(self, q, v, vdot):
        return self.model.inverse_dynamics_jacobian(q, v, vdot)


def _closed_loop(controller, x0, duration, reference):
    """Controller on the true two-link plant (Drake, continuous); the logged inputs and states."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    mpc = builder.AddSystem(controller)
    ref = builder.AddSystem(ConstantVectorSource(np.tile(reference, HORIZON + 1)))
    builder.Connect(plant.get_state_output_port(), mpc.get_state_input_port())
    builder.Connect(ref.get_output_port(), mpc.get_reference_input_port())
    builder.Connect(mpc.GetOutputPort("u"), plant.get_actuation_input_port())
    u_log = LogVectorOutput(mpc.GetOutputPort("u"), builder, PERIOD)
    s_log = LogVectorOutput(mpc.GetOutputPort("status"), builder, PERIOD)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(ctx), x0)
    sim.AdvanceTo(duration)
    return u_log.FindLog(ctx).data().T, s_log.FindLog(ctx).data().T


def _inputs_of(dynamics, x0=np.array([0.2, 0.1, 0.0, 0.0]), reference=np.array([0.8, -0.3, 0.0, 0.0]),
               duration=1.0):
    from drake_pigp.systems import ModelPredictiveController

    ocp = OptimalControlProblem(dynamics, HORIZON, PERIOD, **WEIGHTS, x_bounds=X_BOUNDS, u_bounds=U_BOUNDS)
    inputs, status = _closed_loop(ModelPredictiveController(ocp, RealTimeIteration(ocp)), x0, duration, reference)
    assert np.all(status[1:, 0] == 0.0), status[:, 0]  # every step solved
    assert len(inputs) >= 6 and np.abs(inputs).max() > 1.0  # the loop acts
    return inputs


@pytest.mark.slow  # JAX compiles jacfwd through the closed form's RK4 (~40 s on the shared machine)
def test_learned_model_mpc_with_the_exact_model_equals_the_exact_model_mpc(exact_model):
    """ModelDynamics(MultibodyModel) against the closed-form JAX two-link stepped by the same RK4
    (jax.jacfwd Jacobians): the same RTI gives the same inputs on the true plant, the state box
    active, to 1e-8."""
    from drake_pigp.models.pinc import TwoLinkArm

    substeps = 2
    arm = TwoLinkArm.create(input_matrix=((1.0, 0.0), (0.0, 1.0)))
    exact = _inputs_of(discretize_dynamics(arm.vector_field, 4, 2, PERIOD, substeps))
    learned = _inputs_of(ModelDynamics(exact_model, PERIOD, integrator="rk4", substeps=substeps))
    np.testing.assert_allclose(learned, exact, rtol=0, atol=1e-8)


def test_learned_model_path_with_the_exact_model_equals_the_exact_model_mpc(exact_model):
    """The fast twin: the exact MultibodyModel through the L-GP's path (forward dynamics and the
    implicit-function Jacobian from inverse_dynamics_jacobian and M) against the exact-model MPC
    (Drake's AutoDiffXd forward-dynamics Jacobian): the same inputs on the true plant to 1e-8."""
    exact = _inputs_of(ModelDynamics(exact_model, PERIOD, integrator="rk4"), duration=0.6)
    learned = _inputs_of(ModelDynamics(_InverseOnly(exact_model), PERIOD, integrator="rk4"), duration=0.6)
    np.testing.assert_allclose(learned, exact, rtol=0, atol=1e-8)


@pytest.mark.parametrize("integrator", ["rk4", "semi_implicit", "taylor2"])
def test_model_dynamics_jacobians_match_finite_differences(exact_model, integrator):
    """The chained stage Jacobians (both sources: forward_dynamics_jacobian, and the implicit
    function theorem from inverse_dynamics_jacobian; with a Stribeck friction law) against
    central differences of the discrete map."""
    friction = StribeckCoulombFriction(0.5, 0.3, stribeck=0.8, stribeck_velocity=0.4)
    x, u = np.array([0.3, -0.7, 0.4, -0.2]), np.array([3.0, -1.0])
    for model in (exact_model, _InverseOnly(exact_model), friction.wrap(exact_model)):
        dyn = ModelDynamics(model, PERIOD, integrator=integrator, substeps=3)
        A, B, f = (a[0] for a in dyn.linearize(x[None], u[None]))
        np.testing.assert_allclose(f, dyn.step(x, u), rtol=0, atol=1e-14)
        eps = 1e-6
        A_fd = np.array([(dyn.step(x + eps * e, u) - dyn.step(x - eps * e, u)) / (2 * eps) for e in np.eye(4)]).T
        B_fd = np.array([(dyn.step(x, u + eps * e) - dyn.step(x, u - eps * e)) / (2 * eps) for e in np.eye(2)]).T
        np.testing.assert_allclose(A, A_fd, rtol=0, atol=1e-7)
        np.testing.assert_allclose(B, B_fd, rtol=0, atol=1e-7)


@pytest.fixture(scope="module")
def two_link_lgp(exact_model):
    """An L-GP on 20 noisy two-link samples with the ±50 % prior (its hyperparameters' initial
    point, conditioned: no training)."""
    from drake_pigp.models import LagrangianGP

    rng = np.random.default_rng(0)
    prior = MultibodyModel(make_two_link_plant(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5)))
    q, v, a = (rng.uniform(-1.5, 1.5, (20, 2)) for _ in range(3))
    tau = exact_model.inverse_dynamics(q, v, a)[0] + 0.1 * rng.standard_normal((20, 2))
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior=prior, dissipation="viscous")
    return LagrangianGP.condition(hp, q, v, a, tau, prior=prior)


@pytest.mark.slow  # JAX compiles the nested jacfwd twice (per state and vmapped): ~12 s CPU
def test_lgp_batched_jacobian_equals_the_per_state_loop(two_link_lgp):
    """LagrangianGP.inverse_dynamics_jacobian on a batch (one vmapped jacfwd, the prior's AutoDiffXd
    per state) equals the per-state loop it replaced (jacfwd at each state plus the prior's
    Jacobian) to 1e-12; ModelDynamics.linearize over the stages at once keeps each stage its own
    (the stages reversed give the same rows) and its next states are the step's."""
    import jax.numpy as jnp

    from drake_pigp.models.lgp import _torque_gp_jacobian
    from drake_pigp.models.lgp_posterior import has_prior_dissipation

    lgp = two_link_lgp
    rng = np.random.default_rng(3)
    q, v, a = (rng.uniform(-1.0, 1.0, (6, 2)) for _ in range(3))
    Jq, Jv = lgp.inverse_dynamics_jacobian(q, v, a)
    assert Jq.shape == Jv.shape == (6, 2, 2)
    include = has_prior_dissipation(lgp.prior, lgp.dissipation_kind)
    for i in range(6):
        gq, gv = (np.asarray(j) for j in _torque_gp_jacobian(lgp.hyperparameters, lgp._tr, jnp.asarray(q[i]),
                                                             jnp.asarray(v[i]), jnp.asarray(a[i]),
                                                             with_gradient=lgp.equilibrium))
        pq, pv = lgp.prior.inverse_dynamics_jacobian(q[i], v[i], a[i], include_dissipation=include)
        np.testing.assert_allclose(Jq[i], gq + pq, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Jv[i], gv + pv, rtol=0, atol=1e-12)
    dyn = ModelDynamics(lgp.compile(), PERIOD, integrator="semi_implicit", jacobian_model=lgp)
    X, U = np.c_[q, v], rng.uniform(-3.0, 3.0, (6, 2))
    A, B, F = dyn.linearize(X, U)
    Ar, Br, Fr = (o[::-1] for o in dyn.linearize(X[::-1], U[::-1]))  # the same batch size: no new compile
    np.testing.assert_allclose(A, Ar, rtol=0, atol=1e-12)
    np.testing.assert_allclose(B, Br, rtol=0, atol=1e-12)
    np.testing.assert_allclose(F, np.array([dyn.step(x, u) for x, u in zip(X, U)]), rtol=0, atol=1e-12)


def test_model_dynamics_rk4_converges_to_the_plant(exact_model):
    """RK4 over the period against Drake's error-controlled integration of the plant: 4th order
    (halving the substep divides the error by about 16)."""
    from pydrake.systems.analysis import Simulator

    plant = make_two_link_plant()
    ctx = plant.CreateDefaultContext()
    x, u = np.array([0.3, -0.7, 0.4, -0.2]), np.array([3.0, -1.0])
    plant.get_actuation_input_port().FixValue(ctx, u)
    plant.SetPositionsAndVelocities(ctx, x)
    sim = Simulator(plant, ctx)
    sim.get_mutable_integrator().set_target_accuracy(1e-12)
    sim.AdvanceTo(PERIOD)
    truth = plant.GetPositionsAndVelocities(ctx)
    errs = [np.abs(ModelDynamics(exact_model, PERIOD, substeps=s).step(x, u) - truth).max() for s in (2, 4)]
    assert errs[0] < 3e-5, errs
    assert 8.0 < errs[0] / errs[1] < 24.0, errs


def test_tightening_margin_formula_and_propagation():
    """Φ⁻¹(level) sqrt(aᵀΣa) per row; Σ_{k+1} = A Σ_k Aᵀ + W; box rows on the diagonal; crossed
    margins meet at the middle; bad input raises."""
    rng = np.random.default_rng(0)
    L = rng.normal(size=(3, 3))
    S = L @ L.T
    rows = rng.normal(size=(2, 3))
    expected = scipy.stats.norm.ppf(0.9) * np.sqrt(np.einsum("mi,ij,mj->m", rows, S, rows))
    np.testing.assert_allclose(tightening_margin(S, rows, 0.9), expected, rtol=1e-13)
    np.testing.assert_allclose(tightening_margin(S, None, 0.9), scipy.stats.norm.ppf(0.9) * np.sqrt(np.diag(S)),
                               rtol=1e-13)
    A = rng.normal(size=(4, 3, 3)) * 0.5
    W = np.stack([S * (k + 1) for k in range(4)])
    P = propagate_covariance(A, W)
    ref = np.zeros((3, 3))
    for k in range(4):
        ref = A[k] @ ref @ A[k].T + W[k]
        np.testing.assert_allclose(P[k + 1], ref, rtol=1e-12)
    small = 1e-3 * P[1:2]
    lo, hi = tighten_box([-1.0, -np.inf, 0.0], [1.0, 2.0, 0.1], small, 0.95)
    m = tightening_margin(small[0], None, 0.95)
    assert m[2] > 0.05  # the third row's margins cross
    assert lo[0, 0] == pytest.approx(-1.0 + m[0]) and hi[0, 1] == pytest.approx(2.0 - m[1])
    assert lo[0, 1] == -np.inf
    assert lo[0, 2] == hi[0, 2] == pytest.approx(0.05)  # crossed: the midpoint
    with pytest.raises(ValueError, match="level"):
        tightening_margin(S, rows, 1.0)
    with pytest.raises(ValueError, match="rows"):
        tightening_margin(S, np.ones((2, 4)))


LEVEL = 0.9


@pytest.fixture(scope="module")
def cautious_plan(exact_model):
    """The cautious RTI's converged plan against the q1 limit, its Jacobians and Σ_τ."""
    model = _ConstantCovariance(exact_model, [0.8, 0.5])
    dyn = ModelDynamics(model, PERIOD, integrator="rk4")
    ocp = OptimalControlProblem(dyn, HORIZON, PERIOD, **WEIGHTS, x_bounds=X_BOUNDS, u_bounds=U_BOUNDS)
    strategy = CautiousRealTimeIteration(ocp, LEVEL, initial_iterations=15)
    x0 = np.array([0.2, 0.1, 0.0, 0.0])
    sol = strategy.solve(x0, np.tile([0.8, -0.3, 0.0, 0.0], (HORIZON + 1, 1)))
    assert sol.success
    A, B, _ = dyn.linearize(sol.states[:-1], sol.inputs)
    return strategy, sol, A, B, dyn.torque_covariance(sol.states[:-1], sol.inputs)


def test_cautious_plan_meets_its_tightened_box(cautious_plan):
    """The plan keeps q1 below the limit minus Φ⁻¹(level) σ_k at every stage (the margins of its own
    converged linearisation), touches it, and is more cautious than the plain limit."""
    strategy, sol, A, B, S_tau = cautious_plan
    lo, hi = strategy.tightened_bounds(sol.states, sol.inputs, A, B)
    assert np.all(sol.states[1:, 0] <= hi[:, 0] + 1e-5), sol.states[1:, 0] - hi[:, 0]
    assert np.min(hi[:, 0] - sol.states[1:, 0]) < 1e-4  # the tightened limit is active
    assert np.all(hi[1:, 0] < Q_LIMIT - 0.01)  # a real margin


def test_tightened_constraints_hold_at_the_level_in_monte_carlo(cautious_plan):
    """Monte-Carlo rollouts of the linearised model about the plan, x_{k+1} = x̄_{k+1} + A_k δx_k +
    B_k w_k, w_k ~ N(0, Σ_τ,k), 10⁴ samples: at each stage q1 <= limit with empirical probability
    >= level - 3 binomial std; where the tightened row is active, also <= level + 3 std (the
    Gaussian margin is exact, not just safe)."""
    strategy, sol, A, B, S_tau = cautious_plan
    n_samples = 10_000
    rng = np.random.default_rng(1)
    chol = np.linalg.cholesky(S_tau)
    dx = np.zeros((n_samples, 4))
    _, hi = strategy.tightened_bounds(sol.states, sol.inputs, A, B)
    std = 3.0 * np.sqrt(LEVEL * (1.0 - LEVEL) / n_samples)
    active = 0
    for k in range(HORIZON):
        w = rng.standard_normal((n_samples, 2)) @ chol[k].T
        dx = dx @ A[k].T + w @ B[k].T
        q1 = sol.states[k + 1, 0] + dx[:, 0]
        frac = np.mean(q1 <= Q_LIMIT)
        assert frac >= LEVEL - std, (k, frac)
        if hi[k, 0] - sol.states[k + 1, 0] < 1e-4:
            active += 1
            assert frac <= LEVEL + std, (k, frac)
    assert active >= 2


def test_intersample_margin_keeps_the_continuous_motion_inside_the_box(cautious_plan):
    """intersample=True: the position rows tightened further by h² max(|a_{k-1}|, |a_k|) / 8 (the
    plan's accelerations); a motion that is parabolic between samples (constant acceleration per
    period, peaking mid-period) and meets the tightened box at the samples stays under the limit
    at every instant, while the box without the margin lets it over by h² |a| / 8."""
    strategy, sol, A, B, _ = cautious_plan
    ocp = strategy.ocp
    with_margin = CautiousRealTimeIteration(ocp, LEVEL, intersample=True)
    lo0, hi0 = strategy.tightened_bounds(sol.states, sol.inputs, A, B)
    lo1, hi1 = with_margin.tightened_bounds(sol.states, sol.inputs, A, B)
    a = np.diff(sol.states[:, 2:], axis=0) / PERIOD
    want = PERIOD ** 2 * np.maximum(np.abs(a), np.abs(np.vstack([a[1:], np.zeros((1, 2))]))) / 8
    np.testing.assert_allclose(hi0[:, 0] - hi1[:, 0], want[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(hi1[:, 1:], hi0[:, 1:])  # unbounded rows stay unbounded
    np.testing.assert_array_equal(lo1, lo0)
    # a parabola peaking at mid-period, q(s) = top - acc (s - h/2)² / 2, samples at s = 0 and h
    acc, h = 2.0, PERIOD
    s = np.linspace(0.0, h, 201)
    q = lambda top: top - 0.5 * acc * (s - 0.5 * h) ** 2
    endpoint_at_limit = q(Q_LIMIT + 0.5 * acc * (0.5 * h) ** 2)  # samples exactly at the limit
    assert endpoint_at_limit.max() - Q_LIMIT == pytest.approx(h * h * acc / 8, rel=1e-12)
    X = np.zeros((2, 4))
    X[:, 2] = [0.5 * acc * h, -0.5 * acc * h]  # v across the period: a = -acc
    margin = with_margin.intersample_margins(X)[0, 0]
    tightened = q(Q_LIMIT - margin + 0.5 * acc * (0.5 * h) ** 2)
    assert tightened[0] == pytest.approx(Q_LIMIT - margin) and tightened.max() <= Q_LIMIT + 1e-15


def test_cautious_strategy_rejects_a_model_without_covariance_or_box(exact_model):
    linear = (np.eye(4), PERIOD * np.vstack([np.zeros((2, 2)), np.eye(2)]))
    ocp = OptimalControlProblem(linear, HORIZON, PERIOD, **WEIGHTS, P=np.eye(4), x_bounds=X_BOUNDS)
    with pytest.raises(TypeError, match="torque_covariance"):
        CautiousRealTimeIteration(ocp)
    ocp = OptimalControlProblem(ModelDynamics(exact_model, PERIOD), HORIZON, PERIOD, **WEIGHTS)
    with pytest.raises(ValueError, match="x_bounds"):
        CautiousRealTimeIteration(ocp)
    with pytest.raises(ValueError, match="integrator"):
        ModelDynamics(exact_model, PERIOD, integrator="euler")


def test_cautious_mpc_falls_back_when_the_tightened_problem_is_infeasible(exact_model):
    """A limit the arm is already moving through with too little torque to stop: the QP is
    infeasible, the controller applies the safe input and says so on its status port."""
    from drake_pigp.systems import ModelPredictiveController, MpcStatus

    dyn = ModelDynamics(_ConstantCovariance(exact_model, [0.8, 0.5]), PERIOD)
    ocp = OptimalControlProblem(dyn, HORIZON, PERIOD, **WEIGHTS, x_bounds=X_BOUNDS, u_bounds=(-0.1, 0.1))
    mpc = ModelPredictiveController(ocp, CautiousRealTimeIteration(ocp, 0.95))
    ctx = mpc.CreateDefaultContext()
    mpc.get_state_input_port().FixValue(ctx, np.array([Q_LIMIT - 0.01, 0.0, 3.0, 0.0]))
    mpc.get_reference_input_port().FixValue(ctx, np.zeros((HORIZON + 1) * 4))
    state = mpc.EvalUniquePeriodicDiscreteUpdate(ctx)
    status = state.get_vector(1).value()
    assert status[MpcStatus.CODE] != 0.0
    assert status[MpcStatus.FALLBACK] == MpcStatus.SAFE_INPUT


REQUIRED = [f"{kind}_{m}_{arm}" for kind in ("violations", "tracking_rms", "solve_median_ms", "solve_p99_ms")
            for m in ("nominal", "lgp", "lgp_cautious", "exact") for arm in ("n2", "n7")]


def test_learned_mpc_diagram_plumbing_on_a_short_two_link_run():
    """The diagram's closed loops and report on 0.35 s of the two-link, the exact model standing in
    for the L-GP (no fit): every method runs on the true plant and gets its figures; each update's
    CPU time comes from the controller's status port, the cold solve ran at initialization (every
    periodic update, the first included, is one warm RTI iteration)."""
    from diagrams import learned_mpc as diagram
    from drake_pigp.plants import make_two_link_plant
    from drake_pigp.systems import MpcStatus

    exact = MultibodyModel(make_two_link_plant())
    model_set = {"nominal": MultibodyModel(make_two_link_plant(**diagram.N2_PRIOR)), "lgp": exact, "exact": exact}
    runs = {m: [diagram.closed_loop("n2", m, model_set, 0.35, seed=7)] for m in diagram.METHODS}
    figures = diagram.report({"n2": {"runs": runs, "fit_s": 0.0, "num_samples": 0}}, 0.35, (7,))
    for key in REQUIRED:
        if key.endswith("_n2"):
            assert figures[key] is not None, key
    assert all(figures[f"solve_median_ms_{m}_n2"] > 0 for m in diagram.METHODS)
    assert all(len(runs[m][0]["cpu_s"]) >= 3 and np.all(runs[m][0]["cpu_s"] > 0) for m in diagram.METHODS)
    assert all(runs[m][0]["initialization_s"] > 0 for m in diagram.METHODS)
    for m in diagram.METHODS:
        status = runs[m][0]["status"][1:]
        assert np.all(status[:, MpcStatus.CODE] == 0) and np.all(status[:, MpcStatus.QP_SOLVES] == 1), (m, status)


@pytest.mark.slow  # two L-GP fits and eight closed loops: about two minutes on the shared machine
def test_learned_mpc_quick_mode_writes_the_issue_figures(tmp_path):
    from diagrams import learned_mpc as diagram

    figures = diagram.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "learned_mpc.json").exists() and (tmp_path / "learned_mpc.png").exists()
    for key in REQUIRED:
        assert figures[key] is not None, key


@pytest.mark.parametrize("integrator", ["rk4", "taylor2"])
def test_linearize_with_torque_covariance_is_linearize_and_torque_covariance(exact_model, integrator):
    """The cautious RTI's one-pass linearisation (the forward dynamics evaluated once for the
    Jacobians and Σ_τ) gives exactly ModelDynamics.linearize and torque_covariance, and the
    tightened box from it is the one computed from scratch."""
    model = _ConstantCovariance(exact_model, [0.8, 0.5])
    dyn = ModelDynamics(model, PERIOD, integrator=integrator, substeps=2)
    rng = np.random.default_rng(4)
    X, U = rng.uniform(-1.0, 1.0, (HORIZON + 1, 4)), rng.uniform(-3.0, 3.0, (HORIZON, 2))
    A, B, X1, S = dyn.linearize_with_torque_covariance(X[:-1], U)
    for got, want in zip((A, B, X1, S), (*dyn.linearize(X[:-1], U), dyn.torque_covariance(X[:-1], U))):
        np.testing.assert_array_equal(got, want)
    assert np.all(S[:, 0, 0] > 0.8 ** 2)  # the state-dependent covariance, not zeros
    ocp = OptimalControlProblem(dyn, HORIZON, PERIOD, **WEIGHTS, x_bounds=X_BOUNDS, u_bounds=U_BOUNDS)
    strategy = CautiousRealTimeIteration(ocp, LEVEL, intersample=True)
    (A2, B2, _), S2 = strategy._linearize(X, U)
    for got, want in zip(strategy.tightened_bounds(X, U, A2, B2, S2), strategy.tightened_bounds(X, U)):
        np.testing.assert_array_equal(got, want)


def test_solve_at_initialization_makes_the_first_update_a_warm_step(exact_model):
    """solve_at_initialization=True: Simulator.Initialize solves the OCP cold and keeps the plan in
    the Context (two contexts: two plans); the first periodic update is then one RTI iteration from
    it, and its input is the cold controller's (which runs its initial_iterations in that update)
    to the RTI's convergence."""
    from pydrake.systems.analysis import Simulator

    from drake_pigp.systems import ModelPredictiveController, MpcStatus

    dyn = ModelDynamics(exact_model, PERIOD, integrator="taylor2")
    ocp = OptimalControlProblem(dyn, HORIZON, PERIOD, **WEIGHTS, x_bounds=X_BOUNDS, u_bounds=U_BOUNDS)
    reference = np.tile([0.8, -0.3, 0.0, 0.0], HORIZON + 1)

    def first_update(solve_at_initialization, x0):
        mpc = ModelPredictiveController(ocp, RealTimeIteration(ocp, initial_iterations=10),
                                        solve_at_initialization=solve_at_initialization)
        context = mpc.CreateDefaultContext()
        mpc.get_state_input_port().FixValue(context, x0)
        mpc.get_reference_input_port().FixValue(context, reference)
        simulator = Simulator(mpc, context)
        simulator.Initialize()
        plan = context.get_discrete_state(3).value().copy()  # the input plan, [steps, valid]
        status = context.get_discrete_state(1).value()
        assert status[MpcStatus.CODE] == MpcStatus.NOT_RUN  # no periodic update yet
        simulator.AdvanceTo(0.5 * PERIOD)
        return plan, context.get_discrete_state(0).value().copy(), context.get_discrete_state(1).value().copy()

    x0 = np.array([0.2, 0.1, 0.0, 0.0])
    plan, u_warm, status_warm = first_update(True, x0)
    assert plan[-2:].tolist() == [-1.0, 1.0]  # made for the first update, valid
    other_plan, _, _ = first_update(True, np.array([-0.4, 0.3, 0.5, 0.0]))
    assert np.abs(other_plan[:-2] - plan[:-2]).max() > 1e-2  # each context its own plan
    cold_plan, u_cold, status_cold = first_update(False, x0)
    assert cold_plan[-1] == 0.0  # no plan before the first update
    assert status_warm[MpcStatus.QP_SOLVES] == 1 and status_cold[MpcStatus.QP_SOLVES] == 10
    assert status_warm[MpcStatus.CODE] == status_cold[MpcStatus.CODE] == 0
    assert status_warm[MpcStatus.CPU_TIME] > 0
    np.testing.assert_allclose(u_warm, plan[:2], rtol=0, atol=1e-6 * np.abs(plan[:2]).max())
    np.testing.assert_allclose(u_warm, u_cold, rtol=0, atol=1e-6 * np.abs(u_cold).max())
