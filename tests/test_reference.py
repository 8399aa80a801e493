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


@settings(max_examples=15, deadline=None)
@given(a1=st.floats(0.3, 3.0), a2=st.floats(0.2, 2.0), w=st.floats(0.3, 2.0), phase=st.floats(-3.0, 3.0),
       t=st.floats(0.0, 10.0))
def test_unicycle_flatness_satisfies_the_model_under_autodiff(a1, a2, w, phase, t):
    # drift > 2 a2 w keeps ẏ₂ = 2 a2 w cos(2wt) + drift > 0: no singular point on the path.
    drift = 2.0 * a2 * w + 0.2
    fl = unicycle_flatness()
    D = _derivatives(_lissajous(a1, a2, w, phase, drift), 2)
    x_r = lambda s: fl.state(D(s))
    u_r = lambda s: fl.input(D(s))
    x = x_r(t)
    # d/dt Φ(y_r, ẏ_r) along the path (autodiff) equals f(Φ, Ψ): x_r, u_r solve the ODE ...
    np.testing.assert_allclose(jax.jacfwd(x_r)(t), unicycle_dynamics(x, u_r(t)), atol=1e-10 * (1 + a1 + a2))
    # ... and the output of Φ is the flat output itself.
    np.testing.assert_allclose(unicycle_output(x), D(t)[0], atol=1e-14)
    assert u_r(t)[0] > 0.0  # forward speed ‖ẏ‖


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


@settings(max_examples=10, deadline=None)
@given(order=st.integers(1, 4), ny=st.integers(1, 3), seed=st.integers(0, 1000))
def test_integrator_chain_flatness_satisfies_the_chain(order, ny, seed):
    fl = integrator_chain_flatness(ny, order)
    assert (fl.num_states, fl.num_inputs) == (order * ny, ny)
    coeffs = np.random.default_rng(seed).standard_normal((4, ny))

    def y(t):  # a random smooth path: sums of sines per output
        return jnp.sum(jnp.sin(jnp.arange(1, 5)[:, None] * t + jnp.asarray(coeffs)), axis=0)

    D = _derivatives(y, order)
    t = 0.7
    x_r = lambda s: fl.state(D(s))
    # chain: ẋ = (ẏ, ÿ, …, y^(β)) = shift(x) + B u
    xdot = jax.jacfwd(x_r)(t)
    x, u = x_r(t), fl.input(D(t))
    expected = jnp.concatenate([x[ny:], u])
    np.testing.assert_allclose(xdot, expected, atol=1e-12)
    np.testing.assert_allclose(x[:ny], y(t), atol=1e-14)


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
