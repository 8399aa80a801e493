"""Prediction models for the OCP: ``x_{i+1} = f(x_i, u_i)`` in discrete time.

What a strategy needs from a model, and all it needs: ``num_states``, ``num_inputs``,
``step(x, u)`` (NumPy, inside a Drake callback), ``linearize(X, U) -> (A_i, B_i, f(x_i, u_i))``
batched over stages (RTI's linearisation, the NLP's constraint Jacobians) and ``affine``
(``(A, B, c)`` when the map is affine, for the QP strategies; else ``None``).

* :class:`LinearDynamics` -- ``(A, B, c)``.
* :class:`NonlinearDynamics` -- a JAX function (Jacobians by ``jax.jacfwd``), or a NumPy one with
  its ``jacobian``. A learned prediction model (a PINC, an L-GP's forward dynamics stepped by
  an integrator) plugs in as one of these.
* :func:`discretize_dynamics` -- from ``xdot = f(x, u)``: exact zero-order hold when affine
  (:func:`discretize`), RK4 otherwise.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

__all__ = ["LinearDynamics", "NonlinearDynamics", "as_dynamics", "discretize",
           "discretize_dynamics"]


def _jax():
    import jax

    jax.config.update("jax_enable_x64", True)
    return jax


class _Frozen:
    """Attributes set in ``__init__`` only (then ``_frozen``): the problem's parts are data."""

    _frozen = False

    def __setattr__(self, name, value):
        if self._frozen:
            raise AttributeError(f"{type(self).__name__} is immutable")
        object.__setattr__(self, name, value)


def _readonly(arr):
    arr = np.array(arr, dtype=float)
    arr.flags.writeable = False
    return arr


def _finite_matrix(name, value, shape=None):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name}: expected an array of numbers, found {type(value).__name__}") \
            from err
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, found {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite entries, found {arr}")
    return arr


def discretize(A, B, c, h):
    """Exact zero-order-hold discretisation of ``xdot = A x + B u + c`` over ``h``.

    ``expm([[A, B, c], [0, 0, 0], [0, 0, 0]] h) = [[Ad, Bd, cd], [0, I, 0], [0, 0, 1]]``.
    """
    nx, nu = np.shape(B)
    M = np.zeros((nx + nu + 1, nx + nu + 1))
    M[:nx, :nx] = A
    M[:nx, nx:nx + nu] = B
    M[:nx, -1] = c
    E = scipy.linalg.expm(M * h)
    return E[:nx, :nx], E[:nx, nx:nx + nu], E[:nx, -1]


def _affine_part(step, jac, f0, nx, nu, trials=3, seed=0):
    """``(A, B, c)`` when ``step`` is affine (equal Jacobians at the origin and at ``trials``
    random points, and an exact first-order model there), else ``None``."""
    A0, B0 = (np.asarray(J) for J in jac(np.zeros(nx), np.zeros(nu)))
    rng = np.random.default_rng(seed)
    scale = 1.0 + np.abs(A0).max() + np.abs(B0).max()
    for _ in range(trials):
        x, u = rng.normal(size=nx), rng.normal(size=nu)
        A, B = (np.asarray(J) for J in jac(x, u))
        if not (np.allclose(A, A0, atol=1e-10 * scale) and np.allclose(B, B0, atol=1e-10 * scale)):
            return None
        pred = f0 + A0 @ x + B0 @ u
        if not np.allclose(np.asarray(step(x, u)), pred, atol=1e-9 * (1.0 + np.abs(pred).max())):
            return None
    return _readonly(A0), _readonly(B0), _readonly(f0)


class LinearDynamics:
    """Affine discrete-time dynamics ``x_{i+1} = A x_i + B u_i + c``; immutable.

    ``affine`` is ``(A, B, c)``; ``linearize`` is exact. Calling it works on NumPy and JAX arrays.
    """

    __slots__ = ("A", "B", "c")

    def __init__(self, A, B, c=None):
        A = _finite_matrix("A", A)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A: expected a square (nx, nx) matrix, found shape {A.shape}")
        nx = A.shape[0]
        B = _finite_matrix("B", B)
        if B.ndim != 2 or B.shape[0] != nx:
            raise ValueError(f"B: expected shape ({nx}, nu), found {B.shape}")
        c = np.zeros(nx) if c is None else _finite_matrix("c", c, (nx,))
        for name, value in (("A", A), ("B", B), ("c", c)):
            object.__setattr__(self, name, _readonly(value))

    def __setattr__(self, name, value):
        raise AttributeError("LinearDynamics is immutable")

    @property
    def num_states(self):
        return self.A.shape[0]

    @property
    def num_inputs(self):
        return self.B.shape[1]

    @property
    def affine(self):
        return self.A, self.B, self.c

    def __call__(self, x, u):
        if isinstance(x, np.ndarray) and isinstance(u, np.ndarray):
            return self.A @ x + self.B @ u + self.c
        import jax.numpy as jnp

        return jnp.asarray(self.A) @ x + jnp.asarray(self.B) @ u + jnp.asarray(self.c)

    def step(self, x, u):
        """``f(x, u)`` as a NumPy array (the cheap path inside a Drake callback)."""
        return self.A @ np.asarray(x, float) + self.B @ np.asarray(u, float) + self.c

    def linearize(self, X, U):
        """``(A_i, B_i, f(x_i, u_i))`` at the rows of ``X (n, nx)``, ``U (n, nu)``."""
        n = len(X)
        return (np.broadcast_to(self.A, (n,) + self.A.shape),
                np.broadcast_to(self.B, (n,) + self.B.shape),
                X @ self.A.T + U @ self.B.T + self.c)


class NonlinearDynamics(_Frozen):
    """Discrete-time dynamics ``x_{i+1} = f(x_i, u_i)`` from a function.

    ``f`` is a JAX function (its Jacobians come from ``jax.jacfwd``, batched with ``vmap`` and
    jitted once), or any NumPy function together with ``jacobian(x, u) -> (df/dx, df/du)``.
    ``affine`` is ``(A, B, c)`` when ``f`` is affine (checked at the origin and three random
    points: a heuristic, exact for maps written as ``A @ x + B @ u + c``), else ``None``.
    """

    def __init__(self, f, num_states, num_inputs, *, jacobian=None):
        if not callable(f):
            raise TypeError(f"dynamics: expected a function (x, u) -> x_next, found "
                            f"{type(f).__name__}")
        nx, nu = int(num_states), int(num_inputs)
        if nx < 1 or nu < 1:
            raise ValueError(f"num_states, num_inputs: expected >= 1, found {nx}, {nu}")
        if jacobian is not None and not callable(jacobian):
            raise TypeError(f"jacobian: expected a function (x, u) -> (A, B), found "
                            f"{type(jacobian).__name__}")
        self.f, self.num_states, self.num_inputs, self.jacobian = f, nx, nu, jacobian
        x0, u0 = np.zeros(nx), np.zeros(nu)
        try:
            out = np.asarray(f(x0, u0))
        except (TypeError, ValueError, IndexError) as err:
            raise ValueError(f"dynamics(x, u) failed for x of shape ({nx},) and u of shape "
                             f"({nu},) (check num_states/num_inputs): {err}") from err
        if out.shape != (nx,):
            raise ValueError(f"dynamics(x, u) must return shape ({nx},) for x ({nx},) and u "
                             f"({nu},), found {out.shape}")
        if jacobian is None:
            jax = _jax()
            jac = jax.jacfwd(f, (0, 1))
            self._step = jax.jit(f)
            self._jac = jax.jit(jac)
            self._lin = jax.jit(lambda X, U: (*jax.vmap(jac)(X, U), jax.vmap(f)(X, U)))
        else:
            self._step, self._jac, self._lin = f, jacobian, None
        self.affine = _affine_part(self.step, self._jac, out, nx, nu)
        self._frozen = True

    def __call__(self, x, u):
        return self.f(x, u)

    def step(self, x, u):
        """``f(x, u)`` as a NumPy array."""
        return np.asarray(self._step(np.asarray(x, float), np.asarray(u, float)))

    def linearize(self, X, U):
        """``(A_i, B_i, f(x_i, u_i))`` at the rows of ``X (n, nx)``, ``U (n, nu)``."""
        if self._lin is not None:
            return tuple(np.asarray(a) for a in self._lin(X, U))
        AB = [self._jac(x, u) for x, u in zip(X, U)]
        return (np.array([np.asarray(a) for a, _ in AB]), np.array([np.asarray(b) for _, b in AB]),
                np.array([np.asarray(self.f(x, u)) for x, u in zip(X, U)]))

def _rk4(f, h, substeps):
    def step(x, u):
        dt = h / substeps
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + 0.5 * dt * k1, u)
            k3 = f(x + 0.5 * dt * k2, u)
            k4 = f(x + dt * k3, u)
            x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x
    return step


def discretize_dynamics(f, num_states, num_inputs, period, rk4_substeps=1):
    """Discrete-time dynamics over ``period`` from a JAX ``xdot = f(x, u)``.

    Affine ``f``: the exact zero-order hold (:func:`discretize`), a :class:`LinearDynamics`.
    Otherwise RK4 with ``rk4_substeps`` steps per period, a :class:`NonlinearDynamics`.
    """
    if not (np.isfinite(period) and period > 0):
        raise ValueError(f"period: expected a finite number > 0, found {period}")
    if int(rk4_substeps) < 1:
        raise ValueError(f"rk4_substeps: expected an integer >= 1, found {rk4_substeps}")
    continuous = NonlinearDynamics(f, num_states, num_inputs)
    if continuous.affine is not None:
        return LinearDynamics(*discretize(*continuous.affine, period))
    return NonlinearDynamics(_rk4(f, float(period), int(rk4_substeps)), num_states, num_inputs)


def as_dynamics(dynamics, num_states=None, num_inputs=None):
    """A :class:`LinearDynamics`/:class:`NonlinearDynamics` from one, from ``(A, B[, c])``, or
    from a function ``f(x, u) -> x_next`` (then ``num_states`` and ``num_inputs`` are needed)."""
    if isinstance(dynamics, (LinearDynamics, NonlinearDynamics)):
        dyn = dynamics
    elif isinstance(dynamics, tuple) and len(dynamics) in (2, 3):
        dyn = LinearDynamics(*dynamics)
    elif callable(dynamics):
        if num_states is None or num_inputs is None:
            raise ValueError("num_states, num_inputs: expected integers for dynamics given as a "
                             "function, found None")
        dyn = NonlinearDynamics(dynamics, num_states, num_inputs)
    else:
        raise TypeError(f"dynamics: expected a function (x, u) -> x_next, (A, B[, c]), "
                        f"LinearDynamics or NonlinearDynamics, found {type(dynamics).__name__}")
    for name, given, actual in (("num_states", num_states, dyn.num_states),
                                ("num_inputs", num_inputs, dyn.num_inputs)):
        if given is not None and int(given) != actual:
            raise ValueError(f"{name}: expected {actual} (the dynamics'), found {given}")
    return dyn
