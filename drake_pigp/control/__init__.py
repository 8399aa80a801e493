"""Model predictive control without Drake's systems framework: the problem and its solvers.

* :mod:`.ocp` -- :class:`OptimalControlProblem`, the OCP as validated, immutable data
  (dynamics, horizon, period, weights ``Q, R, P``, the sets, the output map).
* :mod:`.dynamics` -- the prediction models it accepts: :class:`LinearDynamics` ``(A, B, c)`` or
  :class:`NonlinearDynamics` ``f(x, u)`` (JAX, or NumPy with its Jacobian).
* strategies, one interface ``solve(x0, reference, input_reference=None, guess=None) ->``
  :class:`OcpSolution`, each building its ``MathematicalProgram`` once and updating it in place:
  :class:`SparseQP`, :class:`CondensedQP` (per decoupled block, unconstrained minimiser first),
  :class:`RealTimeIteration`, :class:`FullNLP`; and the published PINC-MPC baseline
  :class:`RmspropShooting` (gradient descent through the model, inputs clipped).
* :class:`ModelDynamics` (:mod:`.model_dynamics`) -- any model of the project's protocol
  (L-GP, its compiled evaluator, ``MultibodyModel``, ...) as the discrete prediction model: its
  forward dynamics by RK4 (or semi-implicit Euler) over the period, Jacobians from the model.
* :class:`CautiousRealTimeIteration` (:mod:`.cautious`) -- RTI with the state box tightened by
  the model's torque covariance propagated along the horizon; the margins are
  :mod:`.tightening`'s (Hewing, Kabzan and Zeilinger 2019).
* :func:`choose_strategy` -- the automatic choice.

``drake_pigp.systems.ModelPredictiveController`` wraps an OCP and a strategy as a periodic
discrete-update ``LeafSystem``. This package imports ``pydrake.solvers``, never
``pydrake.systems``.
"""

from __future__ import annotations

import numpy as np

from .cautious import CautiousRealTimeIteration
from .condensed_qp import CondensedQP
from .nlp import FullNLP
from .gradient_descent import RmspropShooting
from .dynamics import (
    LinearDynamics,
    NonlinearDynamics,
    as_dynamics,
    discretize,
    discretize_dynamics,
)
from .model_dynamics import ModelDynamics
from . import tightening
from .ocp import Box, Ellipsoid, OptimalControlProblem, OutputMap
from .rti import RealTimeIteration
from .sparse_qp import SparseQP
from .strategy import DEFAULT_SOLVER_OPTIONS, OcpSolution, Strategy

__all__ = ["Box", "CautiousRealTimeIteration", "CondensedQP", "DEFAULT_SOLVER_OPTIONS", "Ellipsoid", "FullNLP",
           "LinearDynamics", "ModelDynamics", "NonlinearDynamics", "OcpSolution", "OptimalControlProblem",
           "OutputMap", "RealTimeIteration", "RmspropShooting", "SparseQP", "Strategy", "as_dynamics",
           "choose_strategy", "discretize", "discretize_dynamics", "tightening"]


def choose_strategy(ocp, method="auto", formulation="auto", solver=None, solver_options=None, *,
                    decouple=True, unconstrained_first=True, feasibility_tolerance=1e-9,
                    rti_initial_iterations=10):
    """The strategy for ``ocp``.

    ``method``: ``"auto"`` (``"qp"`` for affine dynamics and a linear output map, else
    ``"rti"``), ``"qp"``, ``"rti"`` (:class:`RealTimeIteration`) or ``"nlp"`` (:class:`FullNLP`).
    For ``"qp"``, ``formulation``: ``"auto"`` picks ``"condensed"`` (:class:`CondensedQP`) when
    the terminal set is not an ellipsoid and ``A``'s spectral radius is <= 1 (condensing stays
    well conditioned), else ``"sparse"`` (:class:`SparseQP`). ``solver``: ``"osqp"`` (default)
    or ``"clarabel"`` for QPs (and, condensed only, ``"osqp_persistent"``: OSQP set up once per
    block), ``"ipopt"`` (default) or ``"snopt"`` for ``"nlp"``.
    ``decouple``, ``unconstrained_first``, ``feasibility_tolerance`` go to :class:`CondensedQP`,
    ``rti_initial_iterations`` to :class:`RealTimeIteration` (ignored by the others).
    """
    if method == "auto":
        method = "qp" if ocp.is_linear_quadratic else "rti"
    if method not in ("qp", "rti", "nlp"):
        raise ValueError(f"method: expected 'auto', 'qp', 'rti' or 'nlp', found {method!r}")
    if method == "qp" and not ocp.is_linear_quadratic:
        raise ValueError("method='qp' needs affine dynamics and output map; use 'rti' or 'nlp'")
    if formulation not in ("auto", "sparse", "condensed"):
        raise ValueError(f"formulation: expected 'auto', 'sparse' or 'condensed', found "
                         f"{formulation!r}")
    condensable = method == "qp" and not isinstance(ocp.terminal_set, Ellipsoid)
    if formulation == "condensed" and not condensable:
        raise ValueError("formulation='condensed' needs method='qp' (affine model and output) "
                         "and no ellipsoidal terminal set")
    if method == "nlp":
        return FullNLP(ocp, solver, solver_options)
    if method == "rti":
        return RealTimeIteration(ocp, solver, solver_options,
                                 initial_iterations=rti_initial_iterations)
    if formulation == "auto":
        A = np.asarray(ocp.dynamics.affine[0])
        rho = np.abs(np.linalg.eigvals(A)).max()
        formulation = "condensed" if condensable and rho <= 1.0 + 1e-9 else "sparse"
    if formulation == "condensed":
        return CondensedQP(ocp, solver, solver_options, decouple=decouple,
                           unconstrained_first=unconstrained_first,
                           feasibility_tolerance=feasibility_tolerance)
    return SparseQP(ocp, solver, solver_options)
