"""The interface every OCP solver strategy implements, its result, and the solvers' settings.

A strategy is built once from an :class:`~drake_pigp.control.ocp.OptimalControlProblem`: it
builds its ``MathematicalProgram`` (or programs) once and, on each :meth:`Strategy.solve`, only
updates it in place (``set_bounds``, ``UpdateCoefficients``) and calls the solver. The program
is all it keeps on the object; everything that carries over from one step to the next (the
previous plan, a warm start, a linearisation point) comes in through ``guess``, so one strategy
can serve any number of independent controllers or simulations.
"""

from __future__ import annotations

import abc
import dataclasses
import time

import numpy as np
from pydrake.solvers import (
    ClarabelSolver,
    IpoptSolver,
    OsqpSolver,
    SnoptSolver,
    SolutionResult,
    SolverOptions,
)

__all__ = ["DAQP", "DEFAULT_SOLVER_OPTIONS", "OcpSolution", "PERSISTENT_OSQP", "Strategy"]

# Accuracy-first defaults: Drake's OSQP defaults (eps 1e-3) were measured (issue 5) far off in
# a constrained transient; polishing with eps 1e-6 gave first inputs within the 1e-4 of
# a tight Clarabel solve (benchmarks/mpc.py measures the figures; the README quotes them).
DEFAULT_SOLVER_OPTIONS = {
    "osqp": {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": 1, "max_iter": 20000,
             "check_termination": 5, "eps_prim_inf": 1e-7, "eps_dual_inf": 1e-7},
    "clarabel": {},
    "ipopt": {"tol": 1e-8, "print_level": 0},
    "snopt": {},
    # DAQP's primal_tol (default 1e-6) is the row violation it accepts before adding the row to
    # its working set: 1e-6 let a 0.77 um excess through on the breathing OCP's 1 mm coupling
    # rows, so 1e-9 (the working set's KKT point is exact to rounding; no extra cost measured)
    "daqp": {"primal_tol": 1e-9},
}

_SOLVERS = {"osqp": OsqpSolver, "clarabel": ClarabelSolver, "ipopt": IpoptSolver,
            "snopt": SnoptSolver}

#: what a solve that returned non-finite numbers reports as its code
NON_FINITE_SOLUTION = int(SolutionResult.kSolverSpecificError)


@dataclasses.dataclass(frozen=True, eq=False)
class OcpSolution:
    """One solve of the OCP.

    Attributes:
        inputs: ``(N, nu)`` the plan ``u_0..u_{N-1}``.
        states: ``(N+1, nx)`` its predicted states ``x_0..x_N`` (``x_0`` the given one).
        code: Drake's ``SolutionResult`` as an int (0 = solved; -2 infeasible, -6 iteration
            limit, ...); for several programs, the first failing one's.
        solve_time: wall time of :meth:`Strategy.solve` (s).
        iterations: the solver's iterations, summed over the programs solved.
        qp_solves: how many programs went to the inequality-constrained solver.
        profile: ``None``, or (``CondensedQP(record_profile=True)``) the seconds spent in
            ``Solve`` calls, in the solver itself and in its setup, summed over the step.
    """

    inputs: np.ndarray
    states: np.ndarray
    code: int
    solve_time: float
    iterations: int
    qp_solves: int
    profile: dict | None = None

    @property
    def success(self):
        return self.code == 0


#: OSQP through the ``osqp`` package, one instance set up once per program and updated per step
#: (:class:`~drake_pigp.control.osqp_workspace.OsqpWorkspace`); Drake's OSQP settings apply
PERSISTENT_OSQP = "osqp_persistent"
#: DAQP (Arnström, Bemporad and Axehill 2022), a dual active-set QP solver for small dense QPs,
#: called directly (no Drake wrapper)
DAQP = "daqp"


def make_solver(name, allowed, solver_options=None):
    """``(name, solver, SolverOptions)`` for ``name`` in ``allowed``, options over the defaults;
    for :data:`PERSISTENT_OSQP` and :data:`DAQP`, ``(name, None, settings dict)`` (for the
    former OSQP's settings over ``DEFAULT_SOLVER_OPTIONS["osqp"]``)."""
    if not isinstance(name, str) or name.lower() not in allowed:
        raise ValueError(f"solver: expected one of {allowed}, found {name!r}")
    name = name.lower()
    if name == PERSISTENT_OSQP:
        return name, None, {**DEFAULT_SOLVER_OPTIONS["osqp"], **(solver_options or {})}
    if name == DAQP:
        return name, None, {**DEFAULT_SOLVER_OPTIONS["daqp"], **(solver_options or {})}
    solver = _SOLVERS[name]()
    if not solver.available() or not solver.enabled():
        raise ValueError(f"solver: {name!r} is not available/enabled in this Drake build")
    options = SolverOptions()
    for key, value in {**DEFAULT_SOLVER_OPTIONS[name], **(solver_options or {})}.items():
        options.SetOption(solver.solver_id(), key, value)
    return name, solver, options


def iterations_of(result):
    """The solver's iteration count from its details (0 where it reports none)."""
    try:
        details = result.get_solver_details()
    except Exception:  # noqa: BLE001 - solvers without details
        return 0
    for name in ("iter", "iterations"):
        if hasattr(details, name):
            return int(getattr(details, name))
    return 0


def failure_code(result):
    """The result's code, with a 'solved' that carries non-finite numbers made a failure."""
    code = int(result.get_solution_result())
    return NON_FINITE_SOLUTION if code == 0 else code


class Strategy(abc.ABC):
    """A way to solve an :class:`~drake_pigp.control.ocp.OptimalControlProblem`.

    Subclasses implement :meth:`_solve`; :meth:`solve` checks the arguments and times it.
    """

    #: solvers the strategy accepts, the first the default
    solvers: tuple = ()

    def __init__(self, ocp, solver=None, solver_options=None):
        from .ocp import OptimalControlProblem

        if not isinstance(ocp, OptimalControlProblem):
            raise TypeError(f"ocp: expected an OptimalControlProblem, found {type(ocp).__name__}")
        self.ocp = ocp
        self.solver_options = dict(solver_options or {})
        self.solver, self._solver, self._options = make_solver(
            self.solvers[0] if solver is None else solver, self.solvers, solver_options)

    def solve(self, x0, reference, input_reference=None, guess=None):
        """Solve the OCP from ``x0``.

        Args:
            x0: ``(nx,)`` the initial state ``x_0``.
            reference: ``(N+1, ny)`` (or flat, stage-major) output references ``r_0..r_N``.
            input_reference: ``(N, nu)`` (or flat) ``u_ref``; ``None`` for zeros.
            guess: ``None`` or ``(states (N+1, nx), inputs (N, nu))``: the previous plan shifted
                to this step (a warm start; the linearisation point of RTI; the NLP's initial
                guess).
        Returns:
            :class:`OcpSolution`.
        """
        t0 = time.perf_counter()
        ocp = self.ocp
        N, nx, nu, ny = ocp.horizon, ocp.num_states, ocp.num_inputs, ocp.num_outputs
        x0 = _vector("x0", x0, (nx,))
        reference = _vector("reference", reference, (N + 1, ny))
        uref = np.zeros((N, nu)) if input_reference is None else \
            _vector("input_reference", input_reference, (N, nu))
        if guess is not None:
            try:
                Xg, Ug = guess
            except (TypeError, ValueError):
                raise ValueError("guess: expected None or a pair (states, inputs), found "
                                 f"{type(guess).__name__}") from None
            guess = (_vector("guess states", Xg, (N + 1, nx)),
                     _vector("guess inputs", Ug, (N, nu)))
        code, X, U, iterations, qp_solves, profile = self._solve(x0, reference, uref, guess)
        if code == 0 and not (np.isfinite(X).all() and np.isfinite(U).all()):
            code = NON_FINITE_SOLUTION
        return OcpSolution(inputs=U, states=X, code=int(code),
                           solve_time=time.perf_counter() - t0, iterations=int(iterations),
                           qp_solves=int(qp_solves), profile=profile)

    def cold_start(self, x0):
        """The guess without a previous plan: ``x0`` held over the horizon, and the input ``0``
        projected on the input box."""
        ocp = self.ocp
        u = np.clip(np.zeros(ocp.num_inputs), ocp.u_bounds.lower, ocp.u_bounds.upper)
        return np.tile(x0, (ocp.horizon + 1, 1)), np.tile(u, (ocp.horizon, 1))

    @abc.abstractmethod
    def _solve(self, x0, reference, input_reference, guess):
        """``(code, states, inputs, iterations, qp_solves, profile)`` for checked arguments."""

    def __repr__(self):
        return f"{type(self).__name__}({self.ocp!r}, solver={self.solver!r})"


def _vector(name, value, shape):
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        size = shape[0] * (shape[1] if len(shape) > 1 else 1)
        if arr.size != size:
            raise ValueError(f"{name}: expected shape {shape} (or {size} values), found shape "
                             f"{arr.shape}")
        arr = arr.reshape(shape)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values, found {arr.ravel()[:6]}...")
    return arr
