"""Calibration of a momentum observer's Σ-adaptive gain and contact test (NumPy, no Drake).

Seed ``001_4e261a0bf7300cac.txt``, "L-GP-based Momentum Observers": the Σ-adaptive gain
``K_O(Σ_τ) = K_0 (I + D^-1 Σ_τ D^-1)^-1``, ``D = diag(σ_ref)``, and the contact test
``r_0^T (Σ_τ + C_0)^-1 r_0 > chi2_N(level)`` of :class:`drake_pigp.systems.MomentumObserver`.
Two numbers of that observer come from data or from the gain law itself:

* :func:`contact_free_second_moment` -- ``C_0``, what a static residual ``r_0`` is on motion
  without contact;
* :func:`variance_for_gain` -- the constant ``Σ̄`` at which the gain law gives a wanted gain
  (a Σ-adaptive observer held at a fixed gain, for a control experiment).
"""

from __future__ import annotations

import numpy as np

__all__ = ["contact_free_second_moment", "variance_for_gain"]


def contact_free_second_moment(residual, t, skip=0.0):
    """``C_0 = diag(mean_t r_j(t)^2)`` over the samples with ``t >= skip`` (N m^2).

    ``residual``: (K, N) a static observer's residual ``r_0`` on a record without contact (not the
    one the model was fitted on); ``t``: (K,) its sample times (s); ``skip``: start-up to leave out.

    Diagonal, and a second moment about zero rather than a covariance about the mean: the
    residual's bias belongs to what a contact-free residual may be (it differs from one trajectory
    to the next), and a full sample covariance of a short record whose samples are correlated over
    ``~1/K_O`` has ill-determined small eigenvalues, along which any new motion looks like a
    contact.
    """
    r = np.asarray(residual, dtype=float)
    t = np.asarray(t, dtype=float)
    if r.ndim != 2 or t.shape != (r.shape[0],):
        raise ValueError(f"residual, t: expected shapes (K, N) and (K,), found {r.shape} and {t.shape}")
    keep = t >= skip
    if not keep.any():
        raise ValueError(f"skip: expected a start-up shorter than the record (t up to {t.max():g} s), "
                         f"found {skip}")
    r = r[keep]
    if not np.all(np.isfinite(r)):
        raise ValueError("residual: expected finite values, found non-finite entries")
    return np.diag(np.mean(r**2, axis=0))


def variance_for_gain(reference_std, gain, target_gain):
    """``Σ̄ = diag(σ_ref,j^2 max(K_0,j / g_j - 1, 0))``: the constant ``Σ_τ`` at which the gain law
    ``K_0 (I + D^-1 Σ_τ D^-1)^-1`` gives the diagonal gain ``g`` (``g_j >= K_0,j``: ``Σ̄_jj = 0``).

    Args:
      reference_std: ``σ_ref`` (N m), scalar or (N,), > 0.
      gain: ``K_0`` (1/s), scalar or (N,) diagonal, > 0.
      target_gain: ``g`` (1/s), (N,), > 0.

    Returns:
      ``Σ̄`` (N, N), diagonal (N m^2).
    """
    g = np.asarray(target_gain, dtype=float)
    if g.ndim != 1 or not np.all(np.isfinite(g) & (g > 0)):
        raise ValueError(f"target_gain: expected a positive (N,) array, found {target_gain!r}")
    n = g.shape[0]
    sigma = np.broadcast_to(np.asarray(reference_std, dtype=float), (n,))
    k0 = np.broadcast_to(np.asarray(gain, dtype=float), (n,))
    for name, value in (("reference_std", sigma), ("gain", k0)):
        if not np.all(np.isfinite(value) & (value > 0)):
            raise ValueError(f"{name}: expected positive finite values, scalar or ({n},), found {value!r}")
    return np.diag(sigma**2 * np.clip(k0 / g - 1.0, 0.0, None))
