"""Unicycle synchronisation with a learned, constrained GP reference (issue 5, closed loop 1).

Seed ``000_c2f4b77adebde257.txt``, "Physics-Informed MPC for Mobile Robots" (Matschek et al.
2021): an ego unicycle (``ẋ₁ = u₁ sin x₃, ẋ₂ = u₁ cos x₃, ẋ₃ = u₂, y = (x₁, x₂)``) must synchronise
with a target robot whose periodic motion it does not know. It observes the target's position
(noisy samples) for 1.5 periods, learns one periodic-kernel GP per output, and tracks the GP
reference with an RTI model predictive controller; the reference's states and inputs come from
the flatness maps ``Φ``, ``Ψ``. The target drives a rounded square whose corners need a turn rate
(≈1.3 rad/s) and whose straights need a speed (≈1.33 m/s) above the ego's bounds (0.9 rad/s,
1.25 m/s), so a plain maximum-likelihood fit is not trackable. Compared:

* **unconstrained** reference: plain ML hyperparameters,
* **constrained** reference: ``θ* = argmax log p(γ|χ, θ)`` s.t. ``m⁺ ∈ 𝒴, Φ ∈ 𝒳, Ψ ∈ 𝒰, T_p ≤ t̄``
  on a grid (SNOPT through Drake's ``MathematicalProgram``).

Both closed loops: the same MPC (horizon 20, 0.1 s, state/input boxes), the generator's
``"state_reference"``/``"input_reference"``, safe data updates every 0.3 s during the run.

    python -m diagrams.unicycle_sync --out out/unicycle_sync            # default, < 2 min
    python -m diagrams.unicycle_sync --duration 3 --out /tmp/us         # smoke test
"""

from __future__ import annotations

import os

# Small dense matrices everywhere: OpenBLAS's thread pool only adds latency, and on a loaded
# machine (more busy processes than cores) it made each LAPACK call in the GP gradients ~50x
# slower (measured 100 ms vs 1.3 ms per likelihood gradient). Set before NumPy loads it.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem  # noqa: E402
from pydrake.systems.primitives import VectorLogSink  # noqa: E402

from diagrams._common import Timer, make_parser, new_figure, progress, write_report  # noqa: E402
from drake_pigp.gp import GaussianProcess, Periodic  # noqa: E402
from drake_pigp.models.reference import ReferenceLearningProblem, unicycle_flatness  # noqa: E402
from drake_pigp.models.unicycle import unicycle_dynamics  # noqa: E402
from drake_pigp.control import OptimalControlProblem, RealTimeIteration, discretize_dynamics  # noqa: E402
from drake_pigp.systems import ModelPredictiveController  # noqa: E402
from drake_pigp.systems.mpc import MpcStatus  # noqa: E402
from drake_pigp.systems.reference import GPReferenceGenerator, learn_constrained_hyperparameters  # noqa: E402

jax.config.update("jax_enable_x64", True)

NAME = "unicycle_sync"

# --- the scenario -----------------------------------------------------------------------------
TARGET_PERIOD, TARGET_RADIUS, TARGET_CORNER = 12.0, 2.0, 0.09
OBSERVE_FOR, SAMPLE_DT, NOISE_STD = 18.0, 0.3, 0.05     # 1.5 periods of noisy position samples
V_MIN, V_MAX, W_MAX = 0.05, 1.25, 0.9                   # 𝒰 = [v_min, v_max] x [-w_max, w_max]
ARENA = 2.6                                             # 𝒴 = 𝒳_position = [-2.6, 2.6]²
MPC_PERIOD, HORIZON = 0.1, 20


def target_position(t):
    """The target's rounded square ``z(t) = R (e^{iωt} + c e^{−3iωt})``, ``(…, 2)``."""
    w = 2 * np.pi / TARGET_PERIOD
    z = TARGET_RADIUS * (np.exp(1j * w * np.asarray(t)) + TARGET_CORNER * np.exp(-3j * w * np.asarray(t)))
    return np.stack([z.real, z.imag], axis=-1)


def noisy_sample(t, seed):
    """The position sample at ``t`` with noise drawn from ``(seed, sample index)``: a function of time
    only, so every run (and the data set) sees the same measurements."""
    k = int(round(t / SAMPLE_DT))
    noise = np.random.default_rng([seed, k]).standard_normal(2) * NOISE_STD
    return target_position(k * SAMPLE_DT) + noise


# --- small systems -----------------------------------------------------------------------------
class EgoUnicycle(LeafSystem):
    """The ego robot: continuous unicycle, input ``"u"`` = (speed, turn rate), output ``"state"``."""

    def __init__(self):
        super().__init__()
        self._u = self.DeclareVectorInputPort("u", 2)
        self.DeclareContinuousState(3)
        self.DeclareVectorOutputPort("state", 3, self._calc_state, prerequisites_of_calc={self.xc_ticket()})

    def DoCalcTimeDerivatives(self, context, derivatives):  # noqa: N802
        x = context.get_continuous_state_vector().CopyToVector()
        u = self._u.Eval(context)
        derivatives.get_mutable_vector().SetFromVector(
            np.array([u[0] * np.sin(x[2]), u[0] * np.cos(x[2]), u[1]]))

    def _calc_state(self, context, output):
        output.SetFromVector(context.get_continuous_state_vector().CopyToVector())


class TargetRobot(LeafSystem):
    """The target: ``"position"`` (truth) and ``"measurement"`` (the latest noisy sample)."""

    def __init__(self, seed):
        super().__init__()
        self._seed = seed
        self.DeclareVectorOutputPort("position", 2, lambda c, o: o.SetFromVector(target_position(c.get_time())),
                                     prerequisites_of_calc={self.time_ticket()})
        self.DeclareVectorOutputPort(
            "measurement", 2,
            lambda c, o: o.SetFromVector(noisy_sample(SAMPLE_DT * np.floor(c.get_time() / SAMPLE_DT + 1e-9), seed)),
            prerequisites_of_calc={self.time_ticket()})


class HeadingAligner(LeafSystem):
    """Shifts the reference heading by a multiple of 2π to the branch nearest the ego's heading
    (the flatness map's ``atan2`` heading lives in ``(−π, π]``, the ego's heading is continuous)."""

    def __init__(self, horizon):
        super().__init__()
        self._n = horizon + 1
        self._ref = self.DeclareVectorInputPort("state_reference", 3 * self._n)
        self._state = self.DeclareVectorInputPort("state", 3)
        self.DeclareVectorOutputPort("reference", 3 * self._n, self._calc)

    def _calc(self, context, output):
        ref = self._ref.Eval(context).reshape(self._n, 3).copy()
        heading = self._state.Eval(context)[2]
        ref[:, 2] += 2 * np.pi * np.round((heading - ref[0, 2]) / (2 * np.pi))
        output.SetFromVector(ref.reshape(-1))


# --- learning ----------------------------------------------------------------------------------
def learn(seed, solver, grid_points=121):
    """Data, period scan, plain ML fit and constrained fit. Returns a dict of results."""
    t = np.arange(0.0, OBSERVE_FOR - 1e-9, SAMPLE_DT)
    Y = np.stack([noisy_sample(ti, seed) for ti in t])
    gps = [GaussianProcess(Periodic(period=10.0, lengthscale=1.0, variance=float(np.var(Y[:, j]))),
                           mean=0.0, noise=0.1) for j in range(2)]
    t_bar = 1.2 * TARGET_PERIOD
    grid = OBSERVE_FOR + np.linspace(0.0, t_bar, grid_points)
    bounds = dict(y_bounds=([-ARENA, -ARENA], [ARENA, ARENA]),
                  x_bounds=([-ARENA, -ARENA, -np.inf], [ARENA, ARENA, np.inf]),
                  u_bounds=([V_MIN, -W_MAX], [V_MAX, W_MAX]))
    problem = ReferenceLearningProblem(gps, t, Y, unicycle_flatness(), grid, coverage=t_bar, margin=0.01, **bounds)
    with Timer() as tm_scan:
        period, _ = problem.scan_period(np.linspace(4.0, 16.0, 49))
    problem = problem.with_theta0(np.concatenate([[np.log(period)], problem.theta0[1:]]))
    progress(f"period scan: T_p = {period:.3f} s ({tm_scan.seconds:.1f} s)")
    with Timer() as tm_ml:
        theta_ml, _ = problem.fit_unconstrained(restarts=2, seed=seed)
    progress(f"plain ML fit: T_p = {float(problem.periods(theta_ml)[0]):.4f} s ({tm_ml.seconds:.1f} s)")
    fit = learn_constrained_hyperparameters(problem, theta0=theta_ml, solver=solver)
    progress(f"constrained fit ({solver}): {fit.status}, {fit.solve_time:.1f} s, "
             f"T_p = {float(problem.periods(fit.theta)[0]):.4f} s")
    return dict(t=t, Y=Y, problem=problem, theta_ml=theta_ml, fit=fit, ml_time=tm_ml.seconds + tm_scan.seconds,
                gps_ml=[jax.tree_util.tree_map(np.asarray, gp) for gp in problem.unpack(theta_ml)])


# --- closed loop -------------------------------------------------------------------------------
def closed_loop(gps, data, duration, seed, safe_bounds, label):
    """Simulate ego + MPC + GP reference from ``OBSERVE_FOR`` for ``duration`` s; return logs."""
    fl = unicycle_flatness()
    builder = DiagramBuilder()
    t0 = OBSERVE_FOR
    gen = builder.AddSystem(GPReferenceGenerator(
        gps, data["t"], data["Y"], horizon=HORIZON, period=MPC_PERIOD, flatness=fl, angle_states=(2,),
        update_period=SAMPLE_DT, update_offset=t0, safe_bounds=safe_bounds,
        safe_grid=None if safe_bounds is None else np.linspace(0.0, 1.2 * TARGET_PERIOD, 145)))
    target = builder.AddSystem(TargetRobot(seed))
    # the ego starts 0.4 m inside the target's path, heading 0.3 rad off the target's heading
    p0, p1 = target_position(t0), target_position(t0 + 1e-4)
    heading0 = np.arctan2(p1[0] - p0[0], p1[1] - p0[1])
    x_ego0 = np.array([p0[0] + 0.4, p0[1], heading0 + 0.3])
    ego = builder.AddSystem(EgoUnicycle())
    align = builder.AddSystem(HeadingAligner(HORIZON))
    ocp = OptimalControlProblem(
        discretize_dynamics(unicycle_dynamics, 3, 2, MPC_PERIOD, rk4_substeps=2), HORIZON, MPC_PERIOD,
        Q=[20.0, 20.0, 2.0], R=[1.0, 1.0], x_bounds=([-ARENA, -ARENA, -np.inf], [ARENA, ARENA, np.inf]),
        u_bounds=([0.0, -W_MAX], [V_MAX, W_MAX]))
    mpc = builder.AddSystem(ModelPredictiveController(ocp, RealTimeIteration(ocp), input_reference=True,
                                                      offset=t0))
    builder.Connect(target.GetOutputPort("measurement"), gen.GetInputPort("measurement"))
    builder.Connect(gen.GetOutputPort("state_reference"), align.GetInputPort("state_reference"))
    builder.Connect(ego.GetOutputPort("state"), align.GetInputPort("state"))
    builder.Connect(align.GetOutputPort("reference"), mpc.GetInputPort("reference"))
    builder.Connect(gen.GetOutputPort("input_reference"), mpc.GetInputPort("input_reference"))
    builder.Connect(ego.GetOutputPort("state"), mpc.GetInputPort("state"))
    builder.Connect(mpc.GetOutputPort("u"), ego.GetInputPort("u"))

    def log(port):
        sink = builder.AddSystem(VectorLogSink(port.size(), MPC_PERIOD))
        builder.Connect(port, sink.get_input_port())
        return sink

    logs = {"x": log(ego.GetOutputPort("state")), "u": log(mpc.GetOutputPort("u")),
            "status": log(mpc.GetOutputPort("status")), "ref": log(align.GetOutputPort("reference")),
            "uref": log(gen.GetOutputPort("input_reference")), "target": log(target.GetOutputPort("position")),
            "data": log(gen.GetOutputPort("data_status"))}
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.get_mutable_context().SetTime(t0)
    ego.GetMyMutableContextFromRoot(sim.get_mutable_context()).SetContinuousState(x_ego0)
    sim.Initialize()
    with Timer() as tm:
        steps = max(int(np.ceil(duration / 5.0)), 1)
        for k in range(1, steps + 1):
            sim.AdvanceTo(t0 + min(duration, 5.0 * k))
            progress(f"{label}: simulated {min(duration, 5.0 * k):.0f}/{duration:.0f} s")
    ctx = sim.get_context()
    out = {key: sink.FindLog(ctx) for key, sink in logs.items()}
    out = {key: (lg.sample_times().copy(), lg.data().T.copy()) for key, lg in out.items()}
    out["wall"] = tm.seconds
    # cost of one reference evaluation (all ports share it): the jitted batched call per MPC step
    gen_ctx = gen.GetMyContextFromRoot(ctx)
    X, alpha = gen.window_data(gen_ctx)[0], gen.weights(gen_ctx)
    with Timer() as te:
        for k in range(200):
            gen.evaluate(t0 + 0.01 * k, X, alpha)
    out["eval_ms"] = te.seconds / 200 * 1e3
    return out


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def summarise(log, label):
    """Tracking errors, applied inputs and closed-loop violations of one run."""
    t, x = log["x"]
    _, u = log["u"]
    _, ref = log["ref"]
    _, status = log["status"]
    _, tgt = log["target"]
    xr = ref[:, :3]
    e_pos = np.linalg.norm(x[:, :2] - xr[:, :2], axis=1)
    e_head = np.abs(_wrap(x[:, 2] - xr[:, 2]))
    e_state = np.sqrt(e_pos**2 + e_head**2)
    e_sync = np.linalg.norm(x[:, :2] - tgt, axis=1)
    u_lo, u_hi = np.array([0.0, -W_MAX]), np.array([V_MAX, W_MAX])
    u_exc = np.maximum(np.maximum(u_lo - u, u - u_hi), 0.0).max(axis=1)
    x_exc = np.maximum(np.abs(x[:, :2]) - ARENA, 0.0).max(axis=1)
    tol = 1e-6
    ran = status[:, MpcStatus.CODE] != MpcStatus.NOT_RUN
    timed = np.flatnonzero(ran)[1:]  # solve-time statistics skip the first update (JAX compiles there)
    late = t >= t[0] + 0.5 * (t[-1] - t[0])
    return {
        f"tracking_rms_{label}": float(np.sqrt(np.mean(e_state**2))),
        f"tracking_rms_position_{label}": float(np.sqrt(np.mean(e_pos**2))),
        f"tracking_rms_heading_{label}": float(np.sqrt(np.mean(e_head**2))),
        f"tracking_rms_second_half_{label}": float(np.sqrt(np.mean(e_state[late] ** 2))),
        f"sync_rms_{label}": float(np.sqrt(np.mean(e_sync**2))),
        f"violations_{label}": int(np.sum((u_exc > tol) | (x_exc > tol))),
        f"max_input_excess_{label}": float(u_exc.max()),
        f"max_state_excess_{label}": float(x_exc.max()),
        f"mpc_fallbacks_{label}": int(np.sum(status[ran, MpcStatus.FALLBACK] > 0)),
        f"mpc_solve_median_ms_{label}": float(np.median(status[timed, MpcStatus.SOLVE_TIME]) * 1e3) if timed.size else None,
        f"mpc_solve_p99_ms_{label}": float(np.percentile(status[timed, MpcStatus.SOLVE_TIME], 99) * 1e3) if timed.size else None,
        f"saturated_fraction_{label}": float(np.mean((np.abs(u[:, 1]) >= W_MAX - 1e-6) | (u[:, 0] >= V_MAX - 1e-6))),
        f"data_updates_accepted_{label}": int(log["data"][1][-1, 0]),
        f"data_updates_rejected_{label}": int(log["data"][1][-1, 1]),
        f"sim_wall_s_{label}": float(log["wall"]),
        f"reference_eval_ms_{label}": float(log["eval_ms"]),
    }


def reference_violations(problem, theta, label):
    """Violations of the reference itself on a dense grid (10x the optimisation grid, one period)."""
    dense = problem.grid[0] + np.linspace(0.0, problem.coverage, 10 * problem.grid.size)
    v = problem.violations(theta, dense)
    _, _, u = (np.asarray(z) for z in problem.trajectories(theta, dense))
    outside = np.any((u < problem.u_box.lower) | (u > problem.u_box.upper), axis=1)
    return {f"reference_violation_u_{label}": v["u"], f"reference_violation_x_{label}": v["x"],
            f"reference_violation_y_{label}": v["y"], f"reference_violation_fraction_{label}": float(np.mean(outside)),
            f"reference_peak_speed_{label}": float(u[:, 0].max()),
            f"reference_peak_turn_rate_{label}": float(np.abs(u[:, 1]).max())}


def plots(data, runs):
    problem, fit, theta_ml = data["problem"], data["fit"], data["theta_ml"]
    dense = OBSERVE_FOR + np.linspace(0.0, TARGET_PERIOD, 600)
    fig1, ax = new_figure(1, 1, figsize=(6.4, 6.0))
    ax = ax[0, 0]
    tg = target_position(dense)
    ax.plot(tg[:, 0], tg[:, 1], "k-", lw=2.5, alpha=0.35, label="target path (unknown to ego)")
    ax.plot(data["Y"][:, 0], data["Y"][:, 1], "k.", ms=3, label="noisy samples")
    colors = {"constrained": "tab:blue", "unconstrained": "tab:red"}
    for label, theta in (("constrained", fit.theta), ("unconstrained", theta_ml)):
        y, _, _ = problem.trajectories(theta, dense)
        y = np.asarray(y)
        ax.plot(y[:, 0], y[:, 1], "--", color=colors[label], label=f"{label} GP reference (offline data)")
        x = runs[label]["x"][1]
        ax.plot(x[:, 0], x[:, 1], "-", color=colors[label], lw=1, alpha=0.8, label=f"ego ({label})")
    ax.set_aspect("equal")
    ax.set_xlabel("y₁ = x₁ [m]")
    ax.set_ylabel("y₂ = x₂ [m]")
    ax.set_title("Outputs: target, learned references, ego paths")
    ax.legend(fontsize=7, loc="upper right")

    fig2, axes = new_figure(2, 1, figsize=(8.0, 6.0), sharex=True)
    for label in ("constrained", "unconstrained"):
        t, u = runs[label]["u"]
        _, uref = runs[label]["uref"]
        for i, a in enumerate(axes[:, 0]):
            a.step(t, u[:, i], where="post", color=colors[label], label=f"applied ({label})")
            a.plot(t, uref[:, i], ":", color=colors[label], label=f"reference Ψ ({label})")
    for a, (lo, hi), name in zip(axes[:, 0], ((0.0, V_MAX), (-W_MAX, W_MAX)), ("u₁ speed [m/s]", "u₂ turn rate [rad/s]")):
        a.axhline(lo, color="k", lw=0.8, ls="--")
        a.axhline(hi, color="k", lw=0.8, ls="--", label="bounds U")
        a.set_ylabel(name)
    axes[0, 0].legend(fontsize=7, ncol=3)
    axes[1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title("Applied inputs and reference inputs vs the ego's bounds")

    fig3, axe = new_figure(1, 1, figsize=(8.0, 3.2))
    for label in ("constrained", "unconstrained"):
        t, x = runs[label]["x"]
        xr = runs[label]["ref"][1][:, :3]
        e = np.sqrt(np.sum((x[:, :2] - xr[:, :2]) ** 2, axis=1) + _wrap(x[:, 2] - xr[:, 2]) ** 2)
        axe[0, 0].semilogy(t, e, color=colors[label], label=label)
    axe[0, 0].set_xlabel("t [s]")
    axe[0, 0].set_ylabel("‖x − x_r‖ (m, rad)")
    axe[0, 0].set_title("State tracking error")
    axe[0, 0].legend()
    return {"unicycle_sync_outputs": fig1, "unicycle_sync_inputs": fig2, "unicycle_sync_tracking": fig3}


def main(argv=None):
    parser = make_parser(NAME, default_duration=24.0, description=__doc__)
    parser.add_argument("--solver", choices=("snopt", "ipopt"), default="snopt",
                        help="NLP solver of the constrained hyperparameter learning (default snopt)")
    parser.add_argument("--grid-points", type=int, default=121,
                        help="constraint grid points over t̄ = 1.2 T_p (default 121; violations are "
                             "always also measured on a 10x denser grid)")
    args = parser.parse_args(argv)
    if args.grid_points < 10:
        parser.error(f"--grid-points: expected at least 10, found {args.grid_points}")
    if args.duration <= 0:
        parser.error(f"--duration: expected a positive number of seconds, found {args.duration}")
    if args.meshcat:
        progress("--meshcat: this diagram has no geometry to show; see the PNG plots")
    progress("learning the target's path from noisy samples")
    data = learn(args.seed, args.solver, args.grid_points)
    fit, problem = data["fit"], data["problem"]
    figures = {
        "constrained_status": fit.status,
        "constrained_success": fit.success,
        "constrained_solver": fit.solver,
        "constrained_solver_status": fit.solver_status,
        "constrained_solve_s": fit.solve_time,
        "constrained_cost_evaluations": fit.cost_evaluations,
        "constrained_dense_violation": fit.dense_violations["max"],
        "unconstrained_fit_s": data["ml_time"],
        "neg_lml_constrained": fit.cost,
        "neg_lml_unconstrained": problem.cost_and_gradient(data["theta_ml"])[0],
        "period_constrained": float(problem.periods(fit.theta)[0]),
        "period_unconstrained": float(problem.periods(data["theta_ml"])[0]),
        "period_true": TARGET_PERIOD,
    }
    figures.update(reference_violations(problem, fit.theta, "constrained"))
    figures.update(reference_violations(problem, data["theta_ml"], "unconstrained"))
    runs = {}
    safe = (problem.y_box, problem.x_box, problem.u_box)
    for label, gps, bounds in (("constrained", fit.gps, safe), ("unconstrained", data["gps_ml"], None)):
        progress(f"closed loop with the {label} reference")
        runs[label] = closed_loop(gps, data, args.duration, args.seed, bounds, label)
        figures.update(summarise(runs[label], label))
    keys = ["tracking_rms_constrained", "tracking_rms_unconstrained", "violations_constrained",
            "violations_unconstrained"]
    ordered = {k: figures[k] for k in keys}
    ordered.update({k: v for k, v in figures.items() if k not in ordered})
    write_report(args.out, NAME, ordered, plots=plots(data, runs))
    return ordered


if __name__ == "__main__":
    main()
