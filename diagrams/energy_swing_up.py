"""Energy-based swing-up of the seed's two-link with learned energies, then LQR (issue 17 item 7).

Seed ``001_4e261a0bf7300cac.txt``, "Learning-based Optimal, Passivity- and Energy-based Control":
the L-GP's ``T̂`` and ``V̂`` drive an energy-shaping swing-up law
(:class:`drake_pigp.systems.energy.EnergyShapingController`: the shaped energy is pumped to the
model's upright energy ``V̂(q*)`` through joint 1, a spring-damper aligns joint 2; fully actuated)
that latches to Drake's LQR of the same model's linearisation at the upright ``q* = (π, 0)``.
The same law runs with three models, always on the TRUE plant:

* **exact** -- a ``MultibodyModel`` of the ground truth;
* **param** -- a ``MultibodyModel`` of the ±50 % two-link (masses ``(1.5, 0.5)``, lengths
  ``(1.5, 0.5)``, dampings ``(0.5, 1.5)``, as in ``diagrams.lgp_tracking``);
* **lgp** -- ``LagrangianGP.fit(..., prior=<param>, dissipation="viscous")`` on noisy samples that
  cover the swing: ``q ~ U[-π, π]²``, ``v ~ U[-6, 6]²``, ``vdot ~ U[-20, 20]²``, the true torque
  with noise ``N(0, 0.1²)`` and ``vdot`` with noise ``N(0, (π/180)²)``.

Ground truth: the unit two-link ``MultibodyPlant`` (continuous, error-controlled RK3).

Gains were tuned on starts drawn with seed 100 (:data:`TUNING_SEED`); the reported starts are
drawn with ``--seed`` (default 0): ``q0 ~ U[-0.3, 0.3]²``, ``v0 ~ U[-0.5, 0.5]²`` (near the bottom).

Figures (``--out DIR`` writes ``DIR/energy_swing_up.json`` and ``energy_swing_up.png``), per model
``m`` in ``exact, param, lgp``:

* ``success_rate_<m>``: fraction of starts with ``‖x̃‖ < 0.1`` over the last second
  (``x̃ = [wrap(q - q*); v]``);
* ``time_to_upright_median_<m>``: median over successes of the first time after which
  ``‖x̃‖ < 0.1`` holds to the end (s);
* ``final_error_median_<m>``: median over starts of ``‖x̃‖`` at the end (an L-GP's ``ĝ(q*)`` that
  misses the true holding torque leaves a static offset under the LQR);
* ``switch_rate_<m>``: fraction of starts where the LQR was switched in;
* ``energy_error_rms_<m>``: RMS over starts of the TRUE energy error ``E(x) - E(q*, 0)`` at the
  switch (or at the end, without a switch) [J];
* ``upright_energy_error_<m>``: ``[V̂(q*) - V̂(0)] - [V(q*) - V(0)]`` [J], the model's error in the
  energy the law aims at; ``lqr_closed_loop_max_real_<m>``: the largest real part of the
  eigenvalues of the TRUE plant's linearisation under the model's LQR gain.

    python -m diagrams.energy_swing_up --out out/energy_swing_up
"""

from __future__ import annotations

import numpy as np

from diagrams._common import Timer, make_parser, new_figure, progress, write_report

NAME = "energy_swing_up"
PRIOR = dict(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5))
Q_UP = np.array([np.pi, 0.0])
K_ENERGY, K_ALIGN, D_ALIGN = 0.3, 20.0, 3.0
SWITCH_LEVEL = 5.0
NUM_SAMPLES = 80
SIGMA_TAU = 0.1
SIGMA_ALPHA = np.pi / 180
NUM_STARTS = 20
TUNING_SEED = 100
SUCCESS_RADIUS = 0.1
ACCURACY = 1e-4


def draw_starts(num, seed):
    """``num`` starts near the bottom: ``q0 ~ U[-0.3, 0.3]²``, ``v0 ~ U[-0.5, 0.5]²``, (num, 4).

    Drawn from the stream ``(seed, 1)``, independent of the training data's stream ``seed``."""
    rng = np.random.default_rng((seed, 1))
    return np.hstack([rng.uniform(-0.3, 0.3, (num, 2)), rng.uniform(-0.5, 0.5, (num, 2))])


def collect_data(true_model, num, rng):
    """``num`` noisy samples ``(q, v, vdot, tau)`` over the swing (module docstring)."""
    q = rng.uniform(-np.pi, np.pi, (num, 2))
    v = rng.uniform(-6.0, 6.0, (num, 2))
    vdot = rng.uniform(-20.0, 20.0, (num, 2))
    tau = true_model.inverse_dynamics(q, v, vdot)[0]
    return (q, v, vdot + SIGMA_ALPHA * rng.standard_normal(vdot.shape),
            tau + SIGMA_TAU * rng.standard_normal(tau.shape))


def make_controller(model):
    """The swing-up law of the diagram (gains tuned on seed-100 starts)."""
    from drake_pigp.systems.energy import EnergyShapingController

    return EnergyShapingController(model, K_ENERGY, K_ALIGN, D_ALIGN, switch_level=SWITCH_LEVEL)


def build_loop(controller):
    """The true plant under ``controller``, logging the state and the mode at every step.

    Returns ``(simulator, plant, x_log, mode_log)``; reuse it for every start (state in Context).
    """
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import VectorLogSink

    from drake_pigp.plants import make_two_link_plant

    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    ctrl = builder.AddSystem(controller)
    builder.Connect(plant.get_state_output_port(), ctrl.GetInputPort("state"))
    builder.Connect(ctrl.GetOutputPort("tau"), plant.get_actuation_input_port())
    x_log = builder.AddSystem(VectorLogSink(4))
    builder.Connect(plant.get_state_output_port(), x_log.get_input_port())
    mode_log = builder.AddSystem(VectorLogSink(1))
    builder.Connect(ctrl.GetOutputPort("mode"), mode_log.get_input_port())
    simulator = Simulator(builder.Build())
    simulator.get_mutable_integrator().set_target_accuracy(ACCURACY)
    return simulator, plant, x_log, mode_log


def swing_up(loop, x0, duration):
    """One closed loop from ``x0``: ``{"t", "x" (4, m), "mode_t", "mode"}``."""
    simulator, plant, x_log, mode_log = loop
    context = simulator.get_mutable_context()
    fresh = simulator.get_system().CreateDefaultContext()  # mode 0, empty logs, t = 0
    context.SetTimeStateAndParametersFrom(fresh)
    x_log.FindMutableLog(context).Clear()
    mode_log.FindMutableLog(context).Clear()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context), x0)
    simulator.Initialize()
    simulator.AdvanceTo(duration)
    xl, ml = x_log.FindLog(context), mode_log.FindLog(context)
    return {"t": xl.sample_times().copy(), "x": xl.data().copy(),
            "mode_t": ml.sample_times().copy(), "mode": ml.data()[0].copy()}


def upright_error_norm(x):
    """``‖x̃‖`` per column of ``x`` (4, m)."""
    from drake_pigp.systems.energy import wrap_angle

    return np.linalg.norm(np.vstack([wrap_angle(x[:2] - Q_UP[:, None]), x[2:]]), axis=0)


def run_metrics(run, true_model):
    """``success``, ``time_to_upright``, ``switched``, ``energy_error`` of one run."""
    t, x = run["t"], run["x"]
    err = upright_error_norm(x)
    inside = err < SUCCESS_RADIUS
    success = bool(np.all(inside[t >= t[-1] - 1.0]))
    outside = np.flatnonzero(~inside)
    time_to_upright = float(t[outside[-1] + 1]) if success and outside.size else (0.0 if success else np.nan)
    switched = bool(run["mode"].max() > 0.5)
    k = int(np.searchsorted(t, run["mode_t"][np.argmax(run["mode"] > 0.5)])) if switched else t.size - 1
    k = min(k, t.size - 1)
    e_star = true_model.potential_energy(Q_UP)
    q, v = x[:2, k], x[2:, k]
    energy_error = true_model.kinetic_energy(q, v) + true_model.potential_energy(q) - e_star
    return {"success": success, "time_to_upright": time_to_upright, "switched": switched,
            "energy_error": float(energy_error)}


def lqr_true_max_real(controller, true_model):
    """Largest real part of eig(A - B K) of the TRUE plant's linearisation under the model's LQR."""
    from pydrake.systems.primitives import Linearize

    from drake_pigp.systems import LagrangianGPDynamics

    plant = LagrangianGPDynamics(true_model, hold_nonfinite_input=False)
    context = plant.CreateDefaultContext()
    context.SetContinuousState(np.r_[Q_UP, 0.0, 0.0])
    plant.get_input_port(0).FixValue(context, true_model.gravity(Q_UP))
    lin = Linearize(plant, context, input_port_index=plant.get_input_port(0).get_index(),
                    output_port_index=plant.get_output_port(0).get_index())
    return float(np.max(np.linalg.eigvals(lin.A() - lin.B() @ controller.K).real))


def run(seed=0, duration=15.0, num_starts=NUM_STARTS, num_samples=NUM_SAMPLES, restarts=2, maxiter=200):
    """Fit the L-GP, run the law with each model from the same starts; returns the raw results."""
    from drake_pigp.models import LagrangianGP
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    true_model = MultibodyModel(make_two_link_plant())
    prior_model = MultibodyModel(make_two_link_plant(**PRIOR))
    rng = np.random.default_rng(seed)
    progress(f"collecting {num_samples} noisy samples over the swing")
    data = collect_data(true_model, num_samples, rng)
    progress("fitting the L-GP (marginal likelihood, restarts) ...")
    with Timer() as fit_timer:
        lgp = LagrangianGP.fit(*data, prior=prior_model, dissipation="viscous", seed=seed,
                               restarts=restarts, maxiter=maxiter)
    progress(f"fitted in {fit_timer.seconds:.1f} s")
    models = {"exact": true_model, "param": prior_model, "lgp": lgp}
    starts = draw_starts(num_starts, seed)
    results = {"models": {}, "true_model": true_model, "fit_time_s": fit_timer.seconds,
               "duration": duration, "seed": seed, "num_samples": num_samples, "starts": starts}
    for key, model in models.items():
        with Timer() as timer:
            controller = make_controller(model)
            loop = build_loop(controller)
            runs = [swing_up(loop, x0, duration) for x0 in starts]
        progress(f"{key}: {len(runs)} swing-ups in {timer.seconds:.1f} s")
        results["models"][key] = {"model": model, "controller": controller, "runs": runs,
                                  "wall_s": timer.seconds}
    return results


def report(results):
    """The flat figures of the module docstring."""
    true_model = results["true_model"]
    v_true = true_model.potential_energy(Q_UP) - true_model.potential_energy(np.zeros(2))
    figures = {"seed": results["seed"], "num_starts": len(results["starts"]),
               "duration_s": results["duration"], "num_samples": results["num_samples"],
               "fit_time_s": results["fit_time_s"], "k_energy": K_ENERGY, "k_align": K_ALIGN,
               "d_align": D_ALIGN, "switch_level": SWITCH_LEVEL}
    for key, entry in results["models"].items():
        metrics = [run_metrics(r, true_model) for r in entry["runs"]]
        success = np.array([m["success"] for m in metrics])
        times = np.array([m["time_to_upright"] for m in metrics])[success]
        figures[f"success_rate_{key}"] = float(success.mean())
        figures[f"switch_rate_{key}"] = float(np.mean([m["switched"] for m in metrics]))
        figures[f"time_to_upright_median_{key}"] = float(np.median(times)) if times.size else None
        figures[f"final_error_median_{key}"] = float(np.median([upright_error_norm(r["x"][:, -1:])[0]
                                                                 for r in entry["runs"]]))
        figures[f"energy_error_rms_{key}"] = float(np.sqrt(np.mean([m["energy_error"] ** 2 for m in metrics])))
        model = entry["model"]
        v_hat = float(model.potential_energy(Q_UP)) - float(model.potential_energy(np.zeros(2)))
        figures[f"upright_energy_error_{key}"] = v_hat - v_true
        figures[f"lqr_closed_loop_max_real_{key}"] = lqr_true_max_real(entry["controller"], true_model)
        figures[f"wall_s_{key}"] = entry["wall_s"]
    return figures


def plot(results):
    """Upright error ``‖x̃‖`` and true energy error of every run, one column per model."""
    true_model = results["true_model"]
    e_star = true_model.potential_energy(Q_UP)
    keys = list(results["models"])
    fig, axes = new_figure(2, len(keys), sharex=True, sharey="row")
    for j, key in enumerate(keys):
        for r in results["models"][key]["runs"]:
            t, x = r["t"], r["x"]
            axes[0, j].semilogy(t, upright_error_norm(x), lw=0.7)
            energy = [true_model.kinetic_energy(x[:2, k], x[2:, k]) + true_model.potential_energy(x[:2, k])
                      for k in range(0, t.size, 5)]
            axes[1, j].plot(t[::5], np.asarray(energy) - e_star, lw=0.7)
        axes[0, j].axhline(SUCCESS_RADIUS, color="k", ls="--", lw=0.8)
        axes[0, j].set_title(key)
        axes[1, j].set_xlabel("t [s]")
    axes[0, 0].set_ylabel("‖x̃‖ to the upright")
    axes[1, 0].set_ylabel("E − E* (true) [J]")
    return {NAME: fig}


def main(argv=None):
    parser = make_parser(NAME, 15.0, __doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 starts, 30 samples, one short restart (tests)")
    args = parser.parse_args(argv)
    kwargs = dict(num_starts=2, num_samples=30, restarts=1, maxiter=50) if args.quick else {}
    results = run(seed=args.seed, duration=args.duration, **kwargs)
    figures = report(results)
    figures["quick"] = bool(args.quick)
    return write_report(args.out, NAME, figures, plot(results), title="energy-based swing-up")


if __name__ == "__main__":
    main()
