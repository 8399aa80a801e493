"""Condensed QP: the states eliminated, one input-only QP per decoupled block, and the
unconstrained minimiser first.

For affine dynamics ``x_{i+1} = A x_i + B u_i + c`` the stacked states are
``X = [x_1; ...; x_N] = Phi x_0 + Gam U + w``, so the OCP is the QP in the inputs ``U`` alone:
cost ``1/2 U' H U + f' U`` with the FIXED Hessian ``H = 2 (Gam' Qbar Gam + Rbar)`` and
``f = F_x x_0 + F_r r + F_u u_ref + f_w`` (one matrix-vector product per step); the state,
output and terminal-box rows are ``Gam U`` with bounds shifted by ``Phi x_0 + w``. Condensing
stays well conditioned for (marginally) stable models, spectral radius of ``A`` <= 1, which is
when :func:`~drake_pigp.control.choose_strategy` picks it.

* ``decouple=True``: the connected components of the coupling graph of ``A, B, C, Q, R, P``
  become separate programs (six decoupled axes: six small QPs instead of one large one), each
  built once with a fixed ``QuadraticCost``, a ``LinearCost`` (``UpdateCoefficients`` per step),
  one ``LinearConstraint`` (``set_bounds`` per step) and the fixed input box; warm-started from
  ``guess`` (Drake's OSQP wrapper passes the primal guess on to OSQP). Drake's wrapper sets OSQP
  up again on every solve; ``solver="osqp_persistent"`` keeps one OSQP instance per block, set
  up once (the block's ``H`` and rows are fixed) and given only the step's ``f`` and bounds
  (:mod:`~drake_pigp.control.osqp_workspace`).
* ``unconstrained_first=True``: each block's ``H`` is positive definite and fixed, so before
  calling the QP solver each step minimises the block's cost without its inequality rows,
  ``U = -H_b^-1 f_b`` by one Cholesky solve with ``H_b`` factored once at construction (it
  replaced a second Drake program solved by ``EqualityConstrainedQPSolver``: the same linear
  solve, without the 0.1 ms per block of Drake's per-solve program setup, measured on the
  breathing OCP). If that minimiser satisfies every row and
  input bound (to ``feasibility_tolerance``), it satisfies the KKT conditions of the constrained
  QP with zero multipliers, so it *is* the optimum of the convex QP, exactly, and the QP solver
  is not called for that block (``qp_solves`` counts the blocks that needed it). It is the first
  step of a primal active-set method with an empty working set: a tracking MPC spends most steps
  with no active constraint on most axes.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg
import scipy.sparse
from pydrake.solvers import MathematicalProgram, SolutionResult
from scipy.sparse.csgraph import connected_components

from .ocp import Ellipsoid
from .strategy import (DAQP, NON_FINITE_SOLUTION, PERSISTENT_OSQP, Strategy, failure_code,
                       iterations_of)

__all__ = ["CondensedQP"]

#: DAQP's infinity, and its exit flags as Drake's SolutionResult: 1 optimal, 2 optimal with soft
#: constraints violated (none here), -1 infeasible, -3 unbounded, -4 iteration limit
_DAQP_INF = 1e30
_DAQP_CODES = {1: 0, 2: 0, -1: int(SolutionResult.kInfeasibleConstraints),
               -3: int(SolutionResult.kUnbounded), -4: int(SolutionResult.kIterationLimit)}


class CondensedQP(Strategy):
    """Input-only QPs per decoupled block, each tried unconstrained first (module docstring).

    Args:
        ocp: an OCP with affine dynamics, a linear output map and no ellipsoidal terminal set.
        solver, solver_options: ``"osqp"`` (default), ``"clarabel"`` or ``"osqp_persistent"``
            (OSQP from the ``osqp`` package, one instance per block set up once and updated per
            step: :class:`~drake_pigp.control.osqp_workspace.OsqpWorkspace`, Drake's OSQP
            settings) or ``"daqp"`` (the dual active-set solver DAQP, called directly, cold),
            options over the defaults.
        decouple: one program per decoupled block (``True``) or one for all inputs.
        unconstrained_first: try each block's unconstrained minimiser before the QP solver.
        feasibility_tolerance: absolute slack (in the rows' units) of that test.
        record_profile: fill :attr:`OcpSolution.profile` (a few microseconds per step).

    ``blocks`` lists the blocks (``inputs``: their input indices).
    """

    solvers = ("osqp", "clarabel", PERSISTENT_OSQP, DAQP)

    def __init__(self, ocp, solver=None, solver_options=None, *, decouple=True,
                 unconstrained_first=True, feasibility_tolerance=1e-9, record_profile=False):
        super().__init__(ocp, solver, solver_options)
        if not ocp.is_linear_quadratic or isinstance(ocp.terminal_set, Ellipsoid):
            raise ValueError("ocp: CondensedQP needs affine dynamics, a linear output map and "
                             "no ellipsoidal terminal set (formulation='condensed' needs "
                             "method='qp'); use SparseQP, RealTimeIteration or FullNLP")
        if not (np.isfinite(feasibility_tolerance) and feasibility_tolerance >= 0):
            raise ValueError(f"feasibility_tolerance: expected a finite number >= 0, found "
                             f"{feasibility_tolerance}")
        self.decouple = bool(decouple)
        self.unconstrained_first = bool(unconstrained_first)
        self.feasibility_tolerance = float(feasibility_tolerance)
        self.record_profile = bool(record_profile)
        self._condense()
        self._build_blocks()

    # ------------------------------------------------------------------ construction
    def _condense(self):
        ocp = self.ocp
        nx, nu, ny, N = ocp.num_states, ocp.num_inputs, ocp.num_outputs, ocp.horizon
        A, B, c = (np.asarray(a) for a in ocp.dynamics.affine)
        C, Q, R, P = (np.asarray(a) for a in (ocp.output_map.matrix, ocp.Q, ocp.R, ocp.P))
        Phi = np.zeros((N * nx, nx))
        Gam = np.zeros((N * nx, N * nu))
        w = np.zeros(N * nx)
        Ak, wk = np.eye(nx), np.zeros(nx)
        AkB = [B]
        for i in range(1, N):
            AkB.append(A @ AkB[-1])
        for i in range(N):
            Ak = A @ Ak
            wk = A @ wk + c
            Phi[i * nx:(i + 1) * nx] = Ak
            w[i * nx:(i + 1) * nx] = wk
            for j in range(i + 1):
                Gam[i * nx:(i + 1) * nx, j * nu:(j + 1) * nu] = AkB[i - j]
        H_stage = C.T @ Q @ C
        H_term = P if ocp.P_on_state else C.T @ P @ C
        Qbar = scipy.linalg.block_diag(*([H_stage] * (N - 1) + [H_term]))
        H = 2.0 * (Gam.T @ Qbar @ Gam + np.kron(np.eye(N), R))
        self._H = 0.5 * (H + H.T)
        # linear term: g_x(r) for stages 1..N (stage 0's state cost is constant in U)
        G_ref = np.zeros((N * nx, (N + 1) * ny))
        for i in range(1, N):
            G_ref[(i - 1) * nx:i * nx, i * ny:(i + 1) * ny] = -2.0 * C.T @ Q
        G_ref[(N - 1) * nx:, N * ny:] = (-2.0 * P @ np.linalg.pinv(C) if ocp.P_on_state
                                         else -2.0 * C.T @ P)
        self._F_x = 2.0 * Gam.T @ Qbar @ Phi
        self._F_r = Gam.T @ G_ref
        self._F_u = -2.0 * np.kron(np.eye(N), R)
        self._f_w = 2.0 * Gam.T @ Qbar @ w
        self._Phi, self._Gam, self._w = Phi, Gam, w
        # inequality rows: x_{1..N} boxes, y_{1..N} boxes, terminal box; node = graph vertex
        # and each row's (kind, stage): the warm start's shift of the duals (osqp_persistent)
        rows_M, rows_lo, rows_hi, rows_node, rows_kind, rows_stage = [], [], [], [], [], []

        def add_rows(M_state, lo, hi, nodes, kinds, stages):  # M_state: rows acting on X (N nx)
            keep = np.isfinite(lo) | np.isfinite(hi)
            rows_M.append(M_state[keep]), rows_lo.append(lo[keep]), rows_hi.append(hi[keep])
            rows_node.append(nodes[keep]), rows_kind.append(kinds[keep])
            rows_stage.append(stages[keep])

        I_X = np.eye(N * nx)
        stage = np.repeat(np.arange(N), nx)
        add_rows(I_X, np.tile(ocp.x_bounds.lower, N), np.tile(ocp.x_bounds.upper, N),
                 np.tile(np.arange(nx), N), np.tile(np.arange(nx), N), stage)
        if ocp.y_bounds.is_bounded:
            add_rows(np.kron(np.eye(N), C), np.tile(ocp.y_bounds.lower, N),
                     np.tile(ocp.y_bounds.upper, N), np.tile(nx + nu + np.arange(ny), N),
                     np.tile(nx + np.arange(ny), N), np.repeat(np.arange(N), ny))
        if ocp.terminal_set is not None:
            add_rows(I_X[(N - 1) * nx:], np.asarray(ocp.terminal_set.lower),
                     np.asarray(ocp.terminal_set.upper), np.arange(nx),
                     nx + ny + np.arange(nx), np.full(nx, N - 1))
        M_rows = np.vstack(rows_M)
        self._row_G = M_rows @ Gam                      # rows acting on U
        self._row_off = (M_rows @ Phi, M_rows @ w)      # offset O x0 + o
        self._row_lo, self._row_hi = np.concatenate(rows_lo), np.concatenate(rows_hi)
        self._row_node = np.concatenate(rows_node).astype(int)
        self._row_kind = np.concatenate(rows_kind).astype(int)
        self._row_stage = np.concatenate(rows_stage).astype(int)
        self._coupling = (A, B, C, Q, R, P, H_stage, H_term)

    def _components(self):
        """Connected components of the coupling graph over states, inputs and outputs."""
        ocp = self.ocp
        nx, nu = ocp.num_states, ocp.num_inputs
        A, B, C, Q, R, P, H_stage, H_term = self._coupling
        n_nodes = nx + nu + ocp.num_outputs
        if not self.decouple:
            return np.zeros(n_nodes, int)
        adj = np.zeros((n_nodes, n_nodes), dtype=bool)
        sx, su, sy = slice(0, nx), slice(nx, nx + nu), slice(nx + nu, n_nodes)
        adj[sx, sx] |= (A != 0) | (H_stage != 0) | (H_term != 0)
        adj[sx, su] |= B != 0
        adj[sy, sx] |= C != 0
        adj[sy, sy] |= (Q != 0) | ((P != 0) if not ocp.P_on_state else False)
        adj[su, su] |= R != 0
        _, label = connected_components(scipy.sparse.csr_matrix(adj | adj.T), directed=False)
        with_input = set(label[nx:nx + nu])
        if any(lab not in with_input for lab in label[:nx]):
            return np.zeros(n_nodes, int)  # an uncontrolled part: keep one block
        return label

    def _build_blocks(self):
        ocp = self.ocp
        nx, nu, N = ocp.num_states, ocp.num_inputs, ocp.horizon
        label = self._components()
        self.blocks = []
        for b in sorted(set(label[nx:nx + nu])):
            inputs = np.flatnonzero(label[nx:nx + nu] == b)
            cols = (np.arange(N)[:, None] * nu + inputs[None, :]).ravel()  # stage-major
            rows = np.flatnonzero(label[self._row_node] == b)
            G_b = self._row_G[np.ix_(rows, cols)]
            prog = MathematicalProgram()
            Ub = prog.NewContinuousVariables(len(cols), f"u_block{b}")
            prog.AddQuadraticCost(self._H[np.ix_(cols, cols)], np.zeros(len(cols)), 0.0, Ub,
                                  is_convex=True)
            lin = prog.AddLinearCost(np.zeros(len(cols)), 0.0, Ub)
            con = None
            if len(rows):
                con = prog.AddLinearConstraint(G_b, self._row_lo[rows], self._row_hi[rows], Ub)
            lo_u = np.tile(ocp.u_bounds.lower, N)[cols]
            hi_u = np.tile(ocp.u_bounds.upper, N)[cols]
            if np.any(np.isfinite(lo_u)) or np.any(np.isfinite(hi_u)):
                prog.AddBoundingBoxConstraint(lo_u, hi_u, Ub)
            # the cost without the inequality rows: its minimiser, when feasible, is the
            # block's optimum; H_b is fixed, so factored once (no shortcut if it is singular)
            chol = None
            if self.unconstrained_first:
                try:
                    chol = scipy.linalg.cho_factor(self._H[np.ix_(cols, cols)])
                except np.linalg.LinAlgError:
                    chol = None
            blk = dict(prog=prog, chol=chol, U=Ub, cols=cols, rows=rows, G=G_b, lin=lin,
                       con=con, lo_u=lo_u, hi_u=hi_u, inputs=inputs,
                       box=bool(np.any(np.isfinite(lo_u)) or np.any(np.isfinite(hi_u))))
            if self.solver == PERSISTENT_OSQP:
                blk["workspace"] = self._workspace(blk)
            if self.solver == DAQP:
                blk["H"] = np.ascontiguousarray(self._H[np.ix_(cols, cols)])
            self.blocks.append(blk)
        # the blocks must not couple through the rows (true by construction; checked)
        covered = np.zeros(self._row_G.shape, bool)
        for blk in self.blocks:
            covered[np.ix_(blk["rows"], blk["cols"])] = True
        if np.any(self._row_G[~covered] != 0):
            raise AssertionError("condensed blocks couple through constraint rows")

    def _workspace(self, blk):
        """The block's QP as an :class:`~drake_pigp.control.osqp_workspace.OsqpWorkspace`: the
        rows ``G U`` then (if bounded) the input box, as Drake's wrapper stacks them; set up
        at ``x0 = 0`` (the rows' kinds do not depend on ``x0``), with the stage shifts of the
        plan and of the duals for the warm start."""
        from .osqp_workspace import OsqpWorkspace

        N, cols, rows = self.ocp.horizon, blk["cols"], blk["rows"]
        nb = len(blk["inputs"])
        A = [blk["G"]] + ([np.eye(len(cols))] if blk["box"] else [])
        lo = [self._row_lo[rows] - self._row_off[1][rows]] + ([blk["lo_u"]] if blk["box"] else [])
        hi = [self._row_hi[rows] - self._row_off[1][rows]] + ([blk["hi_u"]] if blk["box"] else [])
        # a stage-major vector moved one stage on, the last stage kept (the MPC's shift)
        stage_u, within = np.divmod(np.arange(len(cols)), nb)
        primal_shift = np.minimum(stage_u + 1, N - 1) * nb + within
        kind = np.concatenate([self._row_kind[rows]] + (
            [-1 - blk["inputs"][within]] if blk["box"] else []))
        stage = np.concatenate([self._row_stage[rows]] + ([stage_u] if blk["box"] else []))
        where = {(k, i): r for r, (k, i) in enumerate(zip(kind, stage))}
        dual_shift = np.array([where.get((k, min(i + 1, N - 1)), r)
                               for r, (k, i) in enumerate(zip(kind, stage))], dtype=int)
        return OsqpWorkspace(self._H[np.ix_(cols, cols)], np.vstack(A), np.zeros(len(cols)),
                             np.concatenate(lo), np.concatenate(hi), self._options,
                             primal_shift=primal_shift, dual_shift=dual_shift)

    # ------------------------------------------------------------------ the step
    def _timed_solve(self, solver, prog, guess, options, profile):
        if profile is None:
            return solver.Solve(prog, guess, options)
        t0 = time.perf_counter()
        result = solver.Solve(prog, guess, options)
        wall = time.perf_counter() - t0
        try:
            details = result.get_solver_details()
        except RuntimeError:  # solvers without details (the equality-constrained QP solver)
            details = None
        profile["solve_wall_s"] += wall
        profile["solver_own_s"] += getattr(details, "run_time",
                                           getattr(details, "solve_time", wall))
        profile["solver_setup_s"] += getattr(details, "setup_time", 0.0)
        return result

    def _persistent_solve(self, blk, f, lo, hi, U_guess, profile):
        """``(code, U_block, iterations)`` from the block's OSQP workspace (bounds: the rows'
        then the input box's)."""
        if blk["box"]:
            lo, hi = np.concatenate([lo, blk["lo_u"]]), np.concatenate([hi, blk["hi_u"]])
        t0 = time.perf_counter()
        code, Ub, iterations, info = blk["workspace"].solve(f, lo, hi, U_guess)
        if profile is not None:
            profile["solve_wall_s"] += time.perf_counter() - t0
            profile["solver_own_s"] += info.run_time
            profile["solver_setup_s"] += info.setup_time
        return code, (Ub if code == 0 else np.full(len(Ub), np.nan)), iterations

    def _daqp_solve(self, blk, f, lo, hi, profile):
        """``(code, U_block, iterations)`` by DAQP, cold (a dual active-set method: it starts
        from the unconstrained minimiser and adds the violated rows; nothing kept between
        solves). The input box goes in as DAQP's simple bounds (listed before the rows)."""
        import daqp

        if blk["box"]:
            lo, hi = np.concatenate([blk["lo_u"], lo]), np.concatenate([blk["hi_u"], hi])
        t0 = time.perf_counter()
        x, _, flag, info = daqp.solve(blk["H"], np.ascontiguousarray(f),
                                      np.ascontiguousarray(blk["G"]),
                                      np.minimum(hi, _DAQP_INF), np.maximum(lo, -_DAQP_INF),
                                      np.zeros(len(hi), dtype=np.int32), **self._options)
        if profile is not None:
            profile["solve_wall_s"] += time.perf_counter() - t0
            profile["solver_own_s"] += info["solve_time"]
            profile["solver_setup_s"] += info["setup_time"]
        code = _DAQP_CODES.get(int(flag), int(SolutionResult.kSolverSpecificError))
        x = np.asarray(x, dtype=float)
        return code, (x if code == 0 else np.full(len(x), np.nan)), int(info["iterations"])

    def _solve(self, x0, reference, input_reference, guess):
        ocp = self.ocp
        nx, nu, N = ocp.num_states, ocp.num_inputs, ocp.horizon
        profile = (dict(solve_wall_s=0.0, solver_own_s=0.0, solver_setup_s=0.0)
                   if self.record_profile else None)
        f = (self._F_x @ x0 + self._F_r @ reference.ravel() + self._F_u @ input_reference.ravel()
             + self._f_w)
        off = self._row_off[0] @ x0 + self._row_off[1]
        lo, hi = self._row_lo - off, self._row_hi - off
        U_guess = None if guess is None else guess[1].ravel()
        U = np.empty(N * nu)
        code, iterations, qp_solves = 0, 0, 0
        tol = self.feasibility_tolerance
        for blk in self.blocks:
            cols, rows = blk["cols"], blk["rows"]
            if blk["chol"] is not None:
                # the exact minimiser without the inequality rows; feasible => optimal (KKT
                # with zero multipliers), so the QP solver is not needed for this block
                Ub = -scipy.linalg.cho_solve(blk["chol"], f[cols])
                if (Ub >= blk["lo_u"] - tol).all() and (Ub <= blk["hi_u"] + tol).all():
                    GU = blk["G"] @ Ub
                    if (GU >= lo[rows] - tol).all() and (GU <= hi[rows] + tol).all():
                        U[cols] = Ub
                        continue
            qp_solves += 1
            if "workspace" in blk:
                block_code, Ub, block_iterations = self._persistent_solve(
                    blk, f[cols], lo[rows], hi[rows], None if U_guess is None else U_guess[cols],
                    profile)
            elif "H" in blk:
                block_code, Ub, block_iterations = self._daqp_solve(blk, f[cols], lo[rows],
                                                                    hi[rows], profile)
            else:
                blk["lin"].evaluator().UpdateCoefficients(f[cols], 0.0)
                if blk["con"] is not None:
                    blk["con"].evaluator().set_bounds(lo[rows], hi[rows])
                result = self._timed_solve(self._solver, blk["prog"],
                                           None if U_guess is None else U_guess[cols],
                                           self._options, profile)
                Ub, block_iterations = result.GetSolution(), iterations_of(result)
                block_code = 0 if result.is_success() else failure_code(result)
            iterations += block_iterations
            finite = np.isfinite(Ub).all()
            if block_code != 0 or not finite:
                if code == 0:
                    code = block_code if block_code != 0 else NON_FINITE_SOLUTION
                Ub = Ub if finite else np.zeros(len(cols))
            U[cols] = Ub
        X = self._Phi @ x0 + self._Gam @ U + self._w
        states = np.vstack([x0[None, :], X.reshape(N, nx)])
        return code, states, U.reshape(N, nu), iterations, qp_solves, profile
