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
