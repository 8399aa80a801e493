"""Excitation trajectories and external-torque scenarios for identification and observer studies
(NumPy, no Drake).

The classical periodic excitation of robot identification (Swevers, Ganseman, Tukel, de Schutter
and Van Brussel 1997, "Optimal robot excitation and identification", IEEE T-RA 13(5)): per joint

    q_i(t)    = q0_i + sum_{l=1}^{L} a_il / (w_f l) sin(w_f l t) - b_il / (w_f l) cos(w_f l t)
    v_i(t)    = sum_l a_il cos(w_f l t) + b_il sin(w_f l t)
    vdot_i(t) = sum_l w_f l (-a_il sin(w_f l t) + b_il cos(w_f l t))

periodic with period ``2 pi / w_f``; position, velocity and acceleration are exact closed forms.

* :class:`FourierTrajectory`, :func:`random_fourier_trajectory` -- the excitation;
* :class:`ShiftedTrajectory`, :func:`nearby_trajectory` -- a validation trajectory in the region a
  training excitation covers, but not on it;
* :func:`contact_pulses` -- contact-like external torques ``tau_ext(t)`` for momentum observers.

Every trajectory is a callable ``t -> (q, v, vdot)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FourierTrajectory", "ShiftedTrajectory", "contact_pulses", "nearby_trajectory",
           "random_fourier_trajectory"]


@dataclass(frozen=True)
class FourierTrajectory:
    """A finite Fourier series per joint (module docstring).

    Attributes:
      q0: (N,) offsets (rad).
      a, b: (N, L) coefficients of the velocity's cosine and sine terms (rad/s).
      base_frequency: ``w_f`` in rad/s (> 0).
    """

    q0: np.ndarray
    a: np.ndarray
    b: np.ndarray
    base_frequency: float

    def __post_init__(self):
        q0 = np.asarray(self.q0, dtype=float)
        a = np.asarray(self.a, dtype=float)
        b = np.asarray(self.b, dtype=float)
        if q0.ndim != 1:
            raise ValueError(f"q0: expected shape (N,), found {q0.shape}")
        if a.ndim != 2 or a.shape[0] != q0.shape[0] or b.shape != a.shape:
            raise ValueError(f"a, b: expected shape ({q0.shape[0]}, L) each, found {a.shape} and {b.shape}")
        if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ValueError("q0, a, b: expected finite values")
        if not (np.isfinite(self.base_frequency) and self.base_frequency > 0):
            raise ValueError(f"base_frequency: expected a finite value > 0, found {self.base_frequency}")
        object.__setattr__(self, "q0", q0)
        object.__setattr__(self, "a", a)
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "base_frequency", float(self.base_frequency))

    @property
    def num_dof(self):
        return self.q0.shape[0]

    @property
    def period(self):
        return 2.0 * np.pi / self.base_frequency

    def __call__(self, t):
        """``(q, v, vdot)`` at time(s) ``t``: each (N,) for a scalar ``t``, (n, N) for ``t`` (n,)."""
        t = np.asarray(t, dtype=float)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        if t.ndim != 1 or not np.all(np.isfinite(t)):
            raise ValueError(f"t: expected a finite scalar or (n,) array, found shape {t.shape}")
        w = self.base_frequency * np.arange(1, self.a.shape[1] + 1)  # (L,)
        s, c = np.sin(t[:, None] * w), np.cos(t[:, None] * w)  # (n, L)
        q = self.q0 + (s / w) @ self.a.T - (c / w) @ self.b.T
        v = c @ self.a.T + s @ self.b.T
        vdot = (-s * w) @ self.a.T + (c * w) @ self.b.T
        if scalar:
            return q[0], v[0], vdot[0]
        return q, v, vdot

    def bounds(self, num_points=2000):
        """Max ``|q - q0|``, ``|v|``, ``|vdot|`` per joint over one period (sampled densely)."""
        t = np.linspace(0.0, self.period, num_points, endpoint=False)
        q, v, vdot = self(t)
        return np.abs(q - self.q0).max(0), np.abs(v).max(0), np.abs(vdot).max(0)


def random_fourier_trajectory(num_dof, *, num_harmonics=5, base_frequency=0.5, q0=None,
                              position_amplitude=1.0, velocity_limit=None, rng=None):
    """A random Fourier excitation scaled so that ``max |q - q0| = position_amplitude`` per joint.

    Coefficients are drawn ``a, b ~ N(0, 1) / l`` (energy falling with the harmonic ``l``), then
    each joint's series is scaled to the requested position amplitude and, if ``velocity_limit``
    is given, scaled down further so that ``max |v| <= velocity_limit``.

    Args:
      num_dof: number of joints N.
      num_harmonics: L.
      base_frequency: ``w_f`` in rad/s.
      q0: (N,) offsets (default zeros).
      position_amplitude: scalar or (N,) target ``max |q - q0|`` (rad).
      velocity_limit: None, scalar or (N,) bound on ``max |v|`` (rad/s).
      rng: ``numpy.random.Generator`` or a seed.
    """
    rng = np.random.default_rng(rng)
    n = int(num_dof)
    if n < 1 or int(num_harmonics) < 1:
        raise ValueError(f"num_dof, num_harmonics: expected >= 1, found {num_dof}, {num_harmonics}")
    harm = np.arange(1, int(num_harmonics) + 1)
    a = rng.standard_normal((n, harm.size)) / harm
    b = rng.standard_normal((n, harm.size)) / harm
    q0 = np.zeros(n) if q0 is None else np.asarray(q0, dtype=float)
    traj = FourierTrajectory(q0, a, b, base_frequency)
    q_range, v_range, _ = traj.bounds()
    gain = np.broadcast_to(np.asarray(position_amplitude, dtype=float), (n,)) / q_range
    if velocity_limit is not None:
        vmax = np.broadcast_to(np.asarray(velocity_limit, dtype=float), (n,))
        gain = np.minimum(gain, vmax / v_range)
    return FourierTrajectory(q0, a * gain[:, None], b * gain[:, None], base_frequency)


class ShiftedTrajectory:
    """``trajectory`` started ``shift`` s later: ``t -> trajectory(t + shift)``."""

    def __init__(self, trajectory, shift):
        if not callable(trajectory):
            raise TypeError(f"trajectory: expected a callable t -> (q, v, vdot), found {type(trajectory).__name__}")
        if not np.isfinite(float(shift)):
            raise ValueError(f"shift: expected a finite time (s), found {shift!r}")
        self.trajectory = trajectory
        self.shift = float(shift)

    def __call__(self, t):
        return self.trajectory(np.asarray(t, dtype=float) + self.shift)


def nearby_trajectory(trajectory, *, amplitude_scale=0.9, offset=0.05, phase=0.25):
    """A trajectory near a Fourier excitation, but not on it: a validation run.

    The series with its coefficients scaled by ``amplitude_scale``, ``q0`` offset by ``offset``
    (rad, scalar or (N,)) on every joint, started ``phase`` periods later. It stays in the region
    the training excitation covers -- the deployment case of a learned model -- where an
    independent random excitation in many joints passes far from a single training trajectory,
    where any local learner reverts to its prior.
    """
    if not isinstance(trajectory, FourierTrajectory):
        raise TypeError(f"trajectory: expected a FourierTrajectory, found {type(trajectory).__name__}")
    near = FourierTrajectory(trajectory.q0 + offset, amplitude_scale * trajectory.a,
                             amplitude_scale * trajectory.b, trajectory.base_frequency)
    return ShiftedTrajectory(near, phase * trajectory.period)


def contact_pulses(t, peak, *, rng=None, first=1.5, spacing=2.0, ramp=0.06, hold=(0.3, 0.9), jitter=0.3):
    """Contact-like external torques ``tau_ext(t)`` (K, N): one pulse about every ``spacing`` s.

    The pulses start at ``first`` s; each has a raised-cosine onset and release of ``ramp`` s and a
    hold drawn from ``U(hold)`` s, and a random direction: ``amplitude_j = U(-1, 1) peak_j`` (N m);
    the next starts ``spacing + U(-jitter, jitter)`` s later. Draws, in this order per pulse: the
    hold, the N amplitudes, the jitter (the same ``rng`` seed gives the same pulses).

    Args:
      t: (K,) times (s), increasing.
      peak: (N,) largest amplitude per joint (N m).
      rng: ``numpy.random.Generator`` or a seed.
    """
    rng = np.random.default_rng(rng)
    t = np.asarray(t, dtype=float)
    peak = np.asarray(peak, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"t: expected times (K,), K >= 1, found shape {t.shape}")
    if peak.ndim != 1 or not np.all(np.isfinite(peak) & (peak >= 0)):
        raise ValueError(f"peak: expected (N,) amplitudes >= 0, found {peak!r}")
    if not ramp > 0:
        raise ValueError(f"ramp: expected a positive duration (s), found {ramp}")
    tau = np.zeros((t.size, peak.size))
    start = first
    while start < t[-1]:
        duration = rng.uniform(*hold)
        amplitude = rng.uniform(-1.0, 1.0, peak.size) * peak
        rise = np.clip((t - start) / ramp, 0.0, 1.0)
        fall = np.clip((start + ramp + duration + ramp - t) / ramp, 0.0, 1.0)
        shape = 0.5 * (1 - np.cos(np.pi * np.minimum(rise, fall)))
        tau += shape[:, None] * amplitude
        start += spacing + rng.uniform(-jitter, jitter)
    return tau
