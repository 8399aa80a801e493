"""The full nonlinear program, solved to convergence by IPOPT or SNOPT at every step.

The sparse program of :class:`~drake_pigp.control._program.SparseProgram` with the dynamics
defects ``f(x_i, u_i) - x_{i+1} = 0`` (and the outputs ``h(x_i)`` in ``Y``) as one vector
constraint each, their Jacobians from the dynamics' and output map's ``linearize`` (JAX for a
JAX model), warm-started from ``guess`` (the shifted previous plan) or from ``x_i = x_0``,
``u_i = 0`` (projected on the input box). The reference of RTI's iterates: what RTI converges
to when the reference stops moving.
"""

from __future__ import annotations

import numpy as np

from ._program import SparseProgram
from .strategy import Strategy, failure_code, iterations_of

__all__ = ["FullNLP"]


class FullNLP(Strategy):
    """The NLP to convergence per ``solve`` (``"ipopt"`` or ``"snopt"``)."""

    solvers = ("ipopt", "snopt")

    def __init__(self, ocp, solver=None, solver_options=None):
        super().__init__(ocp, solver, solver_options)
        self.program = SparseProgram(ocp, nonlinear_constraints=True)

    def _solve(self, x0, reference, input_reference, guess):
        program = self.program
        if guess is None:
            guess = self.cold_start(x0)
        program.set_initial_state(x0)
        program.set_references(reference, input_reference)
        result = self._solver.Solve(program.prog, program.initial_guess(*guess), self._options)
        X, U = program.plan(result)
        code = 0 if result.is_success() else failure_code(result)
        return code, X, U, iterations_of(result), 1, None
