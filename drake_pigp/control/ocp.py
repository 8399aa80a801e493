"""The finite-horizon optimal control problem (OCP) of model predictive control, as data.

Seed ``000_c2f4b77adebde257.txt``, "Model-based Control: Model Predictive Control": at every
sampling instant ``t_k`` the controller measures ``x_k`` and solves

    min_{u_0, ..., u_{N-1}}  sum_{i=0}^{N-1} F(x_i, u_i) + V_f(x_N)
    s.t.  x_{i+1} = f(x_i, u_i),  x_0 = x_k,
          x_i in X,  u_i in U,  y_i = h(x_i) in Y,  x_N in E,

with the quadratic tracking stage cost ``F = |y_i - r_i|_Q^2 + |u_i - u_i^ref|_R^2`` and the
terminal cost ``V_f = |y_N - r_N|_P^2``. :class:`OptimalControlProblem` holds ``f`` (a
:class:`~.dynamics.LinearDynamics` or :class:`~.dynamics.NonlinearDynamics`), ``N``, the
period, ``Q, R, P``, the sets ``X, U, Y`` (:class:`Box`) and ``E`` (:class:`Box` or
:class:`Ellipsoid`) and ``h`` (:class:`OutputMap`); the solver strategies (``sparse_qp``,
``condensed_qp``, ``rti``, ``nlp``) read it and never change it.

Readings taken where the slide is silent (they change the numbers, so they are stated):

* ``x_0 = x_k`` is the measurement, so the state and output boxes hold on the predicted stages
  ``i = 1..N`` (a measured state outside ``X`` cannot be changed by any input; imposing ``X`` on
  ``x_0`` would make every such step infeasible for a reason no input can act on). Input boxes
  hold on ``i = 0..N-1``; the terminal set on ``x_N``.
* ``P`` defaults to the solution of the discrete algebraic Riccati equation (scipy
  ``solve_discrete_are``) for affine dynamics and a linear output map, which makes the
  unconstrained MPC law equal to the infinite-horizon LQR law; otherwise ``P = Q``. ``P`` of
  shape ``(ny, ny)`` weights the tracked quantity at stage ``N``; when an output map is given and
  ``P`` is ``(nx, nx)`` (the DARE default), ``P`` weights the state and the terminal state
  reference is the least-norm state ``pinv(C) r_N`` of the output reference (``P_on_state``).

Dynamics plug in as data: any discrete-time map ``f(x, u) -> x_next`` (a JAX function, or a
NumPy one with its ``jacobian``), or ``(A, B, c)``. A learned prediction model (a PINC, an
L-GP's forward dynamics) is one more such map; the strategies need nothing else from it.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from .dynamics import _affine_part, _finite_matrix, _Frozen, _jax, _readonly, as_dynamics

__all__ = ["Box", "Ellipsoid", "OptimalControlProblem", "OutputMap"]


def weight_matrix(name, value, n):
    """A symmetric positive semidefinite ``(n, n)`` weight from a matrix or its diagonal."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 1 and arr.shape == (n,):
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"{name}: expected shape {(n, n)} (or a diagonal of length {n}), "
                         f"found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite entries, found {arr}")
    scale = max(1.0, np.abs(arr).max())
    if not np.allclose(arr, arr.T, atol=1e-12 * scale):
        raise ValueError(f"{name}: expected a symmetric matrix, found an asymmetric one")
    if np.linalg.eigvalsh(0.5 * (arr + arr.T)).min() < -1e-12 * scale:
        raise ValueError(f"{name}: expected a positive semidefinite matrix, found eigenvalue "
                         f"{np.linalg.eigvalsh(0.5 * (arr + arr.T)).min():.3g}")
    return 0.5 * (arr + arr.T)


# --------------------------------------------------------------------------------- sets
class Box:
    """``{z : lower <= z <= upper}``, ``+-inf`` allowed; immutable."""

    __slots__ = ("lower", "upper")

    def __init__(self, lower, upper, *, size=None, name="box"):
        lo, hi = (np.asarray(b, dtype=float) for b in (lower, upper))
        n = size if size is not None else max(lo.size, hi.size)
        lo = np.broadcast_to(lo, (n,)) if lo.ndim == 0 else lo
        hi = np.broadcast_to(hi, (n,)) if hi.ndim == 0 else hi
        if lo.shape != (n,) or hi.shape != (n,):
            raise ValueError(f"{name}: expected lower and upper of shape ({n},), found "
                             f"{lo.shape} and {hi.shape}")
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
            raise ValueError(f"{name}: expected numbers or +-inf, found NaN in the bounds")
        if np.any(lo > hi):
            raise ValueError(f"{name}: expected lower <= upper, found lower > upper at indices "
                             f"{np.flatnonzero(lo > hi).tolist()}")
        object.__setattr__(self, "lower", _readonly(lo))
        object.__setattr__(self, "upper", _readonly(hi))

    @classmethod
    def of(cls, name, bounds, n):
        """``None`` (unbounded), a :class:`Box`, or a pair ``(lower, upper)`` of scalars/arrays."""
        if bounds is None:
            return cls(-np.inf, np.inf, size=n, name=name)
        if isinstance(bounds, Box):
            if bounds.lower.shape != (n,):
                raise ValueError(f"{name}: expected a Box of size {n}, found {bounds.lower.size}")
            return bounds
        try:
            lo, hi = bounds
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected a pair (lower, upper) or a Box, found "
                             f"{type(bounds).__name__}") from None
        return cls(lo, hi, size=n, name=name)

    @property
    def is_bounded(self):
        """True when some bound is finite (an all-infinite box adds no constraint)."""
        return bool(np.any(np.isfinite(self.lower)) or np.any(np.isfinite(self.upper)))

    def __setattr__(self, name, value):
        raise AttributeError("Box is immutable")

    def __repr__(self):
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()})"


class Ellipsoid:
    """``{x : (x - center)' P (x - center) <= radius^2}``, a second-order cone; immutable."""

    __slots__ = ("P", "center", "radius")

    def __init__(self, P, center, radius, *, name="ellipsoid"):
        center = _finite_matrix(f"{name} center", center)
        n = center.size
        if center.shape != (n,):
            raise ValueError(f"{name} center: expected a vector, found shape {center.shape}")
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"{name} radius: expected a finite number > 0, found {radius}")
        object.__setattr__(self, "P", _readonly(weight_matrix(f"{name} P", P, n)))
        object.__setattr__(self, "center", _readonly(center))
        object.__setattr__(self, "radius", float(radius))

    def __setattr__(self, name, value):
        raise AttributeError("Ellipsoid is immutable")


def _terminal_set(value, nx):
    if value is None or isinstance(value, Box):
        return None if value is None else Box.of("terminal_set", value, nx)
    if isinstance(value, Ellipsoid):
        if value.center.shape != (nx,):
            raise ValueError(f"terminal_set: expected an Ellipsoid in {nx} states, found "
                             f"{value.center.size}")
        return value
    kind = value[0] if isinstance(value, tuple) and value else None
    if kind == "box" and len(value) == 3:
        return Box(value[1], value[2], size=nx, name="terminal_set box")
    if kind == "ellipsoid" and len(value) == 4:
        ell = Ellipsoid(value[1], value[2], value[3], name="terminal_set ellipsoid")
        if ell.center.shape != (nx,):
            raise ValueError(f"terminal_set ellipsoid: expected center ({nx},), found "
                             f"{ell.center.shape}")
        return ell
    raise ValueError("terminal_set: expected None, a Box, an Ellipsoid, ('box', lo, hi) or "
                     f"('ellipsoid', P, center, radius), found {value!r}")


# --------------------------------------------------------------------------------- outputs
class OutputMap(_Frozen):
    """The tracked output ``y = h(x)``: the state itself (``None``), ``C x`` or a JAX function.

    ``matrix`` is ``C`` when ``h`` is linear (``h(0) = 0``), else ``None``; ``tracks_state``
    says that no output map was given (``y = x``).
    """

    def __init__(self, output_map, num_states):
        nx = int(num_states)
        self.num_states = nx
        self.tracks_state = output_map is None
        if output_map is None:
            self.matrix = _readonly(np.eye(nx))
            self.fn = lambda x: x
        elif callable(output_map):
            jax = _jax()
            self.fn = output_map
            try:
                y0 = np.asarray(output_map(np.zeros(nx)))
            except (TypeError, ValueError, IndexError) as err:
                raise ValueError(f"output_map(x) failed for x of shape ({nx},): {err}") from err
            if y0.ndim != 1:
                raise ValueError(f"output_map(x): expected a 1-D array, found shape {y0.shape}")
            jac = jax.jit(jax.jacfwd(output_map))
            self._lin = jax.jit(lambda X: (jax.vmap(jac)(X), jax.vmap(output_map)(X)))
            affine = _affine_part(lambda x, u: output_map(x),
                                  lambda x, u: (jac(x), np.zeros((y0.size, 1))), y0, nx, 1)
            linear = affine is not None and np.allclose(y0, 0.0, atol=1e-14)
            self.matrix = affine[0] if linear else None
        else:
            C = _finite_matrix("output_map", output_map)
            if C.ndim != 2 or C.shape[1] != nx:
                raise ValueError(f"output_map: expected an (ny, {nx}) matrix, found {C.shape}")
            self.matrix = _readonly(C)
            self.fn = self._linear_fn
        self.num_outputs = int(np.asarray(self.fn(np.zeros(nx))).shape[0])
        self._frozen = True

    def _linear_fn(self, x):
        if isinstance(x, np.ndarray):
            return self.matrix @ x
        import jax.numpy as jnp

        return jnp.asarray(self.matrix) @ x

    @property
    def is_linear(self):
        return self.matrix is not None

    def linearize(self, X):
        """``(H_i, h(x_i))`` at the rows of ``X (n, nx)``."""
        if self.matrix is not None:
            return np.broadcast_to(self.matrix, (len(X),) + self.matrix.shape), X @ self.matrix.T
        return tuple(np.asarray(a) for a in self._lin(X))


# --------------------------------------------------------------------------------- the problem
class OptimalControlProblem:
    """The tracking OCP of the module docstring; validated on construction, immutable after.

    Args:
        dynamics: discrete-time ``x_{i+1} = f(x_i, u_i)``: a :class:`LinearDynamics`,
            :class:`NonlinearDynamics`, ``(A, B[, c])``, or a JAX function (then give
            ``num_states`` and ``num_inputs``). For ``xdot = f(x, u)`` use
            :func:`discretize_dynamics`.
        horizon: ``N``, the number of inputs in the plan.
        period: the sampling period ``h`` (s) the dynamics step over.
        Q, R: stage weights on the tracked quantity (``ny``) and on ``u - u_ref`` (``nu``);
            a matrix or its diagonal.
        P: terminal weight (module docstring); default DARE for affine dynamics and a linear
            output map, ``Q`` otherwise.
        output_map: ``None`` (track the state), an ``(ny, nx)`` matrix, or a JAX function ``h(x)``.
        x_bounds, u_bounds, y_bounds: ``None``, a :class:`Box` or ``(lower, upper)``, ``inf``
            allowed.
        terminal_set: ``None``, a :class:`Box`/:class:`Ellipsoid`, ``("box", lo, hi)`` or
            ``("ellipsoid", P_E, center, radius)``.
        num_states, num_inputs: ``nx``, ``nu`` (needed for a function, checked otherwise).

    Attributes are the arguments, normalised (``x_bounds`` a :class:`Box`, ``output_map`` an
    :class:`OutputMap`, ...), plus ``num_states``, ``num_inputs``, ``num_outputs`` and
    ``P_on_state``. :meth:`replace` gives a validated copy with some arguments changed.
    """

    def __init__(self, dynamics, horizon, period, Q, R, *, P=None, output_map=None,
                 x_bounds=None, u_bounds=None, y_bounds=None, terminal_set=None,
                 num_states=None, num_inputs=None):
        args = dict(dynamics=dynamics, horizon=horizon, period=period, Q=Q, R=R, P=P,
                    output_map=output_map, x_bounds=x_bounds, u_bounds=u_bounds,
                    y_bounds=y_bounds, terminal_set=terminal_set, num_states=num_states,
                    num_inputs=num_inputs)
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        set_("_args", args)
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon: expected an integer >= 1, found {horizon!r}")
        if not (np.isfinite(period) and period > 0):
            raise ValueError(f"period: expected a finite number > 0, found {period}")
        dyn = as_dynamics(dynamics, num_states, num_inputs)
        nx, nu, N = dyn.num_states, dyn.num_inputs, int(horizon)
        out = output_map if isinstance(output_map, OutputMap) else OutputMap(output_map, nx)
        if out.num_states != nx:
            raise ValueError(f"output_map: expected an OutputMap of {nx} states, found one of "
                             f"{out.num_states}")
        ny = out.num_outputs
        set_("dynamics", dyn), set_("horizon", N), set_("period", float(period))
        set_("output_map", out)
        set_("num_states", nx), set_("num_inputs", nu), set_("num_outputs", ny)
        set_("Q", _readonly(weight_matrix("Q", Q, ny)))
        set_("R", _readonly(weight_matrix("R", R, nu)))
        set_("x_bounds", Box.of("x_bounds", x_bounds, nx))
        set_("u_bounds", Box.of("u_bounds", u_bounds, nu))
        set_("y_bounds", Box.of("y_bounds", y_bounds, ny))
        set_("terminal_set", _terminal_set(terminal_set, nx))
        P_on_state = False
        if P is None:
            if self.is_linear_quadratic:
                A, B, _ = dyn.affine
                C = out.matrix
                try:
                    P = scipy.linalg.solve_discrete_are(A, B, C.T @ self.Q @ C, self.R)
                except (np.linalg.LinAlgError, ValueError) as err:
                    raise ValueError("P: the discrete Riccati equation has no stabilising "
                                     f"solution for this model and weights ({err}); pass P") \
                        from err
                P = 0.5 * (P + P.T)
                P_on_state = not out.tracks_state
            else:
                P = self.Q
        else:
            P_arr = np.asarray(P, dtype=float)
            if not out.tracks_state and P_arr.shape == (nx, nx) and nx != ny:
                P, P_on_state = weight_matrix("P", P_arr, nx), True
            else:
                P = weight_matrix("P", P_arr, ny)
        if P_on_state and not out.is_linear:
            raise ValueError("P: expected (ny, ny) for a nonlinear output map, found a weight on "
                             f"the state {np.shape(P)}")
        set_("P", _readonly(P))
        set_("P_on_state", P_on_state)

    def __setattr__(self, name, value):
        raise AttributeError(f"OptimalControlProblem is immutable (use replace({name}=...))")

    def replace(self, **changes):
        """A new, validated problem with ``changes`` to the constructor arguments."""
        unknown = set(changes) - set(self._args)
        if unknown:
            raise TypeError(f"replace: expected arguments among {sorted(self._args)}, found "
                            f"{sorted(unknown)}")
        return OptimalControlProblem(**{**self._args, **changes})

    @property
    def is_linear_quadratic(self):
        """Affine dynamics and a linear output map: every OCP is a convex QP."""
        return self.dynamics.affine is not None and self.output_map.is_linear

    def terminal_state_reference(self, r_N):
        """The state the terminal weight pulls ``x_N`` to when ``P_on_state``: ``pinv(C) r_N``."""
        return np.linalg.pinv(self.output_map.matrix) @ r_N

    def __repr__(self):
        return (f"OptimalControlProblem(nx={self.num_states}, nu={self.num_inputs}, "
                f"ny={self.num_outputs}, horizon={self.horizon}, period={self.period}, "
                f"dynamics={type(self.dynamics).__name__})")
