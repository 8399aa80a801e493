"""Prior mean functions (seed 000, slide "Gaussian Process Priors").

``m(ξ)`` "specifies an overall trend but not the particular shape of the functions". Besides
the slide's constant, affine and quadratic means, :class:`CallableMean` wraps any function,
in particular a physics-based nominal model ``m(ξ) = φ̄(ξ)`` (slide "Physics-Informed Gaussian
Processes"), so that the GP learns only the residual ``γ - φ̄(ξ)``.

A mean is called on ONE point (``mean(x)``, x of shape (d,) or a scalar) and evaluated on
many with :meth:`Mean.batch` (``(n, d)`` or ``(n,)`` -> ``(n,)``). The coefficients of the
constant, affine and quadratic means are real hyperparameters (identity transform in
``to_vector``) and are trained with the kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from drake_pigp.gp.base import REAL, Module, as_inputs, check_real

jax.config.update("jax_enable_x64", True)

__all__ = ["Mean", "ZeroMean", "ConstantMean", "AffineMean", "QuadraticMean", "CallableMean", "as_mean"]


class Mean(Module):
    """Base class of prior means; subclasses implement :meth:`evaluate` for one (d,) point."""

    def evaluate(self, x):
        raise NotImplementedError

    def __call__(self, x):
        """``m(x)`` for one point of shape (d,) (or a scalar when d = 1)."""
        x = jnp.asarray(x, dtype=jnp.float64)
        if x.ndim == 0:
            x = x[None]
        if x.ndim != 1:
            raise ValueError(f"x: expected one point of shape (d,) or a scalar, found shape {tuple(x.shape)}")
        return self.evaluate(x)

    def batch(self, X):
        """``m(X[i])`` for every row; X (n, d) or (n,); returns (n,)."""
        X = as_inputs(X, "X")
        return self._batch(X)

    def _batch(self, X):
        return jax.vmap(self.evaluate)(X)

    def derivative(self, T, order: int):
        """``d^order m / dt^order`` at 1-D inputs ``T`` ((n,) or (n, 1)) by JAX autodiff; (n,)."""
        T = as_inputs(T, "T")
        if T.shape[1] != 1:
            raise ValueError(f"T: derivatives need 1-D inputs, found shape {tuple(T.shape)}")

        def f(t):
            return self.evaluate(jnp.reshape(t, (1,)))

        for _ in range(order):
            f = jax.grad(f)
        return jax.vmap(f)(T[:, 0])


class ZeroMean(Mean):
    """``m(ξ) = 0``."""

    def evaluate(self, x):
        return jnp.zeros((), dtype=jnp.float64)

    def _batch(self, X):
        return jnp.zeros((X.shape[0],), dtype=jnp.float64)


class ConstantMean(Mean):
    """``m(ξ) = c``, ``c ∈ R`` (trainable)."""

    _hyper = ("constant",)
    _transforms = {"constant": REAL}

    def __init__(self, constant=0.0):
        c = check_real(constant, "constant", "ConstantMean")
        if c.ndim != 0:
            raise ValueError(f"ConstantMean: constant must be a scalar, found shape {tuple(c.shape)}")
        self._set(constant=c)

    def evaluate(self, x):
        return self.constant

    def _batch(self, X):
        return jnp.full((X.shape[0],), self.constant)


class AffineMean(Mean):
    """``m(ξ) = aᵀξ + b``, slope ``a`` scalar (d = 1, or shared) or (d,), intercept ``b`` (trainable)."""

    _hyper = ("slope", "intercept")
    _transforms = {"slope": REAL, "intercept": REAL}

    def __init__(self, slope=0.0, intercept=0.0):
        a = check_real(slope, "slope", "AffineMean")
        b = check_real(intercept, "intercept", "AffineMean")
        if a.ndim > 1:
            raise ValueError(f"AffineMean: slope must be a scalar or (d,), found shape {tuple(a.shape)}")
        if b.ndim != 0:
            raise ValueError(f"AffineMean: intercept must be a scalar, found shape {tuple(b.shape)}")
        self._set(slope=a, intercept=b)

    def evaluate(self, x):
        _check_coeff_dim(self.slope, "slope", "AffineMean", x.shape[0])
        return jnp.sum(self.slope * x) + self.intercept


class QuadraticMean(Mean):
    """``m(ξ) = Σ_i a_i ξ_i²`` (the slide's ``m(ξ) = a ξ²``), ``a`` scalar or (d,) (trainable)."""

    _hyper = ("coefficient",)
    _transforms = {"coefficient": REAL}

    def __init__(self, coefficient=0.0):
        a = check_real(coefficient, "coefficient", "QuadraticMean")
        if a.ndim > 1:
            raise ValueError(f"QuadraticMean: coefficient must be a scalar or (d,), found shape {tuple(a.shape)}")
        self._set(coefficient=a)

    def evaluate(self, x):
        _check_coeff_dim(self.coefficient, "coefficient", "QuadraticMean", x.shape[0])
        return jnp.sum(self.coefficient * x * x)


class CallableMean(Mean):
    """Any function as prior mean, e.g. a physics-based nominal model ``m(ξ) = φ̄(ξ)``.

    Args:
      fn: ``fn(x) -> scalar`` for ONE point ``x`` of shape (d,), written in JAX so that it
        can be traced and differentiated (``predict_derivatives`` differentiates it). A
        result of shape (1,) is accepted as a scalar.

    ``fn`` is static (part of the pytree structure, compared by identity) and has no
    trainable parameters.
    """

    _static = ("fn",)

    def __init__(self, fn):
        if not callable(fn):
            raise TypeError(f"CallableMean: fn must be callable, found {type(fn).__name__}")
        self._set(fn=fn)

    def evaluate(self, x):
        out = jnp.asarray(self.fn(x), dtype=jnp.float64)
        if out.size != 1:
            raise ValueError(f"CallableMean: fn must return a scalar for one point, found shape {tuple(out.shape)}")
        return jnp.reshape(out, ())


def _check_coeff_dim(value, name, owner, d):
    if jnp.ndim(value) == 1 and jnp.shape(value)[0] != d:
        raise ValueError(f"{owner}: {name} has shape {tuple(jnp.shape(value))} but the inputs have dimension d = {d}")


def as_mean(mean) -> Mean:
    """``None`` -> :class:`ZeroMean`; a number -> :class:`ConstantMean`; a callable -> :class:`CallableMean`."""
    if mean is None:
        return ZeroMean()
    if isinstance(mean, Mean):
        return mean
    if isinstance(mean, (int, float, np.floating, np.integer)) and not isinstance(mean, bool):
        return ConstantMean(float(mean))
    if callable(mean):
        return CallableMean(mean)
    raise TypeError(f"mean: expected None, a number, a callable or a Mean, found {type(mean).__name__}")
