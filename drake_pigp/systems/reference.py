"""GP reference generator and the Drake solve of constrained hyperparameter learning (issue 5).

Seed ``000_c2f4b77adebde257.txt``, "Example: Physics-Informed MPC" (Matschek, Bethge, Findeisen
et al. 2021). The math (flatness maps, the cost and the stacked constraints as JAX functions of
the unconstrained hyperparameters) is in :mod:`drake_pigp.models.reference`; this module

* solves ``θ* = argmax log p(γ | χ, θ)`` s.t. ``m⁺ ∈ 𝒴, Φ(…) ∈ 𝒳, Ψ(…) ∈ 𝒰, T_p ≤ t̄`` with
  Drake's ``MathematicalProgram`` and IPOPT or SNOPT (:func:`learn_constrained_hyperparameters`),
  ONE cost and ONE constraint binding whose values and Jacobians come from JAX, and
* wraps trained GPs in :class:`GPReferenceGenerator`, a ``LeafSystem`` that outputs the
  reference and its time derivatives over an MPC horizon and accepts new data online with fixed
  hyperparameters ("safe data updates").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions
from pydrake.common.value import Value
from pydrake.systems.framework import EventStatus, LeafSystem, ValueProducer

from drake_pigp.models.reference import FlatnessMap, ReferenceLearningProblem

from ._protocol import NonFinitePolicy, all_finite

jax.config.update("jax_enable_x64", True)

__all__ = ["ConstrainedFit", "learn_constrained_hyperparameters", "GPReferenceGenerator", "sample_hold"]

#: how much earlier than its time stamp :func:`sample_hold` holds a sample (s): more than the
#: rounding of periodic event times, far less than any control or plant step
SAMPLE_HOLD_LEAD = 1e-6


def sample_hold(times, values, lead=SAMPLE_HOLD_LEAD):
    """Samples ``values`` (m, n) taken at ``times`` (m,) as a zero-order-hold
    ``PiecewisePolynomial`` for a ``TrajectorySource`` that feeds :class:`GPReferenceGenerator`'s
    ``"measurement"`` port: each sample is held from ``times[i] - lead``, so the periodic update
    at ``times[i]`` reads sample ``i``. Held from ``times[i]`` exactly, Drake's event times
    (``offset + k·period``, rounded) fall just before the stamp at some updates, which then
    read the previous sample under the new stamp (measured on the breathing run's 12.5 Hz
    record: 204 of 1,599 updates), a lagged point in the data window."""
    from pydrake.trajectories import PiecewisePolynomial

    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    if times.ndim != 1 or values.ndim != 2 or values.shape[0] != times.size:
        raise ValueError(f"times, values: expected shapes (m,) and (m, n), found {times.shape} and {values.shape}")
    return PiecewisePolynomial.ZeroOrderHold(times - float(lead), values.T)


# --------------------------------------------------------------------------------------------
# Constrained hyperparameter learning with MathematicalProgram
# --------------------------------------------------------------------------------------------
@dataclass
class ConstrainedFit:
    """Result of :func:`learn_constrained_hyperparameters`.

    ``theta`` is the joint unconstrained vector of the problem, ``gps`` the per-output GPs
    with those hyperparameters; ``status`` is Drake's ``SolutionResult`` name and
    ``solver_status`` the solver's own code (IPOPT ``ApplicationReturnStatus``, SNOPT ``info``).
    ``violations`` are measured on the optimisation grid with the original bounds,
    ``dense_violations`` on a grid 10x denser over the same span (between grid points a
    reference can still leave the sets, e.g. near the flatness singularity ``ẏ = 0``).
    """

    theta: np.ndarray
    gps: list
    success: bool
    status: str
    solver: str
    solver_status: int
    solve_time: float
    cost: float
    cost_evaluations: int
    constraint_evaluations: int
    violations: dict = field(default_factory=dict)
    dense_violations: dict = field(default_factory=dict)


def _autodiff_function(value_and_jacobian, counter, key, scalar):
    """A Drake callback from a NumPy ``θ -> (value, ∂value/∂θ)``: float arrays in -> floats out;
    AutoDiffXd arrays in -> chain rule ``J · ∂θ/∂z`` out."""

    def f(z):
        counter[key] += 1
        if z.dtype == object:
            theta = ExtractValue(z).reshape(-1)
            dtheta = ExtractGradient(z)
            value, jac = value_and_jacobian(theta)
            if scalar:
                return AutoDiffXd(float(value), np.asarray(jac).reshape(1, -1).dot(dtheta).reshape(-1))
            return InitializeAutoDiff(np.asarray(value), np.asarray(jac).dot(dtheta)).reshape(-1)
        value, _ = value_and_jacobian(np.asarray(z, dtype=np.float64))
        return float(value) if scalar else np.asarray(value)

    return f


def learn_constrained_hyperparameters(problem: ReferenceLearningProblem, *, theta0=None, solver: str = "snopt",
                                      max_iterations: int = 300, tolerance: float = 1e-7,
                                      print_level: int = 0) -> ConstrainedFit:
    """Solve the constrained hyperparameter learning problem with Drake's ``MathematicalProgram``.

    Args:
      problem: the :class:`~drake_pigp.models.reference.ReferenceLearningProblem`.
      theta0: initial unconstrained vector (default ``problem.theta0``; the plain ML optimum is a
        good start even when it is infeasible).
      solver: ``"snopt"`` (default) or ``"ipopt"``. SNOPT (SQP with quasi-Newton Hessian) is the
        reliable choice here: its optimum is feasible on a 10x denser grid (tests). IPOPT gets no
        Hessian from Drake (limited-memory BFGS; we set ``mu_strategy adaptive``, ``mu_init
        1e-3``) and may stop at its iteration limit (``kIterationLimit``), at a feasible point or,
        on a non-convex problem, at an unusable one (feasible on the grid but with a near-zero
        speed between grid points). Check ``success`` and ``dense_violations``.
      max_iterations, tolerance: solver limits (IPOPT ``max_iter``/``tol``/``constr_viol_tol``,
        SNOPT ``Major iterations limit``/``Major optimality``/``Major feasibility tolerance``).
      print_level: IPOPT print level (0 silent).

    The cost ``−Σ_j log p(γ_j | χ, θ) / n`` (scaled by the number of samples so that the
    tolerances do not depend on it) and the constraint vector are ONE binding each; their
    gradients/Jacobians are JAX's (reverse mode for the cost, forward mode for the constraints,
    ``θ`` having few entries), jitted once. Drake hands IPOPT no Hessian (limited-memory BFGS).
    """
    if not isinstance(problem, ReferenceLearningProblem):
        raise TypeError(f"problem: expected a ReferenceLearningProblem, found {type(problem).__name__}")
    theta0 = problem.theta0 if theta0 is None else np.asarray(theta0, dtype=np.float64)
    if theta0.shape != problem.theta0.shape or not np.all(np.isfinite(theta0)):
        raise ValueError(f"theta0: expected a finite array of shape {problem.theta0.shape}, found {theta0}")
    n_data = problem.times.size

    def cost(theta):
        v, g = problem.cost_and_gradient(theta)
        return v / n_data, g / n_data

    counter = {"cost": 0, "constraints": 0}
    prog = MathematicalProgram()
    theta = prog.NewContinuousVariables(theta0.size, "theta")
    prog.AddCost(_autodiff_function(cost, counter, "cost", scalar=True), vars=theta)
    prog.AddConstraint(_autodiff_function(problem.constraints_and_jacobian, counter, "constraints", scalar=False),
                       lb=problem.constraint_lower, ub=problem.constraint_upper, vars=theta,
                       description="reference_trackability")
    prog.AddBoundingBoxConstraint(problem.theta_lower, problem.theta_upper, theta)
    prog.SetInitialGuess(theta, np.clip(theta0, problem.theta_lower, problem.theta_upper))

    options = SolverOptions()
    if solver == "ipopt":
        drake_solver = IpoptSolver()
        sid = IpoptSolver.id()
        options.SetOption(sid, "print_level", int(print_level))
        options.SetOption(sid, "max_iter", int(max_iterations))
        options.SetOption(sid, "tol", float(tolerance))
        options.SetOption(sid, "constr_viol_tol", float(tolerance))
        options.SetOption(sid, "mu_strategy", "adaptive")
        options.SetOption(sid, "mu_init", 1e-3)
    elif solver == "snopt":
        drake_solver = SnoptSolver()
        sid = SnoptSolver.id()
        options.SetOption(sid, "Major iterations limit", int(max_iterations))
        options.SetOption(sid, "Major optimality tolerance", float(tolerance))
        options.SetOption(sid, "Major feasibility tolerance", float(tolerance))
    else:
        raise ValueError(f"solver: expected 'ipopt' or 'snopt', found {solver!r}")
    if not drake_solver.available() or not drake_solver.enabled():
        raise RuntimeError(f"solver: {solver} is not available/enabled in this Drake build")

    start = time.perf_counter()
    result = drake_solver.Solve(prog, np.clip(theta0, problem.theta_lower, problem.theta_upper), options)
    solve_time = time.perf_counter() - start
    theta_star = np.asarray(result.GetSolution(theta), dtype=np.float64)
    details = result.get_solver_details()
    solver_status = int(getattr(details, "status", getattr(details, "info", -1)))
    return ConstrainedFit(
        theta=theta_star,
        gps=[jax.tree_util.tree_map(np.asarray, gp) for gp in problem.unpack(theta_star)],
        success=bool(result.is_success()),
        status=str(result.get_solution_result()).split(".")[-1],
        solver=solver,
        solver_status=solver_status,
        solve_time=solve_time,
        cost=float(problem.cost_and_gradient(theta_star)[0]),
        cost_evaluations=counter["cost"],
        constraint_evaluations=counter["constraints"],
        violations=problem.violations(theta_star),
        dense_violations=problem.violations(
            theta_star, np.linspace(problem.grid.min(), problem.grid.max(), 10 * problem.grid.size)),
    )


# --------------------------------------------------------------------------------------------
# The reference generator
# --------------------------------------------------------------------------------------------
class GPReferenceGenerator(LeafSystem):
    """The posterior mean of one GP per output as an MPC reference over the horizon.

    Seed: "Learning Task: Reference Generator for Trajectory Tracking" — ``y_r(τ) = g(τ; D)`` for
    ``τ ∈ [t_k, t_k + T]`` with ``T = horizon · period``; the time derivatives of the posterior
    mean are the flat-output derivatives, mapped to state and input references by ``Φ``, ``Ψ``.

    Args:
      gps: one trained :class:`drake_pigp.gp.GaussianProcess` per output (hyperparameters fixed
        from here on; e.g. ``ConstrainedFit.gps``).
      times, outputs: the data ``(n,)``, ``(n, n_y)``; the most recent ``window`` samples fill the
        data window.
      horizon, period: ``N`` and the MPC sampling period; samples at ``t + i·period``, ``i = 0..N``.
      order: highest derivative ``β`` on ``"reference_derivatives"`` (default ``flatness.order``,
        or 0 without flatness).
      flatness: optional :class:`~drake_pigp.models.reference.FlatnessMap`; adds the
        ``"state_reference"`` and ``"input_reference"`` ports.
      angle_states: indices of state components that are angles (the unicycle heading: ``(2,)``);
        they are unwrapped along the horizon so the reference has no ``2π`` jumps inside it.
      window: size ``W`` of the fixed data window (default ``n``); shapes stay static.
      update_period: if given, declare the ``"measurement"`` input port (``n_y``) and, every
        ``update_period`` seconds (first at ``update_offset``), append the measurement taken at
        that time to the window (the oldest sample drops out) — a *safe data update*: the
        hyperparameters stay fixed, only ``α = (K + σ²I)⁻¹(γ − m)`` is recomputed.
      safe_bounds: optional ``(y_box, x_box, u_box)`` (:class:`~drake_pigp.models.reference.Box`
        or None each) with ``safe_grid`` (times relative to the update time, e.g. one period):
        an update is accepted only if the updated reference satisfies them on that grid;
        otherwise the window is left unchanged and the rejection is counted.
      error_check: optional number ``R >= 2`` of recent samples: an update (with
        ``update_period``) is also rejected when it makes the reference predict the recent data
        worse: on the ``R`` samples before the new one (in both windows), the candidate's and the
        current reference's leave-one-out residuals ``y_i − μ₋ᵢ = α_i / [K⁻¹]_ii`` (Rasmussen &
        Williams 2006, eq. 5.12), each summed as ``Σ_ij (r_ij / σ_j)²`` (``σ_j`` the output's
        noise std). Accepted when ``e_candidate ≤ (1 + error_tolerance) e_current``: a sample
        that does not fit the recent motion (an outlier) spoils its neighbours' predictions.
      error_tolerance: the relative slack of that test (default 0: "does not grow").
      force_after: optional ``K >= 1``: after ``K`` consecutive updates rejected by the
        ``safe_bounds`` check (data the robot cannot follow, e.g. a breath faster than the
        velocity box), the next update that passes the ``error_check`` is accepted although the
        reference then leaves the trackable set: the reference follows the data instead of going
        stale, and only the controller's own constraints bound the motion (``None``, the
        default: never). Counted on ``"forced_updates"``.
      std_output: declare ``"reference_std"`` (needs ``update_period``): the posterior standard
        deviation of the latent reference at ``t + i·period`` (``i = 0..N``), computed at each
        update event for the window it keeps over the times until the next update, so the port
        reads a table.
      read_offset: if given (needs ``update_period``), the reference is *tabulated*: the ports
        are read at the times ``read_offset + k·period`` (an MPC's update times: its ``offset``),
        so each update (event or :meth:`add_data`) evaluates the posterior mean, ``Φ`` and ``Ψ``
        once for the window it keeps, at every such time until the next update plus a horizon,
        and a read at one of those times slices that table instead of evaluating the GPs (the
        same values up to rounding: the table's times are ``t_0 + m·period``). A read at any
        other time (a logger, a user's ``Eval``) evaluates directly, as without it.

    Context: the data window as discrete-state groups ``"window_times"`` ``χ`` (W),
    ``"window_outputs"`` ``γ`` (W n_y, output-major), ``"weights"`` ``α`` (n_y W) and
    ``"data_updates"`` ``[accepted, rejected]``; with ``std_output`` the table ``[t_u, std (M n_y)]``
    of the last update; with ``read_offset`` the table ``[t_0, D, x_ref, u_ref]`` of the last
    update (its rows at ``t_0 + m·period``; the heading unwrapped when read); with ``update_period`` also the non-finite-input
    policy's ``nonfinite_count`` (:mod:`drake_pigp.systems._protocol`): an update whose
    measurement is non-finite is skipped (the window holds) and the steps with a non-finite
    measurement are counted.

    Ports (all outputs depend on time and the data window only):
      ``"reference"``: ``((N+1) n_y,)`` stage-major ``y_r(t), y_r(t+h), …, y_r(t+Nh)`` — the MPC's
        ``"reference"`` port layout.
      ``"reference_derivatives"``: ``((β+1)(N+1) n_y,)``, order-major: entry
        ``[k (N+1) n_y + i n_y + j] = d^k m⁺_j/dt^k (t + i h)``.
      ``"state_reference"``: ``((N+1) n_x,)`` stage-major ``Φ`` (with ``flatness``).
      ``"input_reference"``: ``(N n_u,)`` stage-major ``Ψ`` at ``i = 0..N−1`` (the MPC's
        ``"input_reference"`` layout).
      ``"data_status"``: ``[accepted_updates, rejected_updates]``.
      ``"reference_std"`` (with ``std_output``): ``((N+1) n_y,)`` stage-major posterior std.
      ``"status"`` (with ``update_period``): ``[nonfinite, count]`` of the ``"measurement"`` input.
      ``"forced_updates"`` (with ``force_after``): ``[forced, streak]``: the updates accepted by
        ``force_after`` and the current run of consecutive ``safe_bounds`` rejections.
      ``"update_time"`` (with ``update_period``): ``[wall_s, cpu_s]`` of the last update event
        (``time.perf_counter``, ``time.process_time``): the checks, the factors and the tables
        cost their time once per update, not per read.

    Per evaluation: one jitted call (closed-form derivative cross-covariances of the kernel,
    ``∂^k_t k(t, χ) α``), compiled once in the constructor; it is a cache entry of the Context
    (prerequisites: time, the window and the table), so the ports share one evaluation. With
    ``read_offset`` a read at a tabulated time costs a slice (the breathing MPC's reference
    evaluation: one jitted call per 4 ms step before, one per 80 ms data update with it).
    """

    def __init__(self, gps, times, outputs, *, horizon: int, period: float, order: int | None = None,
                 flatness: FlatnessMap | None = None, angle_states=(), window: int | None = None,
                 update_period: float | None = None, update_offset: float = 0.0,
                 safe_bounds=None, safe_grid=None, error_check: int | None = None,
                 error_tolerance: float = 0.0, std_output: bool = False,
                 read_offset: float | None = None, force_after: int | None = None):
        super().__init__()
        gps = list(gps) if isinstance(gps, (list, tuple)) else [gps]
        for j, gp in enumerate(gps):
            if not (hasattr(gp, "condition") and hasattr(gp, "kernel") and hasattr(gp, "mean")):
                raise TypeError(f"gps[{j}]: expected a GaussianProcess, found {type(gp).__name__}")
        ny = len(gps)
        if flatness is not None:
            if not isinstance(flatness, FlatnessMap):
                raise TypeError(f"flatness: expected a FlatnessMap or None, found {type(flatness).__name__}")
            if flatness.num_outputs != ny:
                raise ValueError(f"flatness: expected {ny} outputs (one per GP), found {flatness.num_outputs}")
        times = np.asarray(times, dtype=np.float64)
        outputs = np.asarray(outputs, dtype=np.float64)
        if outputs.ndim == 1 and ny == 1:
            outputs = outputs[:, None]
        if times.ndim != 1 or times.size < 1:
            raise ValueError(f"times: expected shape (n,) with n >= 1, found shape {times.shape}")
        if outputs.shape != (times.size, ny):
            raise ValueError(f"outputs: expected shape ({times.size}, {ny}), found shape {outputs.shape}")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(outputs))):
            raise ValueError("times/outputs: expected finite values, found NaN or inf")
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon: expected a positive integer, found {horizon!r}")
        if not (np.isscalar(period) and np.isfinite(period) and period > 0):
            raise ValueError(f"period: expected a positive number of seconds, found {period!r}")
        if order is None:
            order = flatness.order if flatness is not None else 0
        if not isinstance(order, (int, np.integer)) or order < 0:
            raise ValueError(f"order: expected a non-negative integer, found {order!r}")
        if flatness is not None and order < flatness.order:
            raise ValueError(f"order: the flatness map needs β = {flatness.order} derivatives, found order={order}")
        window = times.size if window is None else window
        if not isinstance(window, (int, np.integer)) or not 1 <= window <= times.size:
            raise ValueError(f"window: expected an integer in [1, {times.size}] (the data size), found {window!r}")
        angle_states = tuple(int(i) for i in angle_states)
        if flatness is not None and any(not 0 <= i < flatness.num_states for i in angle_states):
            raise ValueError(f"angle_states: expected indices in [0, {flatness.num_states}), found {angle_states}")
        if angle_states and flatness is None:
            raise ValueError("angle_states: needs a flatness map (they index the state reference)")

        self.gps, self.flatness, self.num_outputs = gps, flatness, ny
        self.horizon, self.period, self.order, self.window = int(horizon), float(period), int(order), int(window)
        self.angle_states = angle_states
        self.update_period, self.update_offset = update_period, float(update_offset)
        self.safe_bounds, self.safe_grid = safe_bounds, safe_grid
        N, W = self.horizon, self.window
        self._offsets = self.period * np.arange(N + 1)

        def evaluate(ts, X, alpha):
            cols = []
            for j, gp in enumerate(gps):
                cols.append(jnp.stack([gp.mean.derivative(ts, k) + gp.kernel.derivative_gram(ts, X, k, 0) @ alpha[j]
                                       for k in range(self.order + 1)]))
            D = jnp.stack(cols, axis=-1)                                   # (β+1, m, n_y)
            if flatness is None:
                return D, None, None
            Dm = jnp.moveaxis(D, 0, 1)
            return D, flatness.state(Dm), flatness.input(Dm)

        self._evaluate = jax.jit(evaluate)

        def factors(X, Y):
            """Cholesky factors ``L_j`` (n_y, W, W) and weights ``α_j`` (n_y, W) of the window."""
            Ls, alphas = [], []
            for j, gp in enumerate(gps):
                K = gp.kernel.gram(X) + gp.noise ** 2 * jnp.eye(X.shape[0])
                L = jax.lax.linalg.cholesky(K, symmetrize_input=False)
                r = Y[:, j] - gp.mean._batch(X[:, None])
                Ls.append(L)
                alphas.append(jax.scipy.linalg.cho_solve((L, True), r))
            return jnp.stack(Ls), jnp.stack(alphas)

        def latent_std(ts, X, Ls):
            """Posterior std of each output's latent reference at ``ts``: (m, n_y)."""
            cols = []
            for j, gp in enumerate(gps):
                V = jax.scipy.linalg.solve_triangular(Ls[j], gp.kernel.gram(X, ts), lower=True)
                cols.append(jnp.sqrt(jnp.maximum(gp.kernel.diag(ts) - jnp.sum(V * V, axis=0), 0.0)))
            return jnp.stack(cols, axis=-1)

        self._factors = jax.jit(factors)
        self._latent_std = jax.jit(latent_std)

        # --- safe-update check ---------------------------------------------------------------
        self._safe = None
        if safe_bounds is not None:
            from drake_pigp.models.reference import Box

            if flatness is None:
                raise ValueError("safe_bounds: needs a flatness map (𝒳 and 𝒰 are checked through Φ, Ψ)")
            try:
                yb, xb, ub = safe_bounds
            except (TypeError, ValueError):
                raise TypeError("safe_bounds: expected a (y_bounds, x_bounds, u_bounds) triple") from None
            boxes = (Box.make(yb, ny, "safe_bounds[0]"), Box.make(xb, flatness.num_states, "safe_bounds[1]"),
                     Box.make(ub, flatness.num_inputs, "safe_bounds[2]"))
            grid = np.asarray(safe_grid if safe_grid is not None else self._offsets, dtype=np.float64)
            if grid.ndim != 1 or grid.size < 1 or not np.all(np.isfinite(grid)):
                raise ValueError(f"safe_grid: expected a finite (m,) array, found shape {grid.shape}")
            self._safe = (boxes, grid)

        # --- the recent-error test and the std table (optional) -----------------------------------
        if error_check is not None:
            if update_period is None:
                raise ValueError("error_check: needs update_period (it tests the online updates)")
            if not isinstance(error_check, (int, np.integer)) or not 2 <= error_check <= W:
                raise ValueError(f"error_check: expected an integer in [2, {W}] (the window), found {error_check!r}")
        if not (np.isscalar(error_tolerance) and np.isfinite(error_tolerance) and error_tolerance >= 0):
            raise ValueError(f"error_tolerance: expected a finite number >= 0, found {error_tolerance!r}")
        if std_output and update_period is None:
            raise ValueError("std_output: needs update_period (the table is refreshed by the update events)")
        self.error_check, self.error_tolerance = error_check, float(error_tolerance)
        self.std_output = bool(std_output)
        if read_offset is not None:
            if update_period is None:
                raise ValueError("read_offset: needs update_period (the table is refreshed by the updates)")
            if not (np.isscalar(read_offset) and np.isfinite(read_offset)):
                raise ValueError(f"read_offset: expected a finite number of seconds or None, found {read_offset!r}")
        self.read_offset = None if read_offset is None else float(read_offset)
        if force_after is not None:
            if safe_bounds is None:
                raise ValueError("force_after: needs safe_bounds (it overrides their check)")
            if isinstance(force_after, bool) or not isinstance(force_after, (int, np.integer)) or force_after < 1:
                raise ValueError(f"force_after: expected a positive integer or None, found {force_after!r}")
        self.force_after = None if force_after is None else int(force_after)

        # --- the data window: one discrete-state group per quantity
        X0, Y0 = times[-W:], outputs[-W:]
        alpha0 = self._alphas(X0, Y0)
        self._times_index = self.DeclareDiscreteState(X0)                      # χ (W)
        self._outputs_index = self.DeclareDiscreteState(Y0.T.reshape(-1))      # γ (W n_y), output-major
        self._weights_index = self.DeclareDiscreteState(alpha0.reshape(-1))    # α (n_y W)
        self._updates_index = self.DeclareDiscreteState(np.zeros(2))           # [accepted, rejected]
        self._groups = (self._times_index, self._outputs_index, self._weights_index, self._updates_index)
        self._std_index = None
        if self.std_output:
            steps = int(np.ceil(float(update_period) / self.period - 1e-9))
            self._std_offsets = self.period * np.arange(steps + N + 1)       # τ_m after the update
            t_u0 = float(update_offset) - float(update_period)
            table0 = self._std_table(X0, self.window_factors(X0, Y0)[0], t_u0)
            self._std_index = self.DeclareDiscreteState(np.concatenate([[t_u0], table0.reshape(-1)]))
        self._forced_index = None
        if self.force_after is not None:
            self._forced_index = self.DeclareDiscreteState(np.zeros(2))      # [forced, streak]
        self._table_index = None
        if self.read_offset is not None:
            # reads at t_0 + m·period, m = 0 .. floor(update_period / period), each N + 1 rows
            self._table_rows = int(np.floor(float(update_period) / self.period + 1e-9)) + 1 + N
            t_u0 = float(update_offset) - float(update_period)
            self._table_index = self.DeclareDiscreteState(self._reference_table(X0, alpha0, t_u0))
        window = {self.discrete_state_ticket(i) for i in (self._times_index, self._weights_index)}
        if self._table_index is not None:
            window.add(self.discrete_state_ticket(self._table_index))
        self._evaluation = self.DeclareCacheEntry(
            "reference evaluation (D, x_ref, u_ref)",
            ValueProducer(allocate=lambda: Value[object](None), calc=self._calc_evaluation),
            {self.time_ticket()} | window)

        deps = {self._evaluation.ticket()}
        self.DeclareVectorOutputPort("reference", (N + 1) * ny, self._calc_reference, prerequisites_of_calc=deps)
        self.DeclareVectorOutputPort("reference_derivatives", (self.order + 1) * (N + 1) * ny,
                                     self._calc_derivatives, prerequisites_of_calc=deps)
        if flatness is not None:
            self.DeclareVectorOutputPort("state_reference", (N + 1) * flatness.num_states,
                                         self._calc_state_reference, prerequisites_of_calc=deps)
            self.DeclareVectorOutputPort("input_reference", N * flatness.num_inputs,
                                         self._calc_input_reference, prerequisites_of_calc=deps)
        if self.std_output:
            self.DeclareVectorOutputPort("reference_std", (N + 1) * ny, self._calc_std,
                                         prerequisites_of_calc={self.time_ticket(),
                                                                self.discrete_state_ticket(self._std_index)})
        self.DeclareVectorOutputPort("data_status", 2, self._calc_data_status,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._updates_index)})
        if self._forced_index is not None:
            self.DeclareVectorOutputPort(
                "forced_updates", 2, lambda context, output: output.SetFromVector(
                    context.get_discrete_state(self._forced_index).get_value()),
                prerequisites_of_calc={self.discrete_state_ticket(self._forced_index)})
        self._measurement_port = self._policy = None
        if update_period is not None:
            if not (np.isscalar(update_period) and np.isfinite(update_period) and update_period > 0):
                raise ValueError(f"update_period: expected a positive number of seconds, found {update_period!r}")
            self._measurement_port = self.DeclareVectorInputPort("measurement", ny)
            self._update_time_index = self.DeclareDiscreteState(np.zeros(2))  # [wall_s, cpu_s]
            self.DeclareVectorOutputPort(
                "update_time", 2, lambda context, output: output.SetFromVector(
                    context.get_discrete_state(self._update_time_index).get_value()),
                prerequisites_of_calc={self.discrete_state_ticket(self._update_time_index)})
            self.DeclarePeriodicDiscreteUpdateEvent(float(update_period), float(update_offset), self._on_update)
            self._policy = NonFinitePolicy(self, [self._measurement_port], hold_inputs=False)
            self._policy.declare_status_port()
        # compile once here, not in the first simulation step
        self._evaluate(jnp.asarray(self._offsets), jnp.asarray(X0), jnp.asarray(alpha0))

    # --- data window ---------------------------------------------------------------------------
    def _alphas(self, X, Y):
        """``α_j = (K_j + σ_j² I)⁻¹ (γ_j − m_j(χ))`` with the FIXED hyperparameters, (n_y, W)."""
        return np.stack([np.asarray(gp.condition(X, Y[:, j]).alpha) for j, gp in enumerate(self.gps)])

    def window_factors(self, X, Y):
        """``(L (n_y, W, W), α (n_y, W))`` of the window with the fixed hyperparameters: one jitted
        call; if a factor is not finite (an ill-conditioned window) the library's
        ``GaussianProcess.condition`` and its jitter policy (which raises with the condition
        number) take over."""
        Ls, alphas = (np.asarray(a) for a in self._factors(jnp.asarray(X), jnp.asarray(Y)))
        if not (np.all(np.isfinite(Ls)) and np.all(np.isfinite(alphas))):
            posts = [gp.condition(X, Y[:, j]) for j, gp in enumerate(self.gps)]
            Ls = np.stack([np.asarray(p.L) for p in posts])
            alphas = np.stack([np.asarray(p.alpha) for p in posts])
        return Ls, alphas

    def _std_table(self, X, Ls, t_u):
        """Latent posterior std ``(M, n_y)`` at ``t_u + τ_m`` (the std table of the update at ``t_u``)."""
        return np.asarray(self._latent_std(jnp.asarray(t_u + self._std_offsets), jnp.asarray(X), jnp.asarray(Ls)))

    def _reference_table(self, X, alpha, t_u):
        """``[t_0, D, x_ref, u_ref]`` flattened: the evaluation at ``t_0 + m·period``,
        ``m < M``, ``t_0`` the first read time ``read_offset + k·period`` at or after ``t_u``."""
        k = np.ceil((t_u - self.read_offset) / self.period - 1e-9)
        t0 = self.read_offset + k * self.period
        D, xs, us = self._evaluate(jnp.asarray(t0 + self.period * np.arange(self._table_rows)),
                                   jnp.asarray(X), jnp.asarray(alpha))
        parts = [np.array([t0]), np.asarray(D).reshape(-1)]
        if xs is not None:
            parts += [np.asarray(xs).reshape(-1), np.asarray(us).reshape(-1)]
        return np.concatenate(parts)

    def _tabulated(self, context):
        """The evaluation at the context's time sliced from the table, or None when the time is
        not one of the table's (then the caller evaluates directly)."""
        value = context.get_discrete_state(self._table_index).get_value()
        m = (context.get_time() - value[0]) / self.period
        k = int(np.rint(m))
        N, M = self.horizon, self._table_rows
        if not (abs(m - k) <= 1e-6 and 0 <= k and k + N < M):
            return None
        ny, beta = self.num_outputs, self.order + 1
        size_d = beta * M * ny
        D = value[1:1 + size_d].reshape(beta, M, ny)[:, k:k + N + 1]
        if self.flatness is None:
            return D, None, None
        nx, nu = self.flatness.num_states, self.flatness.num_inputs
        xs = value[1 + size_d:1 + size_d + M * nx].reshape(M, nx)[k:k + N + 1].copy()
        us = value[1 + size_d + M * nx:].reshape(M, nu)[k:k + N]
        for i in self.angle_states:
            xs[:, i] = np.unwrap(xs[:, i])
        return D, xs, us

    def recent_error(self, Ls, alphas, count, skip=0):
        """``Σ_ij (r_ij / σ_j)²`` of leave-one-out residuals on ``count`` recent window samples,
        the last ``skip`` samples left out of the sum.

        Leave-one-out residuals ``r_i = α_i / [K⁻¹]_ii`` (Rasmussen & Williams 2006, eq. 5.12);
        ``[K⁻¹]_ii`` of the trailing samples comes from the trailing block of the Cholesky factor
        alone (``L⁻¹`` is lower triangular: its trailing block is the inverse of ``L``'s).
        """
        import scipy.linalg

        size = count + skip
        total = 0.0
        for j, gp in enumerate(self.gps):
            Linv = scipy.linalg.solve_triangular(Ls[j][-size:, -size:], np.eye(size), lower=True)
            r = alphas[j][-size:] / np.sum(Linv ** 2, axis=0)
            total += float(np.sum(r[:count] ** 2)) / float(gp.noise) ** 2
        return total

    def _window(self, context):
        """``(χ (W,), γ (W, n_y), α (n_y, W), [accepted, rejected])`` of ``context`` (views)."""
        ny, W = self.num_outputs, self.window
        X, Y, alpha, updates = (context.get_discrete_state(i).get_value() for i in self._groups)
        return X, Y.reshape(ny, W).T, alpha.reshape(ny, W), updates

    def window_data(self, context):
        """``(χ (W,), γ (W, n_y))`` in the context's data window."""
        X, Y, _, _ = self._window(context)
        return X.copy(), Y.copy()

    def weights(self, context):
        """``α`` (n_y, W) of the context's data window (fixed hyperparameters)."""
        return self._window(context)[2].copy()

    def _candidate(self, context, t, y):
        """The window ``(χ, γ, α)`` after appending ``(t, y)``, or None if the safety check rejects it."""
        X, Y, _, _ = self._window(context)
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        if y.shape != (self.num_outputs,) or not np.all(np.isfinite(y)):
            raise ValueError(f"y: expected {self.num_outputs} finite outputs, found {y}")
        if not np.isfinite(t):
            raise ValueError(f"t: expected a finite time, found {t}")
        Xn = np.concatenate([X[1:], [float(t)]])
        Yn = np.concatenate([Y[1:], y[None, :]])
        alpha_n = self._alphas(Xn, Yn)
        if self._safe is not None:
            (yb, xb, ub), grid = self._safe
            D, xs, us = self._evaluate(jnp.asarray(t + grid), jnp.asarray(Xn), jnp.asarray(alpha_n))
            ys = np.asarray(D)[0]
            if max(yb.violation(ys), xb.violation(np.asarray(xs)), ub.violation(np.asarray(us))) > 0.0:
                return None
        return Xn, Yn.T.reshape(-1), alpha_n.reshape(-1)

    def _apply(self, context, candidate, vectors):
        """Write ``candidate`` (or count its rejection) into ``vectors(index) -> BasicVector``."""
        updates = self._window(context)[3].copy()
        if candidate is None:
            updates[1] += 1.0
        else:
            updates[0] += 1.0
            for index, value in zip(self._groups, candidate):
                vectors(index).SetFromVector(value)
        vectors(self._updates_index).SetFromVector(updates)
        return candidate is not None

    def add_data(self, context, t: float, y) -> bool:
        """Safe data update on ``context``: append ``(t, y)`` to the window (the oldest drops out),
        recompute ``α`` with the fixed hyperparameters. Returns False (window unchanged) when the
        ``safe_bounds`` check or the ``error_check`` rejects the update. A non-finite ``y`` or ``t`` raises ``ValueError``."""
        return self._update_on(context, float(t), y, context.get_mutable_discrete_state)

    def _update_on(self, context, t, y, vectors) -> bool:
        """The whole update (checks, window, std table) written through ``vectors``; accepted?"""
        if self.error_check is None and not self.std_output and self.force_after is None:
            candidate = self._candidate(context, t, y)
            self._apply(context, candidate, vectors)
            if self._table_index is not None:
                X, _, alpha, _ = self._window(context)
                Xk, alpha_k = (X, alpha) if candidate is None else (candidate[0], candidate[2].reshape(alpha.shape))
                vectors(self._table_index).SetFromVector(self._reference_table(Xk, alpha_k, t))
            return candidate is not None
        X, Y, _, _ = self._window(context)
        y = np.asarray(y, dtype=np.float64).reshape(-1)
        if y.shape != (self.num_outputs,) or not np.all(np.isfinite(y)) or not np.isfinite(t):
            raise ValueError(f"(t, y): expected a finite time and {self.num_outputs} finite outputs, found {t}, {y}")
        Xn = np.concatenate([X[1:], [float(t)]])
        Yn = np.concatenate([Y[1:], y[None, :]])
        Ls_n, alpha_n = self.window_factors(Xn, Yn)
        trackable = True
        if self._safe is not None:
            (yb, xb, ub), grid = self._safe
            D, xs, us = self._evaluate(jnp.asarray(t + grid), jnp.asarray(Xn), jnp.asarray(alpha_n))
            trackable = max(yb.violation(np.asarray(D)[0]), xb.violation(np.asarray(xs)),
                            ub.violation(np.asarray(us))) <= 0.0
        forced = streak = 0.0
        if self._forced_index is not None:
            forced, streak = context.get_discrete_state(self._forced_index).get_value()
        accept = trackable or (self._forced_index is not None and streak >= self.force_after)
        current = None
        if accept and self.error_check is not None:
            current = self.window_factors(X, Y)
            # the same R samples before the new one, each predicted without itself
            e_new = self.recent_error(Ls_n, alpha_n, self.error_check, skip=1)
            e_cur = self.recent_error(*current, self.error_check)
            accept = e_new <= (1.0 + self.error_tolerance) * e_cur
        candidate = (Xn, Yn.T.reshape(-1), alpha_n.reshape(-1)) if accept else None
        self._apply(context, candidate, vectors)
        if self._forced_index is not None:
            vectors(self._forced_index).SetFromVector(
                [forced + float(accept and not trackable), 0.0 if trackable or accept else streak + 1.0])
        if self.std_output:
            if accept:
                Xk, Ls = Xn, Ls_n
            else:
                Xk, Ls = X, (current if current is not None else self.window_factors(X, Y))[0]
            vectors(self._std_index).SetFromVector(np.concatenate([[t], self._std_table(Xk, Ls, t).reshape(-1)]))
        if self._table_index is not None:
            Xk, alpha_k = (Xn, alpha_n) if accept else (X, self._window(context)[2])
            vectors(self._table_index).SetFromVector(self._reference_table(Xk, alpha_k, t))
        return accept

    def _on_update(self, context, discrete_state):
        t0, c0 = time.perf_counter(), time.process_time()
        y = self._measurement_port.Eval(context)
        if not all_finite(y):  # the non-finite-input policy: the window holds (counted per step)
            return EventStatus.DidNothing()
        self._update_on(context, context.get_time(), y, discrete_state.get_mutable_vector)
        discrete_state.get_mutable_vector(self._update_time_index).SetFromVector(
            [time.perf_counter() - t0, time.process_time() - c0])
        return EventStatus.Succeeded()

    # --- evaluation ------------------------------------------------------------------------------
    def evaluate(self, t: float, X, alpha):
        """``(D (β+1, N+1, n_y), x_ref (N+1, n_x) | None, u_ref (N, n_u) | None)`` at ``t + i·period``."""
        D, xs, us = self._evaluate(jnp.asarray(t + self._offsets), jnp.asarray(X), jnp.asarray(alpha))
        D = np.asarray(D)
        if xs is None:
            return D, None, None
        xs = np.array(xs)
        for i in self.angle_states:
            xs[:, i] = np.unwrap(xs[:, i])
        return D, xs, np.asarray(us)[: self.horizon]

    def _calc_evaluation(self, context, abstract):
        value = self._tabulated(context) if self._table_index is not None else None
        if value is None:
            X, _, alpha, _ = self._window(context)
            value = self.evaluate(context.get_time(), X, alpha)
        abstract.set_value(value)

    def _evaluated(self, context):
        return self._evaluation.Eval(context)

    def _calc_reference(self, context, output):
        output.SetFromVector(self._evaluated(context)[0][0].reshape(-1))

    def _calc_derivatives(self, context, output):
        output.SetFromVector(self._evaluated(context)[0].reshape(-1))

    def _calc_state_reference(self, context, output):
        output.SetFromVector(self._evaluated(context)[1].reshape(-1))

    def _calc_input_reference(self, context, output):
        output.SetFromVector(self._evaluated(context)[2].reshape(-1))

    def _calc_std(self, context, output):
        value = context.get_discrete_state(self._std_index).get_value()
        table = value[1:].reshape(-1, self.num_outputs)
        start = int(round((context.get_time() - value[0]) / self.period))
        rows = np.clip(start + np.arange(self.horizon + 1), 0, table.shape[0] - 1)
        output.SetFromVector(table[rows].reshape(-1))

    def _calc_data_status(self, context, output):
        output.SetFromVector(self._window(context)[3])
