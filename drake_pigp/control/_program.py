"""The sparse (multiple-shooting) program in ``(x_0..x_N, u_0..u_{N-1})``, built once.

Shared by :class:`~drake_pigp.control.sparse_qp.SparseQP` (affine dynamics: the QP as it
stands), :class:`~drake_pigp.control.rti.RealTimeIteration` (the dynamics, output costs and
output rows re-linearised in place each step) and :class:`~drake_pigp.control.nlp.FullNLP`
(nonlinear dynamics and output constraints with exact Jacobians instead of the linear rows).
"""

from __future__ import annotations

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import MathematicalProgram

from .ocp import Ellipsoid


class SparseProgram:
    """The OCP as one ``MathematicalProgram``; the per-step updates are its methods.

    Bindings kept for in-place updates: ``initial_state`` (``x_0 = x0`` as equal bounds),
    ``state_bounds`` (the state box on ``x_1..x_N``, or ``None``),
    ``dynamics_rows`` (per stage ``[A_i B_i -I][x_i; u_i; x_{i+1}] = -c_i``; absent for the NLP),
    ``output_rows`` (per stage ``H_i x_i`` in ``Y``), ``state_costs`` (per stage, the fixed
    Hessian ``C'QC``, or the linearised output cost of RTI) and ``linear_cost`` (the references,
    which enter linearly).
    """

    def __init__(self, ocp, nonlinear_constraints=False, conic=True):
        self.ocp = ocp
        nx, nu, ny, N = ocp.num_states, ocp.num_inputs, ocp.num_outputs, ocp.horizon
        out, dyn = ocp.output_map, ocp.dynamics
        prog = MathematicalProgram()
        X = [prog.NewContinuousVariables(nx, f"x{i}") for i in range(N + 1)]
        U = [prog.NewContinuousVariables(nu, f"u{i}") for i in range(N)]
        self.prog, self.X, self.U = prog, X, U
        self.x_all, self.u_all = np.concatenate(X), np.concatenate(U)
        self.z_all = np.concatenate([self.x_all, self.u_all])
        self.initial_state = prog.AddBoundingBoxConstraint(np.zeros(nx), np.zeros(nx), X[0])
        self.dynamics_rows, self.output_rows = [], []
        if not nonlinear_constraints:
            A0, B0, c0 = (dyn.affine if dyn.affine is not None else
                          (a[0] for a in dyn.linearize(np.zeros((1, nx)), np.zeros((1, nu)))))
            for i in range(N):
                self.dynamics_rows.append(prog.AddLinearEqualityConstraint(
                    np.hstack([A0, B0, -np.eye(nx)]), -c0, np.concatenate([X[i], U[i], X[i + 1]])))
        # the state box on x_1..x_N (its bounds are reset per step by the cautious RTI)
        self.state_bounds = None
        if ocp.x_bounds.is_bounded:
            self.state_bounds = prog.AddBoundingBoxConstraint(
                np.tile(ocp.x_bounds.lower, N), np.tile(ocp.x_bounds.upper, N), np.concatenate(X[1:]))
        if ocp.u_bounds.is_bounded:
            prog.AddBoundingBoxConstraint(np.tile(ocp.u_bounds.lower, N),
                                          np.tile(ocp.u_bounds.upper, N), self.u_all)
        y_lo, y_hi = ocp.y_bounds.lower, ocp.y_bounds.upper
        if ocp.y_bounds.is_bounded and not nonlinear_constraints:
            C = out.matrix if out.is_linear else np.zeros((ny, nx))
            for i in range(1, N + 1):
                self.output_rows.append(prog.AddLinearConstraint(C, y_lo, y_hi, X[i]))
        ts = ocp.terminal_set
        if isinstance(ts, Ellipsoid):
            if nonlinear_constraints:
                PE, center = np.asarray(ts.P), np.asarray(ts.center)
                prog.AddConstraint(lambda x: np.array([(x - center) @ PE @ (x - center)]),
                                   np.array([-np.inf]), np.array([ts.radius ** 2]), X[N])
            else:
                if not conic:
                    raise ValueError("terminal_set: an Ellipsoid is a second-order cone: OSQP "
                                     "cannot solve it; use solver='clarabel'")
                # |L'(x - c)| <= radius as the Lorentz cone [radius; L'(x - c)]
                L = np.linalg.cholesky(ts.P + 1e-14 * np.eye(nx))
                prog.AddLorentzConeConstraint(np.vstack([np.zeros((1, nx)), L.T]),
                                              np.concatenate([[ts.radius], -L.T @ ts.center]),
                                              X[N])
        elif ts is not None:
            prog.AddBoundingBoxConstraint(ts.lower, ts.upper, X[N])
        # costs: fixed Hessians per stage, one LinearCost carrying the references
        C = out.matrix
        H_stage = C.T @ ocp.Q @ C if out.is_linear else np.zeros((nx, nx))
        H_term = ocp.P if ocp.P_on_state else (C.T @ ocp.P @ C if out.is_linear
                                               else np.zeros((nx, nx)))
        self.state_costs = [prog.AddQuadraticCost(2.0 * (H_term if i == N else H_stage),
                                                  np.zeros(nx), 0.0, X[i], is_convex=True)
                            for i in range(N + 1)]
        for i in range(N):
            prog.AddQuadraticCost(2.0 * ocp.R, np.zeros(nu), 0.0, U[i], is_convex=True)
        self.linear_cost = prog.AddLinearCost(np.zeros(len(self.z_all)), 0.0, self.z_all)
        # the linear-cost maps: g_x = r G_r (stages < N), g_N = G_N r_N, g_u = -2 u_ref R
        if out.is_linear:
            self._G_r = -2.0 * ocp.Q @ C
            self._G_N = (-2.0 * ocp.P @ np.linalg.pinv(C) if ocp.P_on_state
                         else -2.0 * (ocp.P @ C).T)
        else:
            self._G_r = self._G_N = None
        if nonlinear_constraints:
            self._add_nonlinear_constraints()

    # ------------------------------------------------------------------ per-step updates
    def set_initial_state(self, x0):
        self.initial_state.evaluator().set_bounds(x0, x0)

    def set_references(self, reference, input_reference):
        """The references' linear cost: ``-2 C'Q r_i`` on ``x_i``, ``-2 R u_ref_i`` on ``u_i``."""
        N, nx = self.ocp.horizon, self.ocp.num_states
        g_x = np.zeros((N + 1, nx))
        if self._G_r is not None:
            g_x[:N] = reference[:N] @ self._G_r
            g_x[N] = self._G_N @ reference[N]
        g_u = -2.0 * input_reference @ self.ocp.R
        self.linear_cost.evaluator().UpdateCoefficients(
            np.concatenate([g_x.ravel(), g_u.ravel()]), 0.0)
        self._reference = reference

    def linearize_at(self, Xg, Ug, reference, linearization=None):
        """RTI: dynamics rows (and, for a nonlinear output map, output costs and rows) replaced by
        their first-order models about the guess ``(Xg, Ug)``; returns the dynamics' ``(A_i, B_i,
        f(x̄_i, ū_i))`` (``linearization``: those, already computed by the caller)."""
        ocp = self.ocp
        nx, N = ocp.num_states, ocp.horizon
        A, B, fbar = ocp.dynamics.linearize(Xg[:-1], Ug) if linearization is None else linearization
        minus_I = -np.eye(nx)
        for i in range(N):
            c = fbar[i] - A[i] @ Xg[i] - B[i] @ Ug[i]
            self.dynamics_rows[i].evaluator().UpdateCoefficients(np.hstack([A[i], B[i], minus_I]),
                                                                 -c)
        if not ocp.output_map.is_linear:
            Hs, hbar = ocp.output_map.linearize(Xg)
            y_lo, y_hi = ocp.y_bounds.lower, ocp.y_bounds.upper
            for i in range(N + 1):
                W = ocp.P if i == N else ocp.Q
                d = hbar[i] - Hs[i] @ Xg[i] - reference[i]  # y - r = H x + d
                self.state_costs[i].evaluator().UpdateCoefficients(
                    2.0 * Hs[i].T @ W @ Hs[i], 2.0 * Hs[i].T @ W @ d, 0.0, is_convex=True)
                if i >= 1 and self.output_rows:
                    off = hbar[i] - Hs[i] @ Xg[i]
                    self.output_rows[i - 1].evaluator().UpdateCoefficients(Hs[i], y_lo - off,
                                                                           y_hi - off)
        return A, B, fbar

    def initial_guess(self, Xg, Ug):
        initial = np.zeros(self.prog.num_vars())
        self.prog.SetDecisionVariableValueInVector(
            self.z_all, np.concatenate([Xg.ravel(), Ug.ravel()]), initial)
        return initial

    def plan(self, result):
        ocp = self.ocp
        return (np.asarray(result.GetSolution(self.x_all)).reshape(ocp.horizon + 1, ocp.num_states),
                np.asarray(result.GetSolution(self.u_all)).reshape(ocp.horizon, ocp.num_inputs))

    # ------------------------------------------------------------------ the NLP's constraints
    def _add_nonlinear_constraints(self):
        """Dynamics defects (and outputs) as one vector constraint each, Jacobians from the
        dynamics' and output map's ``linearize``; the nonlinear output cost likewise."""
        ocp = self.ocp
        nx, nu, N = ocp.num_states, ocp.num_inputs, ocp.horizon
        dyn, out = ocp.dynamics, ocp.output_map

        def defects(z):
            Xs = z[:(N + 1) * nx].reshape(N + 1, nx)
            Us = z[(N + 1) * nx:].reshape(N, nu)
            A, B, f = dyn.linearize(Xs[:-1], Us)
            J = np.zeros((N * nx, len(z)))
            for i in range(N):
                r = slice(i * nx, (i + 1) * nx)
                J[r, i * nx:(i + 1) * nx] = A[i]
                J[r, (i + 1) * nx:(i + 2) * nx] = -np.eye(nx)
                J[r, (N + 1) * nx + i * nu:(N + 1) * nx + (i + 1) * nu] = B[i]
            return (f - Xs[1:]).ravel(), J

        zeros = np.zeros(N * nx)
        self.prog.AddConstraint(_WithJacobian(defects), zeros, zeros, self.z_all,
                                description="dynamics")
        if ocp.y_bounds.is_bounded:
            def outputs(xs):
                H, h = out.linearize(xs.reshape(N, nx))
                return h.ravel(), _block_diag(H)

            self.prog.AddConstraint(_WithJacobian(outputs), np.tile(ocp.y_bounds.lower, N),
                                    np.tile(ocp.y_bounds.upper, N),
                                    np.concatenate(self.X[1:]), description="outputs")
        if not out.is_linear:
            Q, P = ocp.Q, ocp.P

            def output_cost(xs):
                H, h = out.linearize(xs.reshape(N + 1, nx))
                e = h - self._reference
                W = [Q] * N + [P]
                value = sum(e[i] @ W[i] @ e[i] for i in range(N + 1))
                grad = np.concatenate([2.0 * H[i].T @ W[i] @ e[i] for i in range(N + 1)])
                return value, grad

            self.prog.AddCost(_ScalarWithGradient(output_cost), self.x_all)


def _block_diag(H):
    n, ny, nx = H.shape
    J = np.zeros((n * ny, n * nx))
    for i in range(n):
        J[i * ny:(i + 1) * ny, i * nx:(i + 1) * nx] = H[i]
    return J


class _WithJacobian:
    """A Drake-callable vector constraint from ``fn(z) -> (value, jacobian)``: floats give the
    value, ``AutoDiffXd`` the chain rule ``value + J dz``."""

    def __init__(self, fn):
        self._fn = fn

    def __call__(self, z):
        if z.dtype == object:
            value, J = self._fn(ExtractValue(z).ravel())
            return InitializeAutoDiff(value, J @ ExtractGradient(z)).ravel()
        return self._fn(np.asarray(z, float))[0]


class _ScalarWithGradient:
    """A Drake-callable scalar cost from ``fn(z) -> (value, gradient)``."""

    def __init__(self, fn):
        self._fn = fn

    def __call__(self, z):
        if z.dtype == object:
            value, grad = self._fn(ExtractValue(z).ravel())
            return AutoDiffXd(float(value), grad @ ExtractGradient(z))
        return float(self._fn(np.asarray(z, float))[0])
