"""Error statistics the studies report (NumPy, no Drake).

* :func:`rms` -- root mean square.
* :func:`time_rms` -- RMS over time of samples at non-uniform times (trapezoid rule), for an
  error-controlled integrator's per-step log.
* :func:`estimation_error_std` -- the figure of seed 001's momentum-observer table: the RMS over
  joints of the per-joint standard deviation over time of an estimate's error (and its RMS).
"""

from __future__ import annotations

import numpy as np

__all__ = ["estimation_error_std", "rms", "time_rms"]


def rms(x, axis=None):
    """``sqrt(mean(x^2))`` over ``axis`` (all entries by default)."""
    return np.sqrt(np.mean(np.square(x), axis=axis))


def time_rms(t, y):
    """``sqrt(∫ y^2 dt / (t_end - t_0))`` by the trapezoid rule on the samples ``y`` (m,) at times ``t`` (m,).

    With a single sample it is ``|y|``.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or y.shape != t.shape:
        raise ValueError(f"t, y: expected equal shapes (m,), found {t.shape} and {y.shape}")
    if t.size < 2:
        return float(np.sqrt(np.mean(y**2)))
    return float(np.sqrt(np.trapezoid(y**2, t) / (t[-1] - t[0])))


def estimation_error_std(estimate, truth, t, skip=0.0):
    """``(sqrt(mean_j std_t(e_j)^2), sqrt(mean e^2))`` of ``e = estimate - truth`` for ``t >= skip``.

    ``estimate``, ``truth``: (K, N) and (K', N) (the common first ``min(K, K')`` samples are
    compared); ``t``: sample times, at least as long. The first figure leaves out each joint's
    bias, the second keeps it.
    """
    estimate = np.asarray(estimate, dtype=float)
    truth = np.asarray(truth, dtype=float)
    K = min(len(estimate), len(truth))
    keep = np.asarray(t, dtype=float)[:K] >= skip
    err = estimate[:K][keep] - truth[:K][keep]
    return float(np.sqrt(np.mean(np.std(err, axis=0) ** 2))), float(np.sqrt(np.mean(err**2)))
