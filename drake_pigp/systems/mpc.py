"""Model predictive control as a periodic discrete-update Drake ``LeafSystem``.

Seed ``000_c2f4b77adebde257.txt``, "Model-based Control: Model Predictive Control": at every
sampling instant ``t_k`` the controller measures ``x_k``, solves the finite-horizon OCP from it,
applies ``u(t) = u_{0|k}`` for ``t in [t_k, t_{k+1})`` and shifts the horizon.

The problem and its solution are not here: the OCP is data
(:class:`~drake_pigp.control.OptimalControlProblem`) and a strategy
(:class:`~drake_pigp.control.SparseQP`, :class:`~drake_pigp.control.CondensedQP`,
:class:`~drake_pigp.control.RealTimeIteration`, :class:`~drake_pigp.control.FullNLP`) solves
it. This system only reads the ports, calls the strategy, falls back when it fails and keeps
in its Context what carries over from one step to the next: the applied input, the status,
the previous plan (the fallback, and the strategy's ``guess``: warm start, RTI's linearisation
point) and the steps since that plan was made.

``delay_compensation=True``: a discrete plant sampled at the same instants reads the
controller's output *before* the controller updates (Drake evaluates all discrete updates of an
instant from the pre-update state), so the input computed at ``t_k`` acts from ``t_{k+1}``. The
controller then predicts ``x_{k+1} = f(x_k, u_applied)`` and solves the OCP from it; reference
stage 0 then belongs to ``t_{k+1}``. This is the usual computational-delay compensation.

When a solve fails (infeasible, iteration limit, non-finite numbers, or the solver raised) the
controller applies the shifted previous plan (fallback level 1); when that is used up or missing,
the first input of a *relaxed* problem if ``relaxed_strategy`` gives one or more (level 4: the
same OCP with some constraints left out, the input box kept, e.g. first without the output rows,
then without the state box either; tried in order, the first that solves is applied: a
closed-loop law that brings a state that left its box back, where a constant input cannot), and
otherwise, or when they fail too, the saturated safe input (level 2). A non-finite value on an
input port (the project's non-finite policy) holds the previous input
(``MpcStatus.NON_FINITE_INPUT``, level 3) and counts the step. The simulation goes on; the
``"status"`` port says what happened and counts the failed solves.

``solve_at_initialization=True``: the OCP is solved once, cold (the strategy's first-step
iterations; a JAX model compiles its functions here), in an initialization event
(``Simulator.Initialize``) from the ports' values at the initial time, and that plan goes to the
Context as the previous plan, marked as made for the first update (it is not shifted). The first
periodic update is then an ordinary warm step, and the cold solve's cost is not one of the
controller's periodic steps.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ..control import OptimalControlProblem, Strategy, choose_strategy, discretize
from ..control.dynamics import as_dynamics, discretize_dynamics
from ..control.strategy import NON_FINITE_SOLUTION, OcpSolution

__all__ = ["ModelPredictiveController", "MpcStatus", "discretize"]

_log = logging.getLogger("drake_pigp.systems")


class MpcStatus:
    """Layout of the ``"status"`` output port:
    ``[code, solve_time_s, iterations, fallback_level, qp_solves, non_finite_count, cpu_time_s,
    fallback_count, input_time_s, input_cpu_time_s]``.

    ``code`` is Drake's ``SolutionResult`` as an int (0 = solved, -2 infeasible, -6 iteration
    limit, ...), ``NOT_RUN`` before the first update, or ``NON_FINITE_INPUT`` on a step whose
    inputs held a NaN or an infinity (no solve; the previous input is held). ``fallback_level``:
    0 = the fresh optimal input, 1 = the shifted previous plan, 2 = the saturated safe input,
    3 = the previous input held, 4 = the relaxed problem's first input (tried between levels 1
    and 2, module docstring). ``qp_solves``: how many programs went to the
    inequality-constrained solver (OSQP/Clarabel/...) this step; on the condensed path a block
    whose unconstrained minimiser is feasible needs none, so 0 means no constraint was active
    anywhere in the plan. ``non_finite_count``: steps with a non-finite input so far.
    ``solve_time_s`` is the wall time of the whole update, ``cpu_time_s`` its process CPU time
    (``time.process_time``): on a shared machine the wall time also counts waiting for a core.
    ``fallback_count``: steps so far whose solve failed (fallback levels 1, 2 and 4).
    ``input_time_s``, ``input_cpu_time_s``: the part of ``solve_time_s`` and ``cpu_time_s``
    spent evaluating the input ports, i.e. the upstream systems computing this instant's state
    and references where no other system had asked for them first (Drake caches port values:
    which reader pays depends on the event order); the controller's own time is the
    difference.
    """

    CODE, SOLVE_TIME, ITERATIONS, FALLBACK, QP_SOLVES, NON_FINITE_COUNT, CPU_TIME, \
        FALLBACK_COUNT, INPUT_TIME, INPUT_CPU_TIME = range(10)
    SIZE = 10
    NOT_RUN = 1.0
    NON_FINITE_INPUT = 2.0
    SOLVED, SHIFTED_PLAN, SAFE_INPUT, HELD_INPUT, RELAXED_PLAN = 0, 1, 2, 3, 4


class ModelPredictiveController(LeafSystem):
    """Tracking MPC: ``"state"`` (+ ``"reference"``, ``"input_reference"``) in; ``"u"``,
    ``"status"`` (:class:`MpcStatus`), ``"predicted_trajectory"`` out (state output ports: no
    direct feedthrough).

    Args:
        ocp: the :class:`~drake_pigp.control.OptimalControlProblem`; its ``period`` is the
            update period.
        strategy: a :class:`~drake_pigp.control.Strategy` built on ``ocp``, or ``None`` for
            :func:`~drake_pigp.control.choose_strategy` ``(ocp)``.
        input_reference: declare the ``"input_reference"`` port (``N nu``); otherwise ``u_ref = 0``.
        safe_input: the level-2 fallback input (default 0), saturated to ``ocp.u_bounds``.
        delay_compensation: solve from the predicted ``f(x_k, u_applied)`` (module docstring).
        initial_input: the input held before the first update (default: the safe input).
        offset: time of the first update (s).
        solve_at_initialization: solve the OCP once in an initialization event and keep that plan
            in the Context as the first update's warm start (module docstring).
        relaxed_strategy: ``None``, a :class:`~drake_pigp.control.Strategy` on the same
            problem with constraints left out (e.g.
            ``choose_strategy(ocp.replace(y_bounds=None))``), or a sequence of them, tried in
            order: the fallback after the shifted plan (level 4, module docstring).

    Ports: ``"state"`` ``(nx,)``, ``"reference"`` ``((N+1) ny,)`` stage-major, optional
    ``"input_reference"`` ``(N nu,)``; ``"u"`` ``(nu,)``, ``"status"`` ``(MpcStatus.SIZE,)``,
    ``"predicted_trajectory"`` ``((N+1) nx,)``. :meth:`from_dynamics` builds the OCP and picks
    the strategy in one call.
    """

    def __init__(self, ocp, strategy=None, *, input_reference=False, safe_input=None,
                 delay_compensation=False, initial_input=None, offset=0.0,
                 solve_at_initialization=False, relaxed_strategy=None):
        super().__init__()
        if not isinstance(ocp, OptimalControlProblem):
            raise TypeError(f"ocp: expected an OptimalControlProblem, found {type(ocp).__name__}")
        if strategy is None:
            strategy = choose_strategy(ocp)
        if not isinstance(strategy, Strategy):
            raise TypeError(f"strategy: expected a drake_pigp.control.Strategy, found "
                            f"{type(strategy).__name__}")
        if strategy.ocp is not ocp:
            raise ValueError("strategy: expected a strategy built on this ocp, found one built "
                             "on another problem")
        if not np.isfinite(offset):
            raise ValueError(f"offset: expected a finite time, found {offset}")
        relaxed = () if relaxed_strategy is None else (
            (relaxed_strategy,) if isinstance(relaxed_strategy, Strategy)
            else tuple(relaxed_strategy) if isinstance(relaxed_strategy, (list, tuple)) else None)
        if relaxed is None or not all(isinstance(r, Strategy) for r in relaxed):
            raise TypeError("relaxed_strategy: expected None, a drake_pigp.control.Strategy or a "
                            f"sequence of them, found {relaxed_strategy!r}")
        for r in (r.ocp for r in relaxed):
            same = (r.num_states, r.num_inputs, r.num_outputs, r.horizon, r.period) == (
                ocp.num_states, ocp.num_inputs, ocp.num_outputs, ocp.horizon, ocp.period)
            if not same:
                raise ValueError("relaxed_strategy: expected a strategy on a problem of the same "
                                 f"sizes, horizon and period as ocp ({ocp!r}), found one on {r!r}")
        self.ocp, self.strategy, self.relaxed_strategy = ocp, strategy, relaxed
        self.input_reference = bool(input_reference)
        self.delay_compensation = bool(delay_compensation)
        self.offset = float(offset)
        self.solve_at_initialization = bool(solve_at_initialization)
        nx, nu, ny, N = ocp.num_states, ocp.num_inputs, ocp.num_outputs, ocp.horizon
        u_lo, u_hi = ocp.u_bounds.lower, ocp.u_bounds.upper
        safe = np.zeros(nu) if safe_input is None else np.asarray(safe_input, dtype=float)
        if safe.shape != (nu,) or not np.all(np.isfinite(safe)):
            raise ValueError(f"safe_input: expected finite values of shape ({nu},), found "
                             f"{safe.shape}")
        self.safe_input = np.clip(safe, u_lo, u_hi)
        init_u = self.safe_input if initial_input is None else np.asarray(initial_input, float)
        if init_u.shape != (nu,) or not np.all(np.isfinite(init_u)):
            raise ValueError(f"initial_input: expected finite values of shape ({nu},), found "
                             f"{init_u.shape}")
        self.initial_input = init_u

        self._state_port = self.DeclareVectorInputPort("state", nx)
        self._ref_port = self.DeclareVectorInputPort("reference", (N + 1) * ny)
        self._uref_port = (self.DeclareVectorInputPort("input_reference", N * nu)
                           if self.input_reference else None)
        status0 = np.zeros(MpcStatus.SIZE)
        status0[MpcStatus.CODE] = MpcStatus.NOT_RUN
        self._g_u = self.DeclareDiscreteState(BasicVector(init_u))
        self._g_status = self.DeclareDiscreteState(BasicVector(status0))
        self._g_xplan = self.DeclareDiscreteState((N + 1) * nx)
        # input plan, then [steps since the plan was computed (-1: made at initialization for the
        # first update), plan valid]
        self._g_uplan = self.DeclareDiscreteState(N * nu + 2)
        self.DeclareStateOutputPort("u", self._g_u)
        self.DeclareStateOutputPort("status", self._g_status)
        self.DeclareStateOutputPort("predicted_trajectory", self._g_xplan)
        self.DeclarePeriodicDiscreteUpdateEvent(ocp.period, self.offset, self._update)
        if self.solve_at_initialization:
            self.DeclareInitializationDiscreteUpdateEvent(self._initial_plan)

    @classmethod
    def from_dynamics(cls, dynamics, num_states, num_inputs, horizon, period, Q, R, *,
                      continuous=False, rk4_substeps=1, method="auto", formulation="auto",
                      solver=None, solver_options=None, decouple=True, unconstrained_first=True,
                      feasibility_tolerance=1e-9, rti_initial_iterations=10,
                      input_reference=False, safe_input=None, delay_compensation=False,
                      initial_input=None, offset=0.0, **problem):
        """OCP, strategy and controller in one call.

        ``dynamics``: a JAX function ``(x, u) -> x_next`` (or ``xdot`` with ``continuous=True``:
        exact zero-order hold for affine models, RK4 with ``rk4_substeps`` otherwise), or what
        :class:`~drake_pigp.control.OptimalControlProblem` accepts. ``problem``: the OCP's
        keywords (``P``, ``output_map``, ``x_bounds``, ``u_bounds``, ``y_bounds``,
        ``terminal_set``). ``method``, ``formulation``, ``solver``, ``solver_options``,
        ``decouple``, ``unconstrained_first``, ``feasibility_tolerance``,
        ``rti_initial_iterations``: :func:`~drake_pigp.control.choose_strategy`. The rest: the
        constructor's.
        """
        if continuous:
            dynamics = discretize_dynamics(dynamics, num_states, num_inputs, period, rk4_substeps)
        else:
            dynamics = as_dynamics(dynamics, num_states, num_inputs)
        ocp = OptimalControlProblem(dynamics, horizon, period, Q, R, **problem)
        strategy = choose_strategy(ocp, method, formulation, solver, solver_options,
                                   decouple=decouple, unconstrained_first=unconstrained_first,
                                   feasibility_tolerance=feasibility_tolerance,
                                   rti_initial_iterations=rti_initial_iterations)
        return cls(ocp, strategy, input_reference=input_reference, safe_input=safe_input,
                   delay_compensation=delay_compensation, initial_input=initial_input,
                   offset=offset)

    # ------------------------------------------------------------------ the update
    def _initial_plan(self, context, discrete_state):
        """Initialization: a cold solve from the ports' values; its plan, when it succeeds, is kept
        as the previous plan of the first update (``-1`` steps old: used unshifted)."""
        ocp = self.ocp
        N, nu = ocp.horizon, ocp.num_inputs
        x = np.asarray(self._state_port.Eval(context), dtype=float)
        ref = np.asarray(self._ref_port.Eval(context), dtype=float)
        uref = np.asarray(self._uref_port.Eval(context), dtype=float) if self._uref_port is not None else None
        if not (np.isfinite(x).all() and np.isfinite(ref).all() and (uref is None or np.isfinite(uref).all())):
            return  # the first update sees the same inputs and reports them
        u_applied = np.asarray(context.get_discrete_state(self._g_u).value())
        x0 = ocp.dynamics.step(x, u_applied) if self.delay_compensation else x
        sol = self._try_solve(self.strategy, x0, ref, uref, None, warn=True)
        if sol.success:
            discrete_state.get_mutable_vector(self._g_xplan).SetFromVector(sol.states.ravel())
            discrete_state.get_mutable_vector(self._g_uplan).SetFromVector(
                np.concatenate([sol.inputs.reshape(N * nu), [-1.0, 1.0]]))

    def _try_solve(self, strategy, x0, ref, uref, guess, warn):
        """``strategy.solve``, with an exception from the solver or the model turned into a failed
        solve (code ``kSolverSpecificError``): inside a running simulation a solver failure
        degrades (module docstring) instead of ending the simulation. ``warn``: log it (the
        context's first failure)."""
        try:
            return strategy.solve(x0, ref, uref, guess)
        except (RuntimeError, ValueError, ArithmeticError, np.linalg.LinAlgError) as err:
            if warn:
                _log.warning("ModelPredictiveController: the solve raised %s: %s (reported on "
                             "the 'status' port as a failed solve)", type(err).__name__, err)
            ocp = self.ocp
            return OcpSolution(inputs=np.zeros((ocp.horizon, ocp.num_inputs)),
                               states=np.zeros((ocp.horizon + 1, ocp.num_states)),
                               code=NON_FINITE_SOLUTION, solve_time=0.0, iterations=0,
                               qp_solves=0)

    def _update(self, context, discrete_state):
        t0, c0 = time.perf_counter(), time.process_time()
        ocp = self.ocp
        N, nx, nu = ocp.horizon, ocp.num_states, ocp.num_inputs
        x = np.asarray(self._state_port.Eval(context), dtype=float)
        ref = np.asarray(self._ref_port.Eval(context), dtype=float)
        uref = (np.asarray(self._uref_port.Eval(context), dtype=float)
                if self._uref_port is not None else np.zeros(N * nu))
        u_applied = np.asarray(context.get_discrete_state(self._g_u).value())
        previous = context.get_discrete_state(self._g_status).value()
        count = previous[MpcStatus.NON_FINITE_COUNT]
        failures = previous[MpcStatus.FALLBACK_COUNT]
        meta = np.asarray(context.get_discrete_state(self._g_uplan).value())
        plan_valid, shift = meta[-1] > 0.5, int(meta[-2])
        U_prev = meta[:-2].reshape(N, nu)
        X_prev = np.asarray(context.get_discrete_state(self._g_xplan).value()).reshape(N + 1, nx)
        inputs_time = [time.perf_counter() - t0, time.process_time() - c0]

        if not (np.isfinite(x).all() and np.isfinite(ref).all() and np.isfinite(uref).all()):
            if count == 0:
                _log.warning("ModelPredictiveController: non-finite input on 'state', "
                             "'reference' or 'input_reference'; holding the previous input "
                             "(reported on the 'status' port)")
            s = shift + 1
            discrete_state.get_mutable_vector(self._g_status).SetFromVector(np.array(
                [MpcStatus.NON_FINITE_INPUT, time.perf_counter() - t0, 0.0,
                 MpcStatus.HELD_INPUT, 0.0, count + 1, time.process_time() - c0, failures,
                 *inputs_time]))
            discrete_state.get_mutable_vector(self._g_uplan).SetFromVector(np.concatenate(
                [U_prev.ravel(), [float(s), float(plan_valid and s < N)]]))
            return  # "u" and "predicted_trajectory" keep their values

        x0 = ocp.dynamics.step(x, u_applied) if self.delay_compensation else x
        guess = None
        if plan_valid:
            # the previous plan shifted by the steps elapsed since it was computed (+1; 0 for the
            # plan made at initialization)
            s = min(shift + 1, N)
            Ug = np.vstack([U_prev[s:], np.tile(U_prev[-1], (s, 1))])
            Xg = np.vstack([X_prev[s:], np.tile(X_prev[-1], (s, 1))])
            Xg[0] = x0
            guess = (Xg, Ug) if np.isfinite(x0).all() else None
        uref_in = uref if self._uref_port is not None else None
        sol = self._try_solve(self.strategy, x0, ref, uref_in, guess, warn=failures == 0)
        qp_solves, iterations = sol.qp_solves, sol.iterations

        if sol.success:
            u, fallback = sol.inputs[0], MpcStatus.SOLVED
            new_meta = np.concatenate([sol.inputs.ravel(), [0.0, 1.0]])
            xplan = sol.states.ravel()
        else:
            failures += 1
            s = shift + 1
            relaxed = None
            if not (plan_valid and s < N):
                for strategy in self.relaxed_strategy:
                    relaxed = self._try_solve(strategy, x0, ref, uref_in, None, warn=False)
                    qp_solves += relaxed.qp_solves
                    iterations += relaxed.iterations
                    if relaxed.success:
                        break
            if plan_valid and s < N:
                u, fallback = U_prev[s], MpcStatus.SHIFTED_PLAN
                new_meta = np.concatenate([U_prev.ravel(), [float(s), 1.0]])
                xplan = X_prev.ravel()
            elif relaxed is not None and relaxed.success:
                # not kept as a plan: the next failed step solves the relaxed problem again
                u, fallback = relaxed.inputs[0], MpcStatus.RELAXED_PLAN
                new_meta = np.concatenate([relaxed.inputs.ravel(), [0.0, 0.0]])
                xplan = relaxed.states.ravel()
            else:
                u, fallback = self.safe_input, MpcStatus.SAFE_INPUT
                new_meta = np.concatenate([U_prev.ravel(), [float(s), 0.0]])
                xplan = X_prev.ravel()
        # Inputs beyond their box by solver tolerance are projected (never more than the solver
        # tolerance: a larger excess means the solve failed and was caught above).
        u = np.clip(u, ocp.u_bounds.lower, ocp.u_bounds.upper)
        status = np.array([sol.code, time.perf_counter() - t0, iterations, fallback, qp_solves,
                           count, time.process_time() - c0, failures, *inputs_time], dtype=float)
        discrete_state.get_mutable_vector(self._g_u).SetFromVector(u)
        discrete_state.get_mutable_vector(self._g_status).SetFromVector(status)
        discrete_state.get_mutable_vector(self._g_xplan).SetFromVector(xplan)
        discrete_state.get_mutable_vector(self._g_uplan).SetFromVector(new_meta)

    # ------------------------------------------------------------------ conveniences
    def get_state_input_port(self):
        return self._state_port

    def get_reference_input_port(self):
        return self._ref_port
