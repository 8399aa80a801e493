"""Synthetic clinical-like breathing motion (Lujan's cos^{2n} model with drift, amplitude
variation and noise) for the breathing-compensation study (seed ``000_c2f4b77adebde257.txt``,
"Physics-Informed MPC for Medical Robotics").

Lujan et al., "A method for incorporating organ motion due to breathing into 3D dose
calculations", Med. Phys. 26(5), 1999:

    z(t) = z0 - b cos^{2n}(pi t / tau - phi)

with ``z0`` the exhale position, ``b`` the amplitude, ``tau`` the breathing period, ``n`` the
shape (larger ``n``: longer rest at exhale) and ``phi`` the phase. The clinical-like record adds
what real traces show: a slow baseline drift ``z0 + d t``, a slowly varying amplitude
``b (1 + a_var sin(2 pi t / T_var + psi))`` and white measurement noise. Six quantities are
generated, the needle's position ``x, y, z`` (m) and orientation angles ``A, B, C`` (rad,
KUKA convention: ``R = Rz(A) Ry(B) Rx(C)``), each its own Lujan trace sharing the period.

NumPy only (no pydrake, no JAX needed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["lujan", "BreathingAxis", "DEFAULT_PATIENT", "BreathingPatient", "QUANTITIES"]

QUANTITIES = ("x", "y", "z", "A", "B", "C")


def lujan(t, z0, b, tau, n, phi=0.0):
    """Lujan's breathing model ``z(t) = z0 - b cos^{2n}(pi t / tau - phi)``; ``t`` any shape."""
    t = np.asarray(t, dtype=float)
    if not (tau > 0) or int(n) != n or n < 1:
        raise ValueError(f"lujan: expected tau > 0 and integer n >= 1, found tau={tau}, n={n}")
    return z0 - b * np.cos(np.pi * t / tau - phi) ** (2 * int(n))


def lujan_derivative(t, b, tau, n, phi=0.0):
    """``dz/dt = 2 n b (pi / tau) cos^{2n-1}(s) sin(s)``, ``s = pi t / tau - phi`` (closed form)."""
    s = np.pi * np.asarray(t, dtype=float) / tau - phi
    return 2 * n * b * (np.pi / tau) * np.cos(s) ** (2 * n - 1) * np.sin(s)


@dataclass(frozen=True)
class BreathingAxis:
    """One quantity's Lujan parameters plus drift (unit/s), amplitude variation and noise std."""

    z0: float
    b: float
    n: int = 2
    phi: float = 0.0
    drift: float = 0.0
    amplitude_variation: float = 0.0
    variation_period: float = 30.0
    noise: float = 0.0


@dataclass(frozen=True)
class BreathingPatient:
    """A patient: the breathing period ``tau`` (s) and six :class:`BreathingAxis` (x..C)."""

    tau: float
    axes: tuple

    def clean(self, t, seed=0):
        """Noise-free motion (m, m, m, rad, rad, rad) at times ``t``: shape ``(len(t), 6)``.

        The amplitude-variation phase is drawn from ``seed`` (the same seed gives the same
        patient state: use one seed for the offline record, another for the online one).
        """
        t = np.asarray(t, dtype=float).ravel()
        rng = np.random.default_rng(seed)
        psi = rng.uniform(0, 2 * np.pi, size=len(self.axes))
        out = np.empty((len(t), len(self.axes)))
        for j, ax in enumerate(self.axes):
            amp = ax.b * (1.0 + ax.amplitude_variation
                          * np.sin(2 * np.pi * t / ax.variation_period + psi[j]))
            out[:, j] = ax.z0 + ax.drift * t - amp * np.cos(np.pi * t / self.tau - ax.phi) ** (2 * ax.n)
        return out

    def record(self, duration, rate, seed=0, t0=0.0):
        """A measured record: ``(t (m,), clean (m, 6), measured (m, 6))`` at ``rate`` Hz."""
        if not (duration > 0 and rate > 0):
            raise ValueError(f"record: duration and rate must be > 0, found {duration}, {rate}")
        t = t0 + np.arange(int(round(duration * rate))) / rate
        clean = self.clean(t, seed=seed)
        rng = np.random.default_rng(seed + 7919)
        noise = np.array([ax.noise for ax in self.axes])
        return t, clean, clean + rng.normal(size=clean.shape) * noise


_DEG = np.pi / 180.0
#: A clinical-like patient: 4 s breathing, liver/spine-like amplitudes (z dominant, ~10 mm),
#: sub-degree rotations, 0.1 mm / 0.02 deg noise, slow drift, +-15 % amplitude variation.
DEFAULT_PATIENT = BreathingPatient(
    tau=4.0,
    axes=(
        BreathingAxis(z0=0.0, b=0.004, n=2, phi=0.1, drift=2e-5, amplitude_variation=0.15,
                      noise=1e-4),
        BreathingAxis(z0=0.0, b=0.002, n=2, phi=0.0, drift=-1e-5, amplitude_variation=0.1,
                      noise=1e-4),
        BreathingAxis(z0=0.0, b=0.010, n=3, phi=0.0, drift=3e-5, amplitude_variation=0.15,
                      noise=1e-4),
        BreathingAxis(z0=0.0, b=1.0 * _DEG, n=2, phi=0.2, amplitude_variation=0.1,
                      noise=0.02 * _DEG),
        BreathingAxis(z0=0.0, b=0.5 * _DEG, n=2, phi=-0.1, amplitude_variation=0.1,
                      noise=0.02 * _DEG),
        BreathingAxis(z0=0.0, b=0.8 * _DEG, n=3, phi=0.0, amplitude_variation=0.1,
                      noise=0.02 * _DEG),
    ),
)


# --------------------------------------------------------------------------------------------
# A harder patient: breath-by-breath period and amplitude, drift, irregular breaths, a pause
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class IrregularBreathingPatient:
    """Lujan's model driven breath by breath (issue 15): drift, irregular breaths and a pause.

    A clinical record is not one periodic signal: the period and depth change from breath to
    breath and drift over minutes, and the patient may hold the breath. Here the six quantities
    share one breathing phase ``theta(t)`` that advances by ``pi`` per breath (``cos^{2n}`` has
    period ``pi``) and an amplitude scale ``a(t)``:

        z_j(t) = z0_j + d_j t - a(t) b_j cos^{2n_j}(theta(t) - phi_j)

    * breath ``k`` lasts ``T_k = T(t_k) (1 + period_jitter * e_k)`` with the period trend ``T(t)``
      linear from ``period_start`` (``t <= 0``) to ``period_end`` (``t = duration``) and
      ``e_k ~ N(0, 1)`` clipped to ``[-2, 2]`` (drawn from ``seed``);
    * its depth is ``a_k = A(t_k) (1 + amplitude_jitter * e'_k)`` with ``A(t)`` linear from
      ``amplitude_start`` to ``amplitude_end``;
    * the pause: the breath running at ``pause_start`` is held at its exhale phase
      (``theta = k pi + pi/2``, where ``cos = 0``) for ``pause_duration`` seconds;
    * ``theta(t)`` and ``a(t)`` are monotone cubic (PCHIP, C1) interpolants through the breath
      knots ``(t_k, k pi)`` and the breaths' mid-times ``(t_k + T_k / 2, a_k)``, so the motion is
      continuous with continuous velocity, and flat during the pause.

    The schedule spans ``[start, duration]``: ``t < 0`` is the offline (pre-intervention) record
    of the same patient, ``[0, duration]`` the intervention. ``axes`` are
    :class:`BreathingAxis` (their ``amplitude_variation`` and ``variation_period`` are unused).
    """

    axes: tuple
    duration: float = 130.0
    start: float = -30.0
    period_start: float = 3.7
    period_end: float = 4.5
    period_jitter: float = 0.08
    amplitude_start: float = 0.95
    amplitude_end: float = 0.8
    amplitude_jitter: float = 0.12
    pause_start: float = 62.0
    pause_duration: float = 6.0
    seed: int = 0

    def __post_init__(self):
        if not (self.duration > 0 and self.start <= 0):
            raise ValueError(f"IrregularBreathingPatient: expected duration > 0 and start <= 0, "
                             f"found duration={self.duration}, start={self.start}")
        if not (self.period_start > 0 and self.period_end > 0):
            raise ValueError(f"IrregularBreathingPatient: expected positive periods, found "
                             f"{self.period_start}, {self.period_end}")
        if not (0 <= self.period_jitter < 0.25 and 0 <= self.amplitude_jitter < 0.5):
            raise ValueError(f"IrregularBreathingPatient: expected period_jitter in [0, 0.25) and "
                             f"amplitude_jitter in [0, 0.5), found {self.period_jitter}, "
                             f"{self.amplitude_jitter}")
        if self.pause_duration < 0:
            raise ValueError(f"pause_duration: expected >= 0, found {self.pause_duration}")
        object.__setattr__(self, "_schedule", self._make_schedule())

    def _trend(self, t, begin, end):
        s = np.clip(np.asarray(t, float) / self.duration, 0.0, 1.0)
        return begin + (end - begin) * s

    def _make_schedule(self):
        from scipy.interpolate import PchipInterpolator

        rng = np.random.default_rng(self.seed)
        starts, periods, depths = [], [], []
        t, paused = float(self.start), None
        while t < self.duration + 10.0:
            e, e2 = np.clip(rng.standard_normal(2), -2.0, 2.0)
            T = float(self._trend(t, self.period_start, self.period_end)) * (1 + self.period_jitter * e)
            starts.append(t), periods.append(T)
            depths.append(float(self._trend(t, self.amplitude_start, self.amplitude_end))
                          * (1 + self.amplitude_jitter * e2))
            hold = 0.0
            if paused is None and self.pause_duration > 0 and t + T > self.pause_start >= t:
                paused = (len(starts) - 1, t + 0.5 * T)
                hold = self.pause_duration
            t += T + hold
        starts, periods, depths = map(np.asarray, (starts, periods, depths))
        knots_t, knots_theta = list(starts), list(np.pi * np.arange(len(starts)))
        pause = (np.nan, np.nan)
        if paused is not None:
            k, t_hold = paused
            pause = (t_hold, t_hold + self.pause_duration)
            knots_t += list(pause)
            knots_theta += [np.pi * k + 0.5 * np.pi] * 2
        order = np.argsort(knots_t)
        theta = PchipInterpolator(np.asarray(knots_t)[order], np.asarray(knots_theta)[order])
        mid, mid_depths = starts + 0.5 * periods, depths
        if paused is not None:  # the held breath keeps its depth through the pause
            k = paused[0]
            mid = np.insert(mid, k + 1, pause[1])
            mid_depths = np.insert(depths, k + 1, depths[k])
        depth = PchipInterpolator(mid, mid_depths, extrapolate=False)
        return dict(starts=starts, periods=periods, depths=depths, pause=pause, theta=theta,
                    depth=depth, mid=mid)

    # --- the schedule -------------------------------------------------------------------------
    @property
    def breath_starts(self) -> np.ndarray:
        """Start time of every breath (s), from ``start`` on."""
        return self._schedule["starts"].copy()

    @property
    def breath_periods(self) -> np.ndarray:
        """Duration of every breath without the pause (s)."""
        return self._schedule["periods"].copy()

    @property
    def breath_depths(self) -> np.ndarray:
        """Amplitude scale ``a_k`` of every breath."""
        return self._schedule["depths"].copy()

    @property
    def pause(self) -> tuple:
        """``(t_begin, t_end)`` of the breath hold (s); NaNs without a pause."""
        return tuple(float(v) for v in self._schedule["pause"])

    def phase(self, t):
        """The breathing phase ``theta(t)`` (rad; ``pi`` per breath)."""
        return self._schedule["theta"](np.asarray(t, float))

    def depth(self, t):
        """The amplitude scale ``a(t)`` (held constant outside the breaths' mid-times)."""
        s = self._schedule
        t = np.clip(np.asarray(t, float), s["mid"][0], s["mid"][-1])
        return s["depth"](t)

    # --- motion --------------------------------------------------------------------------------
    def clean(self, t, seed=None):
        """Noise-free motion (m, m, m, rad, rad, rad) at ``t`` in ``[start, duration]``:
        ``(len(t), 6)``. ``seed`` is accepted for :class:`BreathingPatient`'s signature and
        ignored (the schedule is drawn from the ``seed`` field)."""
        t = np.asarray(t, dtype=float).ravel()
        if t.size and (t.min() < self.start - 1e-9 or t.max() > self.duration + 10.0):
            raise ValueError(f"t: expected times in [{self.start}, {self.duration + 10.0}] (the "
                             f"schedule), found [{t.min()}, {t.max()}]")
        theta, a = self.phase(t), self.depth(t)
        out = np.empty((len(t), len(self.axes)))
        for j, ax in enumerate(self.axes):
            out[:, j] = ax.z0 + ax.drift * t - a * ax.b * np.cos(theta - ax.phi) ** (2 * ax.n)
        return out

    def record(self, duration, rate, seed=0, t0=0.0):
        """A measured record ``(t (m,), clean (m, 6), measured (m, 6))`` at ``rate`` Hz from
        ``t0``; the measurement noise is drawn from ``seed``."""
        if not (duration > 0 and rate > 0):
            raise ValueError(f"record: duration and rate must be > 0, found {duration}, {rate}")
        t = t0 + np.arange(int(round(duration * rate))) / rate
        clean = self.clean(t)
        rng = np.random.default_rng(seed + 7919)
        noise = np.array([ax.noise for ax in self.axes])
        return t, clean, clean + rng.normal(size=clean.shape) * noise


#: The issue-15 patient: the default patient's six axes, 130 s of intervention (~30 breaths),
#: the period drifting from 3.7 s to 4.5 s and the depth from 0.95 to 0.8 (x the axes' b), each
#: breath's period +-8 % and depth +-12 % (1 sigma) irregular, a 6 s breath hold at t ~ 62 s,
#: 30 s of pre-intervention record (t < 0) for the offline hyperparameters.
HARD_PATIENT = IrregularBreathingPatient(axes=DEFAULT_PATIENT.axes)

__all__ += ["IrregularBreathingPatient", "HARD_PATIENT"]
