"""L-GP modelling and control of a soft arm through its PCC reduction (seed 001, "Soft Robotics").

Seed ``001_4e261a0bf7300cac.txt`` ("L-GP-based Control: Soft Robotics"): the soft arm of Della
Santina et al. (2020) discretised into ``N_FEM = 100`` rigid links with ``k_FEM = 10 N m/rad`` and
``d_FEM = 1 N m s/rad`` (:mod:`drake_pigp.plants.soft_chain`: 1 m, 1 kg split evenly, horizontal
plane, no gravity); an L-GP on the 4-segment piecewise-constant-curvature (PCC) description,
trained on ``D = 24`` equidistant samples of the response to a step ``a = 1 N m`` with torque
noise ``sigma = 0.01 a``; then a dynamical resimulation of the trajectory and tracking control.

* **Ground truth**: the 100-link chain, a *discrete* ``MultibodyPlant`` (``time_step`` 1 ms; Drake
  treats joint damping implicitly, which keeps the stiff, heavily damped high modes of the chain
  stable); reduced coordinates ``q_r = P q`` (the segments' bending angles). Accelerations for the
  training set are the discrete plant's own ``generalized_acceleration`` output, reduced by ``P``
  (the continuous forward dynamics at a discrete state is ill-conditioned: the overdamped
  link-level modes have time constants ~1e-6 s, far below the step).
* **Step**: the reduced torque ``tau_r = a [1, 1, 1, 1]`` from rest at ``q = 0``, applied to the chain
  as the uniform joint torque ``a`` on every joint (``tau = P^T tau_r``, so ``J^T tau = tau_r``);
  uniform joint torques cancel link by link except at segment ends, i.e. each segment is bent by a
  pure moment, as the chambers/tendons of a PCC soft arm do. The 24 samples are at
  ``t_k = k T / 24``, ``k = 1..24`` (the impulsive instant ``t = 0`` is left out).
* **Model**: ``LagrangianGP`` with viscous dissipation and, as prior, the PCC Galerkin model
  (:class:`drake_pigp.plants.soft_chain.PCCGalerkinModel`: ``M0(q_r) = J^T M(J q_r) J`` of the chain,
  its Christoffel ``C0``, ``K_r q``, ``D_r qd``). The L-GP of this project learns the elastic
  energy as the potential ``G(q)`` (no gravity here), conditioned on ``V(0) = 0``,
  ``grad V(0) = 0`` (the straight arm is the equilibrium).

  *Why this prior and the Σ_T bound* (the earlier version used the constant ``M0(0)`` of the
  linearised PCC model and an unbounded fit, and its ``M̂`` was indefinite along 100 % of the
  step, so the resimulation diverged after 0.03 s): the reduced inertia is tiny next to the
  stiffness/damping torques and badly conditioned (``λ(M0) ≈ 1e-4 … 0.32``), while 24 samples of
  a step identify it only weakly. The unbounded kinetic GP then fits the torques with a
  correction ``M̃`` of ~1e-3, ten times the prior's smallest eigenvalue, in the direction that
  makes ``M̂`` indefinite. Fix: (c) a prior that is PD at every ``q`` and right in shape (the
  Galerkin mass matrix, which also follows the curling arm), and (a) the kinetic GP's variance
  tied to the prior: ``diag Σ_T ≤ (λ_min(M0(0)) / 2)²`` (``LagrangianGP.fit(bounds=...)``), i.e.
  the GP may move ``M̂`` by about half the prior's smallest inertia eigenvalue. The bound
  ``(0.5 M0_ii)²`` of the ±50 % prior error was tried and is not enough here (``M̂`` not PD at 11 %
  of the step, resimulation diverging at 0.7 s), because ``M0`` is so badly conditioned that an
  entrywise 50 % change already makes it indefinite. With the bound the torque model still
  learns (held-out torque error below the Galerkin prior's) through its potential and dissipation.
* **Resimulation**: ``LagrangianGPDynamics`` of the learned model in a Drake ``Simulator`` under the
  same step, against the reduced ground truth: ``resim_rms`` (rad, RMS over time and segments).
* **Control**: ``AugmentedPDController`` on the learned model, on the full 100-link chain (state fed
  back through ``P``, torque applied through ``P^T``), tracking ``q_d,i(t) = A_i (1 - cos(w t))``;
  compared with the same law on the Galerkin prior and with the same PD gains without a model
  (``tau = -K_p e - K_d edot``). Gains ``K_p = 2 N m/rad``, ``K_d = 0.1 N m s/rad``: the feedback is
  explicit on the discrete chain and ``K_d = 0.4`` already destabilises its link-level modes.

Measured (``python -m diagrams.soft_robot --out out/soft_robot``, seed 0, this 2-core machine):
``M̂ ≻ 0`` at 100 % of the step (min eigenvalue 1.03e-4, the prior's 1.03e-4); held-out torque
RMS 0.032 N m (Galerkin prior 0.150, linear PCC 1.29); ``resim_rms`` 0.189 rad over the 3 s step
whose segments bend to ~2.5 rad (Galerkin prior 0.237, linear PCC 1.100). Tracking on the
100-link chain (RMS for t ≥ 2 s): L-GP 0.184 rad, Galerkin prior 0.077, PD only 0.356 — the
learned model beats model-free PD but *not* its own prior here: the reference returns the first
two segments to ``q_r = 0`` at speed, a region the step data never visits, where the learned
potential/dissipation corrections are extrapolations.

    python -m diagrams.soft_robot --out out/soft_robot
"""

from __future__ import annotations

import sys
import time

import numpy as np

from diagrams._common import Timer, make_parser, new_figure, progress, start_meshcat, write_report

NUM_LINKS, NUM_SEGMENTS = 100, 4
STEP = 1.0  # N m
NOISE = 0.01 * STEP  # N m
TIME_STEP = 1e-3  # s, the discrete chain plant


def _pcc():
    from drake_pigp.plants.soft_chain import PiecewiseConstantCurvature

    return PiecewiseConstantCurvature(NUM_LINKS, NUM_SEGMENTS)


def _block_diag2(A):
    Z = np.zeros_like(A)
    return np.block([[A, Z], [Z, A]])


def simulate_chain(duration, *, tau_r=None, controller=None, reference=None, dt=0.01,
                   meshcat=None, label="chain"):
    """Simulate the 100-link chain from rest at ``q = 0``; return reduced logs.

    Exactly one of ``tau_r`` (a constant reduced torque (4,)) or ``controller`` (a system with
    inputs ``"state"``, ``"desired_state"``, ``"desired_acceleration"`` and output ``"tau"``, all in
    reduced coordinates; ``reference`` then is a callable ``t -> (q_d, qd_d, qdd_d)`` on arrays)
    is given. Returns a dict: ``t`` (K,), ``x`` full state (K, 200), ``x_r`` reduced state (K, 8),
    ``tau_r`` (K, 4).
    """
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import (ConstantVectorSource, Demultiplexer, MatrixGain,
                                            TrajectorySource, VectorLogSink)
    from pydrake.trajectories import PiecewisePolynomial

    from drake_pigp.plants.soft_chain import make_soft_chain_plant

    pcc = _pcc()
    builder = DiagramBuilder()
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        plant = make_soft_chain_plant(NUM_LINKS, builder=builder, time_step=TIME_STEP)
        MeshcatVisualizer.AddToBuilder(builder, builder.GetSubsystemByName("scene_graph"), meshcat)
    else:
        plant = builder.AddSystem(make_soft_chain_plant(NUM_LINKS, time_step=TIME_STEP))
    reduce_state = builder.AddSystem(MatrixGain(_block_diag2(pcc.P)))
    builder.Connect(plant.get_state_output_port(), reduce_state.get_input_port())
    to_joints = builder.AddSystem(MatrixGain(pcc.P.T))  # tau = P^T tau_r
    builder.Connect(to_joints.get_output_port(), plant.get_actuation_input_port())
    if (tau_r is None) == (controller is None):
        raise ValueError("simulate_chain: give exactly one of tau_r and controller")
    if tau_r is not None:
        source = builder.AddSystem(ConstantVectorSource(np.asarray(tau_r, dtype=float)))
        torque_port = source.get_output_port()
    else:
        knots = np.arange(0.0, duration + 0.05, 0.005)
        q_d, qd_d, qdd_d = reference(knots)
        ref = builder.AddSystem(TrajectorySource(
            PiecewisePolynomial.FirstOrderHold(knots, np.hstack([q_d, qd_d, qdd_d]).T)))
        demux = builder.AddSystem(Demultiplexer([2 * NUM_SEGMENTS, NUM_SEGMENTS]))
        builder.Connect(ref.get_output_port(), demux.get_input_port())
        builder.AddSystem(controller)
        builder.Connect(reduce_state.get_output_port(), controller.GetInputPort("state"))
        builder.Connect(demux.get_output_port(0), controller.GetInputPort("desired_state"))
        builder.Connect(demux.get_output_port(1), controller.GetInputPort("desired_acceleration"))
        torque_port = controller.GetOutputPort("tau")
    builder.Connect(torque_port, to_joints.get_input_port())
    sinks = {}
    for key, port in (("x", plant.get_state_output_port()), ("tau_r", torque_port),
                      ("vdot", plant.get_generalized_acceleration_output_port())):
        sinks[key] = builder.AddSystem(VectorLogSink(port.size(), publish_period=dt))
        builder.Connect(port, sinks[key].get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    if meshcat is not None:
        simulator.set_target_realtime_rate(1.0)
    simulator.Initialize()
    t_now, chunk = 0.0, max(duration / 4, dt)
    while t_now < duration - 1e-12:
        t_now = min(duration, t_now + chunk)
        simulator.AdvanceTo(t_now)
        progress(f"  {label}: simulated {t_now:4.1f} / {duration:g} s")
    logs = {k: s.FindLog(simulator.get_context()) for k, s in sinks.items()}
    K = min(log.num_samples() for log in logs.values())
    x = logs["x"].data().T[:K]
    finite = np.all(np.isfinite(x), axis=1) & (np.abs(x).max(axis=1) < 1e3)
    if not np.all(finite):  # a diverging closed loop: keep the samples before it
        K = int(np.argmin(finite))
        x = x[:K]
        progress(f"  {label}: diverged at t = {logs['x'].sample_times()[K]:.3f} s")
    return {"t": logs["x"].sample_times()[:K], "x": x, "x_r": pcc.reduce_state(x),
            "vdot_r": pcc.reduce(logs["vdot"].data().T[:K]), "tau_r": logs["tau_r"].data().T[:K]}


def step_training_data(duration, num_samples=24, *, seed=0, noise=NOISE):
    """The step response and its ``num_samples`` equidistant training samples (noisy torque)."""
    step = simulate_chain(duration, tau_r=np.full(NUM_SEGMENTS, STEP), dt=TIME_STEP, label="step response")
    # t_k = k T / D, k = 1..D: the instant t = 0 itself (the step's impulsive start) is left out.
    idx = np.round(np.arange(1, num_samples + 1) * (len(step["t"]) - 1) / num_samples).astype(int)
    x_r = step["x_r"][idx]
    tau_r = step["tau_r"][idx]
    a_r = step["vdot_r"][idx]
    rng = np.random.default_rng(seed)
    train = {"t": step["t"][idx], "q": x_r[:, :NUM_SEGMENTS], "v": x_r[:, NUM_SEGMENTS:], "vdot": a_r,
             "tau": tau_r + noise * rng.standard_normal(tau_r.shape), "tau_true": tau_r}
    return step, train


def resimulate(model, duration, tau_r, dt=0.01):
    """Simulate the learned model's ``LagrangianGPDynamics`` from rest under ``tau_r``."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder, EventStatus
    from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

    from drake_pigp.systems import LagrangianGPDynamics

    builder = DiagramBuilder()
    dyn = builder.AddSystem(LagrangianGPDynamics(model))
    src = builder.AddSystem(ConstantVectorSource(np.asarray(tau_r, dtype=float)))
    builder.Connect(src.get_output_port(), dyn.GetInputPort("tau"))
    sink = builder.AddSystem(VectorLogSink(2 * NUM_SEGMENTS, publish_period=dt))
    builder.Connect(dyn.GetOutputPort("state"), sink.get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    integrator = simulator.get_mutable_integrator()
    integrator.set_target_accuracy(1e-6)
    integrator.set_requested_minimum_step_size(1e-7)  # a diverging model fails fast, not in minutes
    integrator.set_throw_on_minimum_step_size_violation(True)
    dyn_context = dyn.GetMyContextFromRoot(simulator.get_context())

    def monitor(root_context):
        x = dyn_context.get_continuous_state_vector().CopyToVector()
        if not np.all(np.isfinite(x)) or np.abs(x).max() > 100.0:
            return EventStatus.ReachedTermination(dyn, "state left |x| <= 100 (diverged)")
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    try:
        status = simulator.AdvanceTo(duration)
        if status.reason() == status.ReturnReason.kReachedTerminationCondition:
            progress(f"  resimulation stopped at t = {simulator.get_context().get_time():.3f} s: diverged")
    except RuntimeError as err:  # a learned model can go unstable (e.g. M^ not positive definite)
        progress(f"  resimulation stopped at t = {simulator.get_context().get_time():.3f} s: {str(err)[:80]}")
    log = sink.FindLog(simulator.get_context())
    keep = np.all(np.isfinite(log.data()), axis=0) & (np.abs(log.data()).max(axis=0) < 1e3)
    return log.sample_times()[keep], log.data().T[keep]


class LinearPCCModel:
    """The prior: the PCC model linearised at the straight arm (model protocol, NumPy).

    ``M0 = J^T M(0) J`` (constant), ``C0 = 0``, ``g0(q) = K_r q`` and ``tau_f0 = D_r qd`` with the PCC
    stiffness ``K_r = (k/25) I`` and damping ``D_r = (d/25) I`` (:mod:`drake_pigp.plants.soft_chain`).
    Exact for small bends; at the 2.5 rad bends of the step the true inertia differs strongly
    (the arm curls), which is what the L-GP learns on top of it.
    """

    def __init__(self):
        from drake_pigp.plants.soft_chain import make_soft_chain_plant

        pcc = _pcc()
        plant = make_soft_chain_plant(NUM_LINKS)
        self.M0 = pcc.reduced_mass_matrix(plant, plant.CreateDefaultContext(), np.zeros(NUM_SEGMENTS))
        self.K = pcc.reduced_stiffness(10.0)
        self.D = pcc.reduced_damping(1.0)
        self.num_dof = NUM_SEGMENTS
        self._zero = np.zeros(NUM_SEGMENTS)

    def mass_matrix(self, q):
        return self.M0.copy()

    def bias_term(self, q, v):
        return self._zero.copy()

    def coriolis_matrix(self, q, v):
        return np.zeros((self.num_dof, self.num_dof))

    def gravity(self, q):
        return self.K @ np.asarray(q, dtype=float)

    def potential_energy(self, q):
        q = np.asarray(q, dtype=float)
        return 0.5 * q @ self.K @ q

    def dissipation(self, q, v):
        return self.D @ np.asarray(v, dtype=float)

    def inverse_dynamics(self, q, v, vdot):
        tau = self.M0 @ vdot + self.gravity(q) + self.dissipation(q, v)
        return tau, np.zeros((self.num_dof, self.num_dof))

    def forward_dynamics(self, q, v, tau):
        return np.linalg.solve(self.M0, np.asarray(tau) - self.gravity(q) - self.dissipation(q, v))


def fit_soft_lgp(train, prior, *, seed=0):
    """The L-GP of the soft arm: prior the PCC Galerkin model, viscous dissipation, known noise.

    The torque noise is fixed at its known ``0.01 N m`` and the acceleration noise at 0 (the
    accelerations are the simulator's). The kinetic GP is bounded to ``diag Σ_T ≤ (λ_min(M0(0))/2)²``
    (``LagrangianGP.fit(bounds=...)``): its posterior correction of ``M̂`` then stays a fraction of
    the prior's smallest inertia eigenvalue, so ``M̂ = M0(q) + M̃(q)`` inherits the prior's
    positive definiteness (module docstring: why the unbounded fit does not).
    """
    from drake_pigp.models import LagrangianGP

    M00 = prior.mass_matrix(np.zeros(NUM_SEGMENTS))
    hi = (0.5 * np.linalg.eigvalsh(M00).min()) ** 2
    initial = {"len_T": np.full(NUM_SEGMENTS, 2.0), "len_G": np.full(NUM_SEGMENTS, 2.0), "var_G": 1.0,
               "Sigma_T": 0.25 * hi * (0.5 * np.eye(NUM_SEGMENTS) + 0.5)}
    return LagrangianGP.fit(train["q"], train["v"], train["vdot"], train["tau"], prior=prior,
                            dissipation="viscous", seed=seed, torque_noise=NOISE, accel_noise=0.0,
                            restarts=1, maxiter=100, initial=initial, bounds={"Sigma_T": (None, hi)})


def tracking_reference(amplitude, omega):
    """``q_d = A (1 - cos(w t))`` per segment (starts at rest at 0) and its derivatives."""
    A = np.asarray(amplitude, dtype=float)

    def ref(t):
        t = np.asarray(t, dtype=float)[:, None]
        return A * (1 - np.cos(omega * t)), A * omega * np.sin(omega * t), A * omega**2 * np.cos(omega * t)

    return ref


class _NoModel:
    """A model with ``M = C = g = 0``: the augmented PD law then reduces to plain PD."""

    def __init__(self, n):
        self.num_dof = n
        self._z = np.zeros(n)

    def mass_matrix(self, q):
        return np.zeros((self.num_dof, self.num_dof))

    def bias_term(self, q, v):
        return self._z

    def gravity(self, q):
        return self._z

    def coriolis_matrix(self, q, v):
        return np.zeros((self.num_dof, self.num_dof))


def run(duration=8.0, seed=0, *, step_duration=3.0, num_samples=24, kp=2.0, kd=0.1,
        amplitude=(1.6, 1.2, 1.0, 0.8), omega=1.5, meshcat=None):
    """The study; returns ``(figures, series)``."""
    from drake_pigp.models import LagrangianGP
    from drake_pigp.systems import AugmentedPDController

    figures = {"duration_s": duration, "seed": seed, "step_duration_s": step_duration,
               "num_samples": num_samples, "step_torque_Nm": STEP, "torque_noise_Nm": NOISE,
               "kp": kp, "kd": kd}
    progress("simulating the 1 N m step response of the 100-link chain ...")
    with Timer() as t_step:
        step, train = step_training_data(step_duration, num_samples, seed=seed)
    figures["step_sim_time_s"] = t_step.seconds
    progress(f"fitting the L-GP on {num_samples} samples ...")
    from drake_pigp.plants.soft_chain import PCCGalerkinModel

    prior = PCCGalerkinModel(NUM_LINKS, NUM_SEGMENTS)
    linear = LinearPCCModel()
    with Timer() as t_fit:
        model = fit_soft_lgp(train, prior, seed=seed)
    figures["fit_time_s"] = t_fit.seconds
    tau_fit = model.inverse_dynamics(train["q"], train["v"], train["vdot"])[0]
    figures["train_torque_rms"] = float(np.sqrt(np.mean((tau_fit - train["tau_true"]) ** 2)))
    # held out: every logged instant of the step response after the first sample (exact torque)
    held = np.arange(int(0.1 * len(step["t"])), len(step["t"]), 10)
    args = (step["x_r"][held, :NUM_SEGMENTS], step["x_r"][held, NUM_SEGMENTS:], step["vdot_r"][held])
    tau_true = step["tau_r"][held]
    figures["heldout_torque_rms_lgp"] = float(np.sqrt(np.mean((model.inverse_dynamics(*args)[0] - tau_true) ** 2)))
    for name, m in (("prior", prior), ("linear", linear)):
        tau_m = np.stack([m.inverse_dynamics(*row)[0] for row in zip(*args)])
        figures[f"heldout_torque_rms_{name}"] = float(np.sqrt(np.mean((tau_m - tau_true) ** 2)))
    # M^ along the whole logged step response (every 10 ms, t = 0 included)
    eig = np.array([np.linalg.eigvalsh(model.mass_matrix(q)).min() for q in step["x_r"][::10, :NUM_SEGMENTS]])
    figures["mass_matrix_pd_fraction"] = float(np.mean(eig > 0))
    figures["mass_matrix_min_eig"] = float(eig.min())
    figures["prior_mass_matrix_min_eig"] = float(min(np.linalg.eigvalsh(prior.mass_matrix(q)).min()
                                                     for q in step["x_r"][::10, :NUM_SEGMENTS]))

    progress("resimulating the step with the learned model and with the prior ...")
    resims = {}
    for name, m in (("", model), ("_prior", prior), ("_linear", linear)):
        t_re, x_re = resimulate(m, step_duration, np.full(NUM_SEGMENTS, STEP))
        resims[name] = (t_re, x_re)
        truth_on_re = np.stack([np.interp(t_re, step["t"], step["x_r"][:, i]) for i in range(NUM_SEGMENTS)], 1)
        err = x_re[:, :NUM_SEGMENTS] - truth_on_re
        figures[f"resim_time_reached_s{name}"] = float(t_re[-1])
        figures[f"resim_rms{name}"] = float(np.sqrt(np.mean(err**2))) if t_re[-1] >= step_duration - 1e-6 else float("nan")
        figures[f"resim_max{name}"] = float(np.abs(err).max())
        if name == "":
            for i in range(NUM_SEGMENTS):
                figures[f"resim_rms_segment{i + 1}"] = float(np.sqrt(np.mean(err[:, i] ** 2)))
    t_re, x_re = resims[""]

    reference = tracking_reference(amplitude, omega)
    runs = {}
    for name, ctrl_model in (("lgp", model), ("prior", prior), ("pd", _NoModel(NUM_SEGMENTS))):
        progress(f"tracking control on the 100-link chain ({name}) ...")
        controller = AugmentedPDController(ctrl_model, kp, kd)
        with Timer() as t_ctl:
            log = simulate_chain(duration, controller=controller, reference=reference,
                                 meshcat=meshcat if name == "lgp" else None, label=f"control {name}")
        q_d = reference(log["t"])[0]
        e = log["x_r"][:, :NUM_SEGMENTS] - q_d
        keep = log["t"] >= min(2.0, 0.25 * duration)
        diverged = log["t"].size == 0 or log["t"][-1] < duration - 0.05
        figures[f"control_diverged_{name}"] = bool(diverged)
        figures[f"control_rms_{name}"] = float("nan") if diverged else float(np.sqrt(np.mean(e[keep] ** 2)))
        figures[f"control_max_{name}"] = float("nan") if diverged else float(np.abs(e[keep]).max())
        figures[f"control_torque_rms_{name}"] = float(np.sqrt(np.mean(log["tau_r"] ** 2)))
        figures[f"control_sim_time_s_{name}"] = t_ctl.seconds
        runs[name] = (log, q_d)
    return figures, {"step": step, "train": train, "resim": (t_re, x_re), "resim_prior": resims["_prior"],
                     "resim_linear": resims["_linear"],
                     "control": runs}


def plot_resimulation(series):
    step, train, (t_re, x_re) = series["step"], series["train"], series["resim"]
    fig, axes = new_figure(NUM_SEGMENTS, 1, figsize=(8, 1.9 * NUM_SEGMENTS), sharex=True)
    for i in range(NUM_SEGMENTS):
        ax = axes[i, 0]
        ax.plot(step["t"], step["x_r"][:, i], "k", lw=2, label="100-link chain (reduced)")
        ax.plot(t_re, x_re[:, i], "C1--", lw=1.5, label="L-GP resimulation")
        t_p, x_p = series["resim_prior"]
        ax.plot(t_p, x_p[:, i], "C2:", lw=1.2, label="prior (PCC Galerkin) resimulation")
        t_l, x_l = series["resim_linear"]
        ax.plot(t_l, x_l[:, i], "C3-.", lw=0.9, label="linear PCC resimulation")
        ax.plot(train["t"], train["q"][:, i], "C0o", ms=4, label="training samples (D = 24)")
        ax.set_ylabel(f"q_r{i + 1} (rad)")
    axes[0, 0].set_title("1 N m step response: reduced coordinates, ground truth vs L-GP resimulation")
    axes[0, 0].legend(fontsize=7, loc="lower right")
    axes[-1, 0].set_xlabel("t (s)")
    return fig


def plot_control(series):
    runs = series["control"]
    fig, axes = new_figure(NUM_SEGMENTS, 1, figsize=(8, 1.9 * NUM_SEGMENTS), sharex=True)
    for i in range(NUM_SEGMENTS):
        ax = axes[i, 0]
        log, q_d = runs["lgp"]
        ax.plot(log["t"], q_d[:, i], "k", lw=2, label="reference")
        ax.plot(log["t"], log["x_r"][:, i], "C1", lw=1.3, label="L-GP augmented PD")
        log_p, _ = runs["prior"]
        ax.plot(log_p["t"], log_p["x_r"][:, i], "C0-.", lw=1.0, label="prior-model augmented PD")
        log_pd, _ = runs["pd"]
        ax.plot(log_pd["t"], log_pd["x_r"][:, i], "C2--", lw=1.0, label="PD only")
        ax.set_ylabel(f"q_r{i + 1} (rad)")
    axes[0, 0].set_title("tracking on the 100-link chain through the PCC map")
    axes[0, 0].legend(fontsize=7, loc="lower right")
    axes[-1, 0].set_xlabel("t (s)")
    return fig


def main(argv=None):
    parser = make_parser("soft_robot", default_duration=8.0, description=__doc__)
    parser.add_argument("--step-duration", type=float, default=3.0,
                        help="length of the step response the 24 samples span, s (default 3)")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    meshcat = start_meshcat() if args.meshcat else None
    t0 = time.perf_counter()
    figures, series = run(args.duration, args.seed, step_duration=args.step_duration, meshcat=meshcat)
    figures["wall_time_s"] = time.perf_counter() - t0
    write_report(args.out, "soft_robot", figures,
                 plots={"soft_robot_resimulation": plot_resimulation(series),
                        "soft_robot_control": plot_control(series)},
                 title="soft robot: L-GP on the 4-segment PCC reduction of the 100-link chain")
    return figures


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
