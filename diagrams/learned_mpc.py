"""Learned prediction models in the MPC and the cautious (variance-aware) MPC (issue 15, items 1-2;
seed ``000_c2f4b77adebde257.txt``, "Integrating Physics in Learning for Model Based Control").

Four ``ModelPredictiveController`` s on the TRUE Drake plant, the same OCP but for the prediction
model (:class:`~drake_pigp.control.ModelDynamics`: the model's forward dynamics by the ``taylor2``
step over the period, ``v⁺ = v + h a``, ``q⁺ = q + h v + h² a / 2``, exact Jacobians, RTI with one
OSQP QP per step, built once and updated in place):

* ``nominal`` -- a parametric model with wrong parameters (``MultibodyModel``);
* ``lgp`` -- ``LagrangianGP.fit(..., prior=<nominal>)`` on ``NUM_SAMPLES[arm]`` noisy samples of
  the true plant's inverse dynamics at random states of the task's region (values from the
  compiled evaluator, Jacobians from the JAX model);
* ``lgp_cautious`` -- the same L-GP with :class:`~drake_pigp.control.CautiousRealTimeIteration`:
  the torque covariance (the L-GP's posterior covariance plus the known process-noise torque
  covariance) propagated along the horizon from the measurement-noise covariance, the joint limit tightened by
  ``norm.ppf(LEVEL) sqrt(Σ_k[j, j])`` (:mod:`drake_pigp.control.tightening`) plus the
  intersample margin ``h² |a| / 8`` (``intersample=True``);
* ``exact`` -- the true model (``MultibodyModel`` of the truth, with its friction law).

Arms: ``n2``, the unit two-link (:func:`~drake_pigp.plants.make_two_link_plant`, viscous damping
1 N m s/rad), nominal = ``lgp_tracking``'s ±50 % model (masses (1.5, 0.5), lengths (1.5, 0.5),
dampings (0.5, 1.5)); ``n7``, the iiwa 14 (:func:`~drake_pigp.plants.make_iiwa14_plant`) with a
reflected rotor inertia of ``ARMATURE`` kg m² per joint (known to every model), viscous damping
0.5 N m s/rad and a Stribeck-Coulomb friction in its drives (``N7_FRICTION``; the L-GP's
viscous-Coulomb kernel cannot represent the Stribeck peak, so it is imperfect), nominal =
per-link mass/inertia factors ``N7_SCALE`` and no friction.

Task: every joint follows ``q_d(t) = q_home + a sin(ω t + φ)`` (per joint); joint ``LIMITED[arm]``
has the upper limit ``q_max = q_home + a`` that its reference grazes at each peak (a state-box row of
the OCP on the predicted stages). Noise: the controller measures ``x + N(0, diag(σ_q², σ_v²))``
and the plant receives ``u + N(0, σ_u² I)`` (Drake ``RandomSource`` s held over the period, seeded
per run). The input reference is each model's own inverse dynamics along the reference.

Figures (``learned_mpc.json``), per model ``m`` and arm ``a``: ``violations_<m>_<a>`` = the
number of plant-state samples (logged at ``PERIOD / 4``, all Monte-Carlo runs together) with
``q_j > q_max + VIOLATION_TOL``; ``tracking_rms_<m>_<a>`` = RMS over runs, time and joints of
``q - q_d`` (logged samples, after ``METRIC_START``); ``solve_median_ms_<m>_<a>``,
``solve_p99_ms_<m>_<a>`` over every MPC update of every run (the controller's whole update, wall
time from its status port), against ``period_ms_<a>``; ``solve_cpu_*`` the same updates' process
CPU time (``MpcStatus.CPU_TIME``, also from the status port); ``fallback_steps_<m>_<a>`` (steps
that did not apply a fresh solution); ``initialization_s_max_<m>_<a>`` (the longest
``Simulator.Initialize``: the controller's cold solve, below); plus the setup (``num_runs``,
``seeds``, ``num_samples_<a>``, ``level``, ``qp_solver``, ...).
Seeds ``REPORTED_SEEDS`` (300-309) are reported; ``TUNING_SEEDS`` (disjoint) were used to choose
the period, the horizon and the nominal iiwa's error direction (seed 100 too, in an early quick
run). ``FIRST_SEEDS`` (200-204) gave the first measurement, with semi-implicit Euler
(``q⁺ = q + h v⁺``) and no intersample margin: the cautious iiwa MPC violated its limit (README).
That told us a fix was needed, so those seeds are not reported again; the first measurement's
figures are kept in the JSON with the suffix ``_first`` (:func:`add_first_measurement`). The fix
came from a seed-free open-loop diagnosis along the reference (one period from the reference
state, the true plant against the models' steps): semi-implicit Euler's position lags the
continuous motion by ``h² a / 2`` (at the limited joint's decelerating peak, comparable to the
L-GP's own standard deviation there), a bias that is not in ``Σ``; ``taylor2`` removes
the constant-acceleration part of it at the same cost (one model evaluation per stage). The
L-GP's training data use their own seed (``fit_seed = 0``).

Period and horizon: 100 ms and 8 stages (0.8 s) for both arms, one substep -- the L-GP's Jacobians
(one ``jax.vmap`` ped ``jacfwd`` of its posterior means over the 8 stages plus the prior's AutoDiffXd
per stage) are most of what a step costs, and the cautious step's CPU time at p99 must stay under
the period. ``solve_cpu_*`` is that CPU time (the machine is shared: the status port's wall time
also counts waiting for a core, ``steps_within_period_*`` is the share of wall times within the
period). Every statistic is over ALL periodic updates of the runs. The cold start is not one of
them: each controller solves the OCP once in an initialization event
(``solve_at_initialization=True``: RTI's ``initial_iterations`` from a cold guess, and the first
call of the JAX Jacobian compiles), and keeps that plan in its Context as the first update's
warm start. RTI's QP goes to ``QP_SOLVER`` (``--qp-solver``) for every method; the input
reference is each model's mean torque (``torque_mean`` where it has one), its covariance unused.

    python -m diagrams.learned_mpc --out benchmarks/results/learned_mpc
"""

from __future__ import annotations


import numpy as np

from diagrams._common import Timer, make_parser, new_figure, progress, write_report

NAME = "learned_mpc"
METHODS = ("nominal", "lgp", "lgp_cautious", "exact")
LEVEL = 0.99
VIOLATION_TOL = 1e-4  # rad
METRIC_START = 1.0  # s: tracking error after the initial transient
TUNING_SEEDS = (0, 1, 2)
REPORTED_SEEDS = tuple(range(300, 310))
FIRST_SEEDS = (200, 201, 202, 203, 204)  # the first measurement (semi-implicit Euler, no intersample margin)
INTEGRATOR = "taylor2"
QP_SOLVER = "clarabel"  # RTI's QP solver, every method (interior point: a bounded iteration count; OSQP's ADMM
# took thousands of iterations on the steps where the active set changes)
ARMATURE = 0.3  # kg m^2 per iiwa joint
N7_SCALE = (1.25, 0.75, 0.75, 0.75, 0.75, 0.75, 0.75)
N7_FRICTION = dict(coulomb=0.5, width=0.5, stribeck=0.8, stribeck_velocity=0.3)
N2_PRIOR = dict(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5))

#: per arm: period (s), horizon, home, amplitude, phase, ω (rad/s), limited joint, weights, noise
ARMS = {
    "n2": dict(period=0.1, horizon=8, home=np.array([0.3, 0.6]), amplitude=np.array([0.5, 0.5]),
               phase=np.array([0.0, 1.0]), omega=1.5, limited=0, q_weight=100.0, v_weight=1.0, r_weight=1e-3,
               u_max=40.0, sigma_q=1e-3, sigma_v=1e-2, sigma_u=0.3, num_samples=40, torque_noise=0.1,
               accel_noise=np.pi / 180),
    "n7": dict(period=0.1, horizon=8, home=np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0]),
               amplitude=np.array([0.4, 0.3, 0.4, 0.3, 0.4, 0.3, 0.4]),
               phase=np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]), omega=1.0, limited=1, q_weight=300.0,
               v_weight=1.0, r_weight=1e-3, u_max=np.array([320, 320, 176, 176, 110, 40, 40], float),
               sigma_q=1e-3, sigma_v=1e-2, sigma_u=0.5, num_samples=60, torque_noise=0.1,
               accel_noise=np.pi / 180),
}
QUICK = dict(duration=1.0, seeds=(0,), num_samples={"n2": 12, "n7": 16}, maxiter=5)


# ----------------------------------------------------------------------------------- scenario
def reference(arm, t):
    """``(q_d, v_d, vdot_d)`` at the times ``t`` (k,), each (k, N)."""
    c = ARMS[arm]
    t = np.atleast_1d(t)[:, None]
    s = c["omega"] * t + c["phase"]
    a, w = c["amplitude"], c["omega"]
    return c["home"] + a * np.sin(s), a * w * np.cos(s), -a * w * w * np.sin(s)


def limit(arm):
    """``(joint, q_max)``: the grazed upper limit."""
    c = ARMS[arm]
    j = c["limited"]
    return j, float(c["home"][j] + c["amplitude"][j])


def true_plant(arm, builder=None):
    from drake_pigp.plants import make_iiwa14_plant, make_two_link_plant

    if arm == "n2":
        return make_two_link_plant(builder=builder)
    return make_iiwa14_plant(friction=True, builder=builder)


def _model_of(plant, arm):
    from drake_pigp.plants import MultibodyModel, set_rotor_inertia

    context = plant.CreateDefaultContext()
    if arm == "n7":
        set_rotor_inertia(plant, context, np.full(7, ARMATURE))
    return MultibodyModel(plant, context)


def models(arm, *, num_samples=None, seed=0, maxiter=30):
    """``{"nominal", "lgp" (the LagrangianGP), "exact"}`` and the fit's seconds."""
    from drake_pigp.models import LagrangianGP
    from drake_pigp.plants import StribeckCoulombFriction, make_iiwa14_plant, make_two_link_plant

    c = ARMS[arm]
    n = c["num_samples"] if num_samples is None else num_samples
    if arm == "n2":
        exact = _model_of(make_two_link_plant(), arm)
        nominal = _model_of(make_two_link_plant(**N2_PRIOR), arm)
        fit_options = dict(dissipation="viscous")
    else:
        exact = StribeckCoulombFriction(**N7_FRICTION).wrap(_model_of(make_iiwa14_plant(friction=True), arm))
        nominal = _model_of(make_iiwa14_plant(friction=False, scale=N7_SCALE), arm)
        fit_options = dict(dissipation="viscous_coulomb", coulomb_width=N7_FRICTION["width"], equilibrium=False)
    # training data: the true inverse dynamics at random states about the task, noisy sensors
    rng = np.random.default_rng(seed)
    N = len(c["home"])
    q = c["home"] + rng.uniform(-1.5, 1.5, (n, N)) * c["amplitude"]
    v = rng.uniform(-1.5, 1.5, (n, N)) * c["amplitude"] * c["omega"]
    vdot = rng.uniform(-1.5, 1.5, (n, N)) * c["amplitude"] * c["omega"] ** 2
    tau = np.asarray(exact.inverse_dynamics(q, v, vdot)[0]) + c["torque_noise"] * rng.standard_normal((n, N))
    vdot_measured = vdot + c["accel_noise"] * rng.standard_normal((n, N))
    with Timer() as timer:
        lgp = LagrangianGP.fit(q, v, vdot_measured, tau, prior=nominal, seed=seed, restarts=1, maxiter=maxiter,
                               **fit_options)
    return {"nominal": nominal, "lgp": lgp, "exact": exact}, timer.seconds


def make_controller(arm, method, model_set, qp_solver=QP_SOLVER):
    """The ``ModelPredictiveController`` of ``method`` (module docstring), RTI's QP solved by
    ``qp_solver``, the cold first solve at initialization (``solve_at_initialization``)."""
    from drake_pigp.control import (
        CautiousRealTimeIteration, ModelDynamics, OptimalControlProblem, RealTimeIteration,
    )
    from drake_pigp.systems import ModelPredictiveController

    c = ARMS[arm]
    N = len(c["home"])
    if method in ("lgp", "lgp_cautious"):
        lgp = model_set["lgp"]
        model, jac = lgp.compile(), lgp
    else:
        model, jac = model_set[method], None
    dyn = ModelDynamics(model, c["period"], integrator=INTEGRATOR, jacobian_model=jac)
    j, q_max = limit(arm)
    upper = np.full(2 * N, np.inf)
    upper[j] = q_max
    u_max = np.broadcast_to(c["u_max"], (N,))
    ocp = OptimalControlProblem(dyn, c["horizon"], c["period"], np.r_[np.full(N, c["q_weight"]),
                                                                     np.full(N, c["v_weight"])],
                                np.full(N, c["r_weight"]), x_bounds=(np.full(2 * N, -np.inf), upper),
                                u_bounds=(-u_max, u_max))
    if method == "lgp_cautious":
        strategy = CautiousRealTimeIteration(
            ocp, LEVEL, solver=qp_solver, torque_noise_covariance=c["sigma_u"] ** 2 * np.eye(N), intersample=True,
            initial_covariance=np.diag(np.r_[np.full(N, c["sigma_q"] ** 2), np.full(N, c["sigma_v"] ** 2)]))
    else:
        strategy = RealTimeIteration(ocp, solver=qp_solver)
    return ModelPredictiveController(ocp, strategy, input_reference=True, solve_at_initialization=True), model


def _reference_source(arm, model):
    """``"reference"`` ``[q_d; v_d]`` at ``t + i h`` (i = 0..N), ``"input_reference"`` the model's
    inverse dynamics along it (i = 0..N-1): its mean torque only (``torque_mean`` where the model has
    one; the covariance is not used here)."""
    from pydrake.systems.framework import LeafSystem

    c = ARMS[arm]
    N, H, h = len(c["home"]), c["horizon"], c["period"]
    torque_mean = getattr(model, "torque_mean", None) or (lambda q, v, a: model.inverse_dynamics(q, v, a)[0])

    class HorizonReference(LeafSystem):
        def __init__(self):
            super().__init__()
            self.DeclareVectorOutputPort("reference", (H + 1) * 2 * N, self._ref,
                                         prerequisites_of_calc={self.time_ticket()})
            self.DeclareVectorOutputPort("input_reference", H * N, self._uref,
                                         prerequisites_of_calc={self.time_ticket()})

        def _ref(self, context, output):
            q, v, _ = reference(arm, context.get_time() + h * np.arange(H + 1))
            output.SetFromVector(np.concatenate([q, v], axis=1).ravel())

        def _uref(self, context, output):
            q, v, a = reference(arm, context.get_time() + h * np.arange(H))
            output.SetFromVector(np.array([torque_mean(q[i], v[i], a[i]) for i in range(H)], dtype=float).ravel())

    return HorizonReference()


def closed_loop(arm, method, model_set, duration, seed, qp_solver=QP_SOLVER):
    """One run on the true plant: times, plant states (logged at ``PERIOD / 4``) and the
    controller's status at its updates."""
    from pydrake.common import RandomDistribution, RandomGenerator
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import Adder, Gain, LogVectorOutput, RandomSource

    from drake_pigp.plants import StribeckCoulombFriction, set_rotor_inertia
    from drake_pigp.systems import JointFriction, MpcStatus

    c = ARMS[arm]
    N, h = len(c["home"]), c["period"]
    controller, model = make_controller(arm, method, model_set, qp_solver)
    builder = DiagramBuilder()
    plant = builder.AddSystem(true_plant(arm))
    mpc = builder.AddSystem(controller)
    ref = builder.AddSystem(_reference_source(arm, model))
    meas_noise = builder.AddSystem(RandomSource(RandomDistribution.kGaussian, 2 * N, h))
    meas_gain = builder.AddSystem(Gain(np.r_[np.full(N, c["sigma_q"]), np.full(N, c["sigma_v"])]))
    meas = builder.AddSystem(Adder(2, 2 * N))
    proc_noise = builder.AddSystem(RandomSource(RandomDistribution.kGaussian, N, h))
    proc_gain = builder.AddSystem(Gain(c["sigma_u"], N))
    torque = builder.AddSystem(Adder(2, N))
    builder.Connect(meas_noise.get_output_port(0), meas_gain.get_input_port())
    builder.Connect(plant.get_state_output_port(), meas.get_input_port(0))
    builder.Connect(meas_gain.get_output_port(), meas.get_input_port(1))
    builder.Connect(meas.get_output_port(), mpc.get_state_input_port())
    builder.Connect(ref.GetOutputPort("reference"), mpc.get_reference_input_port())
    builder.Connect(ref.GetOutputPort("input_reference"), mpc.GetInputPort("input_reference"))
    builder.Connect(proc_noise.get_output_port(0), proc_gain.get_input_port())
    builder.Connect(mpc.GetOutputPort("u"), torque.get_input_port(0))
    builder.Connect(proc_gain.get_output_port(), torque.get_input_port(1))
    builder.Connect(torque.get_output_port(), plant.get_actuation_input_port())
    if arm == "n7":
        friction = builder.AddSystem(JointFriction(StribeckCoulombFriction(**N7_FRICTION), N))
        builder.Connect(plant.get_state_output_port(), friction.get_input_port())
        builder.Connect(friction.get_output_port(), plant.get_applied_generalized_force_input_port())
    x_log = LogVectorOutput(plant.get_state_output_port(), builder, h / 4)
    s_log = LogVectorOutput(mpc.GetOutputPort("status"), builder, h)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(int(seed)))
    plant_context = plant.GetMyMutableContextFromRoot(context)
    if arm == "n7":
        set_rotor_inertia(plant, plant_context, np.full(N, ARMATURE))
    q0, v0, _ = reference(arm, 0.0)
    plant.SetPositionsAndVelocities(plant_context, np.r_[q0[0], v0[0]])
    with Timer() as initialization:  # the controller's cold solve (solve_at_initialization)
        simulator.Initialize()
    simulator.AdvanceTo(duration)
    xl, sl = x_log.FindLog(context), s_log.FindLog(context)
    status = sl.data().T
    return {"t": xl.sample_times(), "x": xl.data().T, "status": status,
            "cpu_s": status[1:, MpcStatus.CPU_TIME], "initialization_s": initialization.seconds}


# ----------------------------------------------------------------------------------- diagnosis
def diagnose_discretisation(arm="n7", offsets=range(-5, 5), duration=10.0):
    """Seed-free open-loop check of the prediction's discretisation against the true plant.

    From the reference state at the MPC's sample times ``t_0 = k h`` around each upper peak of the
    limited joint within ``duration`` (``k = floor(t_peak / h) + i``, ``i`` in ``offsets``), the true plant (Drake, continuous, with its friction) runs
    one period under the exact model's reference torque held; per start: the limited joint's
    position error ``q_true(t_0 + h) - q̄_1`` of the exact model's step for each integrator, the
    intersample excess ``max_t q_true - max(q_true(t_0), q_true(t_0 + h))``, and the process
    noise's one-step standard deviation ``sqrt((B Σ_u Bᵀ)[j, j])`` (rad each)."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

    from drake_pigp.control import ModelDynamics
    from drake_pigp.control.model_dynamics import INTEGRATORS
    from drake_pigp.plants import StribeckCoulombFriction, make_iiwa14_plant, set_rotor_inertia
    from drake_pigp.systems import JointFriction

    c = ARMS[arm]
    N, h = len(c["home"]), c["period"]
    j, _ = limit(arm)
    if arm == "n7":
        exact = StribeckCoulombFriction(**N7_FRICTION).wrap(_model_of(make_iiwa14_plant(friction=True), arm))
    else:
        exact = _model_of(true_plant(arm), arm)
    builder = DiagramBuilder()
    plant = builder.AddSystem(true_plant(arm))
    torque = builder.AddSystem(ConstantVectorSource(np.zeros(N)))
    builder.Connect(torque.get_output_port(), plant.get_actuation_input_port())
    if arm == "n7":
        friction = builder.AddSystem(JointFriction(StribeckCoulombFriction(**N7_FRICTION), N))
        builder.Connect(plant.get_state_output_port(), friction.get_input_port())
        builder.Connect(friction.get_output_port(), plant.get_applied_generalized_force_input_port())
    log = LogVectorOutput(plant.get_state_output_port(), builder, h / 40)
    simulator = Simulator(builder.Build())
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    if arm == "n7":
        set_rotor_inertia(plant, plant_context, np.full(N, ARMATURE))
    steps = {name: ModelDynamics(exact, h, integrator=name) for name in INTEGRATORS}
    first_peak = (np.pi / 2 - c["phase"][j]) % (2 * np.pi) / c["omega"]
    peaks = first_peak + 2 * np.pi / c["omega"] * np.arange(int(duration * c["omega"] / (2 * np.pi)) + 1)
    rows = []
    for t0 in [h * (np.floor(t / h) + i) for t in peaks[peaks < duration] for i in offsets]:
        q, v, a = (x[0] for x in reference(arm, np.array([t0])))
        x0, u = np.r_[q, v], np.asarray(exact.inverse_dynamics(q, v, a)[0], dtype=float)
        torque.get_mutable_source_value(torque.GetMyMutableContextFromRoot(context)).set_value(u)
        context.SetTime(0.0)
        plant.SetPositionsAndVelocities(plant_context, x0)
        log.FindMutableLog(context).Clear()
        simulator.Initialize()
        simulator.AdvanceTo(h)
        qj = log.FindLog(context).data()[j]
        _, _, B = steps["taylor2"]._step_and_jacobian(x0[None], u[None])
        row = {"t0_s": float(t0), "vdot_d_j": float(a[j]),
               "intersample_excess_rad": float(qj.max() - max(qj[0], qj[-1])),
               "process_noise_std_rad": float(np.sqrt(c["sigma_u"] ** 2 * (B[0] @ B[0].T)[j, j]))}
        row.update({f"step_error_rad_{name}": float(qj[-1] - dyn.step(x0, u)[j]) for name, dyn in steps.items()})
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------------- study
def run(duration, seeds, *, num_samples=None, maxiter=30, arms=("n2", "n7"), fit_seed=0, methods=METHODS,
        qp_solver=QP_SOLVER):
    """Fit once per arm (seed ``fit_seed``), then every method on every seed; the runs and fits."""
    results = {}
    for arm in arms:
        n = None if num_samples is None else num_samples[arm]
        progress(f"{arm}: fitting the L-GP ...")
        model_set, fit_s = models(arm, num_samples=n, seed=fit_seed, maxiter=maxiter)
        progress(f"{arm}: fitted in {fit_s:.1f} s: {model_set['lgp']}")
        runs = {m: [] for m in methods}
        for method in methods:
            for seed in seeds:
                with Timer() as timer:
                    runs[method].append(closed_loop(arm, method, model_set, duration, seed, qp_solver))
                progress(f"  {arm} {method} seed {seed}: {timer.seconds:.1f} s wall")
        results[arm] = {"runs": runs, "fit_s": fit_s, "num_samples": model_set["lgp"].num_samples}
    return results


def report(results, duration, seeds):
    from drake_pigp.systems import MpcStatus

    figures = {"num_runs": len(seeds), "seeds": " ".join(map(str, seeds)),
               "tuning_seeds": " ".join(map(str, TUNING_SEEDS)), "duration_s": duration, "level": LEVEL,
               "violation_tol_rad": VIOLATION_TOL}
    for arm, res in results.items():
        c = ARMS[arm]
        j, q_max = limit(arm)
        N = len(c["home"])
        figures[f"period_ms_{arm}"] = 1e3 * c["period"]
        figures[f"horizon_{arm}"] = c["horizon"]
        figures[f"num_samples_{arm}"] = res["num_samples"]
        figures[f"fit_s_{arm}"] = res["fit_s"]
        for m in res["runs"]:
            runs = res["runs"][m]
            viol, err, solve, fallback, overshoot, cpu = 0, [], [], 0, 0.0, []
            for r in runs:
                q = r["x"][:, :N]
                viol += int(np.sum(q[:, j] > q_max + VIOLATION_TOL))
                overshoot = max(overshoot, float(np.max(q[:, j] - q_max)))
                keep = r["t"] >= min(METRIC_START, 0.5 * r["t"][-1])
                err.append((q[keep] - reference(arm, r["t"][keep])[0]).ravel())
                S = r["status"][1:]  # the first row is the initial (not run) status
                solve.append(S[:, MpcStatus.SOLVE_TIME])
                cpu.append(r["cpu_s"])
                fallback += int(np.sum(S[:, MpcStatus.FALLBACK] != MpcStatus.SOLVED))
            solve = 1e3 * np.concatenate(solve)
            figures[f"violations_{m}_{arm}"] = viol
            figures[f"tracking_rms_{m}_{arm}"] = float(np.sqrt(np.mean(np.concatenate(err) ** 2))) if err else None
            figures[f"solve_median_ms_{m}_{arm}"] = float(np.median(solve))
            figures[f"solve_p99_ms_{m}_{arm}"] = float(np.percentile(solve, 99))
            cpu = 1e3 * np.concatenate(cpu)
            figures[f"solve_cpu_median_ms_{m}_{arm}"] = float(np.median(cpu))
            figures[f"solve_cpu_p99_ms_{m}_{arm}"] = float(np.percentile(cpu, 99))
            figures[f"solve_cpu_max_ms_{m}_{arm}"] = float(np.max(cpu))
            # the first periodic step of each run: warm too (the cold solve ran at initialization)
            figures[f"solve_cpu_max_ms_first_{m}_{arm}"] = float(max(1e3 * r["cpu_s"][0] for r in runs))
            figures[f"initialization_s_max_{m}_{arm}"] = float(max(r["initialization_s"] for r in runs))
            figures[f"steps_{m}_{arm}"] = int(cpu.size)
            figures[f"steps_within_period_{m}_{arm}"] = float(np.mean(solve <= 1e3 * c["period"]))
            figures[f"max_overshoot_rad_{m}_{arm}"] = overshoot
            figures[f"fallback_steps_{m}_{arm}"] = fallback
    return figures


def plot(results):
    plots = {}
    colors = {"nominal": "tab:red", "lgp": "tab:blue", "lgp_cautious": "tab:green", "exact": "k"}
    fig, axes = new_figure(len(results), 2, figsize=(13, 3.4 * len(results)))
    for row, (arm, res) in enumerate(results.items()):
        j, q_max = limit(arm)
        ax = axes[row, 0]
        for m in res["runs"]:
            r = res["runs"][m][0]
            ax.plot(r["t"], r["x"][:, j], color=colors[m], lw=1.0, label=m)
        t = next(iter(res["runs"].values()))[0]["t"]
        ax.plot(t, reference(arm, t)[0][:, j], color="0.6", ls=":", label="reference")
        ax.axhline(q_max, color="tab:orange", ls="--", label="limit")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"q{j + 1} (rad)")
        ax.set_title(f"{arm}: joint {j + 1} against its limit (first seed of the run)")
        ax.legend(fontsize=7, ncol=3)
        ax = axes[row, 1]
        for m in res["runs"]:
            s = 1e3 * np.concatenate([r["status"][1:, 1] for r in res["runs"][m]])
            cpu = 1e3 * np.concatenate([r["cpu_s"] for r in res["runs"][m]])
            bins = np.geomspace(max(0.5, min(s.min(), cpu.min())), max(s.max(), cpu.max()) * 1.01, 40)
            ax.hist(s, bins=bins, histtype="step", color=colors[m], label=f"{m} (wall)")
            ax.hist(cpu, bins=bins, histtype="step", color=colors[m], ls=":", label=f"{m} (CPU)")
        ax.set_xscale("log")
        ax.axvline(1e3 * ARMS[arm]["period"], color="tab:orange", ls="--", label="period")
        ax.set_xlabel("MPC update time (ms): wall from the status port, CPU of the solve")
        ax.set_ylabel("steps")
        ax.set_title(f"{arm}: solve times, all runs")
        ax.legend(fontsize=7)
    fig.tight_layout()
    plots[NAME] = fig
    return plots


def add_first_measurement(figures, path):
    """``figures`` plus ``<key>_first`` for each key of the first measurement's JSON at ``path``
    (seeds ``FIRST_SEEDS``, module docstring); unchanged when there is no such file."""
    import json
    import os

    if os.path.exists(path):
        with open(path) as f:
            first = json.load(f)
        figures.update({f"{k}_first": v for k, v in first.items()})
    return figures


def main(argv=None):
    parser = make_parser(NAME, 10.0, __doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="one short run per method, tiny fits (tests)")
    parser.add_argument("--tuning", action="store_true", help="run on the tuning seeds (not reported)")
    parser.add_argument("--arms", nargs="*", default=["n2", "n7"], help="arms to run (default n2 n7)")
    parser.add_argument("--methods", nargs="*", default=list(METHODS), help="methods to run (default all)")
    parser.add_argument("--qp-solver", default=QP_SOLVER, choices=("osqp", "clarabel"),
                        help=f"RTI's QP solver (default {QP_SOLVER})")
    parser.add_argument("--seeds", nargs="*", type=int, default=None,
                        help="run only these of the reported (or, with --tuning, tuning) seeds (a reduced check)")
    parser.add_argument("--diagnose", action="store_true",
                        help="only the seed-free discretisation check (diagnose_discretisation) -> <NAME>_diagnosis.json")
    args = parser.parse_args(argv)
    if args.diagnose:
        import json
        import os

        rows = diagnose_discretisation()
        summary = {f"max_abs_{k}": max(abs(r[k]) for r in rows) for k in rows[0] if k != "t0_s"}
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, f"{NAME}_diagnosis.json"), "w") as f:
            json.dump({"arm": "n7", "summary": summary, "rows": rows}, f, indent=2)
        return summary
    if args.quick:
        duration, seeds = QUICK["duration"], QUICK["seeds"]
        results = run(duration, seeds, num_samples=QUICK["num_samples"], maxiter=QUICK["maxiter"], arms=args.arms,
                      qp_solver=args.qp_solver)
    else:
        duration, seeds = args.duration, TUNING_SEEDS if args.tuning else REPORTED_SEEDS
        if args.seeds is not None:
            unknown = sorted(set(args.seeds) - set(seeds))
            if unknown:
                raise ValueError(f"--seeds: expected a subset of {seeds}, found {unknown}")
            seeds = tuple(s for s in seeds if s in args.seeds)
        results = run(duration, seeds, arms=args.arms, methods=tuple(args.methods), qp_solver=args.qp_solver)
    figures = report(results, duration, seeds)
    figures["quick"] = bool(args.quick)
    figures["qp_solver"] = args.qp_solver
    if not args.quick and not args.tuning:
        import os

        add_first_measurement(figures, os.path.join(args.out, f"{NAME}_first.json"))
    write_report(args.out, NAME, figures, plot(results))
    return figures


if __name__ == "__main__":
    main()
