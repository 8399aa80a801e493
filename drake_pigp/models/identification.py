"""Least-squares identification of a parametric robot model from torque data (NumPy/SciPy, no Drake).

Rigid-body dynamics are linear in the inertial parameters (seed 001, "Classical Rigid Body
Dynamics": ``M q'' + C q' + g = Y(q, q', q'') theta``). Here the parameters are *corrections* of a
nominal model, so the measured motor torque is modelled as

    tau_m = tau_0(q, q', q'') + sum_p (theta_p - 1) dY_p(q, q', q'') + D_v q' + F_c tanh(q' / eps)

where ``tau_0`` is the nominal model's inverse dynamics and ``dY_p`` the change of that inverse
dynamics when parameter ``p`` (e.g. the mass of link i, or its rotational inertia) is doubled —
exact by linearity. The friction part is per joint: viscous ``D_v`` and Coulomb ``F_c`` with a
``tanh`` smoothing of width ``eps``. Everything is linear in ``(theta, D_v, F_c)``, so
:func:`fit_linear_parameters` solves a bounded linear least-squares problem
(``scipy.optimize.least_squares`` with the exact Jacobian, 'trf' method).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

__all__ = ["friction_regressor", "fit_linear_parameters", "LinearFit"]


def friction_regressor(v, coulomb_width=0.02):
    """Per-joint friction columns ``[diag(v), diag(tanh(v / eps))]``: (n, N, 2N) for ``v`` (n, N).

    ``tau_f = Phi(v) @ [D_v; F_c]`` with ``D_v`` (N,) viscous and ``F_c`` (N,) Coulomb coefficients.
    """
    v = np.asarray(v, dtype=float)
    if v.ndim != 2 or not np.all(np.isfinite(v)):
        raise ValueError(f"v: expected a finite (n, N) array, found shape {v.shape}")
    if not coulomb_width > 0:
        raise ValueError(f"coulomb_width: expected > 0, found {coulomb_width}")
    n, N = v.shape
    eye = np.eye(N)
    return np.concatenate([v[:, :, None] * eye, np.tanh(v / coulomb_width)[:, :, None] * eye], axis=2)


@dataclass(frozen=True)
class LinearFit:
    """Result of :func:`fit_linear_parameters`: parameters, names, residual RMS (per joint and total)."""

    params: np.ndarray
    names: tuple
    rms_per_joint: np.ndarray
    rms: float
    cost: float

    def as_dict(self):
        return dict(zip(self.names, self.params.tolist()))


def fit_linear_parameters(regressor, target, *, names=None, lower=None, upper=None, x0=None,
                          weights=None):
    """Bounded least squares ``min_x sum_k w_j^2 (Y_k x - y_k)_j^2`` over all samples ``k``, joints ``j``.

    Args:
      regressor: (n, N, P) array ``Y``.
      target: (n, N) array ``y`` (e.g. measured torque minus the nominal model's torque).
      names: optional P parameter names.
      lower, upper: optional (P,) bounds (``-inf``/``inf`` allowed).
      x0: optional (P,) start (default: the unconstrained least-squares solution, clipped into bounds).
      weights: optional (N,) per-joint weights (e.g. 1 / torque noise std).

    Returns:
      :class:`LinearFit`; ``rms_per_joint`` is the unweighted residual RMS of each joint.
    """
    Y = np.asarray(regressor, dtype=float)
    y = np.asarray(target, dtype=float)
    if Y.ndim != 3:
        raise ValueError(f"regressor: expected shape (n, N, P), found {Y.shape}")
    n, N, P = Y.shape
    if y.shape != (n, N):
        raise ValueError(f"target: expected shape ({n}, {N}), found {y.shape}")
    if not (np.all(np.isfinite(Y)) and np.all(np.isfinite(y))):
        raise ValueError("regressor, target: expected finite values")
    if n * N < P:
        raise ValueError(f"regressor: expected at least P={P} equations, found {n * N}")
    w = np.ones(N) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (N,):
        raise ValueError(f"weights: expected shape ({N},), found {w.shape}")
    lo = np.full(P, -np.inf) if lower is None else np.asarray(lower, dtype=float)
    hi = np.full(P, np.inf) if upper is None else np.asarray(upper, dtype=float)
    if lo.shape != (P,) or hi.shape != (P,):
        raise ValueError(f"lower, upper: expected shape ({P},), found {lo.shape}, {hi.shape}")
    A = (Y * w[None, :, None]).reshape(n * N, P)
    b = (y * w[None, :]).reshape(n * N)
    if x0 is None:
        x0 = np.linalg.lstsq(A, b, rcond=None)[0]
    with np.errstate(invalid="ignore"):  # inf bounds stay inf
        inner_lo = np.where(np.isfinite(lo), lo + 1e-9 * (1 + np.abs(lo)), -np.inf)
        inner_hi = np.where(np.isfinite(hi), hi - 1e-9 * (1 + np.abs(hi)), np.inf)
    x0 = np.clip(np.asarray(x0, dtype=float), inner_lo, inner_hi)
    result = least_squares(lambda x: A @ x - b, x0, jac=lambda x: A, bounds=(lo, hi), method="trf",
                           x_scale="jac")
    residual = (Y @ result.x) - y
    rms_j = np.sqrt(np.mean(residual**2, axis=0))
    names = tuple(names) if names is not None else tuple(f"p{i}" for i in range(P))
    if len(names) != P:
        raise ValueError(f"names: expected {P} names, found {len(names)}")
    return LinearFit(result.x, names, rms_j, float(np.sqrt(np.mean(residual**2))), float(result.cost))
