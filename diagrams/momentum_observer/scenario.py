"""The scenario of the momentum-observer study: the simulated arm's drive effects, the sensors'
noise, the excitations and the contact pulses (all seeded)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drake_pigp.models.excitation import contact_pulses, nearby_trajectory, random_fourier_trajectory
from drake_pigp.plants.friction import StribeckCoulombFriction

NUM_DOF = 7
#: Home pose of the excitation (rad): elbow bent, wrist up, away from singularities.
HOME = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0])
#: Largest external torque per joint of a contact pulse (N m).
CONTACT_PEAK = np.array([12.0, 12.0, 8.0, 8.0, 4.0, 2.5, 1.5])


@dataclass
class RobotTruth:
    """Drive effects of the simulated "real" arm beyond the published link inertials.

    Viscous joint damping ``D_v`` (N m s/rad), the Stribeck-Coulomb drive friction (levels ``F_c``,
    ``F_s`` in N m, Stribeck velocity and Coulomb width in rad/s) and the reflected rotor inertia
    (armature, kg m^2) per joint.
    """

    viscous: np.ndarray = field(default_factory=lambda: np.array([0.8, 0.8, 0.5, 0.5, 0.3, 0.2, 0.2]))
    coulomb: np.ndarray = field(default_factory=lambda: np.array([1.5, 1.5, 1.0, 1.0, 0.6, 0.4, 0.3]))
    stribeck: np.ndarray = field(default_factory=lambda: np.array([2.2, 2.2, 1.5, 1.5, 0.9, 0.6, 0.45]))
    stribeck_velocity: float = 0.1
    coulomb_width: float = 0.02
    armature: np.ndarray = field(default_factory=lambda: np.array([0.4, 0.4, 0.2, 0.2, 0.1, 0.05, 0.05]))

    def drive_friction(self):
        """The drives' :class:`~drake_pigp.plants.friction.StribeckCoulombFriction`."""
        return StribeckCoulombFriction(self.coulomb, self.coulomb_width, self.stribeck, self.stribeck_velocity)


@dataclass
class Noise:
    """Measurement noise standard deviations: ``q`` (rad), ``v`` (rad/s), ``vdot`` (rad/s^2), ``tau`` (N m)."""

    q: float = 1e-4
    v: float = 2e-3
    vdot: float = 0.05
    tau: float = 0.05


def excitation(seed, *, amplitude=(0.9, 0.5, 0.9, 0.6, 0.9, 0.7, 1.0), velocity_limit=1.2,
               base_frequency=2 * np.pi / 10.0, num_harmonics=5):
    """A random Fourier excitation about :data:`HOME` (period 10 s by default)."""
    return random_fourier_trajectory(NUM_DOF, num_harmonics=num_harmonics,
                                     base_frequency=base_frequency, q0=HOME,
                                     position_amplitude=np.asarray(amplitude),
                                     velocity_limit=velocity_limit, rng=seed)


def manufacturer_scale(seed):
    """Per-link factors in [0.75, 1.25] of the manufacturer model's masses and inertias."""
    return np.random.default_rng(10_000 + seed).uniform(0.75, 1.25, NUM_DOF)


@dataclass
class Scenario:
    """Everything seeded that the study runs on (:func:`make_scenario`).

    Attributes:
      seed: the study's seed.
      truth, noise: the simulated arm's drive effects and the sensors' noise.
      nominal_scale: the manufacturer model's per-link mass and inertia factors.
      training, validation, calibration: the excitations (callables ``t -> (q, v, vdot)``).
      discrepancy_validation: the excitation of the record on which the L-GP's model discrepancy is
        chosen (:func:`~.models.fit_lgp`): another motion near the training one, never the validation.
      validation_kind: ``"nearby"`` or ``"random"``.
      measurement_seeds: the seed of each record's measurement noise.
    """

    seed: int
    truth: RobotTruth
    noise: Noise
    nominal_scale: np.ndarray
    training: object
    validation: object
    calibration: object
    validation_kind: str
    measurement_seeds: dict
    discrepancy_validation: object = None

    def contact_pulses(self, t):
        """``tau_ext(t)`` (K, 7) of the validation with contacts (:func:`~drake_pigp.models.excitation.contact_pulses`)."""
        return contact_pulses(t, CONTACT_PEAK, rng=self.seed + 2000)


def make_scenario(seed=0, validation="nearby", *, truth=None, noise=None):
    """The study's scenario for ``seed``.

    Training: :func:`excitation` (``seed``). Validation: ``"nearby"`` (default) the training series
    with 0.9x amplitudes, ``q0`` offset by 0.05 rad and started a quarter period later
    (:func:`~drake_pigp.models.excitation.nearby_trajectory`: a different motion in the region the
    training data cover), or ``"random"``, an independent excitation (seed + 1000), which in 7-D
    passes far from the single training trajectory. Calibration of the contact test: an independent
    excitation (seed + 500), never used for fitting. The L-GP's discrepancy validation: the training
    series with 1.1x amplitudes, ``q0`` offset by -0.05 rad, started half a period later (a second
    motion near the training one, as the test's "nearby" is; its parameters were set once, before
    any figure of it was seen).
    """
    training = excitation(seed)
    if validation == "random":
        validation_trajectory = excitation(seed + 1000)
    elif validation == "nearby":
        validation_trajectory = nearby_trajectory(training, amplitude_scale=0.9, offset=0.05, phase=0.25)
    else:
        raise ValueError(f"validation: expected 'nearby' or 'random', found {validation!r}")
    return Scenario(seed=seed, truth=truth or RobotTruth(), noise=noise or Noise(),
                    nominal_scale=manufacturer_scale(seed), training=training,
                    validation=validation_trajectory, calibration=excitation(seed + 500),
                    validation_kind=validation,
                    measurement_seeds={"training": seed + 1, "calibration": seed + 501,
                                       "free": seed + 3, "contact": seed + 7, "discrepancy_validation": seed + 900},
                    discrepancy_validation=nearby_trajectory(training, amplitude_scale=1.1, offset=-0.05, phase=0.5))
