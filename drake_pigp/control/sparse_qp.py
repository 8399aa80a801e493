"""Sparse QP: the OCP with affine dynamics as one QP in ``(x_0..x_N, u_0..u_{N-1})``.

The general convex formulation: any affine model (stable or not), box and ellipsoidal terminal
sets (the latter a second-order cone, for Clarabel). Built once; each step only
``set_bounds`` on ``x_0`` and one ``LinearCost.UpdateCoefficients`` (the references enter the
cost linearly). The solver starts cold: OSQP's ADMM on this form is slow where the condensed
form (:class:`~drake_pigp.control.condensed_qp.CondensedQP`) applies, and interior-point
solvers ignore a primal guess.
"""

from __future__ import annotations

from ._program import SparseProgram
from .strategy import Strategy, failure_code, iterations_of

__all__ = ["SparseQP"]


class SparseQP(Strategy):
    """One QP per step on the sparse program (``solver`` ``"osqp"`` or ``"clarabel"``)."""

    solvers = ("osqp", "clarabel")

    def __init__(self, ocp, solver=None, solver_options=None):
        super().__init__(ocp, solver, solver_options)
        if not ocp.is_linear_quadratic:
            raise ValueError("ocp: SparseQP needs affine dynamics and a linear output map "
                             "(method='qp' needs affine ones); use RealTimeIteration or FullNLP")
        self.program = SparseProgram(ocp, conic=self.solver != "osqp")

    def _solve(self, x0, reference, input_reference, guess):
        program = self.program
        program.set_initial_state(x0)
        program.set_references(reference, input_reference)
        result = self._solver.Solve(program.prog, None, self._options)
        X, U = program.plan(result)
        code = 0 if result.is_success() else failure_code(result)
        return code, X, U, iterations_of(result), 1, None
