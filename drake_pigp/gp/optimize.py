"""Maximum-likelihood training: L-BFGS-B with JAX gradients and seeded restarts.

``scipy.optimize.minimize(method="L-BFGS-B", jac=True)`` drives a JAX ``value_and_grad``;
hyperparameters are optimised in an unconstrained space (log / softplus transforms live in
the models), so bounds are optional. A non-finite loss (a failed Cholesky under tracing
returns NaN) is reported to L-BFGS-B as a large value, which makes it backtrack instead
of stopping.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.optimize

__all__ = ["OptimizationRun", "RestartResult", "minimize_restarts"]


@dataclass(frozen=True)
class OptimizationRun:
    """One L-BFGS-B run: its final point and loss (``fun`` is ``penalty`` if it ended non-finite)."""

    x: np.ndarray
    fun: float
    success: bool
    message: str
    nit: int
    finite: bool


@dataclass(frozen=True)
class RestartResult:
    """Best point over restarts, with every run's final loss for inspection (and every run, in
    the order of the initial points, in ``runs``: selecting among them otherwise -- e.g. by a
    validation error -- is the caller's choice)."""

    x: np.ndarray
    fun: float
    success: bool
    message: str
    all_fun: tuple[float, ...]
    nit: int
    runs: tuple[OptimizationRun, ...] = ()


def minimize_restarts(
    value_and_grad: Callable[[np.ndarray], tuple[float, np.ndarray]],
    initial_points: Sequence[np.ndarray],
    *,
    bounds: Sequence[tuple[float | None, float | None]] | None = None,
    maxiter: int = 500,
    gtol: float = 1e-6,
    penalty: float = 1e25,
) -> RestartResult:
    """Minimise ``value_and_grad`` from each of ``initial_points``; return the best run.

    Args:
      value_and_grad: ``x -> (f(x), ∇f(x))`` on a flat float64 vector.
      initial_points: one flat vector per restart (the first is usually the user's guess).
      bounds: optional L-BFGS-B bounds in the optimisation space.
      maxiter: iterations per restart.
      gtol: projected-gradient tolerance.
      penalty: the value reported for a non-finite loss.
    """
    if len(initial_points) == 0:
        raise ValueError("initial_points: expected at least one starting point, found none")

    def fun(x):
        value, grad = value_and_grad(np.asarray(x, dtype=np.float64))
        value = float(value)
        grad = np.asarray(grad, dtype=np.float64)
        if not np.isfinite(value) or not np.all(np.isfinite(grad)):
            return penalty, np.zeros_like(x)
        return value, grad

    best = None
    all_fun, runs = [], []
    for x0 in initial_points:
        x0 = np.asarray(x0, dtype=np.float64).ravel()
        res = scipy.optimize.minimize(
            fun, x0, jac=True, method="L-BFGS-B", bounds=bounds,
            options={"maxiter": maxiter, "gtol": gtol},
        )
        all_fun.append(float(res.fun))
        runs.append(OptimizationRun(x=np.asarray(res.x), fun=float(res.fun), success=bool(res.success),
                                    message=str(res.message), nit=int(res.nit), finite=bool(res.fun < penalty)))
        if best is None or res.fun < best.fun:
            best = res
    if best.fun >= penalty:
        raise RuntimeError(
            "minimize_restarts: every restart ended at a non-finite loss "
            f"({len(initial_points)} restarts); check the data scale and the initial hyperparameters"
        )
    return RestartResult(
        x=np.asarray(best.x), fun=float(best.fun), success=bool(best.success),
        message=str(best.message), all_fun=tuple(all_fun), nit=int(best.nit), runs=tuple(runs),
    )
