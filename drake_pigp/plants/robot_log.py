"""Long joint logs of the 7-DoF arm as a user records them: encoder positions, commanded torques,
and velocities and accelerations estimated from the positions (issue 16).

A real arm logs at 1 kHz; what a user has is the encoder position ``q`` and the torque, never the
true ``v`` and ``vdot``. This module simulates such a log and estimates the derivatives the way a
user must. Every part is stated here and seeded:

* **The arm.** :func:`~drake_pigp.plants.make_iiwa14_plant` (continuous), with the drive effects of
  :data:`DRIVE_VISCOUS` (viscous joint damping, N m s/rad), :data:`DRIVE_ROTOR_INERTIA` (reflected
  rotor inertia, kg m^2, :func:`~drake_pigp.plants.set_rotor_inertia`) and the Stribeck-Coulomb
  drive friction :func:`drive_friction` (:class:`~drake_pigp.plants.StribeckCoulombFriction`, the
  values of the momentum-observer study's "real" arm) entering the plant's
  ``applied_generalized_force`` port through :class:`~drake_pigp.systems.friction.JointFriction`.
* **The excitation.** :func:`log_excitation`: a band-limited Fourier series
  (:class:`~drake_pigp.models.excitation.FourierTrajectory`) with a long base period (600 s by
  default, so ten minutes do not repeat one short path) and energy only in the harmonics between
  ``band`` Hz, scaled to per-joint position amplitudes and a velocity limit about :data:`HOME`.
* **The controller.** Drake's ``InverseDynamicsController`` on the manufacturer model (the published
  inertials and the drives' rotor inertias; no damping, no friction), ``kp = 400``, ``kd = 40`` per
  joint (critically damped at 20 rad/s), tracking the excitation; it acts on the simulated state
  (the encoder's quantisation is far below its tracking error). ``tau`` in the log is its commanded
  torque plus the torque sensor's noise.
* **Integration.** Runge-Kutta 3 with a fixed 1 ms step (``dt``, the logging period; error
  control off), the VectorLogSinks publish at every step: at each logged instant ``t_k`` the state,
  the plant's generalized acceleration and the commanded torque satisfy the continuous-time
  dynamics exactly, so ``tau_true = M vdot_true + C v_true + g + D v_true + tau_fc(v_true)`` holds
  at every row of the log.
* **Sensors** (:class:`Sensors`): encoder ``q = Q(q_true + n_q)`` with ``n_q ~ N(0, encoder_noise^2)``
  and ``Q`` rounding to the encoder resolution (default 2 pi / 2^19 rad, a 19-bit absolute encoder);
  torque ``tau = tau_commanded + n_tau``, ``n_tau ~ N(0, torque_noise^2)`` (a joint torque sensor,
  or the drive's current-to-torque error).
* **Differentiation** (:class:`SavitzkyGolay`): ``v`` and ``vdot`` from the encoder ``q`` by
  ``scipy.signal.savgol_filter(q, window_length, polyorder, deriv=1 or 2, delta=dt, axis=0)``
  (least-squares polynomial of degree ``polyorder`` over ``window_length`` samples, its derivative
  at the centre; ``mode="interp"`` at the ends). Default ``window_length = 101`` (0.1 s at 1 kHz),
  ``polyorder = 4``: the smallest acceleration error against the simulated truth among windows
  31-201 and orders 3-5 on a 10-s log of seed 0 (a tuning seed the benchmarks do not use). The
  filter is linear and shift-invariant: on ``A sin(w t)`` its estimate of the ``d``-th derivative is
  ``A Im(H_d(w) e^{i w t})`` with the frequency response ``H_d(w) = sum_k c_k e^{i w k dt}``
  (coefficients ``c_k`` from ``scipy.signal.savgol_coeffs``), so the error peaks at the bias
  ``A |H_d(w) - (i w)^d|`` (:meth:`SavitzkyGolay.sinusoid_error`); on white position noise of std
  ``sigma`` its estimate has std ``sigma sqrt(sum_k c_k^2)`` (:meth:`SavitzkyGolay.noise_gain`).

:func:`simulate_robot_log` returns a :class:`RobotLog`; :meth:`RobotLog.save` /
:meth:`RobotLog.load` cache it to an ``.npz`` (bit-exact round trip; a corrupt or foreign file gets
a ``ValueError`` naming the path), :func:`cached_robot_log` does both.

This module builds a Drake diagram, so it imports ``pydrake.systems`` (and
:mod:`drake_pigp.systems.friction`) inside :func:`simulate_robot_log` only: the log's data class,
the excitation and the filter stay usable without the systems framework.
"""

from __future__ import annotations

import json
import pathlib
import time
from dataclasses import dataclass, field

import numpy as np

from drake_pigp._npz import read_npz_with_header
from drake_pigp.models.excitation import FourierTrajectory
from drake_pigp.plants.friction import StribeckCoulombFriction

__all__ = ["DRIVE_ROTOR_INERTIA", "DRIVE_VISCOUS", "HOME", "RobotLog", "SavitzkyGolay", "Sensors",
           "cached_robot_log", "drive_friction", "log_excitation", "simulate_robot_log"]

FORMAT = "drake_pigp.RobotLog"
FORMAT_VERSION = 1
NUM_DOF = 7

#: Home pose of the excitation (rad): elbow bent, wrist up, away from singularities.
HOME = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0])
#: Per-joint position amplitude of the excitation about :data:`HOME` (rad).
AMPLITUDE = np.array([0.9, 0.5, 0.9, 0.6, 0.9, 0.7, 1.0])
#: Viscous joint damping of the drives (N m s/rad).
DRIVE_VISCOUS = np.array([0.8, 0.8, 0.5, 0.5, 0.3, 0.2, 0.2])
#: Reflected rotor inertia of the drives (kg m^2).
DRIVE_ROTOR_INERTIA = np.array([0.4, 0.4, 0.2, 0.2, 0.1, 0.05, 0.05])
_COULOMB = np.array([1.5, 1.5, 1.0, 1.0, 0.6, 0.4, 0.3])
_STRIBECK = np.array([2.2, 2.2, 1.5, 1.5, 0.9, 0.6, 0.45])


def drive_friction():
    """The drives' Stribeck-Coulomb friction: ``F_c`` = (1.5, 1.5, 1.0, 1.0, 0.6, 0.4, 0.3) N m,
    ``F_s`` = 1.47 ``F_c``, Stribeck velocity 0.1 rad/s, sign width 0.02 rad/s."""
    return StribeckCoulombFriction(_COULOMB, 0.02, _STRIBECK, 0.1)


def log_excitation(seed, *, period=600.0, band=(0.1, 1.0), amplitude=AMPLITUDE, velocity_limit=1.5,
                   q0=HOME):
    """A band-limited random Fourier excitation for a long log.

    Base frequency ``w_f = 2 pi / period``; harmonics ``l`` with ``l / period`` in ``band`` (Hz) get
    velocity coefficients ``a_l, b_l ~ N(0, 1) / l`` (the others zero); each joint is then scaled so
    that ``max |q - q0| = amplitude`` and ``max |v| <= velocity_limit`` over one period (evaluated by an
    inverse FFT on a grid of at least 32 points per period of the highest harmonic).

    Args:
      seed: seeds the coefficients (a ``numpy.random.Generator`` or an int).
      period: base period (s); the excitation repeats after it.
      band: ``(low, high)`` frequencies (Hz) of the harmonics that carry energy.
    """
    period = float(period)
    low, high = (float(b) for b in band)
    if not (np.isfinite(period) and period > 0):
        raise ValueError(f"period: expected a finite duration > 0 (s), found {period!r}")
    if not 0 <= low < high:
        raise ValueError(f"band: expected 0 <= low < high (Hz), found {band!r}")
    harmonics = np.arange(1, int(np.floor(high * period)) + 1)
    active = harmonics / period >= low
    if not np.any(active):
        raise ValueError(f"band: no harmonic of 1/{period:g} Hz lies in {band!r} Hz; lengthen the period")
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((NUM_DOF, harmonics.size)) / harmonics * active
    b = rng.standard_normal((NUM_DOF, harmonics.size)) / harmonics * active
    q0 = np.asarray(q0, dtype=float)
    w = 2 * np.pi / period * harmonics
    q, v = _series_on_grid(-b / w, -a / w), _series_on_grid(a, b)  # q - q0 and v over one period
    gain = np.broadcast_to(np.asarray(amplitude, dtype=float), (NUM_DOF,)) / np.abs(q).max(1)
    gain = np.minimum(gain, float(velocity_limit) / np.abs(v).max(1))
    return FourierTrajectory(q0, a * gain[:, None], b * gain[:, None], 2 * np.pi / period)


def _series_on_grid(alpha, beta):
    """``sum_l alpha_l cos(2 pi l j / M) + beta_l sin(2 pi l j / M)``, ``l = 1..L``, on ``j = 0..M-1``
    (``M`` a power of two >= 32 L) by ``numpy.fft.irfft``: (N, M) for (N, L) coefficients."""
    L = alpha.shape[1]
    M = 1 << int(np.ceil(np.log2(32 * L)))
    spectrum = np.zeros((alpha.shape[0], M // 2 + 1), dtype=complex)
    spectrum[:, 1:L + 1] = 0.5 * M * (alpha - 1j * beta)
    return np.fft.irfft(spectrum, n=M, axis=1)


@dataclass(frozen=True)
class Sensors:
    """What the arm's sensors add (module docstring).

    Attributes:
      encoder_resolution: quantisation step of the encoder (rad); 0 for none.
      encoder_noise: std of the Gaussian noise on the position before quantisation (rad).
      torque_noise: std of the Gaussian noise on the logged torque (N m).
    """

    encoder_resolution: float = 2 * np.pi / 2**19
    encoder_noise: float = 1e-5
    torque_noise: float = 0.05

    def __post_init__(self):
        for name in ("encoder_resolution", "encoder_noise", "torque_noise"):
            value = getattr(self, name)
            if not (np.ndim(value) == 0 and np.isfinite(float(value)) and float(value) >= 0):
                raise ValueError(f"{name}: expected a finite scalar >= 0, found {value!r}")

    def encoder(self, q_true, rng):
        """``Q(q_true + n_q)``: the encoder reading of ``q_true`` (rad)."""
        q = q_true + self.encoder_noise * rng.standard_normal(q_true.shape)
        step = self.encoder_resolution
        return np.round(q / step) * step if step > 0 else q

    def torque(self, tau_true, rng):
        """``tau_true + n_tau`` (N m)."""
        return tau_true + self.torque_noise * rng.standard_normal(tau_true.shape)


@dataclass(frozen=True)
class SavitzkyGolay:
    """Velocities and accelerations from sampled positions by ``scipy.signal.savgol_filter``.

    Attributes:
      window_length: samples in the window (odd, > polyorder).
      polyorder: degree of the local least-squares polynomial (>= 2 for an acceleration).
    """

    window_length: int = 101
    polyorder: int = 4

    def __post_init__(self):
        w, p = self.window_length, self.polyorder
        if not (isinstance(w, (int, np.integer)) and w % 2 == 1 and w > 0):
            raise ValueError(f"window_length: expected an odd positive integer, found {w!r}")
        if not (isinstance(p, (int, np.integer)) and 2 <= p < w):
            raise ValueError(f"polyorder: expected an integer in [2, window_length), found {p!r}")

    @property
    def half_window(self):
        """Samples at each end whose estimate is not centred (``window_length // 2``)."""
        return self.window_length // 2

    def derivatives(self, q, dt):
        """``(v, vdot)`` (n, N) estimated from positions ``q`` (n, N) sampled every ``dt`` s."""
        from scipy.signal import savgol_filter

        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[0] < self.window_length:
            raise ValueError(f"q: expected (n, N) positions with n >= window_length = {self.window_length}, "
                             f"found shape {q.shape}")
        v = savgol_filter(q, self.window_length, self.polyorder, deriv=1, delta=dt, axis=0)
        vdot = savgol_filter(q, self.window_length, self.polyorder, deriv=2, delta=dt, axis=0)
        return v, vdot

    def frequency_response(self, frequency, dt, deriv):
        """``H_d(w) = sum_k c_k e^{i w k dt}`` of the centred filter of derivative ``deriv`` at
        ``frequency`` ``w`` (rad/s): the estimate of ``d^d/dt^d e^{i w t}`` is ``H_d(w) e^{i w t}``."""
        from scipy.signal import savgol_coeffs

        half = self.window_length // 2
        # savgol_coeffs with use="dot": the estimate at the centre is sum_j c_j x[j], j = 0..W-1, x[j] at (j - half) dt.
        c = savgol_coeffs(self.window_length, self.polyorder, deriv=deriv, delta=dt, use="dot")
        k = np.arange(self.window_length) - half
        w = np.atleast_1d(np.asarray(frequency, dtype=float))
        return np.exp(1j * np.outer(w, k) * dt) @ c

    def sinusoid_error(self, frequency, dt, deriv, amplitude=1.0):
        """The filter's largest error ``A |H_d(w) - (i w)^d|`` on ``A sin(w t)`` away from the ends."""
        w = np.atleast_1d(np.asarray(frequency, dtype=float))
        return float(amplitude) * np.abs(self.frequency_response(w, dt, deriv) - (1j * w) ** deriv)

    def noise_gain(self, dt, deriv):
        """``sqrt(sum_k c_k^2)``: the std of the estimate of derivative ``deriv`` per unit white position noise."""
        from scipy.signal import savgol_coeffs

        c = savgol_coeffs(self.window_length, self.polyorder, deriv=deriv, delta=dt, use="dot")
        return float(np.sqrt(np.sum(c**2)))


_ARRAYS = ("t", "q", "v", "vdot", "tau", "q_true", "v_true", "vdot_true", "tau_true")


@dataclass(frozen=True)
class RobotLog:
    """A joint log at a fixed rate: what the user has and what the simulation knows.

    Attributes (each (K, N) but ``t`` (K,)):
      t: sample times (s).
      q: encoder positions (rad); v, vdot: their Savitzky-Golay derivatives (rad/s, rad/s^2).
      tau: logged torque (N m): commanded plus sensor noise.
      q_true, v_true, vdot_true: the simulated state and acceleration.
      tau_true: the commanded torque (N m), which ``(q_true, v_true, vdot_true)`` satisfy exactly.
      info: settings of the log (seed, duration, sensors, filter, generation time...).
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    vdot: np.ndarray
    tau: np.ndarray
    q_true: np.ndarray
    v_true: np.ndarray
    vdot_true: np.ndarray
    tau_true: np.ndarray
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)):
            raise ValueError(f"t: expected finite sample times (K,), found shape {t.shape}")
        object.__setattr__(self, "t", t)
        for name in _ARRAYS[1:]:
            x = np.asarray(getattr(self, name), dtype=float)
            if x.ndim != 2 or x.shape[0] != t.size or not np.all(np.isfinite(x)):
                raise ValueError(f"{name}: expected finite values of shape ({t.size}, N), found shape {x.shape}")
            object.__setattr__(self, name, x)

    @property
    def num_samples(self):
        return self.t.size

    @property
    def num_dof(self):
        return self.q.shape[1]

    @property
    def duration(self):
        return float(self.t[-1] - self.t[0])

    def arrays(self):
        """``(q, v, vdot, tau)``: what a learner trains on."""
        return self.q, self.v, self.vdot, self.tau

    def true_arrays(self):
        """``(q_true, v_true, vdot_true, tau_true)``: the noise-free rows."""
        return self.q_true, self.v_true, self.vdot_true, self.tau_true

    def take(self, index):
        """The log restricted to the rows ``index`` (an index array or a slice)."""
        return RobotLog(**{name: getattr(self, name)[index] for name in _ARRAYS}, info=dict(self.info))

    def subsample(self, n, rng=None):
        """``n`` distinct rows drawn uniformly without replacement (in time order) by ``rng``."""
        n = int(n)
        if not 1 <= n <= self.num_samples:
            raise ValueError(f"n: expected 1 <= n <= {self.num_samples} (the log's samples), found {n}")
        rng = np.random.default_rng(rng)
        return self.take(np.sort(rng.choice(self.num_samples, size=n, replace=False)))

    def save(self, path):
        """Write the log to an ``.npz`` (float64 as is: :meth:`load` gives back identical arrays)."""
        header = {"format": FORMAT, "version": FORMAT_VERSION, "info": self.info}
        np.savez(path, header=np.array(json.dumps(header)), **{name: getattr(self, name) for name in _ARRAYS})

    @classmethod
    def load(cls, path):
        """A log written by :meth:`save`; a ``ValueError`` naming ``path`` for a corrupt or foreign file."""
        header, contents = read_npz_with_header(path, FORMAT, FORMAT_VERSION, "RobotLog",
                                                on_version=" (delete the file to regenerate the log)")
        try:
            return cls(**{name: contents[name] for name in _ARRAYS}, info=header.get("info", {}))
        except KeyError as err:
            raise ValueError(f"path: {path} lacks the array {err}; the file is truncated or foreign") from None
        except ValueError as err:
            raise ValueError(f"path: {path} is inconsistent ({err})") from None


def _manufacturer_model():
    """The controller's model: published inertials and the drives' rotor inertias; no damping, no friction."""
    from pydrake.multibody.tree import JointActuatorIndex

    from drake_pigp.plants.iiwa import make_iiwa14_plant

    plant = make_iiwa14_plant(friction=False)
    for i, inertia in enumerate(DRIVE_ROTOR_INERTIA):
        plant.get_joint_actuator(JointActuatorIndex(i)).set_default_rotor_inertia(float(inertia))
    return plant


def simulate_robot_log(duration, seed=0, *, trajectory=None, sensors=Sensors(), differentiator=SavitzkyGolay(),
                       dt=1e-3, kp=400.0, kd=40.0):
    """Simulate the arm (module docstring) tracking an excitation for ``duration`` s, logged every ``dt``.

    Args:
      duration: logged time (s); the log has ``floor(duration / dt) + 1`` rows. The simulation runs
        ``half_window`` steps of the differentiator longer at each end, which are dropped, so every
        row's ``v``, ``vdot`` is a centred estimate (the log's ``t`` starts at ``half_window * dt``).
      seed: seeds the excitation (``log_excitation(seed)`` unless ``trajectory`` is given) and the
        sensor noise (``numpy.random.default_rng([seed, 1])``).
      trajectory: a callable ``t -> (q, v, vdot)`` to track instead (e.g. a ``FourierTrajectory``).
      sensors: :class:`Sensors`; differentiator: :class:`SavitzkyGolay` (or any object with
        ``derivatives(q, dt)``).
      dt: integration step and logging period (s).
      kp, kd: the controller's per-joint gains.

    Returns:
      a :class:`RobotLog`; ``info["generation_s"]`` and ``info["generation_cpu_s"]`` are the wall and
      process CPU time of building and simulating the diagram (the sensors and the filter excluded).
    """
    from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
    from pydrake.systems.controllers import InverseDynamicsController
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import Demultiplexer, TrajectorySource, VectorLogSink
    from pydrake.trajectories import PiecewisePolynomial

    from drake_pigp.plants.adapter import set_rotor_inertia
    from drake_pigp.plants.iiwa import make_iiwa14_plant
    from drake_pigp.systems.friction import JointFriction

    duration, dt = float(duration), float(dt)
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration: expected a finite time > 0 (s), found {duration!r}")
    if not (np.isfinite(dt) and 0 < dt <= duration):
        raise ValueError(f"dt: expected a step in (0, duration] (s), found {dt!r}")
    excitation = "log_excitation" if trajectory is None else type(trajectory).__name__
    if trajectory is None:
        trajectory = log_excitation(seed)
    elif not callable(trajectory):
        raise TypeError(f"trajectory: expected a callable t -> (q, v, vdot), found {type(trajectory).__name__}")
    n = NUM_DOF
    t0, c0 = time.perf_counter(), time.process_time()

    builder = DiagramBuilder()
    plant = builder.AddSystem(make_iiwa14_plant(friction=True, damping=DRIVE_VISCOUS))
    friction = builder.AddSystem(JointFriction(drive_friction(), n))
    builder.Connect(plant.get_state_output_port(), friction.get_input_port())
    builder.Connect(friction.get_output_port(), plant.get_applied_generalized_force_input_port())

    # The reference [q_d; v_d; vdot_d], first-order hold between 2 ms knots.
    knots = np.arange(0.0, duration + (2 * int(getattr(differentiator, "half_window", 0)) + 4) * dt + 2e-3, 2e-3)
    q_d, v_d, vdot_d = (np.concatenate(parts) for parts in
                        zip(*(trajectory(knots[i:i + 10_000]) for i in range(0, knots.size, 10_000))))
    reference = builder.AddSystem(TrajectorySource(
        PiecewisePolynomial.FirstOrderHold(knots, np.hstack([q_d, v_d, vdot_d]).T)))
    demux = builder.AddSystem(Demultiplexer([2 * n, n]))
    builder.Connect(reference.get_output_port(), demux.get_input_port())
    controller = builder.AddSystem(InverseDynamicsController(
        _manufacturer_model(), kp=np.full(n, float(kp)), ki=np.zeros(n), kd=np.full(n, float(kd)),
        has_reference_acceleration=True))
    builder.Connect(plant.get_state_output_port(), controller.get_input_port_estimated_state())
    builder.Connect(demux.get_output_port(0), controller.get_input_port_desired_state())
    builder.Connect(demux.get_output_port(1), controller.get_input_port_desired_acceleration())
    builder.Connect(controller.get_output_port_control(), plant.get_actuation_input_port())
    sinks = {}
    for key, port in (("state", plant.get_state_output_port()),
                      ("vdot", plant.get_generalized_acceleration_output_port()),
                      ("tau", controller.get_output_port_control())):
        sinks[key] = builder.AddSystem(VectorLogSink(port.size(), publish_period=dt))
        builder.Connect(port, sinks[key].get_input_port())
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    set_rotor_inertia(plant, plant_context, DRIVE_ROTOR_INERTIA)
    q0, v0, _ = trajectory(0.0)
    plant.SetPositions(plant_context, q0)
    plant.SetVelocities(plant_context, v0)
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta3", dt)
    integrator.set_fixed_step_mode(True)
    simulator.Initialize()
    num_rows = int(np.floor(duration / dt + 1e-9)) + 1
    margin = int(getattr(differentiator, "half_window", 0))
    simulator.AdvanceTo((num_rows - 1 + 2 * margin) * dt)

    logs = {key: sink.FindLog(context) for key, sink in sinks.items()}
    K = min(log.num_samples() for log in logs.values())
    t = logs["state"].sample_times()[:K]
    state = logs["state"].data().T[:K]
    q_true, v_true = state[:, :n], state[:, n:]
    vdot_true, tau_true = logs["vdot"].data().T[:K], logs["tau"].data().T[:K]
    generation_s, generation_cpu_s = time.perf_counter() - t0, time.process_time() - c0

    rng = np.random.default_rng([int(seed), 1])
    q = sensors.encoder(q_true, rng)
    tau = sensors.torque(tau_true, rng)
    v, vdot = differentiator.derivatives(q, dt)
    keep = slice(margin, margin + num_rows)  # centred estimates only: the filter's ends are dropped
    t, q, v, vdot, tau, q_true, v_true, vdot_true, tau_true = (
        x[keep] for x in (t, q, v, vdot, tau, q_true, v_true, vdot_true, tau_true))
    info = {"seed": int(seed), "duration": duration, "generation_s": generation_s,
            "generation_cpu_s": generation_cpu_s, "excitation": excitation,
            "settings": _settings(duration, seed, sensors=sensors, differentiator=differentiator, dt=dt, kp=kp, kd=kd)}
    return RobotLog(t, q, v, vdot, tau, q_true, v_true, vdot_true, tau_true, info=info)


def cached_robot_log(path, duration, seed=0, **options):
    """The log at ``path`` if it was written with these settings; else simulate it, save it, return it.

    ``options`` are those of :func:`simulate_robot_log` but ``trajectory`` (a log of the default
    excitation of ``seed`` only). A corrupt or foreign file at ``path`` raises the ``ValueError`` of
    :meth:`RobotLog.load` (delete it to regenerate); a valid log of other settings is regenerated and
    overwritten.
    """
    if "trajectory" in options:
        raise TypeError("trajectory: cached_robot_log caches logs of log_excitation(seed) only")
    path = pathlib.Path(path)
    wanted = _settings(duration, seed, **options)
    if path.exists():
        log = RobotLog.load(path)
        if log.info.get("settings") == wanted:
            return log
    log = simulate_robot_log(duration, seed, **options)
    path.parent.mkdir(parents=True, exist_ok=True)
    log.save(path)
    return log


def _settings(duration, seed, *, sensors=Sensors(), differentiator=SavitzkyGolay(), dt=1e-3, kp=400.0, kd=40.0):
    """The settings a log is a function of, as JSON-able values (what :func:`cached_robot_log` compares)."""
    return {"duration": float(duration), "seed": int(seed), "dt": float(dt), "kp": float(kp), "kd": float(kd),
            "sensors": repr(sensors), "differentiator": repr(differentiator), "format_version": FORMAT_VERSION}
