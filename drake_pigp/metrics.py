"""Error statistics the studies report (NumPy, no Drake).

* :func:`rms` -- root mean square.
* :func:`time_rms` -- RMS over time of samples at non-uniform times (trapezoid rule), for an
  error-controlled integrator's per-step log.
* :func:`estimation_error_std` -- the figure of seed 001's momentum-observer table: the RMS over
  joints of the per-joint standard deviation over time of an estimate's error (and its RMS).

Scores of a probabilistic torque prediction against ground truth:

A model predicts at each of ``b`` states a Gaussian ``N(τ̂, Σ)`` over the ``N`` joint torques
(``Σ`` the posterior covariance of the noise-free torque; zeros for a point model). Against the
true torques ``τ`` (b, N):

* :func:`torque_rms`: ``sqrt(mean_{b, j} (τ̂ - τ)²)``, the "overall torque RMS error" of seed 001
  ("Monte Carlo: Generalization Comparison").
* :func:`interval_coverage`: the fraction of the ``b · N`` entries inside their central
  ``level`` marginal interval ``τ̂_j ± z σ_j``, ``σ_j² = Σ_jj + σ_n²``, ``z = Φ⁻¹((1 + level)/2)``
  (1.95996… for 95 %). A calibrated model covers a fraction ``level``.
* :func:`gaussian_nlpd`: the mean over states of the negative log density of a measurement
  ``y = τ + ε``, ``ε ~ N(0, diag σ_n²)``, under the predictive ``N(τ̂, S)``, ``S = Σ + diag σ_n²``,
  averaged over ``ε`` in closed form (no sampled noise)::

      E_ε[-log N(τ + ε; τ̂, S)] = 1/2 [N log 2π + log det S + (τ - τ̂)ᵀ S⁻¹ (τ - τ̂) + tr(S⁻¹ diag σ_n²)]

  With ``σ_n = 0`` it is the density of the noise-free truth under the latent posterior.
  Lower is better; it punishes both errors and over- or under-confident variances.

NumPy only; inputs are checked and a bad one raises a ``ValueError`` naming it.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtri

__all__ = ["estimation_error_std", "gaussian_nlpd", "interval_coverage", "rms", "time_rms", "torque_rms"]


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

def _as_pair(mean, truth):
    mean = np.asarray(mean, dtype=float)
    truth = np.asarray(truth, dtype=float)
    if mean.ndim != 2:
        raise ValueError(f"mean: expected a (b, N) array of predicted torques, found shape {mean.shape}")
    if truth.shape != mean.shape:
        raise ValueError(f"truth: expected the shape of mean {mean.shape}, found {truth.shape}")
    return mean, truth


def _as_cov(cov, shape):
    cov = np.asarray(cov, dtype=float)
    b, N = shape
    if cov.shape != (b, N, N):
        raise ValueError(f"cov: expected a ({b}, {N}, {N}) array of torque covariances, found {cov.shape}")
    return cov


def _as_noise_var(noise_var, N):
    """``σ_n²`` per joint (N,) from a scalar or an (N,) array of variances."""
    noise_var = np.asarray(noise_var, dtype=float)
    if noise_var.shape not in ((), (N,)):
        raise ValueError(f"noise_var: expected a scalar or ({N},) variances, found shape {noise_var.shape}")
    if not (np.all(np.isfinite(noise_var)) and np.all(noise_var >= 0)):
        raise ValueError(f"noise_var: expected finite variances >= 0, found {noise_var}")
    return np.broadcast_to(noise_var, (N,))


def torque_rms(mean, truth) -> float:
    """``sqrt(mean((τ̂ - τ)²))`` over every state and joint."""
    mean, truth = _as_pair(mean, truth)
    return float(np.sqrt(np.mean((mean - truth) ** 2)))


def interval_coverage(mean, cov, truth, level=0.95, noise_var=0.0) -> float:
    """Fraction of torque entries inside the central ``level`` interval ``τ̂_j ± z sqrt(Σ_jj + σ_n²)``.

    Args:
        mean: (b, N) predicted torques ``τ̂``.
        cov: (b, N, N) predicted covariances ``Σ`` (only the diagonals are used).
        truth: (b, N) true torques.
        level: the interval's probability, in (0, 1).
        noise_var: ``σ_n²`` (scalar or per joint (N,)) added to the variances (0: the interval
            of the noise-free torque).
    """
    mean, truth = _as_pair(mean, truth)
    cov = _as_cov(cov, mean.shape)
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f"level: expected a probability in (0, 1), found {level}")
    z = float(ndtri(0.5 * (1.0 + level)))
    var = np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None) + _as_noise_var(noise_var, mean.shape[1])
    return float(np.mean(np.abs(mean - truth) <= z * np.sqrt(var)))


def gaussian_nlpd(mean, cov, truth, noise_var=0.0, min_eigenvalue=1e-12) -> float:
    """Mean negative log predictive density (nats per state) of ``N(τ̂, Σ + σ_n² I)`` (module docstring).

    Args:
        mean, cov, truth: as in :func:`interval_coverage`.
        noise_var: ``σ_n²`` (scalar or per joint (N,)), the variance of the measurement noise
            (``S = Σ + diag σ_n²``); the density is averaged over the noise in closed form.
        min_eigenvalue: eigenvalues of ``S`` below it (round-off of a posterior that interpolates
            noise-free data) are raised to it, so that ``S`` is invertible.
    """
    mean, truth = _as_pair(mean, truth)
    cov = _as_cov(cov, mean.shape)
    N = mean.shape[1]
    noise_var = _as_noise_var(noise_var, N)
    S = 0.5 * (cov + np.swapaxes(cov, 1, 2)) + np.diag(noise_var)
    eigval, eigvec = np.linalg.eigh(S)
    eigval = np.maximum(eigval, float(min_eigenvalue))
    r = np.einsum("bji,bj->bi", eigvec, truth - mean)  # residual in S's eigenbasis
    mahalanobis = np.sum(r * r / eigval, axis=1)
    # E[εᵀ S⁻¹ ε] = Σ_j σ_j² (S⁻¹)_jj, (S⁻¹)_jj = Σ_k V_jk² / λ_k
    noise_term = np.einsum("j,bjk,bk->b", noise_var, eigvec**2, 1.0 / eigval)
    nlpd = 0.5 * (N * np.log(2 * np.pi) + np.sum(np.log(eigval), axis=1) + mahalanobis + noise_term)
    return float(np.mean(nlpd))
