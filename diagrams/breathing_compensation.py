"""Breathing-motion compensation with a GP-supported MPC on a 7-DoF arm (issues 5 and 15).

Seed ``000_c2f4b77adebde257.txt``, "Physics-Informed MPC for Medical Robotics": a robot holds a
needle that must follow the patient's breathing in six quantities (x, y, z, A, B, C), with
"an individual GP with periodic kernel for each quantity; coupling via constraints",
"guaranteed trackability using constrained GP", "patient-specific hyperparameters and safe data
updates for online reference predictions"; the seed's MPC uses the GP means only ("variances
not (directly) exploited"). Here:

* Patient (:data:`~drake_pigp.models.breathing.HARD_PATIENT`): 130 s (30 breaths) of Lujan
  ``cos^{2n}`` breathing driven breath by breath: period drifting 3.7 -> 4.5 s and depth
  0.95 -> 0.8, each breath +-8 % / +-12 % irregular, a 6 s breath hold at t ~ 63 s, baseline
  drift, 0.1 mm / 0.02 deg measurement noise at 12.5 Hz.
* Reference: one GP per quantity with a locally periodic kernel ``Periodic x SE(DECAY)`` (a
  strictly periodic kernel cannot fit breaths of changing period: it ties every sample to the
  samples one fixed period away, which disagree; README, "Breathing-motion compensation"),
  hyperparameters (one shared period) learned on the 12 s before the intervention UNDER the
  trackability constraints (positions in the safety
  box, velocities and accelerations inside the MPC's state and input boxes) with
  :class:`~drake_pigp.models.reference.ReferenceLearningProblem` and SNOPT, the machinery of
  ``diagrams/unicycle_sync.py``; the constraints hold on a grid over the ``t_bar`` = 5 s after
  the data and are checked on a 10x denser grid (``reference_feasible_dense``).
* Safe online updates (:class:`~drake_pigp.systems.GPReferenceGenerator`, hyperparameters
  fixed, window 8 s): each new sample (12.5 Hz) is accepted only if the updated reference stays
  inside the trackability boxes on the dense grid over one period ahead AND its held-out error
  on the last ``RECENT`` samples (leave-one-out) is not larger than the current reference's
  (prediction/leave-one-out) on the same samples; otherwise the previous window is kept. The
  window, the weights, the counts and the std table live in the generator's Context.
* Coupling via constraints: the needle shaft must cross the skin within ``SKIN_RADIUS`` of the
  moving entry point (a linearised disk, 4 pairs of rows ``|n_k^T (L x - e)| <= r``, ``L`` of
  :func:`lateral_map` mixing x, y, z with the angles B, C): rows of the MPC involving five
  quantities at once (:func:`coupled_mpc_problem`).
* Variances exploited: the reference's predictive std tightens those rows by
  ``Phi^-1(level) std`` (cautious, ``level`` 0.95), compared with the same run with the
  variances unused (``*_mean_only``).
* MPC: :class:`~drake_pigp.systems.ModelPredictiveController`, horizon 30 at 4 ms, task-space
  double integrators plus the exogenous entry point; the arm (``make_iiwa14_plant``, discrete,
  1 ms) follows the task acceleration through differential IK and Drake's
  ``InverseDynamicsController`` plus ``h D vdot_d``: Drake's discrete plant integrates the joint
  damping ``D`` implicitly, ``(M + h D)(v+ - v) = h (tau - C v + g - D v)``, while the inverse
  dynamics compensate ``D v`` explicitly, so without that term the arm reaches only
  ``(M + h D)^-1 M vdot_d`` (for the light wrist, visibly less: the needle's measured yaw rate
  went past its box while the MPC braked). The MPC updates half a plant step before the
  plant's steps (:func:`build_loop`), so its zero-order hold is what the plant applies.
* Graceful degradation: a failed solve falls back to the shifted plan, then to the relaxed
  problems (without the coupling rows; without the state box either: it brings a needle that
  left its box back), then to zero acceleration, counted per level (``fallback_*_steps``); an empty tightened band
  (margin >= radius) is left untightened and counted (``tightening_dropped_steps``).

Reported: the seed's mean absolute control errors of the needle against the patient's true
motion (seed: e_x = 0.97 mm, e_y = 0.20 mm, e_z = 0.78 mm, e_A = 0.23 deg, e_B = 0.10 deg,
e_C = 0.19 deg), box and coupling violations, accepted/rejected updates, solve times against
the 4 ms budget.

Run: ``python -m diagrams.breathing_compensation --out out/breathing_compensation``.
"""

from __future__ import annotations

import numpy as np

from drake_pigp.control.tightening import tightening_margin
from drake_pigp.models.breathing import HARD_PATIENT, QUANTITIES
from diagrams._common import Timer, make_parser, new_figure, progress, start_meshcat, write_report

#: MPC shape of the seed: horizon 30 at 4 ms.
HORIZON = 30
PERIOD = 0.004
_DEG = np.pi / 180.0
#: box constraints (per quantity x, y, z, A, B, C): velocity, acceleration, position half-range.
#: The z velocity bound (13 mm/s) lies below the peak breathing velocity of a deep breath (the
#: default patient's z peak is 12.2 mm/s, +15 % amplitude variation): the box is active at times.
V_MAX = np.array([0.01, 0.01, 0.013, 1.5 * _DEG, 1.5 * _DEG, 1.5 * _DEG])
A_MAX = np.array([0.2, 0.2, 0.2, 10 * _DEG, 10 * _DEG, 10 * _DEG])
P_BOX = np.array([0.02, 0.02, 0.02, 3 * _DEG, 3 * _DEG, 3 * _DEG])

#: OSQP settings of the breathing MPCs, for Drake's wrapper ("osqp") and the persistent
#: workspace ("osqp_persistent") alike (:func:`make_breathing_mpc` says why)
OSQP_OPTIONS = {"polishing": 0, "scaling": 5, "eps_abs": 3e-7, "eps_rel": 3e-7}

NAME = "breathing_compensation"
#: measurements and safe data updates (Hz), the reference's data window (s), the record before
#: the intervention the hyperparameters are learned on (s)
ONLINE_RATE, WINDOW, OFFLINE_DURATION = 12.5, 8.0, 12.0
#: recent samples of the error test of a data update (about 1 s) and its relative slack: the
#: statistic is a sum of 6 x 12 squared standardised residuals, whose relative std is
#: sqrt(2 / 72) = 17 %, so 25 % is "does not grow" beyond its own noise (about 1.5 std)
RECENT, RECENT_TOLERANCE = 12, 0.25
#: coverage t_bar (upper bound of the period, s) and constraint grid points of the learning
COVERAGE, GRID_POINTS = 5.0, 30
#: the needle tip's depth below the skin (m) and the allowed shaft offset at the skin (m)
NEEDLE_DEPTH, SKIN_RADIUS = 0.06, 1.0e-3
#: decay time (s) of the locally periodic kernel ``Periodic x SE(decay)``: breaths further back
#: than a few ``decay`` inform the reference less (None: the strictly periodic kernel)
DECAY = 4.0
#: confidence level of the cautious tightening
LEVEL = 0.95


def task_space_model(period=PERIOD):
    """Six double integrators ``x = [p (6); v (6)]``, ``u = a (6)``, exact ZOH at ``period``."""
    h = period
    A = np.block([[np.eye(6), h * np.eye(6)], [np.zeros((6, 6)), np.eye(6)]])
    B = np.vstack([0.5 * h * h * np.eye(6), h * np.eye(6)])
    return A, B


def make_breathing_mpc(center=None, solver="osqp", solver_options=None, period=PERIOD,
                       horizon=HORIZON, **strategy_options):
    """The breathing MPC: track ``[p_ref; v_ref]`` with box constraints around ``center``.

    The OCP (:class:`~drake_pigp.control.OptimalControlProblem`): six double integrators
    (:func:`task_space_model`), boxes on positions, velocities and accelerations.
    :func:`~drake_pigp.control.choose_strategy` finds the six axes decoupled and picks
    :class:`~drake_pigp.control.CondensedQP`: one 30-input QP per axis, each tried
    unconstrained first and otherwise solved by OSQP warm-started from the shifted previous
    plan. ``strategy_options`` go to ``choose_strategy`` (``formulation="sparse"`` with
    ``solver="clarabel"`` for the general program, ``unconstrained_first=False``, ...);
    ``benchmarks/mpc.py`` times the alternatives in one run (README, "MPC").

    OSQP settings here (``solver_options`` overrides): solution polishing off (on this OCP it
    changed neither the first input's error against a tight solve nor the closed-loop state
    excess beyond the bars, and with it on OSQP prints "Polishing not needed" on every solve
    without active constraints); five Ruiz scaling passes instead of ten (a cheaper
    ``osqp_setup``, which Drake's wrapper re-runs on every solve) with eps 3e-7 instead of 1e-6,
    which keeps the first-input error and the state excess well inside the 1e-4 and 1e-6 bars
    (``breathing_u0_err``, ``breathing_state_violation`` in ``mpc.json``).
    """
    from drake_pigp.control import LinearDynamics, OptimalControlProblem, choose_strategy
    from drake_pigp.systems.mpc import ModelPredictiveController

    center = np.zeros(6) if center is None else np.asarray(center, float)
    # weights: 1 mm (or 1 mrad) of error costs 1e-2 per stage, like 1 m/s^2 of acceleration
    Q = np.concatenate([np.full(6, 1e4), np.full(6, 1.0)])
    R = np.full(6, 1e-2)
    options = dict(OSQP_OPTIONS) if solver in ("osqp", "osqp_persistent") else {}
    options.update(solver_options or {})
    x_lo = np.concatenate([center - P_BOX, -V_MAX])
    x_hi = np.concatenate([center + P_BOX, V_MAX])
    ocp = OptimalControlProblem(LinearDynamics(*task_space_model(period)), horizon, period, Q, R,
                                x_bounds=(x_lo, x_hi), u_bounds=(-A_MAX, A_MAX))
    strategy = choose_strategy(ocp, solver=solver, solver_options=options, **strategy_options)
    return ModelPredictiveController(ocp, strategy)




# --------------------------------------------------------------------------------------------
# Orientation angles A, B, C (KUKA: R = Rz(A) Ry(B) Rx(C), i.e. Drake's RollPitchYaw(C, B, A))
# --------------------------------------------------------------------------------------------
def rpy_rate_matrix(rpy):
    """``M(rpy)`` with ``w_A = M rpy_dot`` for ``R_AB = Rz(y) Ry(p) Rx(r)``, rpy = (r, p, y).

    Columns: the roll axis ``Rz Ry e_x``, the pitch axis ``Rz e_y``, the yaw axis ``e_z``
    (same map as Drake's ``RollPitchYaw.CalcAngularVelocityInParentFromRpyDt``).
    """
    _, p, y = rpy
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])


def rpy_rate_matrix_dot(rpy, rpy_dot):
    """Time derivative of :func:`rpy_rate_matrix` (closed form) along ``rpy_dot``."""
    _, p, y = rpy
    _, pd, yd = rpy_dot
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[-sy * yd * cp - cy * sp * pd, -cy * yd, 0.0],
                     [cy * yd * cp - sy * sp * pd, -sy * yd, 0.0],
                     [-cp * pd, 0.0, 0.0]])


def abc_from_rpy(rpy):
    """(A, B, C) = (yaw, pitch, roll)."""
    return np.array([rpy[2], rpy[1], rpy[0]])


# --------------------------------------------------------------------------------------------
# Reference: one periodic GP per quantity, hyperparameters learned under trackability
# --------------------------------------------------------------------------------------------
def trackability_boxes():
    """``(Y, X, U)`` of the reference: positions in the safety box, ``(p, p_dot)`` in the MPC's
    state box, ``p_ddot`` in its input box (what the task-space MPC, hence the arm, can follow)."""
    from drake_pigp.models.reference import Box

    return (Box.make((-P_BOX, P_BOX), 6, "y_bounds"),
            Box.make((np.concatenate([-P_BOX, -V_MAX]), np.concatenate([P_BOX, V_MAX])), 12,
                     "x_bounds"),
            Box.make((-A_MAX, A_MAX), 6, "u_bounds"))


def reference_problem(t, Y, period=4.0, lengthscale=1.0, noise_fraction=0.03, decay=DECAY,
                      coverage=COVERAGE, grid_points=GRID_POINTS):
    """The constrained learning problem of :func:`learn_reference` with its initial guess: per
    quantity ``Periodic(period, lengthscale, var(Y_j))``, constant mean ``mean(Y_j)``, noise
    ``noise_fraction std(Y_j)``; the constraint grid ``grid_points`` times over ``[0, t_bar]``."""
    from drake_pigp.gp import ConstantMean, GaussianProcess, Periodic, SquaredExponential
    from drake_pigp.gp.kernels import Product
    from drake_pigp.models.reference import ReferenceLearningProblem, integrator_chain_flatness

    def kernel(j):
        k = Periodic(period=period, lengthscale=lengthscale, variance=float(np.var(Y[:, j])))
        return k if decay is None else Product(k, SquaredExponential(lengthscale=decay, variance=1.0))

    yb, xb, ub = trackability_boxes()
    gps = [GaussianProcess(kernel(j),
                           mean=ConstantMean(float(np.mean(Y[:, j]))),
                           noise=noise_fraction * float(np.std(Y[:, j]))) for j in range(6)]
    return ReferenceLearningProblem(gps, t, Y, integrator_chain_flatness(6, 2),
                                    np.linspace(0.0, coverage, grid_points), y_bounds=yb,
                                    x_bounds=xb, u_bounds=ub, coverage=coverage, margin=0.02,
                                    theta_spread=1.5)


def learn_reference(t, Y, seed=0, solver="snopt", coverage=COVERAGE, grid_points=GRID_POINTS,
                    max_iterations=40, log=progress):
    """Patient-specific hyperparameters of six periodic-kernel GPs under trackability constraints.

    :class:`~drake_pigp.models.reference.ReferenceLearningProblem` with the flatness map of six
    double integrators (``x = (y, y_dot)``, ``u = y_ddot``) and the boxes of
    :func:`trackability_boxes`, one shared period (one patient, one breathing rhythm) bounded by
    the coverage ``t_bar``; the period is scanned first, then plain maximum likelihood, then the
    constrained problem (:func:`~drake_pigp.systems.reference.learn_constrained_hyperparameters`,
    SNOPT) from the ML optimum. The constraints are imposed on ``grid_points`` times over one
    ``t_bar`` (the posterior mean is ``T_p``-periodic) and checked on a 10x denser grid
    (``ConstrainedFit.dense_violations``). Returns ``(fit, problem, theta_ml)``.
    """
    from drake_pigp.systems.reference import learn_constrained_hyperparameters

    problem = reference_problem(t, Y, coverage=coverage, grid_points=grid_points)
    period, _ = problem.scan_period(np.linspace(3.0, coverage, 21))
    problem = problem.with_theta0(np.concatenate([[np.log(period)], problem.theta0[1:]]))
    theta_ml, _ = problem.fit_unconstrained(restarts=2, seed=seed)
    log("ML hyperparameters: T_p = %.3f s, dense violation %.3g"
        % (float(problem.periods(theta_ml)[0]), problem.violations(theta_ml, dense_grid(problem))["max"]))
    fit = learn_constrained_hyperparameters(problem, theta0=theta_ml, solver=solver,
                                            max_iterations=max_iterations)
    log("constrained hyperparameters (%s): %s in %.1f s, T_p = %.3f s, dense violation %.3g"
        % (solver, fit.status, fit.solve_time, float(problem.periods(fit.theta)[0]),
           fit.dense_violations["max"]))
    return fit, problem, theta_ml


def reference_with_hyperparameters(problem, theta, with_cost=True):
    """A :class:`~drake_pigp.systems.reference.ConstrainedFit` at given hyperparameters (no
    solve; for tests and short runs): the grid and dense-grid violations measured."""
    import jax

    from drake_pigp.systems.reference import ConstrainedFit

    theta = np.asarray(theta, dtype=float)
    return ConstrainedFit(
        theta=theta, gps=[jax.tree_util.tree_map(np.asarray, gp) for gp in problem.unpack(theta)],
        success=True, status="given", solver="none", solver_status=0, solve_time=0.0,
        cost=float(problem.cost_and_gradient(theta)[0]) if with_cost else float("nan"),
        cost_evaluations=int(with_cost),
        constraint_evaluations=0, violations=problem.violations(theta),
        dense_violations=problem.violations(theta, dense_grid(problem)))


def dense_grid(problem):
    """The 10x denser check grid over the same span as ``problem.grid``."""
    return np.linspace(problem.grid.min(), problem.grid.max(), 10 * problem.grid.size)


# --------------------------------------------------------------------------------------------
# Coupling constraint: the needle shaft crosses the skin near the (moving) entry point
# --------------------------------------------------------------------------------------------
#: directions ``n_k`` of the coupling rows ``|n_k^T (s - e)| <= r``: a square of half-width ``r``
#: in the skin plane (world x and y), which keeps the (x, B) and (y, C) pairs separate QPs
COUPLING_DIRECTIONS = np.eye(2)


def lateral_map(R0, depth=NEEDLE_DEPTH):
    """``L (2, 6)``: where the needle shaft crosses the skin, in the skin plane (world x, y).

    The skin is the horizontal plane ``depth`` above the needle tip. With the needle along the
    flange ``z`` axis and ``R = R0 Rz(A) Ry(B) Rx(C)``, the needle axis is
    ``R0 (e_z + [B, -C, 0])`` to first order in the angles, so the shaft point at the skin is
    ``p - depth R0 (e_z + [B, -C, 0])`` (depth along the near-vertical needle) and its
    horizontal position, up to a constant, ``[x, y] - depth (B R0[:2, 0] - C R0[:2, 1])``:
    linear in ``(x, y, z, A, B, C)``, coupling each position with an angle. The patient's
    entry point ``e`` is the same map of the patient's motion."""
    R0 = np.asarray(R0, dtype=float)
    # the nominal pose's exact zeros come out of the kinematics as round-off (~1e-16): kept, they
    # would couple the (x, B) and (y, C) rows into one QP of twice the size (4x the OSQP time)
    R0 = np.where(np.abs(R0) < 1e-12, 0.0, R0)
    L = np.zeros((2, 6))
    L[:, :2] = np.eye(2)
    L[:, 4], L[:, 5] = -depth * R0[:2, 0], depth * R0[:2, 1]
    return L


def coupled_mpc_problem(R0, center=None, radius=SKIN_RADIUS, depth=NEEDLE_DEPTH, period=PERIOD,
                        horizon=HORIZON):
    """The breathing OCP with the skin-entry coupling constraint (20 states).

    State ``xi = [x (12); e (2); e_dot (2); e_ddot (2); m (4)]``: the needle's task state, the
    entry point's lateral position and its first two derivatives (exogenous: ``e`` follows its
    second-order Taylor expansion over the 0.12 s horizon, read from the GP reference at each
    step), and the tightening margins ``m_k`` (constant over the horizon). Outputs: the needle
    state (tracked, weights of :func:`make_breathing_mpc`) and, per direction ``n_k``,
    ``n_k^T (L x_p - e) + m_k <= r`` and ``n_k^T (L x_p - e) - m_k >= -r`` (zero weight): the
    shaft stays within ``r - m_k`` of the entry point along ``n_k``. Boxes on the needle as in
    :func:`make_breathing_mpc`. Input ``u`` (6) the task acceleration. The rows are linear in
    the state: the small-angle linearisation of :func:`lateral_map`, exact for the planned
    motion's sub-degree angles.
    """
    from drake_pigp.control import OptimalControlProblem
    import scipy.linalg

    center = np.zeros(6) if center is None else np.asarray(center, float)
    h, K = period, len(COUPLING_DIRECTIONS)
    A12, B12 = task_space_model(period)
    nx = 12 + 6 + K
    A = np.zeros((nx, nx))
    A[:12, :12] = A12
    E = np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    A[12:18, 12:18] = np.kron(E, np.eye(2))
    A[18:, 18:] = np.eye(K)
    B = np.zeros((nx, 6))
    B[:12] = B12
    L = lateral_map(R0, depth)
    NL = COUPLING_DIRECTIONS @ L                      # (K, 6)
    C = np.zeros((12 + 2 * K, nx))
    C[:12, :12] = np.eye(12)
    C[12:12 + K, :6], C[12 + K:, :6] = NL, NL
    C[12:12 + K, 12:14] = C[12 + K:, 12:14] = -COUPLING_DIRECTIONS
    C[12:12 + K, 18:] = np.eye(K)
    C[12 + K:, 18:] = -np.eye(K)
    Qd = np.concatenate([np.full(6, 1e4), np.full(6, 1.0), np.zeros(2 * K)])
    R = np.full(6, 1e-2)
    P12 = scipy.linalg.solve_discrete_are(A12, B12, np.diag(Qd[:12]), np.diag(R))
    P = np.zeros((12 + 2 * K, 12 + 2 * K))
    P[:12, :12] = 0.5 * (P12 + P12.T)
    inf = np.full(nx - 12, np.inf)
    x_lo = np.concatenate([center - P_BOX, -V_MAX, -inf])
    x_hi = np.concatenate([center + P_BOX, V_MAX, inf])
    y_lo = np.concatenate([np.full(12 + K, -np.inf), np.full(K, -radius)])
    y_hi = np.concatenate([np.full(12, np.inf), np.full(K, radius), np.full(K, np.inf)])
    return OptimalControlProblem((A, B), horizon, period, Qd, R, P=P, output_map=C,
                                 x_bounds=(x_lo, x_hi), u_bounds=(-A_MAX, A_MAX),
                                 y_bounds=(y_lo, y_hi))


def make_coupled_mpc(R0, solver="daqp", offset=0.0, **problem):
    """:class:`~drake_pigp.systems.ModelPredictiveController` on :func:`coupled_mpc_problem`:
    condensed QPs, one per decoupled block ((x, B) and (y, C) with their entry-point rows, z,
    A), unconstrained minimiser first, OSQP settings of
    :func:`make_breathing_mpc`; updates at ``offset + k PERIOD``. ``solver``: ``"daqp"``
    (default: the dual active-set solver, cold; the block QPs have 30 or 60 inputs and 90 or
    240 rows, of which an MPC step activates few: measured 10-20x faster on them than OSQP's
    hundreds of ADMM iterations at eps 3e-7), ``"osqp_persistent"`` (one OSQP instance
    per block, set up once and updated per step), ``"osqp"`` (Drake's wrapper, set up on every
    solve) or ``"clarabel"``.

    Fallback after a failed solve (:class:`~drake_pigp.systems.mpc.ModelPredictiveController`):
    the shifted previous plan, then the relaxed problems -- without the coupling rows (an
    accepted data update after a stale window can move the reference entry point further than
    the needle can follow within one stage: the rows are infeasible until it has caught up, and
    the boxes still hold), then without the state box either (it brings a needle that left its
    box back: a constant acceleration would keep it drifting away; the first 130 s run did
    that for 20 s, until the arm left its workspace) -- then zero acceleration.
    """
    from drake_pigp.control import choose_strategy
    from drake_pigp.systems.mpc import ModelPredictiveController

    ocp = coupled_mpc_problem(R0, **problem)
    options = dict(OSQP_OPTIONS) if solver in ("osqp", "osqp_persistent") else {}
    relaxed = [choose_strategy(ocp.replace(**drop), solver=solver, solver_options=options)
               for drop in (dict(y_bounds=None), dict(y_bounds=None, x_bounds=None))]
    return ModelPredictiveController(
        ocp, choose_strategy(ocp, solver=solver, solver_options=options), offset=offset,
        relaxed_strategy=relaxed)


def _make_systems():
    """The diagram's small LeafSystems (defined lazily: pydrake.systems imports)."""
    from pydrake.math import RollPitchYaw, RotationMatrix
    from pydrake.multibody.tree import JacobianWrtVariable
    from pydrake.systems.framework import LeafSystem

    class CoupledMpcState(LeafSystem):
        """The coupled MPC's state ``[x (12); e, e_dot, e_ddot (6); m (K)]`` from its inputs.

        ``"task_state"`` (12); ``"reference_derivatives"`` ((3)(N+1)(6), order-major, from
        :class:`~drake_pigp.systems.GPReferenceGenerator`): ``e^(k) = L m_+^(k)(t)``;
        ``"reference_std"`` ((N+1) 6): the margin ``m_k = Phi^-1(level) max_i std(n_k^T L y_i)``
        over the horizon, with independent per-quantity GPs ``std(n^T L y)^2 = sum_j
        (n^T L)_j^2 std_j^2``; ``level=None``: mean only, ``m = 0``. A pure function of its
        inputs (nothing remembered).

        An empty tightened band: when the reference's std has grown so much (a run of rejected
        data updates leaves the window stale and the prediction reaches further) that
        ``m_k >= radius``, no shaft position satisfies the tightened pair of rows and the QP is
        infeasible; that row pair is then left untightened (``m_k = 0``, the mean-only rows) and
        ``"tightening_status"`` (K) says so (1 where the tightening was dropped).
        """

        def __init__(self, L, level, horizon=HORIZON, radius=SKIN_RADIUS):
            super().__init__()
            self.L, self.level, self.N, self.radius = np.asarray(L), level, horizon, radius
            self.rows = COUPLING_DIRECTIONS @ self.L
            self._x = self.DeclareVectorInputPort("task_state", 12)
            self._d = self.DeclareVectorInputPort("reference_derivatives", 3 * (horizon + 1) * 6)
            self._s = self.DeclareVectorInputPort("reference_std", (horizon + 1) * 6)
            self.DeclareVectorOutputPort("mpc_state", 12 + 6 + len(COUPLING_DIRECTIONS), self._calc)
            self.DeclareVectorOutputPort(
                "tightening_status", len(COUPLING_DIRECTIONS),
                lambda context, output: output.SetFromVector(
                    self.tightened_margins(self._s.Eval(context))[1].astype(float)),
                {self.input_port_ticket(self._s.get_index())})

        def margins(self, std):
            """Tightening margins ``m_k`` from the reference's std, before the empty-band check."""
            if self.level is None:
                return np.zeros(len(COUPLING_DIRECTIONS))
            # one GP per quantity: independent, so each stage's covariance is diagonal
            variance = np.asarray(std).reshape(self.N + 1, 6) ** 2
            covariance = variance[:, :, None] * np.eye(6)
            return tightening_margin(covariance, self.rows, self.level).max(axis=0)

        def tightened_margins(self, std):
            """``(m, dropped)``: the margins applied (0 where the band would be empty) and where."""
            m = self.margins(std)
            dropped = m >= self.radius
            return np.where(dropped, 0.0, m), dropped

        def _calc(self, context, output):
            D = self._d.Eval(context).reshape(3, self.N + 1, 6)
            e = [self.L @ D[k, 0] for k in range(3)]
            output.SetFromVector(np.concatenate([self._x.Eval(context), *e,
                                                 self.tightened_margins(self._s.Eval(context))[0]]))

    class NeedleTaskSpace(LeafSystem):
        """Plant state -> needle task state; MPC task acceleration -> joint accelerations.

        Task coordinates relative to the nominal needle pose ``X_WN0``: ``p - p0`` and the angles
        (A, B, C) of ``R0^T R`` (so they stay near 0, far from the RPY singularity).
        ``"task_state"`` = ``[p - p0; ABC; p_dot; ABC_dot]`` (12) depends on the plant state only;
        ``"vdot_desired"`` = ``J^+ (a_des - Jdot v) + (I - J^+ J) vdot_null`` (7) on both inputs,
        with ``a_des = [R0 (M abc_ddot + M_dot abc_dot); p_ddot]`` (spatial, world frame) and a
        null-space PD toward the nominal configuration.
        """

        def __init__(self, plant, frame, p_FN, q_nominal, kp_null=25.0, kd_null=10.0):
            super().__init__()
            self.plant, self.frame, self.p_FN = plant, frame, np.asarray(p_FN, float)
            self.ctx = plant.CreateDefaultContext()
            self.q0 = np.asarray(q_nominal, float)
            self.kp, self.kd = kp_null, kd_null
            plant.SetPositions(self.ctx, self.q0)
            X = plant.CalcRelativeTransform(self.ctx, plant.world_frame(), frame)
            self.p0 = X.multiply(self.p_FN)
            self.R0 = X.rotation().matrix()
            nq = plant.num_positions()
            self._x = self.DeclareVectorInputPort("plant_state", 2 * nq)
            self._a = self.DeclareVectorInputPort("task_acceleration", 6)
            self.DeclareVectorOutputPort("task_state", 12, self._calc_task,
                                         {self.input_port_ticket(self._x.get_index())})
            self.DeclareVectorOutputPort("vdot_desired", nq, self._calc_vdot,
                                         {self.input_port_ticket(self._x.get_index()),
                                          self.input_port_ticket(self._a.get_index())})

        def kinematics(self, x):
            plant, ctx, nq = self.plant, self.ctx, self.plant.num_positions()
            plant.SetPositionsAndVelocities(ctx, x)
            X = plant.CalcRelativeTransform(ctx, plant.world_frame(), self.frame)
            J = plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kV, self.frame,
                                                  self.p_FN, plant.world_frame(),
                                                  plant.world_frame())
            p = X.multiply(self.p_FN)
            Rrel = self.R0.T @ X.rotation().matrix()
            rpy = RollPitchYaw(RotationMatrix(Rrel)).vector()
            V = J @ x[nq:]
            w_rel = self.R0.T @ V[:3]
            rpy_dot = np.linalg.solve(rpy_rate_matrix(rpy), w_rel)
            return p, rpy, V, rpy_dot, J

        def _calc_task(self, context, output):
            x = self._x.Eval(context)
            p, rpy, V, rpy_dot, _ = self.kinematics(x)
            output.SetFromVector(np.concatenate([p - self.p0, abc_from_rpy(rpy), V[3:],
                                                 abc_from_rpy(rpy_dot)]))

        def _calc_vdot(self, context, output):
            x = self._x.Eval(context)
            a = self._a.Eval(context)
            nq = self.plant.num_positions()
            p, rpy, V, rpy_dot, J = self.kinematics(x)
            bias = self.plant.CalcBiasSpatialAcceleration(
                self.ctx, JacobianWrtVariable.kV, self.frame, self.p_FN,
                self.plant.world_frame(), self.plant.world_frame())
            Jdot_v = np.concatenate([bias.rotational(), bias.translational()])
            rpy_ddot = np.array([a[5], a[4], a[3]])  # (C, B, A) ddot = (roll, pitch, yaw)
            alpha_rel = rpy_rate_matrix(rpy) @ rpy_ddot + rpy_rate_matrix_dot(rpy, rpy_dot) @ rpy_dot
            a_des = np.concatenate([self.R0 @ alpha_rel, a[:3]])
            Jp = np.linalg.pinv(J)
            q, v = x[:nq], x[nq:]
            vdot_null = -self.kp * (q - self.q0) - self.kd * v
            vdot = Jp @ (a_des - Jdot_v) + (np.eye(nq) - Jp @ J) @ vdot_null
            output.SetFromVector(vdot)

    return CoupledMpcState, NeedleTaskSpace


Q_NOMINAL = np.array([0.0, 0.55, 0.0, -1.45, 0.0, 1.15, 0.0])
NEEDLE_OFFSET = np.array([0.0, 0.0, 0.15])  # needle tip in the flange (iiwa_link_7) frame


def run(duration=None, seed=0, level=LEVEL, patient=None, meshcat=False,
        solver="daqp", time_step=0.001, learned=None, log=progress, mpc_offset=None,
        force_after=None):
    """Learn the reference (unless ``learned`` = :func:`learn_reference`'s result is given),
    build, simulate and measure one closed loop; ``level=None`` runs mean-only (variances
    unused); ``mpc_offset``: time of the MPC's first update (default half a plant step before
    ``PERIOD``, :func:`build_loop`); ``force_after``: the reference's
    ``GPReferenceGenerator(force_after=...)`` (None: a data update that leaves the trackable set
    is always rejected). Returns ``(figures, logs)``."""
    loop = build_loop(duration=duration, seed=seed, level=level, patient=patient,
                      meshcat=meshcat, solver=solver, time_step=time_step, learned=learned,
                      log=log, mpc_offset=mpc_offset, force_after=force_after)
    sim, duration = loop["sim"], loop["duration"]
    sim.Initialize()
    log("simulating %.1f s (%s; MPC at %.0f Hz, horizon %d) ..."
        % (duration, "mean only" if level is None else f"cautious, level {level}",
           1 / PERIOD, HORIZON))
    with Timer() as t_sim:
        steps = max(int(np.ceil(duration / 16.0)), 1)
        for i in range(1, steps + 1):
            sim.AdvanceTo(duration * i / steps)
            log("  t = %.1f s" % (duration * i / steps))
    loop["t_sim"] = t_sim
    return _measure(loop)


def build_loop(duration=None, seed=0, level=LEVEL, patient=None, meshcat=False,
               solver="daqp", time_step=0.001, learned=None, log=progress,
               mpc_offset=None, force_after=None):
    """The closed loop of :func:`run`, built and not simulated: a dict of its parts (``sim``,
    ``diagram``, ``ctx``, the systems ``mpc``, ``gen``, ``task``, ``state``, the loggers, ...)
    and settings, which :func:`_measure` reads after the simulation."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import (LogVectorOutput, MatrixGain, TrajectorySource,
                                            ZeroOrderHold)

    from drake_pigp.models.reference import integrator_chain_flatness
    from drake_pigp.plants import make_iiwa14_plant
    from drake_pigp.systems import GPReferenceGenerator, add_inverse_dynamics_actuation, sample_hold

    patient = HARD_PATIENT if patient is None else patient
    duration = float(patient.duration if duration is None else duration)
    base = patient.clean(np.array([0.0]))[0]  # the motion at t = 0 -> task origin
    if learned is None:
        log("offline record (%.0f s before the intervention at %.1f Hz), constrained learning ..."
            % (OFFLINE_DURATION, ONLINE_RATE))
        t_off, _, y_off = patient.record(OFFLINE_DURATION, ONLINE_RATE, seed=seed + 100,
                                         t0=-OFFLINE_DURATION)
        with Timer() as t_fit:
            fit, problem, theta_ml = learn_reference(t_off, y_off - base, seed=seed, solver="snopt",
                                                     log=log)
        learned = dict(fit=fit, problem=problem, theta_ml=theta_ml, seconds=t_fit.seconds)
    fit, problem = learned["fit"], learned["problem"]
    t_on, clean_on, y_on = patient.record(duration + WINDOW + 1.0, ONLINE_RATE, seed=seed,
                                          t0=-WINDOW)
    y_on = y_on - base
    W = int(round(WINDOW * ONLINE_RATE))
    before = t_on <= 1e-12

    CoupledMpcState, NeedleTaskSpace = _make_systems()
    builder = DiagramBuilder()
    if meshcat:
        plant = make_iiwa14_plant(friction=True, builder=builder, time_step=time_step)
    else:
        plant = make_iiwa14_plant(friction=True, time_step=time_step)
        builder.AddSystem(plant)
    flange = plant.GetFrameByName("iiwa_link_7")
    task = builder.AddSystem(NeedleTaskSpace(plant, flange, NEEDLE_OFFSET, Q_NOMINAL))
    L = lateral_map(task.R0)
    nq = plant.num_positions()
    idc = add_inverse_dynamics_actuation(builder, plant, task.GetOutputPort("vdot_desired"), time_step)
    # half a plant step before the loggers' and the plant's instants t_k = k PERIOD: the MPC
    # reads the state x(t_k) the plant's step at t_k starts from, and that step already applies
    # the new acceleration, so stage i of the plan is the state at t_k + i PERIOD (at the same
    # instant as a plant step, Drake's discrete updates all read the pre-update values: the
    # plant would apply the previous acceleration for one more step, which the ZOH model does
    # not know). The reference is then evaluated half a plant step early.
    mpc_offset = PERIOD - 0.5 * time_step if mpc_offset is None else float(mpc_offset)
    mpc = builder.AddSystem(make_coupled_mpc(task.R0, solver=solver, offset=mpc_offset))
    safe_grid = dense_grid(problem) - problem.grid.min()
    gen = builder.AddSystem(GPReferenceGenerator(
        fit.gps, t_on[before][-W:], y_on[before][-W:], horizon=HORIZON, period=PERIOD,
        flatness=integrator_chain_flatness(6, 2), window=W, update_period=1.0 / ONLINE_RATE,
        update_offset=1.0 / ONLINE_RATE, safe_bounds=trackability_boxes(), safe_grid=safe_grid,
        error_check=RECENT, error_tolerance=RECENT_TOLERANCE, std_output=True,
        read_offset=mpc_offset,  # the MPC reads the reference at its updates: a table per data update
        force_after=force_after))
    meas = builder.AddSystem(TrajectorySource(sample_hold(t_on[~before], y_on[~before])))
    state = builder.AddSystem(CoupledMpcState(L, level))
    K, N1 = len(COUPLING_DIRECTIONS), HORIZON + 1
    ny = 12 + 2 * K
    pad = np.zeros((N1 * ny, N1 * 12))
    for i in range(N1):
        pad[i * ny:i * ny + 12, i * 12:(i + 1) * 12] = np.eye(12)
    ref = builder.AddSystem(MatrixGain(pad))
    first = builder.AddSystem(MatrixGain(np.hstack([np.eye(12), np.zeros((12, 12 * HORIZON))])))
    first_std = builder.AddSystem(MatrixGain(np.hstack([np.eye(6), np.zeros((6, 6 * HORIZON))])))

    builder.Connect(meas.get_output_port(), gen.GetInputPort("measurement"))
    builder.Connect(plant.get_state_output_port(), task.GetInputPort("plant_state"))
    builder.Connect(task.GetOutputPort("task_state"), state.GetInputPort("task_state"))
    builder.Connect(gen.GetOutputPort("reference_derivatives"),
                    state.GetInputPort("reference_derivatives"))
    builder.Connect(gen.GetOutputPort("reference_std"), state.GetInputPort("reference_std"))
    builder.Connect(state.GetOutputPort("mpc_state"), mpc.GetInputPort("state"))
    builder.Connect(gen.GetOutputPort("state_reference"), ref.get_input_port())
    builder.Connect(ref.get_output_port(), mpc.GetInputPort("reference"))
    builder.Connect(gen.GetOutputPort("state_reference"), first.get_input_port())
    builder.Connect(gen.GetOutputPort("reference_std"), first_std.get_input_port())
    builder.Connect(mpc.GetOutputPort("u"), task.GetInputPort("task_acceleration"))
    if meshcat:
        from pydrake.visualization import AddDefaultVisualization

        vis = start_meshcat()
        if vis is not None:
            AddDefaultVisualization(builder, meshcat=vis)
    log_task = LogVectorOutput(task.GetOutputPort("task_state"), builder, PERIOD)
    log_u = LogVectorOutput(mpc.GetOutputPort("u"), builder, PERIOD)
    log_status = LogVectorOutput(mpc.GetOutputPort("status"), builder, PERIOD)
    # what the MPC read at its update (t_k - half a plant step), held for the loggers at t_k:
    # logging the reference ports at t_k directly would evaluate the GPs a second time per period
    held = {}
    for name, port in [("tightening", state.GetOutputPort("tightening_status")),
                       ("ref", first.get_output_port()), ("std", first_std.get_output_port()),
                       ("margin", state.GetOutputPort("mpc_state"))]:
        held[name] = builder.AddSystem(ZeroOrderHold(PERIOD, port.size(), mpc_offset))
        builder.Connect(port, held[name].get_input_port())
    log_tightening = LogVectorOutput(held["tightening"].get_output_port(), builder, PERIOD)
    log_ref = LogVectorOutput(held["ref"].get_output_port(), builder, PERIOD)
    log_std = LogVectorOutput(held["std"].get_output_port(), builder, PERIOD)
    log_margin = LogVectorOutput(held["margin"].get_output_port(), builder, PERIOD)
    log_data = LogVectorOutput(gen.GetOutputPort("data_status"), builder, 1.0 / ONLINE_RATE)
    log_update_time = LogVectorOutput(gen.GetOutputPort("update_time"), builder, 1.0 / ONLINE_RATE)
    diagram = builder.Build()

    # the reference the loop starts from, on the dense grid (later ones pass the same check)
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    plant.SetPositions(plant.GetMyMutableContextFromRoot(ctx), Q_NOMINAL)
    for name, port in [("tightening", state.GetOutputPort("tightening_status")),
                       ("ref", first.get_output_port()), ("std", first_std.get_output_port()),
                       ("margin", state.GetOutputPort("mpc_state"))]:   # the holds start at t = 0
        held[name].GetMyMutableContextFromRoot(ctx).SetDiscreteState(
            port.Eval(port.get_system().GetMyContextFromRoot(ctx)))
    gen_ctx = gen.GetMyContextFromRoot(ctx)
    D0, x0s, u0s = gen._evaluate(np.asarray(safe_grid), *(np.asarray(a) for a in (
        gen.window_data(gen_ctx)[0], gen.weights(gen_ctx))))
    yb, xb, ub = trackability_boxes()
    online_violation = max(yb.violation(np.asarray(D0)[0]), xb.violation(np.asarray(x0s)),
                           ub.violation(np.asarray(u0s)))
    return dict(locals())


def skin_offsets(L, needle6, patient6):
    """``|n_k^T L (needle - patient)|`` (m): the shaft's distance from the TRUE entry point along
    each direction, ``(m, K)``."""
    return np.abs((np.asarray(needle6) - np.asarray(patient6)) @ (COUPLING_DIRECTIONS @ L).T)


def _step_times(prefix, budget_suffix, ms):
    """``<prefix>_median_ms``, ``_p99_ms``, ``_max_ms`` of the per-step times ``ms`` and
    ``within_budget_share<budget_suffix>``: the share of steps inside the 4 ms period."""
    return {f"{prefix}_median_ms": float(np.median(ms)),
            f"{prefix}_p99_ms": float(np.percentile(ms, 99)), f"{prefix}_max_ms": float(ms.max()),
            f"within_budget_share{budget_suffix}": float(np.mean(ms <= PERIOD * 1e3))}


def _measure(L):
    from drake_pigp.systems.mpc import MpcStatus

    duration, ctx, patient, base = L["duration"], L["ctx"], L["patient"], L["base"]
    task_log = L["log_task"].FindLog(ctx)
    t, Xt = task_log.sample_times(), task_log.data().T
    true = patient.clean(t) - base
    status = L["log_status"].FindLog(ctx).data().T
    u = L["log_u"].FindLog(ctx).data().T
    t_ref = L["log_ref"].FindLog(ctx).sample_times()
    ref0 = L["log_ref"].FindLog(ctx).data().T
    std0 = L["log_std"].FindLog(ctx).data().T
    margins = L["log_margin"].FindLog(ctx).data().T[:, 18:]
    data_log = L["log_data"].FindLog(ctx)
    t_data, data = data_log.sample_times(), data_log.data().T
    scale = np.array([1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi])
    err = (Xt[:, :6] - true) * scale
    figures = {}
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        figures[f"e_{name}_{unit}"] = float(np.mean(np.abs(err[:, j])))
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        figures[f"e_{name}_{unit}_max"] = float(np.max(np.abs(err[:, j])))
    true_ref_t = patient.clean(t_ref) - base
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        figures[f"gp_ref_err_{name}_{unit}"] = float(np.mean(np.abs(
            (ref0[:, j] - true_ref_t[:, j]) * scale[j])))
    # box constraints of the needle at every MPC sample
    bound = np.concatenate([P_BOX, V_MAX])
    state_excess = np.abs(Xt) - bound
    input_excess = np.abs(u) - A_MAX
    figures["violations"] = int(np.sum(state_excess > 1e-6) + np.sum(input_excess > 1e-9))
    figures["max_state_excess"] = float(state_excess.max())
    figures["max_input_excess"] = float(input_excess.max())
    figures["velocity_box_use"] = float(np.max(np.abs(Xt[:, 6:]) / V_MAX))
    figures["acceleration_box_use"] = float(np.max(np.abs(u) / A_MAX))
    # the coupling constraint against the TRUE entry point (what the MPC only knows through the GP)
    off = skin_offsets(L["L"], Xt[:, :6], true)
    figures["coupling_violations"] = int(np.sum(np.any(off > SKIN_RADIUS + 1e-9, axis=1)))
    figures["coupling_max_offset_mm"] = float(off.max() * 1e3)
    figures["coupling_mean_margin_mm"] = float(np.mean(margins) * 1e3)
    figures["reference_std_z_mean_mm"] = float(np.mean(std0[:, 2]) * 1e3)
    figures["reference_abs_err_over_std_z_median"] = float(np.median(
        np.abs(ref0[:, 2] - true_ref_t[:, 2]) / np.maximum(std0[:, 2], 1e-12)))
    st = status[1:]
    ms = st[:, MpcStatus.SOLVE_TIME] * 1e3
    cpu = st[:, MpcStatus.CPU_TIME] * 1e3
    level = st[:, MpcStatus.FALLBACK]
    # the controller's own step: the update less the evaluation of its input ports (the GP
    # reference, the task-space kinematics: upstream systems, computed where first asked for)
    ms_in = st[:, MpcStatus.INPUT_TIME] * 1e3
    cpu_in = st[:, MpcStatus.INPUT_CPU_TIME] * 1e3
    own, own_cpu = ms - ms_in, cpu - cpu_in
    tightening = L["log_tightening"].FindLog(ctx).data().T[1:]
    # the reference's data updates (12.5 Hz: checks, factors, the std and reference tables), each
    # logged after its event; in a real-time deployment they run beside the 4 ms loop
    update_log = L["log_update_time"].FindLog(ctx)
    update_times = update_log.data().T[update_log.sample_times() >= 1.0 / ONLINE_RATE - 1e-9] * 1e3
    fit = L["fit"]
    figures.update({
        "duration_s": float(duration), "mpc_steps": int(len(st)),
        "updates_accepted": int(data[-1, 0]), "updates_rejected": int(data[-1, 1]),
        "updates_forced": (int(L["gen"].GetOutputPort("forced_updates").Eval(L["gen"].GetMyContextFromRoot(ctx))[0])
                           if L["force_after"] is not None else 0),
        "force_after": -1 if L["force_after"] is None else int(L["force_after"]),
        "reference_feasible_dense": int(fit.dense_violations["max"] <= 0.0
                                        and L["online_violation"] <= 0.0),
        "reference_dense_violation_offline": float(fit.dense_violations["max"]),
        "reference_dense_violation_online_start": float(L["online_violation"]),
        "constrained_fit_status": fit.status, "constrained_fit_s": float(fit.solve_time),
        "reference_period_s": float(L["problem"].periods(fit.theta)[0]),
        **_step_times("solve", "", ms),
        "qp_solve_steps_share": float(np.mean(st[:, MpcStatus.QP_SOLVES] > 0)),
        **_step_times("solve_cpu", "_cpu", cpu),
        **_step_times("solve_own", "_own", own),
        **_step_times("solve_own_cpu", "_own_cpu", own_cpu),
        "input_eval_cpu_median_ms": float(np.median(cpu_in)),
        "input_eval_cpu_p99_ms": float(np.percentile(cpu_in, 99)),
        "data_update_median_ms": float(np.median(update_times[:, 0])),
        "data_update_p99_ms": float(np.percentile(update_times[:, 0], 99)),
        "data_update_cpu_median_ms": float(np.median(update_times[:, 1])),
        "data_update_cpu_p99_ms": float(np.percentile(update_times[:, 1], 99)),
        "mpc_solver": L["solver"],
        "fallback_steps": int(np.sum(st[:, MpcStatus.FALLBACK] > 0)),
        "fallback_shifted_plan_steps": int(np.sum(level == MpcStatus.SHIFTED_PLAN)),
        "fallback_relaxed_steps": int(np.sum(level == MpcStatus.RELAXED_PLAN)),
        "fallback_safe_input_steps": int(np.sum(level == MpcStatus.SAFE_INPUT)),
        "failed_solves": int(np.sum(st[:, MpcStatus.CODE] != 0)),
        "failed_solves_counted": int(st[-1, MpcStatus.FALLBACK_COUNT]),
        "non_finite_steps": int(st[-1, MpcStatus.NON_FINITE_COUNT]),
        "tightening_dropped_steps": int(np.sum(np.any(tightening > 0.5, axis=1))),
        "mpc_offset_ms": float(L["mpc_offset"]) * 1e3,
        "sim_wall_s": float(L["t_sim"].seconds), "horizon": HORIZON, "period_ms": PERIOD * 1e3,
        "level": float("nan") if L["level"] is None else float(L["level"]),
        "skin_radius_mm": SKIN_RADIUS * 1e3, "needle_depth_mm": NEEDLE_DEPTH * 1e3,
    })
    logs = dict(t=t, X=Xt, true=true, t_ref=t_ref, ref0=ref0, std0=std0, u=u, status=status,
                err=err, scale=scale, t_data=t_data, data=data, offsets=off, margins=margins,
                t_meas=L["t_on"], y_meas=L["y_on"], pause=patient.pause, learned=L["learned"], L=L["L"])
    return figures, logs


SEED_TABLE = {"e_x_mm": 0.97, "e_y_mm": 0.20, "e_z_mm": 0.78, "e_A_deg": 0.23, "e_B_deg": 0.10,
              "e_C_deg": 0.19}


def plot(logs, logs_mean_only=None):
    """The patient, the reference with its 2-sigma band and the update markers, the errors."""
    sc = logs["scale"]
    fig, axes = new_figure(3, 1, figsize=(12, 10), sharex=True)
    t, tm = logs["t"], logs["t_meas"]
    pause = logs["pause"]
    shade = np.all(np.isfinite(pause)) and pause[0] < t[-1]   # the breath hold inside the run
    ax = axes[0, 0]
    for j, name in enumerate(QUANTITIES[:3]):
        ax.plot(t, logs["true"][:, j] * 1e3, lw=0.8, label=f"{name} (true)")
    seen = (tm > 0) & (tm <= t[-1])
    ax.plot(tm[seen], logs["y_meas"][seen, 2] * 1e3, "k.", ms=1.0, label="z measured")
    ax.set_ylabel("patient [mm]")
    ax.set_title("patient: drift, irregular breaths, breath hold (shaded)")
    ax = axes[1, 0]
    r, s = logs["ref0"][:, 2] * 1e3, logs["std0"][:, 2] * 1e3
    ax.plot(t, logs["true"][:, 2] * 1e3, "k-", lw=0.8, label="z true")
    ax.plot(logs["t_ref"], r, "C1-", lw=0.8, label="GP reference")
    ax.fill_between(logs["t_ref"], r - 2 * s, r + 2 * s, color="C1", alpha=0.3,
                    label="reference +-2 std")
    dd = np.diff(logs["data"], axis=0, prepend=np.zeros((1, 2)))
    rej = logs["t_data"][dd[:, 1] > 0]
    # markers where the Context's counters rose between two log samples; the totals are the counters
    accepted, rejected = (int(round(x)) for x in logs["data"][-1])
    ax.plot(rej, np.interp(rej, logs["t_ref"], r), "rx", ms=4, label=f"rejected update ({rejected})")
    acc = logs["t_data"][dd[:, 0] > 0]
    ax.plot(acc, np.full(acc.shape, ax.get_ylim()[0]), "g|", ms=4,
            label=f"accepted update ({accepted})")
    ax.set_ylabel("z [mm]")
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    ax = axes[2, 0]
    ax.plot(t, logs["offsets"].max(axis=1) * 1e3, "C0-", lw=0.6, label="skin offset (cautious)")
    if logs_mean_only is not None:
        ax.plot(logs_mean_only["t"], logs_mean_only["offsets"].max(axis=1) * 1e3, "C3-", lw=0.6,
                alpha=0.7, label="skin offset (mean only)")
    ax.axhline(SKIN_RADIUS * 1e3, color="k", ls="--", lw=0.8, label="radius r")
    ax.set_ylabel("shaft - entry point [mm]")
    ax.set_xlabel("t [s]")
    ax.legend(loc="upper right", fontsize=7)
    for a in axes[:, 0]:
        if shade:
            a.axvspan(*pause, color="0.85", zorder=0)
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=4)

    fig2, axes2 = new_figure(6, 1, figsize=(12, 12), sharex=True)
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        a = axes2[j, 0]
        a.plot(t, logs["err"][:, j], "C0-", lw=0.6, label="cautious")
        if logs_mean_only is not None:
            a.plot(logs_mean_only["t"], logs_mean_only["err"][:, j], "C3-", lw=0.6, alpha=0.6,
                   label="mean only")
        a.set_ylabel(f"e_{name} [{unit}]")
        a.axhline(0, color="k", lw=0.5)
        if shade:
            a.axvspan(*pause, color="0.85", zorder=0)
    axes2[0, 0].legend(loc="upper right", fontsize=7)
    axes2[0, 0].set_title("control errors (needle - true patient motion)")
    axes2[-1, 0].set_xlabel("t [s]")
    return {"breathing_reference": fig, "breathing_errors": fig2}


def main(argv=None):
    parser = make_parser(NAME, default_duration=HARD_PATIENT.duration, description=__doc__)
    parser.add_argument("--solver", default="daqp",
                        choices=["daqp", "osqp_persistent", "osqp", "clarabel"],
                        help="the coupled MPC's QP solver: DAQP, a dual active-set method "
                             "(default), OSQP set up once per block and updated per step, OSQP "
                             "through Drake's wrapper (set up on every solve), or Clarabel")
    parser.add_argument("--level", type=float, default=LEVEL,
                        help="confidence level of the cautious tightening (default %(default)s)")
    parser.add_argument("--force-after", type=int, default=None, metavar="K",
                        help="accept a data update that leaves the trackable set after K "
                             "consecutive such rejections (default: never)")
    args = parser.parse_args(argv)
    figures, logs = run(duration=args.duration, seed=args.seed, level=args.level,
                        meshcat=args.meshcat, solver=args.solver, force_after=args.force_after)
    learned = logs.pop("learned")
    mean_only, logs_mo = run(duration=args.duration, seed=args.seed, level=None,
                             solver=args.solver, learned=learned, force_after=args.force_after)
    logs_mo.pop("learned")
    return report(args.out, figures, logs, mean_only, logs_mo, learned["seconds"])


def report(out, figures, logs, mean_only, logs_mo, fit_seconds):
    """Merge the cautious run's figures with the mean-only run's (``*_mean_only``) and the
    seed's table (``seed_*``, ``*_over_seed``); write the JSON and the plots."""
    figures = dict(figures)
    for key in [k for k in figures if k.startswith("e_") and not k.endswith("_max")] + [
            "violations", "coupling_violations", "coupling_max_offset_mm", "solve_median_ms",
            "solve_p99_ms", "within_budget_share", "updates_accepted", "updates_rejected",
            "solve_cpu_median_ms", "solve_cpu_p99_ms", "solve_own_cpu_median_ms",
            "solve_own_cpu_p99_ms", "within_budget_share_own_cpu", "fallback_steps",
            "failed_solves", "tightening_dropped_steps", "velocity_box_use"]:
        figures[f"{key}_mean_only"] = mean_only[key]
    for key, value in SEED_TABLE.items():
        figures[f"seed_{key}"] = value
        figures[f"{key}_over_seed"] = figures[key] / value
    figures["reference_fit_s"] = float(fit_seconds)
    write_report(out, NAME, figures, plots=plot(logs, logs_mo))
    return figures


__all__ = ["HORIZON", "PERIOD", "V_MAX", "A_MAX", "P_BOX", "task_space_model",
           "make_breathing_mpc", "rpy_rate_matrix", "rpy_rate_matrix_dot", "trackability_boxes",
           "learn_reference", "dense_grid", "lateral_map", "coupled_mpc_problem",
           "make_coupled_mpc", "skin_offsets", "build_loop",
           "run", "main"]

if __name__ == "__main__":
    main()
