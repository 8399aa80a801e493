"""Small immutable JAX pytrees with named, transformed hyperparameters, and input checks.

Every kernel, mean and GP in :mod:`drake_pigp.gp` is a :class:`Module`: an immutable object
whose *leaves* (the arrays JAX traces) are exactly its hyperparameters, and whose sub-modules
(for example the two halves of a kernel sum) are pytree children. Everything that is not a
hyperparameter (a fixed scale factor, a user's mean function) is static auxiliary data.

Hyperparameters live in two spaces:

* the *natural* space, as the user writes them (``lengthscale=0.5``), and
* the *unconstrained* space of :meth:`Module.to_vector`: ``log`` of positive parameters,
  the identity for real ones (a constant mean, affine coefficients). DESIGN.md asks for
  positivity by transforms; we take ``log`` (not softplus) because it makes
  lengthscales and variances scale-free for L-BFGS-B and its inverse ``exp`` is exact.

:meth:`Module.from_vector` is pure JAX, so ``jax.grad`` / ``jax.jit`` / ``jax.jacobian``
can differentiate through it (the checks in the constructors run only on concrete values).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

__all__ = ["Module", "POSITIVE", "REAL", "is_tracer", "as_inputs", "as_targets", "check_positive"]

#: Transform names: positive parameters are stored as ``log`` in the vector; real ones as is.
POSITIVE = "positive"
REAL = "real"


def is_tracer(x) -> bool:
    """True when ``x`` is a JAX tracer (inside ``jit``/``grad``/``vmap``), so it cannot be inspected."""
    return isinstance(x, jax.core.Tracer)


def check_positive(value, argument: str, owner: str, *, allow_zero: bool = False):
    """Return ``value`` as a float64 JAX array, raising ``ValueError`` if it is not positive.

    Tracers pass unchecked (their values are unknown while tracing); the check is for the
    concrete values a user passes to a constructor.
    """
    if is_tracer(value):
        return jnp.asarray(value, dtype=jnp.float64)
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}: {argument} must be finite, found {arr.tolist()}")
    bad = arr < 0 if allow_zero else arr <= 0
    if np.any(bad):
        expected = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{owner}: {argument} must be {expected}, found {arr.tolist()}")
    return jnp.asarray(arr)


def check_real(value, argument: str, owner: str):
    """Return ``value`` as a float64 JAX array, raising ``ValueError`` if it is not finite."""
    if is_tracer(value):
        return jnp.asarray(value, dtype=jnp.float64)
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}: {argument} must be finite, found {arr.tolist()}")
    return jnp.asarray(arr)


def _to_float_array(value, name, expected):
    """A float64 array: NumPy for concrete values (cheap checks, no device round trips), the
    JAX array itself for tracers."""
    if isinstance(value, (list, tuple)):
        value = np.asarray(value, dtype=np.float64)
    if not hasattr(value, "shape"):
        raise TypeError(f"{name}: expected an array of shape {expected}, found {type(value).__name__}")
    if is_tracer(value):
        return value.astype(jnp.float64)
    return np.asarray(value, dtype=np.float64)


def as_inputs(X, name: str = "X", *, dim: int | None = None):
    """Validate GP inputs and return them as a float64 (n, d) JAX array.

    ``X`` may be (n, d) or (n,) (meaning d = 1). Raises ``ValueError`` naming ``name`` for
    other ranks, for zero points, for a dimension different from ``dim``, and (for concrete
    arrays) for NaN or inf entries.
    """
    X = _to_float_array(X, name, "(n, d) or (n,)")
    if X.ndim == 1:
        X = X[:, None]
    if X.ndim != 2:
        raise ValueError(f"{name}: expected shape (n, d) or (n,), found shape {tuple(X.shape)}")
    if X.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one point, found shape {tuple(X.shape)}")
    if dim is not None and X.shape[1] != dim:
        raise ValueError(
            f"{name}: expected input dimension d = {dim}, found shape {tuple(X.shape)} (d = {X.shape[1]})"
        )
    if isinstance(X, np.ndarray) and not np.all(np.isfinite(X)):
        bad = np.argwhere(~np.isfinite(X))
        raise ValueError(f"{name}: expected finite values, found NaN or inf at index {tuple(int(i) for i in bad[0])}")
    return jnp.asarray(X)


def as_targets(y, n: int, name: str = "y"):
    """Validate targets: a float64 (n,) array with finite entries (concrete arrays)."""
    y = _to_float_array(y, name, f"({n},)")
    if y.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) to match the inputs, found shape {tuple(y.shape)}")
    if isinstance(y, np.ndarray) and not np.all(np.isfinite(y)):
        bad = np.argwhere(~np.isfinite(y))
        raise ValueError(f"{name}: expected finite values, found NaN or inf at index {int(bad[0][0])}")
    return jnp.asarray(y)


class Module:
    """Immutable pytree whose leaves are named hyperparameters.

    Subclasses declare

    * ``_children``: names of sub-module attributes (pytree children, recursed into),
    * ``_hyper``: names of array hyperparameters (pytree leaves),
    * ``_transforms``: ``{name: POSITIVE | REAL}`` (default ``POSITIVE``),
    * ``_static``: names of static attributes (hashable; part of the tree structure).

    and set attributes in ``__init__`` with :meth:`_set`. Subclasses are registered as JAX
    pytrees automatically. Unflattening bypasses ``__init__`` (JAX may unflatten with
    placeholder leaves), so constructors may validate freely.
    """

    _children: tuple[str, ...] = ()
    _hyper: tuple[str, ...] = ()
    _transforms: dict[str, str] = {}
    _static: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        jax.tree_util.register_pytree_node(cls, cls._tree_flatten, cls._tree_unflatten)

    # --- pytree protocol -------------------------------------------------------------
    def _leaf_names(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(children, hyper) attribute names of this instance (a per-instance override wins)."""
        return self.__dict__.get("_instance_leaves", (self._children, self._hyper))

    def _tree_flatten(self):
        children, hyper = self._leaf_names()
        leaves = [getattr(self, c) for c in children] + [getattr(self, h) for h in hyper]
        aux = (children, hyper, tuple(getattr(self, s) for s in self._static))
        return leaves, aux

    @classmethod
    def _tree_unflatten(cls, aux, leaves):
        children, hyper, static = aux
        obj = object.__new__(cls)
        for name, value in zip(children + hyper, leaves):
            object.__setattr__(obj, name, value)
        for name, value in zip(cls._static, static):
            object.__setattr__(obj, name, value)
        object.__setattr__(obj, "_instance_leaves", (children, hyper))
        return obj

    def _set(self, **values):
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def __setattr__(self, name, value):
        raise AttributeError(f"{type(self).__name__} is immutable; use .replace({name}=...)")

    def replace(self, **changes):
        """A copy with some attributes replaced (no validation: for internal and traced use)."""
        leaves, aux = self._tree_flatten()
        obj = self._tree_unflatten(aux, leaves)
        for name, value in changes.items():
            if not hasattr(self, name):
                raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")
            object.__setattr__(obj, name, value)
        return obj

    # --- named hyperparameters ---------------------------------------------------------
    def parameter_specs(self, prefix: str = "") -> list[tuple[str, str, tuple[int, ...]]]:
        """``[(name, transform, shape), ...]`` in pytree-leaf order."""
        children, hyper = self._leaf_names()
        specs = []
        for c in children:
            specs += getattr(self, c).parameter_specs(prefix + c + ".")
        for h in hyper:
            specs.append((prefix + h, self._transforms.get(h, POSITIVE), tuple(jnp.shape(getattr(self, h)))))
        return specs

    def parameters(self) -> dict[str, Any]:
        """``{name: value}`` of every hyperparameter, in natural (constrained) space."""
        leaves = jax.tree_util.tree_leaves(self)
        return {name: value for (name, _, _), value in zip(self.parameter_specs(), leaves)}

    def vector_names(self) -> list[str]:
        """Names of the entries of :meth:`to_vector` (``name[i]`` for vector hyperparameters)."""
        names = []
        for name, _, shape in self.parameter_specs():
            size = int(np.prod(shape))
            if shape == ():
                names.append(name)
            else:
                names += [f"{name}[{i}]" for i in range(size)]
        return names

    def to_vector(self):
        """Flat unconstrained vector: ``log`` of positive hyperparameters, real ones as is."""
        leaves = jax.tree_util.tree_leaves(self)
        parts = []
        for (name, transform, _), value in zip(self.parameter_specs(), leaves):
            value = jnp.ravel(jnp.asarray(value, dtype=jnp.float64))
            parts.append(jnp.log(value) if transform == POSITIVE else value)
        if not parts:
            return jnp.zeros((0,), dtype=jnp.float64)
        return jnp.concatenate(parts)

    def from_vector(self, theta):
        """A copy with hyperparameters from an unconstrained vector (inverse of :meth:`to_vector`).

        Pure JAX: usable inside ``jax.grad`` / ``jit``.
        """
        theta = jnp.asarray(theta)
        specs = self.parameter_specs()
        size = sum(int(np.prod(shape)) for _, _, shape in specs)
        if theta.shape != (size,):
            raise ValueError(
                f"theta: expected shape ({size},) for parameters {self.vector_names()}, "
                f"found shape {tuple(theta.shape)}"
            )
        if not is_tracer(theta) and not bool(jnp.all(jnp.isfinite(theta))):
            bad = [n for n, v in zip(self.vector_names(), np.asarray(theta)) if not np.isfinite(v)]
            raise ValueError(f"theta: expected finite values, found NaN or inf for {bad}")
        leaves, treedef = jax.tree_util.tree_flatten(self)
        new_leaves, start = [], 0
        for name, transform, shape in specs:
            k = int(np.prod(shape))
            piece = jnp.reshape(theta[start:start + k], shape)
            new_leaves.append(jnp.exp(piece) if transform == POSITIVE else piece)
            start += k
        return jax.tree_util.tree_unflatten(treedef, new_leaves)

    def __repr__(self):
        children, hyper = self._leaf_names()
        parts = []
        for c in children:
            parts.append(f"{c}={getattr(self, c)!r}")
        for h in hyper:
            v = getattr(self, h)
            if is_tracer(v):
                parts.append(f"{h}=<traced>")
            else:
                arr = np.asarray(v)
                parts.append(f"{h}={arr.item() if arr.ndim == 0 else arr.tolist()}")
        for s in self._static:
            parts.append(f"{s}={getattr(self, s)!r}")
        return f"{type(self).__name__}({', '.join(parts)})"

