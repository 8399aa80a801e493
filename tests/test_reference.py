"""Flatness maps, constrained hyperparameter learning and the GP reference generator (issue 5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drake_pigp.models.reference import (
    Box,
    FlatnessMap,
    integrator_chain_flatness,
    unicycle_flatness,
)
from drake_pigp.models.unicycle import unicycle_dynamics, unicycle_output


# --------------------------------------------------------------------------------------------
# Flatness maps against the models
# --------------------------------------------------------------------------------------------
def _lissajous(a1, a2, w, phase, drift):
    """A smooth planar path whose speed never vanishes (the drift keeps ẏ₂ away from zero
    wherever ẏ₁ = 0 would be) -- the flatness singularity ẏ = 0 is excluded by construction."""

    def y(t):
        return jnp.array([a1 * jnp.sin(w * t + phase), a2 * jnp.sin(2.0 * w * t) + drift * t])

    return y


def _derivatives(path, order):
    fns = [path]
    for _ in range(order):
        fns.append(jax.jacfwd(fns[-1]))
    return lambda t: jnp.stack([f(t) for f in fns])


@jax.jit
def _unicycle_flatness_residuals(params, t):
    """(d/dt Φ − f(Φ, Ψ), h(Φ) − y, u₁) along a Lissajous path with parameters (a1, a2, w, phase)."""
    a1, a2, w, phase = params
    drift = 2.0 * a2 * w + 0.2   # ẏ₂ = 2 a2 w cos(2wt) + drift > 0: no singular point on the path
    fl = unicycle_flatness()
    D = _derivatives(_lissajous(a1, a2, w, phase, drift), 2)
    x_r = lambda s: fl.state(D(s))
    u = fl.input(D(t))
    x = x_r(t)
    return jax.jacfwd(x_r)(t) - unicycle_dynamics(x, u), unicycle_output(x) - D(t)[0], u[0]


@settings(max_examples=15, deadline=None)
@given(a1=st.floats(0.3, 3.0), a2=st.floats(0.2, 2.0), w=st.floats(0.3, 2.0), phase=st.floats(-3.0, 3.0),
       t=st.floats(0.0, 10.0))
def test_unicycle_flatness_satisfies_the_model_under_autodiff(a1, a2, w, phase, t):
    ode, out, speed = _unicycle_flatness_residuals(jnp.array([a1, a2, w, phase]), t)
    # d/dt Φ(y_r, ẏ_r) along the path (autodiff) equals f(Φ, Ψ): x_r, u_r solve the ODE
    # (round-off of terms of size ~ a w² ≤ 12 -> 1e-10 relative) ...
    np.testing.assert_allclose(ode, 0.0, atol=1e-10 * (1 + a1 + a2))
    # ... and the output of Φ is the flat output itself.
    np.testing.assert_allclose(out, 0.0, atol=1e-14)
    assert speed > 0.0  # forward speed ‖ẏ‖


def test_unicycle_flatness_simulation_reproduces_the_output():
    """Integrating the model from x_r(0) with u_r(t) reproduces y_r(t) (RK4 with the input
    evaluated at the stage times, h = 1e-3 over 8 s: global error O(h⁴) ~ 1e-10 -> tol 1e-7)."""
    fl = unicycle_flatness()
    D = jax.jit(_derivatives(_lissajous(1.5, 0.6, 0.8, 0.3, 1.2), 2))
    u_r = jax.jit(lambda s: fl.input(D(s)))
    f = jax.jit(unicycle_dynamics)
    h, steps = 1e-3, 8000

    def step(x, k):
        t = k * h
        u0, um, u1 = u_r(t), u_r(t + 0.5 * h), u_r(t + h)
        k1 = f(x, u0)
        k2 = f(x + 0.5 * h * k1, um)
        k3 = f(x + 0.5 * h * k2, um)
        k4 = f(x + h * k3, u1)
        return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), x

    x0 = fl.state(D(0.0))
    xT, xs = jax.lax.scan(step, x0, jnp.arange(steps))
    ts = np.arange(steps) * h
    ys = jax.vmap(lambda s: D(s)[0])(ts)
    assert float(jnp.max(jnp.abs(xs[:, :2] - ys))) < 1e-7
    assert float(jnp.max(jnp.abs(xT[:2] - D(steps * h)[0]))) < 1e-7


def test_unicycle_heading_follows_the_sin_convention():
    # Moving along +x₂ is heading 0; along +x₁ is heading +π/2 (ẋ₁ = u₁ sin x₃).
    fl = unicycle_flatness()
    D = jnp.array([[0.0, 0.0], [0.0, 2.0], [0.0, 0.0]])
    np.testing.assert_allclose(fl.state(D), [0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(fl.input(D), [2.0, 0.0], atol=1e-15)
    D = jnp.array([[1.0, 2.0], [3.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(fl.state(D), [1.0, 2.0, np.pi / 2], atol=1e-15)


@pytest.mark.parametrize("order, ny", [(1, 1), (2, 2), (3, 1), (4, 3)])
@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 1000), t=st.floats(-5.0, 5.0))
def test_integrator_chain_flatness_satisfies_the_chain(order, ny, seed, t):
    fl = integrator_chain_flatness(ny, order)
    assert (fl.num_states, fl.num_inputs) == (order * ny, ny)
    coeffs = np.random.default_rng(seed).standard_normal((4, ny))
    ode, out = _chain_residuals(order, ny)(jnp.asarray(coeffs), t)
    # chain: ẋ = (ẏ, ÿ, …, y^(β)) = shift(x) + B u, and x starts with y
    np.testing.assert_allclose(ode, 0.0, atol=1e-12)
    np.testing.assert_allclose(out, 0.0, atol=1e-14)


_CHAIN_CACHE = {}


def _chain_residuals(order, ny):
    if (order, ny) not in _CHAIN_CACHE:
        fl = integrator_chain_flatness(ny, order)

        def residuals(coeffs, t):
            def y(s):  # a random smooth path: sums of sines per output
                return jnp.sum(jnp.sin(jnp.arange(1, 5)[:, None] * s + coeffs), axis=0)

            D = _derivatives(y, order)
            x_r = lambda s: fl.state(D(s))
            x, u = x_r(t), fl.input(D(t))
            return jax.jacfwd(x_r)(t) - jnp.concatenate([x[ny:], u]), x[:ny] - y(t)

        _CHAIN_CACHE[order, ny] = jax.jit(residuals)
    return _CHAIN_CACHE[order, ny]


def test_flatness_maps_batch_and_reject_bad_shapes():
    fl = unicycle_flatness()
    D = jnp.stack([jnp.array([[0.0, 0.0], [1.0, 1.0], [0.0, 0.1]])] * 5)
    assert fl.state(D).shape == (5, 3) and fl.input(D).shape == (5, 2)
    with pytest.raises(ValueError, match="derivative orders"):
        fl.input(jnp.zeros((2, 2)))          # Ψ needs β + 1 = 3 orders
    with pytest.raises(ValueError, match=r"\(K, 2\)"):
        fl.state(jnp.zeros((3, 3)))          # wrong number of outputs
    with pytest.raises(ValueError, match="order"):
        integrator_chain_flatness(2, 0)
    with pytest.raises(ValueError, match="num_states"):
        FlatnessMap(order=1, num_outputs=1, num_states=0, num_inputs=1, state_map=None, input_map=None)


def test_box_validation_and_tightening():
    box = Box.make(([0.0, -np.inf], [1.0, 2.0]), 2, "u_bounds")
    t = box.tightened(0.1)
    np.testing.assert_allclose(t.lower, [0.1, -np.inf])
    np.testing.assert_allclose(t.upper, [0.9, 2.0])  # one-sided bounds are not tightened
    assert box.violation(np.array([[1.5, 0.0], [0.5, 2.25]])) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="lower <= upper"):
        Box.make(([1.0], [0.0]), 1, "x_bounds")
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        Box.make(([0.0, 0.0], [1.0, 1.0]), 3, "x_bounds")
    with pytest.raises(TypeError, match="y_bounds"):
        Box.make(3.0, 1, "y_bounds")


# --------------------------------------------------------------------------------------------
# Constrained hyperparameter learning
# --------------------------------------------------------------------------------------------
PERIOD, RADIUS, CORNER = 12.0, 2.0, 0.09
V_MAX, W_MAX, V_MIN = 1.25, 0.9, 0.05


def _target(t):
    """Rounded square z = R (e^{iωt} + c e^{−3iωt}): peak turn rate ω (1+9c)/(1−3c) ≈ 1.30 rad/s
    and peak speed R ω (1+3c) ≈ 1.33 m/s, both above the ego's bounds (0.9 rad/s, 1.25 m/s)."""
    w = 2 * np.pi / PERIOD
    z = RADIUS * (np.exp(1j * w * t) + CORNER * np.exp(-3j * w * t))
    return np.stack([z.real, z.imag], axis=-1)


@pytest.fixture(scope="module")
def learning():
    from drake_pigp.gp import GaussianProcess, Periodic
    from drake_pigp.models.reference import ReferenceLearningProblem
    from drake_pigp.systems.reference import learn_constrained_hyperparameters

    rng = np.random.default_rng(0)
    t = np.arange(0.0, 18.0, 0.3)                      # 1.5 periods, 60 samples
    Y = _target(t) + 0.05 * rng.standard_normal((t.size, 2))
    gps = [GaussianProcess(Periodic(period=11.0, lengthscale=1.0, variance=float(np.var(Y[:, j]))),
                           mean=0.0, noise=0.1) for j in range(2)]
    t_bar = 1.2 * PERIOD
    grid = 18.0 + np.linspace(0.0, t_bar, 121)
    problem = ReferenceLearningProblem(
        gps, t, Y, unicycle_flatness(), grid, y_bounds=([-2.6, -2.6], [2.6, 2.6]),
        x_bounds=([-2.6, -2.6, -np.inf], [2.6, 2.6, np.inf]), u_bounds=([V_MIN, -W_MAX], [V_MAX, W_MAX]),
        coverage=t_bar, margin=0.01)
    period, _ = problem.scan_period(np.linspace(6.0, 16.0, 41))
    problem = problem.with_theta0(np.concatenate([[np.log(period)], problem.theta0[1:]]))
    theta_ml, _ = problem.fit_unconstrained(restarts=2)
    fit = learn_constrained_hyperparameters(problem, theta0=theta_ml)
    return problem, theta_ml, fit, t, Y


def test_plain_ml_reference_violates_the_input_bounds(learning):
    problem, theta_ml, _, _, _ = learning
    # The ML fit reproduces the target, so Ψ exceeds 𝒰 (turn rate ~1.3 > 0.9 rad/s): the
    # constraints below are active, not decoration.
    assert problem.violations(theta_ml)["u"] > 0.2
    assert abs(float(problem.periods(theta_ml)[0]) - PERIOD) < 0.05


def test_constrained_optimum_is_feasible_on_a_dense_grid(learning):
    problem, theta_ml, fit, _, _ = learning
    assert fit.success, fit.status
    # Dense grid: 10x the optimisation grid over one whole period past the grid (periodicity
    # carries it to all times). Bounds were tightened by margin = 1 % of their width during the
    # solve, so between grid points the original bounds hold exactly (violation 0, no tolerance).
    dense = problem.grid[0] + np.linspace(0.0, 1.2 * PERIOD, 10 * problem.grid.size)
    v = problem.violations(fit.theta, dense)
    assert v["max"] == 0.0, v
    assert fit.dense_violations["max"] == 0.0 and fit.violations["max"] == 0.0
    later = dense + 3 * float(problem.periods(fit.theta)[0])     # three periods later: same mean
    assert problem.violations(fit.theta, later)["max"] == 0.0
    # coverage constraint T_p <= t̄ and the likelihood price of trackability
    assert float(problem.periods(fit.theta)[0]) <= problem.coverage
    assert fit.cost > problem.cost_and_gradient(theta_ml)[0]
    # the solver's constraint rows agree with the problem's own evaluation
    g, J = problem.constraints_and_jacobian(fit.theta)
    assert np.all(g >= problem.constraint_lower - 1e-6) and np.all(g <= problem.constraint_upper + 1e-6)
    assert J.shape == (g.size, problem.num_parameters)


def test_constraint_jacobian_matches_central_differences(learning):
    problem, theta_ml, _, _, _ = learning
    _, J = problem.constraints_and_jacobian(theta_ml)
    h = 1e-6
    for i in (0, 1, 4):  # period, a lengthscale, a noise
        e = np.zeros(problem.num_parameters)
        e[i] = h
        fd = (problem.constraints_and_jacobian(theta_ml + e)[0] - problem.constraints_and_jacobian(theta_ml - e)[0]) / (2 * h)
        # O(h²) truncation + O(eps/h) round-off on values of order 1: 1e-5 relative
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_periodic_reference_extrapolates_over_several_periods(learning):
    problem, theta_ml, _, t, _ = learning
    T = float(problem.periods(theta_ml)[0])
    err = []
    for n in range(4):   # the period after the data, and three more
        ts = t[-1] + n * PERIOD + np.linspace(0.0, PERIOD, 200)
        y, _, _ = problem.trajectories(theta_ml, ts)
        err.append(np.sqrt(np.mean(np.sum((np.asarray(y) - _target(ts)) ** 2, axis=1))))
    # ~ noise level / sqrt(samples per phase) in the first period; a period error δT shifts the
    # phase by n δT ω per period, so allow 50 % growth after three periods.
    assert err[0] < 0.05, err
    assert err[3] < 1.5 * err[0] + 0.01, (err, T)


# --------------------------------------------------------------------------------------------
# GPReferenceGenerator
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def generator(learning):
    from drake_pigp.systems.reference import GPReferenceGenerator

    problem, _, fit, t, Y = learning
    gen = GPReferenceGenerator(fit.gps, t, Y, horizon=10, period=0.2, flatness=unicycle_flatness(),
                               angle_states=(2,))
    return gen, fit.gps, t, Y


def _port(system, context, name):
    return system.GetOutputPort(name).Eval(context)


def test_generator_derivatives_equal_autodiff_of_the_posterior_mean(generator):
    gen, gps, t, Y = generator
    ctx = gen.CreateDefaultContext()
    t0 = 23.7
    ctx.SetTime(t0)
    N, ny = 10, 2
    D = _port(gen, ctx, "reference_derivatives").reshape(3, N + 1, ny)
    ts = t0 + 0.2 * np.arange(N + 1)
    for j, gp in enumerate(gps):
        post = gp.condition(t, Y[:, j])
        m = lambda s: post.mean(jnp.reshape(s, (1,)))[0]
        for k, f in enumerate((m, jax.grad(m), jax.grad(jax.grad(m)))):
            expected = np.asarray(jax.vmap(f)(jnp.asarray(ts)))
            np.testing.assert_allclose(D[k, :, j], expected, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(_port(gen, ctx, "reference"), D[0].reshape(-1))
    fl = unicycle_flatness()
    Dm = np.moveaxis(D, 0, 1)
    xs = np.array(fl.state(Dm))
    xs[:, 2] = np.unwrap(xs[:, 2])
    np.testing.assert_allclose(_port(gen, ctx, "state_reference").reshape(N + 1, 3), xs, atol=1e-12)
    np.testing.assert_allclose(_port(gen, ctx, "input_reference").reshape(N, 2), np.asarray(fl.input(Dm))[:N],
                               atol=1e-12)
    # the heading is continuous along the horizon (unwrapped)
    assert np.all(np.abs(np.diff(xs[:, 2])) < np.pi / 2)


def test_safe_data_update_keeps_hyperparameters_and_changes_the_mean(generator):
    gen, gps, t, Y = generator
    ctx = gen.CreateDefaultContext()
    ctx.SetTime(20.0)
    before = _port(gen, ctx, "reference").copy()
    hyper_before = [np.asarray(gp.to_vector()).copy() for gp in gps]
    y_new = _target(18.1) + np.array([0.3, -0.2])
    assert gen.add_data(ctx, 18.1, y_new)
    after = _port(gen, ctx, "reference")
    assert np.max(np.abs(after - before)) > 1e-3               # the mean moved
    X, Yw = gen.window_data(ctx)
    assert X.shape == t.shape and X[-1] == 18.1 and np.all(X[:-1] == t[1:])   # fixed-size window
    np.testing.assert_array_equal(Yw[-1], y_new)
    for gp, h in zip(gen.gps, hyper_before):
        np.testing.assert_array_equal(np.asarray(gp.to_vector()), h)       # hyperparameters fixed
    # equals a fresh posterior with the SAME hyperparameters on the new window
    ts = 20.0 + 0.2 * np.arange(11)
    for j, gp in enumerate(gps):
        fresh = np.asarray(gp.condition(X, Yw[:, j]).mean(ts))
        np.testing.assert_allclose(after.reshape(11, 2)[:, j], fresh, atol=1e-10)
    np.testing.assert_array_equal(_port(gen, ctx, "data_status"), [1.0, 0.0])


def test_online_updates_through_the_measurement_port_and_the_safety_check(learning):
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from drake_pigp.systems.reference import GPReferenceGenerator

    problem, _, fit, t, Y = learning
    bounds = (problem.y_box, problem.x_box, problem.u_box)
    builder = DiagramBuilder()
    gen = builder.AddSystem(GPReferenceGenerator(
        fit.gps, t, Y, horizon=5, period=0.2, flatness=unicycle_flatness(), update_period=0.5,
        update_offset=18.0, safe_bounds=bounds, safe_grid=np.linspace(0.0, PERIOD, 60)))
    # a measurement far outside 𝒴 (10 m away): every update would pull the reference out of the box
    src = builder.AddSystem(ConstantVectorSource(np.array([10.0, 10.0])))
    builder.Connect(src.get_output_port(), gen.GetInputPort("measurement"))
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.get_mutable_context().SetTime(17.9)
    sim.AdvanceTo(19.2)  # updates at 18.0, 18.5, 19.0
    ctx = gen.GetMyContextFromRoot(sim.get_context())
    np.testing.assert_array_equal(_port(gen, ctx, "data_status"), [0.0, 3.0])
    np.testing.assert_array_equal(gen.window_data(ctx)[0], t)      # window unchanged
    # a plausible measurement is accepted through the same port
    gen2 = GPReferenceGenerator(fit.gps, t, Y, horizon=5, period=0.2, flatness=unicycle_flatness(),
                                update_period=0.5, update_offset=18.0, safe_bounds=bounds,
                                safe_grid=np.linspace(0.0, PERIOD, 60))
    ctx2 = gen2.CreateDefaultContext()
    ctx2.SetTime(18.0)
    gen2.GetInputPort("measurement").FixValue(ctx2, _target(18.0))
    state = gen2.EvalUniquePeriodicDiscreteUpdate(ctx2)
    ctx2.SetDiscreteState(state)
    np.testing.assert_array_equal(_port(gen2, ctx2, "data_status"), [1.0, 0.0])
    assert gen2.window_data(ctx2)[0][-1] == 18.0


@pytest.mark.parametrize("std_output", [False, True])  # the update's short path and its full one
def test_tabulated_reference_equals_the_direct_evaluation(learning, std_output):
    """With ``read_offset`` the ports at the read times slice the table of the last update; the
    values equal a generator that evaluates every read (the same window, the same updates) to
    time rounding (the table's times are ``t_0 + m·period``: ~1e-14 s, slopes O(10)), at reads
    inside the table, after an accepted and a rejected update (event and ``add_data``), and a
    read at any other time evaluates directly."""
    from drake_pigp.systems.reference import GPReferenceGenerator

    problem, _, fit, t, Y = learning
    kw = dict(horizon=5, period=0.2, flatness=unicycle_flatness(), angle_states=(2,), update_period=0.5,
              update_offset=18.0, safe_bounds=(problem.y_box, problem.x_box, problem.u_box),
              safe_grid=np.linspace(0.0, PERIOD, 60), std_output=std_output)
    direct = GPReferenceGenerator(fit.gps, t, Y, **kw)
    table = GPReferenceGenerator(fit.gps, t, Y, read_offset=0.05, **kw)
    cd, ct = direct.CreateDefaultContext(), table.CreateDefaultContext()
    names = ("reference", "reference_derivatives", "state_reference", "input_reference")

    def agree(time, tabulated):
        cd.SetTime(time)
        ct.SetTime(time)
        assert (table._tabulated(ct) is not None) == tabulated, time
        for name in names:
            np.testing.assert_allclose(_port(table, ct, name), _port(direct, cd, name), rtol=1e-10,
                                       atol=1e-10, err_msg=f"{name} at t = {time}")

    # the initial table (t_u = 17.5): reads at 17.65, 17.85, 18.05 (0.05 + k 0.2 after t_u)
    for time in (17.65, 17.85, 18.05):
        agree(time, True)
    agree(17.7, False)       # not a read time
    agree(18.25, False)      # after the table's last read
    agree(17.45, False)      # before its first
    # an accepted update through add_data at 18.0: the table moves on with the new window
    assert direct.add_data(cd, 18.0, _target(18.0)) and table.add_data(ct, 18.0, _target(18.0))
    for time in (18.05, 18.25, 18.45):
        agree(time, True)
    # a rejected update through the event (a measurement 10 m away): the old window, a new table
    for gen, ctx in ((direct, cd), (table, ct)):
        ctx.SetTime(18.5)
        gen.GetInputPort("measurement").FixValue(ctx, np.array([10.0, 10.0]))
        ctx.SetDiscreteState(gen.EvalUniquePeriodicDiscreteUpdate(ctx))
    np.testing.assert_array_equal(_port(table, ct, "data_status"), [1.0, 1.0])
    wall, cpu = _port(table, ct, "update_time")            # the event's own time, on its port
    assert 0.0 < wall < 60.0 and 0.0 <= cpu < 60.0
    for time in (18.65, 18.85, 19.05):
        agree(time, True)
    agree(18.45, False)
    with pytest.raises(ValueError, match="read_offset: needs update_period"):
        GPReferenceGenerator(fit.gps, t, Y, horizon=5, period=0.2, read_offset=0.0)
    with pytest.raises(ValueError, match="read_offset: expected a finite"):
        GPReferenceGenerator(fit.gps, t, Y, horizon=5, period=0.2, update_period=0.5, read_offset=np.nan)


def test_force_after_accepts_untrackable_data_after_a_run_of_rejections(learning):
    """``force_after=2``: measurements 10 m away fail the trackability check; the third of a run
    is accepted (the streak restarts), unless the error check rejects it too."""
    from drake_pigp.systems.reference import GPReferenceGenerator

    problem, _, fit, t, Y = learning
    kw = dict(horizon=5, period=0.2, flatness=unicycle_flatness(), update_period=0.5, update_offset=18.0,
              safe_bounds=(problem.y_box, problem.x_box, problem.u_box),
              safe_grid=np.linspace(0.0, PERIOD, 60), force_after=2)
    far = np.array([10.0, 10.0])
    gen = GPReferenceGenerator(fit.gps, t, Y, **kw)
    ctx = gen.CreateDefaultContext()
    accepted = [gen.add_data(ctx, time, far) for time in (18.0, 18.5, 19.0, 19.5)]
    assert accepted == [False, False, True, False]
    np.testing.assert_array_equal(_port(gen, ctx, "data_status"), [1.0, 3.0])
    np.testing.assert_array_equal(_port(gen, ctx, "forced_updates"), [1.0, 1.0])
    assert gen.window_data(ctx)[0][-1] == 19.0 and np.all(gen.window_data(ctx)[1][-1] == far)
    # the error check still applies to a forced update: an outlier spoils its neighbours' fit
    # (by orders of magnitude: a slack of 100 % lets the clean sample below through)
    checked = GPReferenceGenerator(fit.gps, t, Y, error_check=3, error_tolerance=1.0, **kw)
    ctx = checked.CreateDefaultContext()
    assert not any(checked.add_data(ctx, time, far) for time in (18.0, 18.5, 19.0, 19.5))
    np.testing.assert_array_equal(_port(checked, ctx, "forced_updates"), [0.0, 4.0])
    # a trackable sample ends the streak
    assert checked.add_data(ctx, 18.0, _target(18.0))
    np.testing.assert_array_equal(_port(checked, ctx, "forced_updates"), [0.0, 0.0])
    with pytest.raises(ValueError, match="force_after: expected a positive integer"):
        GPReferenceGenerator(fit.gps, t, Y, **{**kw, "force_after": 0})
    with pytest.raises(ValueError, match="force_after: needs safe_bounds"):
        GPReferenceGenerator(fit.gps, t, Y, horizon=5, period=0.2, force_after=2)


@pytest.mark.parametrize("lead, mismatches", [(None, 0), (0.0, 204)])
def test_sample_hold_gives_each_periodic_update_its_own_sample(lead, mismatches):
    """``sample_hold`` read by a periodic update at the sample rate (Drake's event times
    ``offset + k period``): every update reads the sample of its own time, over the breathing
    run's 12.5 Hz record (from -8 s, 130 s of updates). Held from the stamps exactly
    (``lead=0``), 204 of the updates read the previous sample (what the breathing run had)."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder, LeafSystem
    from pydrake.systems.primitives import TrajectorySource

    from drake_pigp.systems import sample_hold

    rate = 12.5
    t = -8.0 + np.arange(int(round(139.0 * rate))) / rate   # as BreathingPatient.record stamps them
    t = t[t > 1e-12]

    class Reader(LeafSystem):  # counts the updates that read another sample than their own
        def __init__(self):
            super().__init__()
            self.port = self.DeclareVectorInputPort("y", 1)
            self.DeclareDiscreteState(np.zeros(2))  # [reads, mismatches]
            self.DeclarePeriodicDiscreteUpdateEvent(1.0 / rate, 1.0 / rate, self.update)

        def update(self, context, state):
            reads, bad = context.get_discrete_state().get_value()
            k = int(round(context.get_time() * rate)) - 1
            state.get_mutable_vector().SetFromVector([reads + 1, bad + (self.port.Eval(context)[0] != k)])

    index = np.arange(t.size, dtype=float)[:, None]
    hold = sample_hold(t, index) if lead is None else sample_hold(t, index, lead=lead)
    builder = DiagramBuilder()
    source = builder.AddSystem(TrajectorySource(hold))
    reader = builder.AddSystem(Reader())
    builder.Connect(source.get_output_port(), reader.get_input_port())
    sim = Simulator(builder.Build())
    sim.AdvanceTo(130.0)
    reads, bad = reader.GetMyContextFromRoot(sim.get_context()).get_discrete_state().get_value()
    assert reads >= 1624 and bad == mismatches
    with pytest.raises(ValueError, match=r"times, values: expected shapes \(m,\) and \(m, n\)"):
        sample_hold(t, index[:-1])


def test_bad_inputs_raise_clear_errors(learning):
    from drake_pigp.models.reference import ReferenceLearningProblem
    from drake_pigp.systems.reference import GPReferenceGenerator, learn_constrained_hyperparameters

    problem, _, fit, t, Y = learning
    fl = unicycle_flatness()
    with pytest.raises(ValueError, match=r"outputs: expected shape \(60, 2\)"):
        GPReferenceGenerator(fit.gps, t, Y[:, :1], horizon=5, period=0.1)
    with pytest.raises(ValueError, match="horizon"):
        GPReferenceGenerator(fit.gps, t, Y, horizon=0, period=0.1)
    with pytest.raises(ValueError, match="period"):
        GPReferenceGenerator(fit.gps, t, Y, horizon=5, period=-0.1)
    with pytest.raises(ValueError, match="window"):
        GPReferenceGenerator(fit.gps, t, Y, horizon=5, period=0.1, window=100)
    with pytest.raises(ValueError, match="order"):
        GPReferenceGenerator(fit.gps, t, Y, horizon=5, period=0.1, flatness=fl, order=1)
    with pytest.raises(ValueError, match="finite"):
        GPReferenceGenerator(fit.gps, t, np.where(np.arange(60)[:, None] == 3, np.nan, Y), horizon=5, period=0.1)
    with pytest.raises(TypeError, match="gps"):
        GPReferenceGenerator([1.0, 2.0], t, Y, horizon=5, period=0.1)
    gen = GPReferenceGenerator(fit.gps, t, Y, horizon=2, period=0.1)
    with pytest.raises(ValueError, match="y: expected 2 finite outputs"):
        gen.add_data(gen.CreateDefaultContext(), 18.0, [1.0, np.inf])
    with pytest.raises(ValueError, match="one GaussianProcess per output"):
        ReferenceLearningProblem(fit.gps[:1], t, Y, fl, problem.grid)
    with pytest.raises(ValueError, match=r"u_bounds: expected lower and upper of shape \(2,\)"):
        ReferenceLearningProblem(fit.gps, t, Y, fl, problem.grid, u_bounds=([0.0], [1.0]))
    with pytest.raises(ValueError, match="theta0"):
        learn_constrained_hyperparameters(problem, theta0=np.zeros(3))
    with pytest.raises(ValueError, match="solver"):
        learn_constrained_hyperparameters(problem, solver="osqp")
    with pytest.raises(TypeError, match="problem"):
        learn_constrained_hyperparameters("not a problem")

