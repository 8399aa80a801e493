"""One OSQP problem set up once and re-solved with new vectors: the solver cache of
``CondensedQP(solver="osqp_persistent")``.

OSQP (Stellato et al. 2020, "OSQP: an operator splitting solver for quadratic programs") solves

    min_z 1/2 z' P z + q' z   s.t.   l <= A z <= u

by ADMM on the KKT system ``[P + sigma I, A'; A, -1/rho]``. Its setup (Ruiz scaling of ``P, A``
and the factorisation of that system) depends on ``P``, ``A``, ``rho`` and the kind of each row
(equality, inequality, free: it sets that row's ``rho``), not on ``q, l, u``. Drake's wrapper
(``MathematicalProgram`` -> ``OsqpSolver``) runs the setup on every ``Solve``; a tracking MPC
changes only ``q, l, u`` from step to step, so :class:`OsqpWorkspace` keeps one ``osqp.OSQP``
instance and per solve calls its update API (``update(q=, l=, u=)``, and ``Px`` / ``Ax`` for new
values on the set-up sparsity pattern), ``warm_start`` and ``solve``.

What a solve depends on, and why the instance is a cache, not state:

* the problem data given to :meth:`solve` and the primal start ``x`` (the caller's guess: in the
  MPC, the shifted previous plan kept in the controller's Context);
* the dual start: the shifted duals of this instance's own last solve when ``x`` IS that solve's
  solution shifted (``primal_shift``; the MPC's guess after a successful step), else zeros (a
  cold start, another context's guess, a fallback plan: the dual start Drake's wrapper uses);
* ``rho``: OSQP adapts it during a solve; it is reset to the setting after any solve that
  changed it, so every solve starts from the set-up ``rho`` and factorisation.

So what carries over beyond the Context is a dual warm start, and a warm start changes the
answer only within the solver's tolerances (``eps_abs``, ``eps_rel``: the same termination
test, on the unscaled residuals, as Drake's path). Two contexts sharing one instance are safe:
neither's guess is the other's last plan, so each then starts its duals at zero. One difference
from Drake's path that is not a warm start: the cost scaling of the Ruiz equilibration is taken
from ``P`` and the ``q`` given at construction, not re-derived from each step's ``q`` (Drake's
per-solve setup); it changes the iterates, not the termination test.

Codes follow Drake's ``OsqpSolver``: solved (also "solved inaccurate") 0, primal infeasible
``kInfeasibleConstraints``, dual infeasible ``kDualInfeasible``, iteration limit
``kIterationLimit``, anything else ``kSolverSpecificError``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
from pydrake.solvers import SolutionResult

__all__ = ["OsqpWorkspace", "osqp_code"]

#: OSQP's status_val -> Drake's SolutionResult, as Drake's OsqpSolver maps them
_INFEASIBLE = int(SolutionResult.kInfeasibleConstraints)
_CODES = {1: 0, 2: 0,                                           # solved, solved inaccurate
          3: _INFEASIBLE, 4: _INFEASIBLE,
          5: int(SolutionResult.kDualInfeasible), 6: int(SolutionResult.kDualInfeasible),
          7: int(SolutionResult.kIterationLimit)}


def osqp_code(status_val):
    """Drake's ``SolutionResult`` (as an int) for OSQP's ``status_val``, as ``OsqpSolver``
    maps it."""
    return _CODES.get(int(status_val), int(SolutionResult.kSolverSpecificError))


class OsqpWorkspace:
    """``osqp.OSQP`` set up once on ``P`` (symmetric, its upper triangle used) and ``A``.

    Args:
        P: ``(n, n)`` cost Hessian (dense or sparse); its nonzero pattern is fixed.
        A: ``(m, n)`` constraint rows; pattern fixed.
        q, l, u: representative vectors for the setup (``l, u`` fix each row's kind: keep
            their infinite entries where later bounds have them).
        settings: OSQP settings (``eps_abs``, ``polishing``, ...), Drake's option names.
        primal_shift, dual_shift: ``(n,)`` and ``(m,)`` index arrays: ``x[primal_shift]`` is
            a solution ``x`` moved one stage on (the MPC's shift), ``y[dual_shift]`` its duals
            likewise; ``None``: no dual warm start.
    """

    def __init__(self, P, A, q, l, u, settings, *, primal_shift=None, dual_shift=None):
        import osqp

        P = scipy.sparse.triu(scipy.sparse.csc_matrix(P), format="csc")
        A = scipy.sparse.csc_matrix(A)
        n, m = P.shape[0], A.shape[0]
        if P.shape != (n, n) or A.shape[1] != n:
            raise ValueError(f"P, A: expected shapes (n, n) and (m, n), found {P.shape} and "
                             f"{A.shape}")
        self.n, self.m = n, m
        self._P_pattern, self._A_pattern = (P.indptr.copy(), P.indices.copy()), \
            (A.indptr.copy(), A.indices.copy())
        settings = {"verbose": 0, **settings}
        self.rho = float(settings.get("rho", 0.1))
        self._solver = osqp.OSQP()
        self._inf = float(self._solver.constant("OSQP_INFTY"))
        self._solver.setup(P, np.asarray(q, float), A, *self._bounds(l, u), **settings)
        if (primal_shift is None) != (dual_shift is None):
            raise ValueError("primal_shift, dual_shift: expected both or neither")
        self._shift = None if primal_shift is None else (np.asarray(primal_shift, int),
                                                         np.asarray(dual_shift, int))
        self._last = None   # (x, y) of the last successful solve

    def _bounds(self, l, u):
        return (np.maximum(np.asarray(l, float), -self._inf),
                np.minimum(np.asarray(u, float), self._inf))

    def solve(self, q, l, u, x=None, *, P=None, A=None):
        """``(code, x, iterations, info)`` of the QP with these vectors (and new values of ``P``,
        ``A`` on their set-up patterns), from the primal start ``x`` (``None``: zeros)."""
        solver = self._solver
        update = dict(q=np.asarray(q, float))
        update["l"], update["u"] = self._bounds(l, u)
        for name, M, pattern in (("Px", P, self._P_pattern), ("Ax", A, self._A_pattern)):
            if M is not None:
                M = scipy.sparse.csc_matrix(M)
                if name == "Px":
                    M = scipy.sparse.triu(M, format="csc")
                M.sort_indices()
                if not (np.array_equal(M.indptr, pattern[0]) and
                        np.array_equal(M.indices, pattern[1])):
                    raise ValueError(f"{name[0]}: expected the set-up sparsity pattern, found "
                                     "another (build a new workspace)")
                update[name] = M.data
        solver.update(**update)
        x0 = np.zeros(self.n) if x is None else np.asarray(x, float)
        y0 = np.zeros(self.m)
        if self._shift is not None and self._last is not None and x is not None:
            px, py = self._shift
            if np.array_equal(x0, self._last[0][px]):
                y0 = self._last[1][py]
        solver.warm_start(x=x0, y=y0)
        result = solver.solve(raise_error=False)
        info = result.info
        if info.rho_updates > 0:
            solver.update_settings(rho=self.rho)   # back to the set-up rho and factorisation
        code = osqp_code(info.status_val)
        x_sol = np.array(result.x, dtype=float)
        if code == 0 and np.isfinite(x_sol).all():
            self._last = (x_sol, np.array(result.y, dtype=float))
        else:
            self._last = None
        return code, x_sol, int(info.iter), info
