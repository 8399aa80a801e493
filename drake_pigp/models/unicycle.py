"""The kinematic unicycle of the seed's "Physics-Informed MPC for Mobile Robots" slide (JAX, no Drake).

Model, in the seed's convention (heading ``x₃`` measured from the ``x₂`` axis, hence ``sin`` for ``x₁``)::

    ẋ₁ = u₁ sin x₃
    ẋ₂ = u₁ cos x₃
    ẋ₃ = u₂
    y  = (x₁, x₂)

``x = (x₁, x₂, x₃)`` is the planar position [m] and heading [rad], ``u = (u₁, u₂)`` the forward
speed [m/s] and turn rate [rad/s]. The flat output is ``y``; its flatness maps ``Φ``, ``Ψ`` live in
:func:`drake_pigp.models.reference.unicycle_flatness`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

__all__ = ["NUM_STATES", "NUM_INPUTS", "NUM_OUTPUTS", "unicycle_dynamics", "unicycle_output", "rk4_step"]

NUM_STATES = 3
NUM_INPUTS = 2
NUM_OUTPUTS = 2


def unicycle_dynamics(x, u):
    """``ẋ = f(x, u)`` of the unicycle; ``x`` (3,), ``u`` (2,) -> (3,). JAX-traceable."""
    x = jnp.asarray(x)
    u = jnp.asarray(u)
    return jnp.stack([u[0] * jnp.sin(x[2]), u[0] * jnp.cos(x[2]), u[1]])


def unicycle_output(x):
    """``y = h(x) = (x₁, x₂)``, the planar position."""
    return jnp.asarray(x)[:2]


def rk4_step(f, x, u, dt):
    """One classical Runge-Kutta step of ``ẋ = f(x, u)`` with ``u`` held over ``dt``."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
