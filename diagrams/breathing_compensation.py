"""Breathing-motion compensation with a GP-supported MPC on a 7-DoF arm (issue 5, loop 2).

Seed ``000_c2f4b77adebde257.txt``, "Physics-Informed MPC for Medical Robotics": a robot holds a
needle that must follow the patient's breathing in six quantities (x, y, z, A, B, C).

* Patient: synthetic clinical-like records from Lujan's ``z0 - b cos^{2n}(pi t / tau - phi)``
  with drift, amplitude variation and noise (:mod:`drake_pigp.models.breathing`): an "offline"
  record (another session of the same patient) and the "online" one during the intervention.
* Reference: per quantity its own GP with a periodic kernel (``drake_pigp.gp``), hyperparameters
  learned OFFLINE on the offline record (32 s at 5 Hz; time-invariant, patient-specific); ONLINE
  at every new measurement (25 Hz) the GP is re-conditioned on the last 8 s of measurements with
  those fixed hyperparameters ("safe data updates") and its posterior mean and mean derivative over the horizon are the MPC reference
  (variances not used, as on the slide). Two interchangeable implementations of that reference:
  ``--reference numpy`` (default; this file's ``GPBreathingReference``, a NumPy Cholesky per
  update, tested against the library's posterior) and ``--reference generator`` (the library's
  ``GPReferenceGenerator`` with the same GPs; its data update goes through the library's
  ``condition`` with its jitter-policy checks, so that run is several times slower).
* MPC: :class:`~drake_pigp.systems.ModelPredictiveController`, horizon 30 at 4 ms, six decoupled
  double integrators in task space (state ``[p; p_dot]``, input the task acceleration), coupled
  through box constraints on positions (a safety box), velocities and accelerations.
* Arm: ``make_iiwa14_plant`` (discrete ``MultibodyPlant``, 1 ms steps) with the needle tip
  0.15 m along the flange (``iiwa_link_7``) axis. The MPC's task acceleration becomes joint accelerations by differential IK,
  ``vdot = J^+ (xdd - Jdot v) + (I - J^+ J) vdot_null`` with Drake's
  ``CalcJacobianSpatialVelocity`` / ``CalcBiasSpatialAcceleration`` (angles A, B, C map to the
  angular velocity through Drake's ``RollPitchYaw`` rate maps), and Drake's
  ``InverseDynamicsController`` (computed torque) drives the plant.

Reported: mean absolute control errors of the needle against the patient's true (noise-free)
motion in mm and degrees (seed: e_x = 0.97 mm, e_y = 0.20 mm, e_z = 0.78 mm, e_A = 0.23 deg,
e_B = 0.10 deg, e_C = 0.19 deg), constraint violations of the closed loop at every MPC sample
and solve-time statistics.

Run: ``python -m diagrams.breathing_compensation --out out/breathing_compensation``.
"""

from __future__ import annotations

import numpy as np

from drake_pigp.models.breathing import DEFAULT_PATIENT, QUANTITIES
from diagrams._common import Timer, make_parser, new_figure, progress, start_meshcat, write_report

#: MPC shape of the seed: horizon 30 at 4 ms.
HORIZON = 30
PERIOD = 0.004
_DEG = np.pi / 180.0
#: box constraints (per quantity x, y, z, A, B, C): velocity, acceleration, position half-range.
#: The z velocity bound (13 mm/s) lies below the peak breathing velocity of a deep breath (the
#: default patient's z peak is 12.2 mm/s, +15 % amplitude variation): the box is active at times.
V_MAX = np.array([0.01, 0.01, 0.013, 1.5 * _DEG, 1.5 * _DEG, 1.5 * _DEG])
A_MAX = np.array([0.2, 0.2, 0.2, 10 * _DEG, 10 * _DEG, 10 * _DEG])
P_BOX = np.array([0.02, 0.02, 0.02, 3 * _DEG, 3 * _DEG, 3 * _DEG])


def task_space_model(period=PERIOD):
    """Six double integrators ``x = [p (6); v (6)]``, ``u = a (6)``, exact ZOH at ``period``."""
    h = period
    A = np.block([[np.eye(6), h * np.eye(6)], [np.zeros((6, 6)), np.eye(6)]])
    B = np.vstack([0.5 * h * h * np.eye(6), h * np.eye(6)])
    return A, B


def make_breathing_mpc(center=None, solver="osqp", solver_options=None, period=PERIOD,
                       horizon=HORIZON, **strategy_options):
    """The breathing MPC: track ``[p_ref; v_ref]`` with box constraints around ``center``.

    The OCP (:class:`~drake_pigp.control.OptimalControlProblem`): six double integrators
    (:func:`task_space_model`), boxes on positions, velocities and accelerations.
    :func:`~drake_pigp.control.choose_strategy` finds the six axes decoupled and picks
    :class:`~drake_pigp.control.CondensedQP`: one 30-input QP per axis, each tried
    unconstrained first and otherwise solved by OSQP warm-started from the shifted previous
    plan. ``strategy_options`` go to ``choose_strategy`` (``formulation="sparse"`` with
    ``solver="clarabel"`` for the general program, ``unconstrained_first=False``, ...);
    ``benchmarks/mpc.py`` times the alternatives in one run (README, "MPC").

    OSQP settings here (``solver_options`` overrides): solution polishing off (on this OCP it
    changed neither the first input's error against a tight solve nor the closed-loop state
    excess beyond the bars, and with it on OSQP prints "Polishing not needed" on every solve
    without active constraints); five Ruiz scaling passes instead of ten (a cheaper
    ``osqp_setup``, which Drake's wrapper re-runs on every solve) with eps 3e-7 instead of 1e-6,
    which keeps the first-input error and the state excess well inside the 1e-4 and 1e-6 bars
    (``breathing_u0_err``, ``breathing_state_violation`` in ``mpc.json``).
    """
    from drake_pigp.control import LinearDynamics, OptimalControlProblem, choose_strategy
    from drake_pigp.systems.mpc import ModelPredictiveController

    center = np.zeros(6) if center is None else np.asarray(center, float)
    # weights: 1 mm (or 1 mrad) of error costs 1e-2 per stage, like 1 m/s^2 of acceleration
    Q = np.concatenate([np.full(6, 1e4), np.full(6, 1.0)])
    R = np.full(6, 1e-2)
    options = {"polishing": 0, "scaling": 5, "eps_abs": 3e-7, "eps_rel": 3e-7} \
        if solver == "osqp" else {}
    options.update(solver_options or {})
    x_lo = np.concatenate([center - P_BOX, -V_MAX])
    x_hi = np.concatenate([center + P_BOX, V_MAX])
    ocp = OptimalControlProblem(LinearDynamics(*task_space_model(period)), horizon, period, Q, R,
                                x_bounds=(x_lo, x_hi), u_bounds=(-A_MAX, A_MAX))
    strategy = choose_strategy(ocp, solver=solver, solver_options=options, **strategy_options)
    return ModelPredictiveController(ocp, strategy)




# --------------------------------------------------------------------------------------------
# Orientation angles A, B, C (KUKA: R = Rz(A) Ry(B) Rx(C), i.e. Drake's RollPitchYaw(C, B, A))
# --------------------------------------------------------------------------------------------
def rpy_rate_matrix(rpy):
    """``M(rpy)`` with ``w_A = M rpy_dot`` for ``R_AB = Rz(y) Ry(p) Rx(r)``, rpy = (r, p, y).

    Columns: the roll axis ``Rz Ry e_x``, the pitch axis ``Rz e_y``, the yaw axis ``e_z``
    (same map as Drake's ``RollPitchYaw.CalcAngularVelocityInParentFromRpyDt``).
    """
    _, p, y = rpy
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])


def rpy_rate_matrix_dot(rpy, rpy_dot):
    """Time derivative of :func:`rpy_rate_matrix` (closed form) along ``rpy_dot``."""
    _, p, y = rpy
    _, pd, yd = rpy_dot
    cp, sp, cy, sy = np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[-sy * yd * cp - cy * sp * pd, -cy * yd, 0.0],
                     [cy * yd * cp - sy * sp * pd, -sy * yd, 0.0],
                     [-cp * pd, 0.0, 0.0]])


def abc_from_rpy(rpy):
    """(A, B, C) = (yaw, pitch, roll)."""
    return np.array([rpy[2], rpy[1], rpy[0]])


# --------------------------------------------------------------------------------------------
# Reference: per-quantity periodic GPs, online re-conditioning with fixed hyperparameters
# --------------------------------------------------------------------------------------------
def fit_offline_gps(t, Y, restarts=1, seed=0):
    """One ``GaussianProcess(Periodic)`` per quantity, hyperparameters by marginal likelihood.

    The data are centred and scaled per quantity (the mean and scale are stored with the GP);
    the periodic kernel's period starts at 4 s (the typical breathing period), bounded to
    [2, 8] s.
    """
    from drake_pigp.gp import GaussianProcess, Periodic

    gps = []
    for j in range(Y.shape[1]):
        mu, sd = float(Y[:, j].mean()), float(Y[:, j].std())
        y = (Y[:, j] - mu) / sd
        gp = GaussianProcess(Periodic(period=4.0, lengthscale=1.0, variance=1.0), noise=0.1)
        trained = gp.fit(t, y, restarts=restarts, seed=seed + j,
                         bounds={"kernel.period": (2.0, 8.0)})
        gps.append((trained, sd))
    return gps


class PeriodicMeanEvaluator:
    """NumPy posterior mean and its time derivative of a periodic-kernel GP (for callbacks).

    ``m(t) = c + sum_i k(t, t_i) alpha_i``, ``k = s2 exp(-2 sin^2(pi (t - t')/T) / l^2)``,
    ``dk/dt = -k (2 pi / (l^2 T)) sin(2 pi (t - t') / T)`` (tested against the library's
    ``GaussianProcess.condition(...).predict_derivatives``).
    """

    def __init__(self, gp, scale):
        k = gp.kernel
        self.T = float(np.asarray(k.period).ravel()[0])
        self.l2 = float(np.asarray(k.lengthscale).ravel()[0]) ** 2
        self.s2 = float(k.variance)
        self.noise2 = float(gp.noise) ** 2
        self.gp, self.scale = gp, float(scale)

    def condition(self, t, y):
        """Safe data update: condition on (t, y) with the fixed (offline) hyperparameters.

        ``alpha = (K + s_n^2 I)^{-1} (y - c) / scale`` by a NumPy/SciPy Cholesky (the library's
        ``condition`` runs its jitter-policy checks, too slow for a 25 Hz update inside a
        simulation). ``c`` is the window's mean.
        """
        import scipy.linalg

        t, y = np.asarray(t, float), np.asarray(y, float)
        self.offset = float(np.mean(y))
        d = t[:, None] - t[None, :]
        K = self.s2 * np.exp(-2.0 * np.sin(np.pi * d / self.T) ** 2 / self.l2)
        K[np.diag_indices_from(K)] += self.noise2
        factor = scipy.linalg.cho_factor(K, lower=True)
        self.t_data = t
        self.alpha = scipy.linalg.cho_solve(factor, (y - self.offset) / self.scale) * self.scale

    def mean_and_rate(self, ts):
        d = ts[:, None] - self.t_data[None, :]
        arg = np.pi * d / self.T
        k = self.s2 * np.exp(-2.0 * np.sin(arg) ** 2 / self.l2)
        dk = -k * (2.0 * np.pi / (self.l2 * self.T)) * np.sin(2.0 * arg)
        return self.offset + k @ self.alpha, dk @ self.alpha


def _make_systems():
    """The diagram's small LeafSystems (defined lazily: pydrake.systems imports)."""
    from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
    from pydrake.multibody.tree import JacobianWrtVariable
    from pydrake.systems.framework import BasicVector, LeafSystem

    class GPBreathingReference(LeafSystem):
        """Outputs the MPC reference ``[p_ref; v_ref]`` over the horizon from six periodic GPs.

        Online "safe data updates" every ``update_period``: each GP is re-conditioned on the
        measurements of the last ``window`` seconds with t_i <= t (fixed hyperparameters). The
        output depends on time and on the stored window only (no feedthrough).
        """

        def __init__(self, evaluators, t_meas, y_meas, window, update_period, horizon, period):
            super().__init__()
            self.ev, self.t_meas, self.y_meas = evaluators, t_meas, y_meas
            self.window, self.N, self.h = window, horizon, period
            self._g = self.DeclareDiscreteState(1)  # time of the last data update
            self.DeclarePeriodicDiscreteUpdateEvent(update_period, 0.0, self._update)
            self.DeclareVectorOutputPort("reference", (horizon + 1) * 12, self._calc,
                                         {self.time_ticket(), self.xd_ticket()})
            self.condition_at(0.0)
            self.num_updates = 0

        def condition_at(self, t):
            sel = (self.t_meas <= t + 1e-12) & (self.t_meas > t - self.window)
            for j, ev in enumerate(self.ev):
                ev.condition(self.t_meas[sel], self.y_meas[sel, j])
            self._t_cond = t

        def _update(self, context, discrete_state):
            t = context.get_time()
            self.condition_at(t)
            self.num_updates += 1
            discrete_state.get_mutable_vector(self._g).SetFromVector([t])

        def _calc(self, context, output):
            ts = context.get_time() + np.arange(self.N + 1) * self.h
            ref = np.empty((self.N + 1, 12))
            for j, ev in enumerate(self.ev):
                ref[:, j], ref[:, 6 + j] = ev.mean_and_rate(ts)
            output.SetFromVector(ref.ravel())

    class NeedleTaskSpace(LeafSystem):
        """Plant state -> needle task state; MPC task acceleration -> joint accelerations.

        Task coordinates relative to the nominal needle pose ``X_WN0``: ``p - p0`` and the angles
        (A, B, C) of ``R0^T R`` (so they stay near 0, far from the RPY singularity).
        ``"task_state"`` = ``[p - p0; ABC; p_dot; ABC_dot]`` (12) depends on the plant state only;
        ``"vdot_desired"`` = ``J^+ (a_des - Jdot v) + (I - J^+ J) vdot_null`` (7) on both inputs,
        with ``a_des = [R0 (M abc_ddot + M_dot abc_dot); p_ddot]`` (spatial, world frame) and a
        null-space PD toward the nominal configuration.
        """

        def __init__(self, plant, frame, p_FN, q_nominal, kp_null=25.0, kd_null=10.0):
            super().__init__()
            self.plant, self.frame, self.p_FN = plant, frame, np.asarray(p_FN, float)
            self.ctx = plant.CreateDefaultContext()
            self.q0 = np.asarray(q_nominal, float)
            self.kp, self.kd = kp_null, kd_null
            plant.SetPositions(self.ctx, self.q0)
            X = plant.CalcRelativeTransform(self.ctx, plant.world_frame(), frame)
            self.p0 = X.multiply(self.p_FN)
            self.R0 = X.rotation().matrix()
            nq = plant.num_positions()
            self._x = self.DeclareVectorInputPort("plant_state", 2 * nq)
            self._a = self.DeclareVectorInputPort("task_acceleration", 6)
            self.DeclareVectorOutputPort("task_state", 12, self._calc_task,
                                         {self.input_port_ticket(self._x.get_index())})
            self.DeclareVectorOutputPort("vdot_desired", nq, self._calc_vdot,
                                         {self.input_port_ticket(self._x.get_index()),
                                          self.input_port_ticket(self._a.get_index())})

        def kinematics(self, x):
            plant, ctx, nq = self.plant, self.ctx, self.plant.num_positions()
            plant.SetPositionsAndVelocities(ctx, x)
            X = plant.CalcRelativeTransform(ctx, plant.world_frame(), self.frame)
            J = plant.CalcJacobianSpatialVelocity(ctx, JacobianWrtVariable.kV, self.frame,
                                                  self.p_FN, plant.world_frame(),
                                                  plant.world_frame())
            p = X.multiply(self.p_FN)
            Rrel = self.R0.T @ X.rotation().matrix()
            rpy = RollPitchYaw(RotationMatrix(Rrel)).vector()
            V = J @ x[nq:]
            w_rel = self.R0.T @ V[:3]
            rpy_dot = np.linalg.solve(rpy_rate_matrix(rpy), w_rel)
            return p, rpy, V, rpy_dot, J

        def _calc_task(self, context, output):
            x = self._x.Eval(context)
            p, rpy, V, rpy_dot, _ = self.kinematics(x)
            output.SetFromVector(np.concatenate([p - self.p0, abc_from_rpy(rpy), V[3:],
                                                 abc_from_rpy(rpy_dot)]))

        def _calc_vdot(self, context, output):
            x = self._x.Eval(context)
            a = self._a.Eval(context)
            nq = self.plant.num_positions()
            p, rpy, V, rpy_dot, J = self.kinematics(x)
            bias = self.plant.CalcBiasSpatialAcceleration(
                self.ctx, JacobianWrtVariable.kV, self.frame, self.p_FN,
                self.plant.world_frame(), self.plant.world_frame())
            Jdot_v = np.concatenate([bias.rotational(), bias.translational()])
            rpy_ddot = np.array([a[5], a[4], a[3]])  # (C, B, A) ddot = (roll, pitch, yaw)
            alpha_rel = rpy_rate_matrix(rpy) @ rpy_ddot + rpy_rate_matrix_dot(rpy, rpy_dot) @ rpy_dot
            a_des = np.concatenate([self.R0 @ alpha_rel, a[:3]])
            Jp = np.linalg.pinv(J)
            q, v = x[:nq], x[nq:]
            vdot_null = -self.kp * (q - self.q0) - self.kd * v
            vdot = Jp @ (a_des - Jdot_v) + (np.eye(nq) - Jp @ J) @ vdot_null
            output.SetFromVector(vdot)

    return GPBreathingReference, NeedleTaskSpace


def _generator_reference(builder, gps, t_on, y_on, window, online_rate):
    """The MPC reference from helper D2's :class:`~drake_pigp.systems.GPReferenceGenerator`.

    The offline GPs (fitted on centred, scaled data) are re-expressed in physical units
    (variance x sd^2, noise x sd, constant mean = the mean of the first online window); the
    generator appends each online measurement (25 Hz, fed by a zero-order-hold trajectory of
    the record) to its data window with the hyperparameters fixed, and outputs the posterior
    mean and its first derivative over the horizon (order-major), which a ``MatrixGain``
    permutes into the MPC's stage-major ``[p_ref; v_ref]``. Returns that reference port.
    """
    from pydrake.trajectories import PiecewisePolynomial
    from pydrake.systems.primitives import MatrixGain, TrajectorySource

    from drake_pigp.gp import ConstantMean, GaussianProcess, Periodic
    from drake_pigp.systems import GPReferenceGenerator

    before = t_on <= 1e-12
    W = int(round(window * online_rate))
    t0, y0 = t_on[before][-W:], y_on[before][-W:]
    phys = []
    for j, (gp, sd) in enumerate(gps):
        k = gp.kernel
        phys.append(GaussianProcess(
            Periodic(period=float(np.ravel(k.period)[0]), lengthscale=float(np.ravel(k.lengthscale)[0]),
                     variance=float(k.variance) * sd ** 2),
            mean=ConstantMean(float(y0[:, j].mean())), noise=float(gp.noise) * sd))
    gen = builder.AddSystem(GPReferenceGenerator(
        phys, t0, y0, horizon=HORIZON, period=PERIOD, order=1, window=W,
        update_period=1.0 / online_rate, update_offset=1.0 / online_rate))
    after = ~before
    traj = PiecewisePolynomial.ZeroOrderHold(t_on[after], y_on[after].T)
    meas = builder.AddSystem(TrajectorySource(traj))
    builder.Connect(meas.get_output_port(), gen.GetInputPort("measurement"))
    N1 = HORIZON + 1
    perm = np.zeros((N1 * 12, 2 * N1 * 6))
    for i in range(N1):
        for j in range(6):
            perm[i * 12 + j, 0 * N1 * 6 + i * 6 + j] = 1.0       # p_ref
            perm[i * 12 + 6 + j, 1 * N1 * 6 + i * 6 + j] = 1.0   # v_ref
    gain = builder.AddSystem(MatrixGain(perm))
    builder.Connect(gen.GetOutputPort("reference_derivatives"), gain.get_input_port())
    return gain.get_output_port()


Q_NOMINAL = np.array([0.0, 0.55, 0.0, -1.45, 0.0, 1.15, 0.0])
NEEDLE_OFFSET = np.array([0.0, 0.0, 0.15])  # needle tip in the flange (iiwa_link_7) frame


def run(duration=8.0, seed=0, meshcat=False, offline_duration=32.0, offline_rate=5.0,
        online_rate=25.0, window=8.0, update_period=0.04, solver="osqp", time_step=0.001,
        reference="numpy", log=progress):
    """Build, simulate and measure the closed loop; returns (figures, logs)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.controllers import InverseDynamicsController
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import LogVectorOutput

    from drake_pigp.plants import make_iiwa14_plant

    patient = DEFAULT_PATIENT
    log("patient records: offline (%.0f s at %.0f Hz) and online (at %.0f Hz)"
        % (offline_duration, offline_rate, online_rate))
    t_off, _, y_off = patient.record(offline_duration, offline_rate, seed=seed + 100)
    t_on, clean_on, y_on = patient.record(duration + window + 1.0, online_rate, seed=seed,
                                          t0=-window)
    base = patient.clean(np.array([0.0]), seed=seed)[0]  # motion at t = 0 -> task origin
    y_on, clean_on = y_on - base, clean_on - base

    log("offline GP hyperparameters (6 periodic-kernel GPs, marginal likelihood) ...")
    with Timer() as t_fit:
        gps = fit_offline_gps(t_off, y_off - y_off.mean(0), seed=seed)
    evaluators = [PeriodicMeanEvaluator(gp, sd) for gp, sd in gps]
    periods = [ev.T for ev in evaluators]
    log("fitted in %.1f s; periods %s s" % (t_fit.seconds, np.round(periods, 3)))

    GPBreathingReference, NeedleTaskSpace = _make_systems()
    builder = DiagramBuilder()
    if meshcat:
        plant = make_iiwa14_plant(friction=True, builder=builder, time_step=time_step)
    else:
        plant = make_iiwa14_plant(friction=True, time_step=time_step)
        builder.AddSystem(plant)
    flange = plant.GetFrameByName("iiwa_link_7")
    task = builder.AddSystem(NeedleTaskSpace(plant, flange, NEEDLE_OFFSET, Q_NOMINAL))
    nq = plant.num_positions()
    # computed torque on the same (rigid-body) model; the plant's joint damping is the inner
    # loop's model error, corrected by the MPC's feedback at 250 Hz
    idc = builder.AddSystem(InverseDynamicsController(plant, np.zeros(nq), np.zeros(nq),
                                                      np.zeros(nq), True))
    mpc = builder.AddSystem(make_breathing_mpc(solver=solver))
    if reference == "generator":
        ref_port = _generator_reference(builder, gps, t_on, y_on, window, online_rate)
    elif reference == "numpy":
        ref_port = builder.AddSystem(GPBreathingReference(
            evaluators, t_on, y_on, window, update_period, HORIZON, PERIOD)).GetOutputPort(
                "reference")
    else:
        raise ValueError(f"reference: expected 'generator' or 'numpy', found {reference!r}")
    builder.Connect(plant.get_state_output_port(), task.GetInputPort("plant_state"))
    builder.Connect(task.GetOutputPort("task_state"), mpc.GetInputPort("state"))
    builder.Connect(ref_port, mpc.GetInputPort("reference"))
    builder.Connect(mpc.GetOutputPort("u"), task.GetInputPort("task_acceleration"))
    builder.Connect(task.GetOutputPort("vdot_desired"), idc.get_input_port_desired_acceleration())
    builder.Connect(plant.get_state_output_port(), idc.get_input_port_estimated_state())
    builder.Connect(plant.get_state_output_port(), idc.get_input_port_desired_state())
    builder.Connect(idc.get_output_port_control(), plant.get_actuation_input_port())
    if meshcat:
        from pydrake.visualization import AddDefaultVisualization

        vis = start_meshcat()
        if vis is not None:
            AddDefaultVisualization(builder, meshcat=vis)
    log_task = LogVectorOutput(task.GetOutputPort("task_state"), builder, 0.001)
    log_u = LogVectorOutput(mpc.GetOutputPort("u"), builder, PERIOD)
    log_status = LogVectorOutput(mpc.GetOutputPort("status"), builder, PERIOD)
    log_ref = LogVectorOutput(ref_port, builder, PERIOD)
    diagram = builder.Build()

    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    plant.SetPositions(plant.GetMyMutableContextFromRoot(ctx), Q_NOMINAL)
    sim.Initialize()
    log("simulating %.1f s (MPC at %.0f Hz, horizon %d) ..." % (duration, 1 / PERIOD, HORIZON))
    with Timer() as t_sim:
        steps = 8
        for i in range(1, steps + 1):
            sim.AdvanceTo(duration * i / steps)
            log("  t = %.2f s" % (duration * i / steps))
    return _measure(locals())


def _measure(L):
    duration, ctx = L["duration"], L["ctx"]
    patient, seed, base = L["patient"], L["seed"], L["base"]
    task_log = L["log_task"].FindLog(ctx)
    t, Xt = task_log.sample_times(), task_log.data().T
    true = L["patient"].clean(t, seed=seed) - base
    status = L["log_status"].FindLog(ctx).data().T
    u = L["log_u"].FindLog(ctx).data().T
    t_ref = L["log_ref"].FindLog(ctx).sample_times()
    ref0 = L["log_ref"].FindLog(ctx).data().T[:, :6]
    scale = np.array([1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi])
    err = (Xt[:, :6] - true) * scale
    figures = {}
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        figures[f"e_{name}_{unit}"] = float(np.mean(np.abs(err[:, j])))
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        figures[f"e_{name}_{unit}_max"] = float(np.max(np.abs(err[:, j])))
    # GP reference vs the true motion (what no controller can remove)
    true_ref_t = patient.clean(t_ref, seed=seed) - base
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        figures[f"gp_ref_err_{name}_{unit}"] = float(np.mean(np.abs((ref0[:, j] - true_ref_t[:, j])
                                                                   * scale[j])))
    # the MPC's own tracking error: needle against the GP reference it was given
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        r = np.interp(t, t_ref, ref0[:, j])
        figures[f"mpc_err_{name}_{unit}"] = float(np.mean(np.abs((Xt[:, j] - r) * scale[j])))
    # constraint satisfaction at every logged instant (1 ms) and at every MPC sample
    bound = np.concatenate([P_BOX, V_MAX])
    state_excess = np.abs(Xt) - bound
    input_excess = np.abs(u) - A_MAX
    figures["violations"] = int(np.sum(state_excess > 1e-6) + np.sum(input_excess > 1e-9))
    figures["max_state_excess"] = float(state_excess.max())
    figures["max_input_excess"] = float(input_excess.max())
    figures["velocity_box_use"] = float(np.max(np.abs(Xt[:, 6:]) / V_MAX))
    figures["acceleration_box_use"] = float(np.max(np.abs(u) / A_MAX))
    from drake_pigp.systems.mpc import MpcStatus

    st = status[1:]
    ms = st[:, MpcStatus.SOLVE_TIME] * 1e3
    figures.update({
        "mpc_steps": int(len(st)), "solve_median_ms": float(np.median(ms)),
        "solve_p99_ms": float(np.percentile(ms, 99)), "solve_max_ms": float(ms.max()),
        "fallback_steps": int(np.sum(st[:, MpcStatus.FALLBACK] > 0)),
        "failed_solves": int(np.sum(st[:, MpcStatus.CODE] != 0)),
        "gp_periods_s": ",".join(f"{p:.3f}" for p in L["periods"]),
        "gp_fit_s": float(L["t_fit"].seconds), "sim_wall_s": float(L["t_sim"].seconds),
        "duration_s": float(duration), "horizon": HORIZON, "period_ms": PERIOD * 1e3,
        "seed_e_x_mm": 0.97, "seed_e_y_mm": 0.20, "seed_e_z_mm": 0.78,
        "seed_e_A_deg": 0.23, "seed_e_B_deg": 0.10, "seed_e_C_deg": 0.19,
    })
    logs = dict(t=t, X=Xt, true=true, t_ref=t_ref, ref0=ref0, u=u, status=status, err=err,
                scale=scale)
    return figures, logs


def plot(logs):
    fig, axes = new_figure(6, 1, figsize=(10, 13), sharex=True)
    fig2, axes2 = new_figure(6, 1, figsize=(10, 13), sharex=True)
    t, sc = logs["t"], logs["scale"]
    for j, name in enumerate(QUANTITIES):
        unit = "mm" if j < 3 else "deg"
        ax = axes[j, 0]
        ax.plot(t, logs["true"][:, j] * sc[j], "k-", lw=1.0, label="patient (true)")
        ax.plot(logs["t_ref"], logs["ref0"][:, j] * sc[j], "C1--", lw=1.0, label="GP reference")
        ax.plot(t, logs["X"][:, j] * sc[j], "C0-", lw=0.8, label="needle")
        ax.set_ylabel(f"{name} [{unit}]")
        ax2 = axes2[j, 0]
        ax2.plot(t, logs["err"][:, j], "C3-", lw=0.8)
        ax2.set_ylabel(f"e_{name} [{unit}]")
        ax2.axhline(0, color="k", lw=0.5)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    axes2[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title("breathing compensation: needle vs patient motion and GP reference")
    axes2[0, 0].set_title("control errors (needle - true patient motion)")
    return {"breathing_tracking": fig, "breathing_errors": fig2}


def main(argv=None):
    parser = make_parser("breathing_compensation", default_duration=8.0, description=__doc__)
    parser.add_argument("--solver", default="osqp", choices=["osqp", "clarabel"])
    parser.add_argument("--reference", default="numpy", choices=["numpy", "generator"],
                        help="this file's NumPy GP evaluator (default) or helper D2's "
                             "GPReferenceGenerator (same GPs; slower data updates)")
    args = parser.parse_args(argv)
    figures, logs = run(duration=args.duration, seed=args.seed, meshcat=args.meshcat,
                        solver=args.solver, reference=args.reference)
    figures["reference_source"] = args.reference
    write_report(args.out, "breathing_compensation", figures, plots=plot(logs))
    return figures


__all__ = ["HORIZON", "PERIOD", "V_MAX", "A_MAX", "P_BOX", "task_space_model",
           "make_breathing_mpc", "rpy_rate_matrix", "rpy_rate_matrix_dot", "fit_offline_gps",
           "PeriodicMeanEvaluator", "run", "main"]

if __name__ == "__main__":
    main()
