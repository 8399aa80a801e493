# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A Lagrangian GP next to your own `MultibodyPlant`
#
# This tutorial walks a Drake user through the whole path of `drake_pigp`:
#
# 1. **your robot**: a URDF of your own, loaded with Drake's `Parser` into a `MultibodyPlant`,
#    and a second URDF with *wrong* inertial parameters -- the parametric model you would have
#    from a CAD file or a data sheet;
# 2. **logging data**: simulate the true plant under an exciting input, log it with Drake's
#    `VectorLogSink`, add measurement noise and put it into a `drake_pigp.data.Dataset`;
# 3. **learning**: fit a Lagrangian GP (L-GP) with the wrong model as its prior and compare the
#    two on held-out data;
# 4. **deploying**: drop each model into an augmented PD tracking controller next to the true
#    plant, simulate with Drake's `Simulator`, and compare the tracking errors.
#
# It is a plain Python script in "percent" format: Jupyter (with jupytext) and VS Code open it as
# a notebook, one cell per `# %%`. From a shell in the repository root, with the package
# installed as the README's set-up does:
#
# ```bash
# python examples/tutorial_lgp_in_drake.py --out out/tutorial          # about 20 s
# python examples/tutorial_lgp_in_drake.py --quick --out out/tutorial  # what the tests run
# ```
#
# The test suite runs it (`tests/test_tutorial.py`), so what you read here runs.
#
# Conventions, the same as Drake's and the project's: state `x = [q; v]`, velocities `v`,
# accelerations `vdot`, and the rigid-body model
#
# $$\tau = M(q)\,\dot v + C(q, v)\,v + g(q) + \tau_f(v), \qquad \tau_f = D\,v \ \text{(joint damping)},$$
#
# where `g = -CalcGravityGeneralizedForces` (Drake writes gravity on the other side).

# %%
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import PidController
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import Demultiplexer, LogVectorOutput, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from drake_pigp.data import Dataset
from drake_pigp.models import LagrangianGP
from drake_pigp.plants import MultibodyModel
from drake_pigp.systems import AugmentedPDController

# %% [markdown]
# ## 1. Your robot, as a URDF
#
# A planar two-link arm that hangs down at `q = 0` and swings in the x-z plane: two revolute
# joints about `y`, an upper arm of 0.6 m, joint damping `D = diag(d1, d2)` in the joints'
# `<dynamics damping=...>`, and one `SimpleTransmission` per joint so that Drake creates an
# actuator (and the plant an actuation input port). Each link's inertia is that of a slender rod
# about its centre of mass, `I = m L^2 / 12`.
#
# Write your own robot here. The URDF is a template only so that we can write the *wrong*
# model below with the same text; a real user would have two files (or one file and a
# hand-edited copy).

# %%
ARM_URDF = """<?xml version="1.0"?>
<robot name="planar_arm">
  <link name="base"/>
  <joint name="base_weld" type="fixed">
    <parent link="world"/>
    <child link="base"/>
  </joint>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 -{com1}"/>
      <mass value="{mass1}"/>
      <inertia ixx="{rod1}" iyy="{rod1}" izz="1e-4" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="shoulder" type="continuous">
    <parent link="base"/>
    <child link="upper_arm"/>
    <axis xyz="0 1 0"/>
    <dynamics damping="{damping1}"/>
  </joint>

  <link name="forearm">
    <inertial>
      <origin xyz="0 0 -{com2}"/>
      <mass value="{mass2}"/>
      <inertia ixx="{rod2}" iyy="{rod2}" izz="1e-4" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="elbow" type="continuous">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 -0.6"/>
    <axis xyz="0 1 0"/>
    <dynamics damping="{damping2}"/>
  </joint>

  <transmission type="SimpleTransmission" name="shoulder_transmission">
    <joint name="shoulder"/>
    <actuator name="shoulder_motor"/>
  </transmission>
  <transmission type="SimpleTransmission" name="elbow_transmission">
    <joint name="elbow"/>
    <actuator name="elbow_motor"/>
  </transmission>
</robot>
"""

# The robot as it is ...
TRUE_PARAMETERS = dict(mass1=2.0, mass2=1.0, com1=0.30, com2=0.25, damping1=0.4, damping2=0.2)
# ... and as the data sheet says it is: masses +40 % / -40 %, centres of mass +30 % / -30 %,
# dampings -50 % / +50 % (the rod inertias follow the wrong masses).
WRONG_PARAMETERS = dict(mass1=2.8, mass2=0.6, com1=0.39, com2=0.175, damping1=0.2, damping2=0.3)


def arm_urdf(mass1, mass2, com1, com2, damping1, damping2):
    """The arm's URDF text; the rod inertias follow from the masses (lengths 0.6 m and 0.5 m)."""
    return ARM_URDF.format(mass1=mass1, mass2=mass2, com1=com1, com2=com2,
                           rod1=mass1 * 0.6**2 / 12, rod2=mass2 * 0.5**2 / 12,
                           damping1=damping1, damping2=damping2)


def load_arm(parameters, builder=None):
    """A finalized continuous ``MultibodyPlant`` of the arm (added to ``builder`` if given)."""
    plant = MultibodyPlant(time_step=0.0)  # continuous: Drake's error-controlled integrators
    if builder is not None:
        builder.AddSystem(plant)
    Parser(plant).AddModelsFromString(arm_urdf(**parameters), "urdf")
    plant.Finalize()
    return plant


# %% [markdown]
# `MultibodyModel(plant)` wraps any finalized plant in the model protocol of the project:
# `mass_matrix(q)`, `bias_term(q, v)` (= `C(q, v) v`), `gravity(q)`, `dissipation(q, v)` and
# `inverse_dynamics(q, v, vdot) -> (tau, cov)`, all evaluated by Drake (`CalcMassMatrix`,
# `CalcBiasTerm`, ...). The wrong plant wrapped this way is our **parametric model**; the true
# one gives us ground truth to compare against (a real robot would not have it).

# %%
def make_models():
    true_model = MultibodyModel(load_arm(TRUE_PARAMETERS))
    parametric_model = MultibodyModel(load_arm(WRONG_PARAMETERS))
    return true_model, parametric_model


# %% [markdown]
# ## 2. Logging data from a simulation
#
# We excite the true plant with Drake's `PidController` (here a PD: `ki = 0`) tracking a sum of
# sines on each joint,
#
# $$q_{d,j}(t) = \sum_k a_{jk} \sin(\omega_k t + \varphi_{jk}),$$
#
# given to the controller as a `PiecewisePolynomial` in a `TrajectorySource` (a cubic spline of
# the sines with continuous second derivatives; `output_derivative_order=1` makes the source
# output `[q_d; v_d]`). The PD has no model, so gravity pulls the arm off the reference: that
# does not matter, we only want rich data.
#
# Three `VectorLogSink`s (`LogVectorOutput`) record, every `dt` seconds, the plant's `state`
# `[q; v]`, its `generalized_acceleration` output `vdot`, and the torque the controller applied.
# In simulation the acceleration is exact. **On a real robot** you measure only `q` (and maybe
# `v`): estimate `v` and `vdot` by a smoothing differentiator (e.g. a Savitzky-Golay filter,
# `scipy.signal.savgol_filter(q, window, 3, deriv=2, delta=dt, axis=0)`) or by the derivative of
# a spline fitted to `q`; its error is the acceleration noise that `LagrangianGP.fit` learns
# below (its `accel_noise`, learned unless you give it).
#
# Sensors are noisy, so we add Gaussian noise to the logged torque (`SIGMA_TAU`) and
# acceleration (`SIGMA_VDOT`) before the data goes into a `Dataset`.

# %%
SIGMA_TAU = 0.1    # N m, torque measurement noise (standard deviation)
SIGMA_VDOT = 0.05  # rad/s^2, acceleration estimation noise
EXCITATION_FREQUENCIES = np.array([0.5, 1.1, 1.7])  # rad/s, omega_k


def sum_of_sines(amplitudes, phases, duration, step=0.02):
    """``q_d`` of the formula above as a Drake ``PiecewisePolynomial`` (cubic, C2) on [0, duration].

    ``amplitudes`` and ``phases`` are (N, K) arrays for the K frequencies ``EXCITATION_FREQUENCIES``.
    """
    t = np.arange(0.0, duration + step, step)
    angles = EXCITATION_FREQUENCIES[None, :, None] * t + phases[:, :, None]  # (N, K, m)
    q = np.sum(amplitudes[:, :, None] * np.sin(angles), axis=1)  # (N, m)
    v_ends = np.sum(amplitudes[:, :, None] * EXCITATION_FREQUENCIES[None, :, None]
                    * np.cos(angles[:, :, [0, -1]]), axis=1)  # (N, 2): exact end slopes
    return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
        t, q, v_ends[:, :1], v_ends[:, 1:])


def excitation(seed, duration):
    """A random sum of sines: three amplitudes of 0.2-0.5 rad per joint (x 1.2 at the elbow)."""
    rng = np.random.default_rng(seed)
    amplitudes = rng.uniform(0.2, 0.5, (2, 3)) * np.array([[1.0], [1.2]])
    phases = rng.uniform(0.0, 2 * np.pi, (2, 3))
    return sum_of_sines(amplitudes, phases, duration)


def log_excitation_run(reference, duration, dt, kp=(40.0, 15.0), kd=(8.0, 3.0)):
    """Simulate the *true* arm under a PD tracking ``reference``; return the logged arrays.

    Returns ``t`` (m,), ``q``, ``v``, ``vdot``, ``tau`` (m, 2): exact (noise-free) samples.
    """
    builder = DiagramBuilder()
    plant = load_arm(TRUE_PARAMETERS, builder)
    pd = builder.AddSystem(PidController(kp=np.asarray(kp), ki=np.zeros(2), kd=np.asarray(kd)))
    desired = builder.AddSystem(TrajectorySource(reference, output_derivative_order=1))
    builder.Connect(plant.get_state_output_port(), pd.get_input_port_estimated_state())
    builder.Connect(desired.get_output_port(), pd.get_input_port_desired_state())
    builder.Connect(pd.get_output_port_control(), plant.get_actuation_input_port())
    state_log = LogVectorOutput(plant.get_state_output_port(), builder, dt)
    vdot_log = LogVectorOutput(plant.get_generalized_acceleration_output_port(), builder, dt)
    tau_log = LogVectorOutput(pd.get_output_port_control(), builder, dt)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context),
                                    np.concatenate([reference.value(0.0).ravel(),
                                                    reference.EvalDerivative(0.0, 1).ravel()]))
    simulator.get_mutable_integrator().set_target_accuracy(1e-6)
    simulator.AdvanceTo(duration)

    # Dataset.from_logs splits the state log into q and v (a VectorLog stores one column per sample)
    data = Dataset.from_logs(*(log.FindLog(context) for log in (state_log, vdot_log, tau_log)))
    return {"t": state_log.FindLog(context).sample_times().copy(),
            "q": data.q, "v": data.v, "vdot": data.vdot, "tau": data.tau}


def to_dataset(log, rng, every=1):
    """Every ``every``-th logged sample as a ``Dataset``, with measurement noise on ``tau`` and ``vdot``."""
    idx = slice(None, None, every)
    q, v, vdot, tau = (log[k][idx] for k in ("q", "v", "vdot", "tau"))
    return Dataset(q, v,
                   vdot + SIGMA_VDOT * rng.standard_normal(vdot.shape),
                   tau + SIGMA_TAU * rng.standard_normal(tau.shape))


# %% [markdown]
# ## 3. Fitting an L-GP with the wrong model as its prior
#
# The L-GP places GPs on the *energies*, not on the torque: the kinetic energy
# `T(q, v) = 1/2 v^T M(q) v` with a matrix GP `M(q)` whose mean is the prior's `M0(q)`, the
# potential `V(q)` with mean the prior's potential, and here a viscous dissipation
# `tau_f = D v` (`dissipation="viscous"`). The torque is the Lagrange operator applied to them,
#
# $$\tau = \frac{d}{dt}\frac{\partial L}{\partial v} - \frac{\partial L}{\partial q} + \tau_f,
# \qquad L = T - V,$$
#
# a linear operator, so the torque is again a GP and the data `(q, v, vdot, tau)` condition it in
# closed form. Whatever the data say, the model stays a Lagrangian system: `M(q)` symmetric, `C`
# from the Christoffel symbols, `g = dV/dq`. With the wrong model as the prior mean, the GP only
# learns the *correction*, which takes few samples.
#
# `LagrangianGP.fit` picks the hyperparameters (length scales, variances, noise levels) by
# maximising the marginal likelihood over `restarts` L-BFGS-B runs, then conditions on all the
# samples. `accel_noise` is learned (through `M0`), as is `torque_noise`.
#
# We test on a **held-out** run: another random excitation, never seen in training, and compare
# with the exact torque the simulation applied (the RMS below is per joint, in N m):
#
# $$\text{RMS} = \sqrt{\tfrac{1}{m N} \sum_{i, j} (\hat\tau_{ij} - \tau_{ij})^2}.$$
#
# `inverse_dynamics(q, v, vdot)` returns the torque *and* its posterior covariance (zeros for a
# parametric model): the L-GP says where it is unsure. `torque_within_2std` is the share of
# held-out torque entries whose error is within two posterior standard deviations (about 95 %
# for a calibrated Gaussian; it needs enough data to get there).

# %%
def fit_lgp(train, prior, *, restarts, maxiter, seed=0):
    return LagrangianGP.fit(train, prior=prior, dissipation="viscous", seed=seed,
                            restarts=restarts, maxiter=maxiter)


def torque_rms(model, log):
    """Per-joint torque RMS [N m] of ``model.inverse_dynamics`` on exact logged samples."""
    tau_hat, _ = model.inverse_dynamics(log["q"], log["v"], log["vdot"])
    return float(np.sqrt(np.mean((tau_hat - log["tau"]) ** 2)))


def torque_within_2std(model, log):
    """Share of held-out torque entries with ``|tau_hat - tau| <= 2 sqrt(cov_jj)``."""
    tau_hat, cov = model.inverse_dynamics(log["q"], log["v"], log["vdot"])
    std = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    return float(np.mean(np.abs(tau_hat - log["tau"]) <= 2 * std))


# %% [markdown]
# ## 4. Dropping the model into a diagram next to the `MultibodyPlant`
#
# `AugmentedPDController(model, kp, kd)` is a Drake `LeafSystem` computing the seed's augmented
# PD law
#
# $$\tau = \hat M(q)\,\dot v_d + \hat C(q, v)\,v_d + \hat g(q) + \hat\tau_f(v_d) - K_p e - K_d \dot e,
# \qquad e = q - q_d,\ \dot e = v - v_d,$$
#
# for any model of the protocol -- `MultibodyModel` and `LagrangianGP` alike -- so the two
# controllers differ only in the model they are given. Its input ports are `"state"`
# `[q; v]`, `"desired_state"` `[q_d; v_d]` and `"desired_acceleration"` `vdot_d`; its output is
# `"tau"`. The controller calls `model.compile()` for you where the model has it (for the L-GP, a
# NumPy evaluator with precomputed weights, cheap enough for every integrator step). With an
# exact model the error obeys `M e'' + (C + K_d) e' + K_p e = 0` and vanishes;
# a wrong model leaves a residual that only the gains fight.
#
# The reference is again a Drake `TrajectorySource`: with `output_derivative_order=2` it outputs
# `[q_d; v_d; vdot_d]`, and a `Demultiplexer` splits it into the controller's two inputs. A
# `VectorLogSink` records the true plant's state.

# %%
KP = KD = 10.0


def task_reference(duration):
    """The task to track: a sum of sines of its own (not one of the training excitations)."""
    amplitudes = np.array([[0.6, 0.3, 0.0], [0.5, 0.0, 0.4]])
    phases = np.array([[0.0, 1.0, 0.0], [0.5, 0.0, 2.0]])
    return sum_of_sines(amplitudes, phases, duration)


def track(model, reference, duration, dt=0.01):
    """Simulate the augmented PD loop with ``model`` on the true arm; the error log and wall time.

    Returns ``t`` (m,), ``error`` (m, 4) = ``[e, edot]`` and ``wall`` (s of ``AdvanceTo``).
    """
    builder = DiagramBuilder()
    plant = load_arm(TRUE_PARAMETERS, builder)
    controller = builder.AddSystem(AugmentedPDController(model, kp=KP, kd=KD))
    desired = builder.AddSystem(TrajectorySource(reference, output_derivative_order=2))
    split = builder.AddSystem(Demultiplexer([4, 2]))  # [q_d; v_d] | vdot_d
    builder.Connect(desired.get_output_port(), split.get_input_port())
    builder.Connect(split.get_output_port(0), controller.GetInputPort("desired_state"))
    builder.Connect(split.get_output_port(1), controller.GetInputPort("desired_acceleration"))
    builder.Connect(plant.get_state_output_port(), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("tau"), plant.get_actuation_input_port())
    state_log = LogVectorOutput(plant.get_state_output_port(), builder, dt)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    x0 = np.concatenate([reference.value(0.0).ravel(), reference.EvalDerivative(0.0, 1).ravel()])
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context), x0)  # start on it
    simulator.get_mutable_integrator().set_target_accuracy(1e-4)
    simulator.Initialize()
    start = time.perf_counter()
    simulator.AdvanceTo(duration)
    wall = time.perf_counter() - start

    log = state_log.FindLog(context)
    t, x = log.sample_times(), log.data()
    x_d = np.vstack([reference.vector_values(t), reference.derivative(1).vector_values(t)])
    return {"t": t.copy(), "error": (x - x_d).T, "wall": wall}


def tracking_rms(run):
    """RMS over time of ``||[e, edot]||`` (uniformly logged samples)."""
    return float(np.sqrt(np.mean(np.sum(run["error"] ** 2, axis=1))))


# %% [markdown]
# ## 5. Putting it together
#
# `main` runs the steps above, prints a small table and writes `OUT/tutorial_lgp_in_drake.json`
# (the figures) and `OUT/tutorial_lgp_in_drake.png`. It also shows the round trip of a trained
# model through a file, `model.save(path)` and `LagrangianGP.load(path, prior=...)`: the file
# stores the GP, not the prior, so you pass the same prior back when loading (here, the wrong
# plant's `MultibodyModel`), and the loaded model drives the L-GP controller.
#
# The table has a third row, `exact`: the true plant's own `MultibodyModel`. It is a check of
# the data -- its held-out torque error is round-off, so the logged torque is exactly
# `M vdot + C v + g + D v` of the true arm and the logs, the transposes and the sign conventions
# agree -- and the best any model can do in the closed loop (what is left is the integrator's
# error). The real-time factor is simulated time over wall time of `AdvanceTo`: the price of the
# learned model in the loop.

# %%
def main(argv=None):
    parser = argparse.ArgumentParser(description="L-GP tutorial: your URDF, logged data, an L-GP, "
                                                 "and the L-GP in a Drake diagram.")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out") / "tutorial",
                        help="output folder (JSON figures, PNG plot, the saved model)")
    parser.add_argument("--quick", action="store_true",
                        help="fewer samples, one restart, a shorter simulation (what the tests run)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the noise and the fit")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    quick = args.quick
    # quick: 30 training samples from 12 s, 1 restart, 6 s of tracking
    data_duration, train_every, restarts, maxiter, task_duration = (
        (12.0, 8, 1, 100, 6.0) if quick else (24.0, 6, 3, 200, 20.0))
    dt = 0.05
    rng = np.random.default_rng(args.seed)
    figures = {"quick": quick, "seed": args.seed, "sigma_tau": SIGMA_TAU, "sigma_vdot": SIGMA_VDOT}

    print("1. loading the arm (true and wrong URDF) ...")
    true_model, parametric_model = make_models()

    print("2. logging the excitation runs (training and held-out) ...")
    train_log = log_excitation_run(excitation(1, data_duration), data_duration, dt)
    test_log = log_excitation_run(excitation(2, data_duration), data_duration, dt)
    train = to_dataset(train_log, rng, every=train_every)
    figures["num_train_samples"] = train.num_samples
    figures["num_test_samples"] = int(test_log["t"].size)
    print(f"   {train}, held-out run of {test_log['t'].size} samples")

    print("3. fitting the L-GP with the wrong model as its prior ...")
    start = time.perf_counter()
    lgp = fit_lgp(train, parametric_model, restarts=restarts, maxiter=maxiter, seed=args.seed)
    figures["fit_s"] = time.perf_counter() - start
    print(f"   {lgp} in {figures['fit_s']:.1f} s")
    path = args.out / "lgp_arm.npz"
    lgp.save(path)
    lgp = LagrangianGP.load(path, prior=parametric_model)
    for key, model in (("parametric", parametric_model), ("lgp", lgp), ("exact", true_model)):
        figures[f"torque_rms_{key}"] = torque_rms(model, test_log)
    figures["torque_within_2std_lgp"] = torque_within_2std(lgp, test_log)
    print(f"   held-out torque within 2 posterior std: {100 * figures['torque_within_2std_lgp']:.0f} %")

    print("4. tracking the task with the augmented PD law and each model ...")
    reference = task_reference(task_duration)
    runs = {}
    for key, model in (("parametric", parametric_model), ("lgp", lgp), ("exact", true_model)):
        runs[key] = track(model, reference, task_duration)
        figures[f"tracking_rms_{key}"] = tracking_rms(runs[key])
        figures[f"realtime_factor_{key}"] = task_duration / runs[key]["wall"]

    print()
    print(f"{'model':<22}{'held-out torque RMS [N m]':>27}{'tracking ||[e, edot]|| RMS':>29}"
          f"{'real-time factor':>18}")
    labels = {"parametric": "parametric (wrong)", "lgp": "L-GP", "exact": "exact (ground truth)"}
    for key, label in labels.items():
        print(f"{label:<22}{figures[f'torque_rms_{key}']:>27.4g}{figures[f'tracking_rms_{key}']:>29.4g}"
              f"{figures[f'realtime_factor_{key}']:>18.1f}")
    print()

    (args.out / "tutorial_lgp_in_drake.json").write_text(json.dumps(figures, indent=2) + "\n")
    plot(test_log, {"parametric": parametric_model, "lgp": lgp}, runs,
         args.out / "tutorial_lgp_in_drake.png")
    print(f"figures, plot and model written to {args.out}/")
    return figures


def plot(test_log, models, runs, path):
    """Held-out torque errors (top) and tracking error norms (bottom), saved as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"parametric": "tab:red", "lgp": "tab:blue", "exact": "tab:green"}
    fig, ax = plt.subplots(2, 1, figsize=(8, 6))
    for key, model in models.items():
        tau_hat, cov = model.inverse_dynamics(test_log["q"], test_log["v"], test_log["vdot"])
        ax[0].plot(test_log["t"], np.linalg.norm(tau_hat - test_log["tau"], axis=1),
                   color=colors[key], label=key)
        if np.any(cov):
            ax[0].plot(test_log["t"], 2 * np.sqrt(np.trace(cov, axis1=1, axis2=2)), color=colors[key],
                       ls="--", lw=1, label=f"{key}: 2 posterior std")
    ax[0].set(xlabel="t [s]", ylabel=r"$\|\hat\tau - \tau\|$ [N m]", title="held-out torque error")
    for key, run in runs.items():
        ax[1].semilogy(run["t"], np.maximum(np.linalg.norm(run["error"], axis=1), 1e-9),
                       color=colors[key], label=key)
    ax[1].set(xlabel="t [s]", ylabel=r"$\|[e, \dot e]\|$", title="tracking error, augmented PD")
    for a in ax:
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# %% [markdown]
# ## Where to go next
#
# The README of the project goes on from here:
#
# * **A short tour** -- the GP core (`drake_pigp.gp`), the Lagrangian GP's other queries
#   (`mass_matrix`, `gravity`, `potential_energy`, `torque_variance`, error bounds) and the other
#   Drake systems: `LagrangianGPDynamics` (the L-GP as a plant, for LQR or trajectory
#   optimisation), `MomentumObserver` (external-torque estimation), `ModelPredictiveController`.
# * **Closed loops and benchmarks** -- `python -m diagrams.lgp_tracking` is this tutorial's loop
#   on the seed's two-link, with measured figures; the other diagrams add observers, MPC and a
#   soft robot.
#
# For a real robot: log `q` (and the commanded torque) from your driver, estimate `v` and `vdot`
# as described in step 2, build the `Dataset` the same way, and keep the rest unchanged.

# %%
if __name__ == "__main__":
    # In Jupyter or VS Code the kernel's own arguments are in sys.argv: run the quick version there.
    main(["--quick"] if "ipykernel" in sys.modules else None)
