"""Real-time iteration (RTI; Diehl, Bock and Schlöder 2005) for nonlinear dynamics or outputs.

Each step solves ONE QP: the sparse program of
:class:`~drake_pigp.control._program.SparseProgram` with the dynamics
``x_{i+1} = f(x̄_i, ū_i) + A_i (x_i - x̄_i) + B_i (u_i - ū_i)`` (and a nonlinear output map)
linearised about the guess ``(x̄, ū)``, in place (``UpdateCoefficients`` per stage; Jacobians
from the dynamics' ``linearize``, one batched jitted JAX call for a JAX model). The guess is
the previous plan shifted by one stage, so that over the steps the iterates follow the NLP's
solution (one SQP iteration per sampling instant). Without a guess (the first step) it runs
``initial_iterations`` SQP iterations from ``x̄_i = x_0``, ``ū_i = 0`` (projected on the input
box).
"""

from __future__ import annotations

import numpy as np

from ._program import SparseProgram
from .strategy import Strategy, failure_code, iterations_of

__all__ = ["RealTimeIteration"]


class RealTimeIteration(Strategy):
    """RTI: one Gauss-Newton SQP step (a QP, ``"osqp"`` or ``"clarabel"``) per ``solve``."""

    solvers = ("osqp", "clarabel")

    def __init__(self, ocp, solver=None, solver_options=None, initial_iterations=10):
        super().__init__(ocp, solver, solver_options)
        if int(initial_iterations) < 1:
            raise ValueError(f"initial_iterations: expected an integer >= 1, found "
                             f"{initial_iterations}")
        self.initial_iterations = int(initial_iterations)
        self.program = SparseProgram(ocp, conic=self.solver != "osqp")

    def _linearize(self, Xg, Ug):
        """The dynamics' ``(A_i, B_i, f(x̄_i, ū_i))`` about the guess ``(Xg, Ug)``, and what
        :meth:`_update_constraints` needs besides (plain RTI: ``None``; the cautious variant: the
        model's torque covariance at the same stage points, from the same model evaluations)."""
        return self.ocp.dynamics.linearize(Xg[:-1], Ug), None

    def _update_constraints(self, guess, A, B, extra):
        """Hook run after each linearisation about ``guess = (X, U)`` with its stage Jacobians
        ``A``, ``B`` (and :meth:`_linearize`'s ``extra``), before the QP is solved (plain RTI:
        nothing; the cautious variant tightens the state box here)."""

    def _solve(self, x0, reference, input_reference, guess):
        program = self.program
        if guess is None:
            guess = self.cold_start(x0)
            iterations = self.initial_iterations
        else:
            iterations = 1
        program.set_initial_state(x0)
        program.set_references(reference, input_reference)
        total_iterations = 0
        for k in range(iterations):
            linearization, extra = self._linearize(*guess)
            A, B, _ = program.linearize_at(*guess, reference, linearization)
            self._update_constraints(guess, A, B, extra)
            result = self._solver.Solve(program.prog, None, self._options)
            total_iterations += iterations_of(result)
            X, U = program.plan(result)
            if not result.is_success():
                return failure_code(result), X, U, total_iterations, k + 1, None
            guess = (X, U)
        return 0, X, U, total_iterations, iterations, None
