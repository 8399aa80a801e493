"""L-GP-based tracking control of the unit two-link (seed 001, "L-GP-based Tracking Control"),
and the structure-preserving controllers of Evangelisti, Della Santina & Hirche 2024.

Seed ``001_4e261a0bf7300cac.txt``: the augmented PD law (PD+, ``AugmentedPDController``)

    tau = M^(q) vdot_d + C^(q, v) v_d + g^(q) [+ tau^_f(q, v_d)] - K_p e - K_d edot

with ``K_p = K_d = 10 I`` tracks ``q_d(t) = pi/2 sin t`` on both joints from
``x0 = [pi/4, pi/4, 0, 0]`` for 20 s. The authors' study (issue 17) adds the projector-based PD+
(``ProjectorPDController``) and its variance-adaptive variant (``adaptive_gain``, the gain
``K(Sigma)`` on top of the same ``K_p = K_d = 10 I``, ``Sigma`` the L-GP's torque covariance at the
desired acceleration, sampled every ``GAIN_UPDATE_PERIOD`` = 10 ms and held; ``gain_mean_natvar_lgp``,
``gain_max_natvar_lgp``: the time mean and the maximum of its diagonal entries for ``t >= 10 s``);
every controller uses the same gains and the same L-GP fit. The closed loops (``RUNS``):
``parametric``/``lgp``/``exact`` (PD+ with each model, today's keys; ``pdp_param``, ``pdp_lgp``,
``exact`` in the comparison table), ``nat_param``, ``nat_lgp`` (projector PD+), ``natvar_lgp``
(variance-adaptive projector PD+). The models:

* **parametric** -- the two-link whose parameters are off by ±50 % (masses ``(1.5, 0.5)`` kg,
  lengths ``(1.5, 0.5)`` m, dampings ``(0.5, 1.5)`` N m s/rad), in closed form (:func:`prior_model`,
  the values of a ``MultibodyModel`` of that plant to round-off);
* **L-GP** -- ``LagrangianGP.fit(..., prior=<the parametric model>, dissipation="viscous")`` on
  ``D = 34`` noisy samples (``sigma_tau = 0.1 N m``, ``sigma_alpha = pi/180 rad/s^2``);
* **exact** -- a ``MultibodyModel`` of the ground truth (the best any model can do).

Ground truth: the unit two-link ``MultibodyPlant`` (m = 1 kg, l = 1 m uniform rods, g = 10,
joint damping 1 N m s/rad), continuous, simulated by Drake's error-controlled RK3.

Training data (what a robot logs on its first run): the same task executed once with the
parametric controller on the true plant; 34 samples equidistant over its first ``4 pi`` s, the
applied torque ``tau`` with noise ``N(0, 0.1^2)`` and the true acceleration ``vdot`` (from the
plant) with noise ``N(0, (pi/180)^2)``; ``q`` and ``v`` exact. The parametric controller leaves the
reference, so the samples cover a neighbourhood of the task, not the task itself.

Figures (``--out DIR`` writes ``DIR/lgp_tracking.json``): ``err_l2_*`` = RMS over time of
``||[e, edot]||`` for ``t >= 10 s`` (trapezoid over the per-step log), ``err_max_*`` its maximum, ``tau_rms_*``
the RMS torque norm (``tau_max_parametric/lgp/exact``: the maximum over the whole run, as before).
For the comparison, per controller ``c`` in ``COMPARISON`` and ``t >= 10 s``: ``err_l2_<c>`` (the
same RMS), ``tau_l2_<c>`` (RMS of ``||tau||``), ``tau_max_<c>`` (``tau_max_ss_<c>``; for ``exact``
only ``tau_max_ss_exact``, since ``tau_max_exact`` keeps its whole-run meaning), ``tau_mean_<c>``,
``e_max_<c>``, ``e_mean_<c>``, ``de_max_<c>``, ``de_mean_<c>`` (time means of ``||e||``,
``||edot||``), and ``err_l2int_<c>``, ``tau_l2int_<c>``: ``sqrt(integral ||.||^2 dt)``, the
authors' "L2" (their table's figures). The error bound at work (``bound_*``, :func:`tracking_bound`):
``LagrangianGP.torque_error_bound`` (seed 001's uniform bound, ``delta = 0.05``) on one period of
the reference gives ``bound_delta_tau_lgp``; :func:`drake_pigp.models.error_bound.tracking_error_bound`
turns it into an envelope and an ultimate bound (``bound_ultimate_lgp``) on ``||[e, edot]||`` of
the L-GP PD+ loop; ``bound_inside_fraction`` is the fraction of ``t >= 10 s`` its measured error
spends inside the envelope. ``delta_tau_max_lgp`` is the L-GP's actual torque error on that grid
(against the truth), the same for the parametric model gives a deterministic bound
(``bound_ultimate_parametric``, ``bound_inside_fraction_parametric``).
``realtime_factor`` = simulated time / wall time of the L-GP closed loop
(timed without visualisation; ``--meshcat`` replays the L-GP loop afterwards as a recording;
``realtime_factor_natvar_lgp`` the same for the variance-adaptive loop, "the" real-time factor
of issue 17;
``realtime_factor_cpu`` uses the process CPU time instead, robust to a shared machine;
``steps_<key>``, ``derivative_evaluations_<key>`` (= evaluations of the controller's law) and
``us_per_derivative_cpu_<key>``: the integrator's work and its CPU cost per evaluation, per loop),
the fit time and the models' errors against the ground truth along the reference
(``model_tau_rms_*`` N m, ``mass_rel_err_*`` relative Frobenius, ``gravity_rms_*`` N m).

The script reads as scenario (the reference, the true and the ±50 % plant, :func:`collect_data`),
:func:`run` (fit, closed loops), :func:`report` (figures) and :func:`plot`.

    python -m diagrams.lgp_tracking --out out/lgp_tracking
"""

from __future__ import annotations

import time

import numpy as np

from diagrams._common import Timer, make_parser, new_figure, progress, start_meshcat, write_report
from drake_pigp.metrics import time_rms

NAME = "lgp_tracking"
AMPLITUDE = np.pi / 2
X0 = np.array([np.pi / 4, np.pi / 4, 0.0, 0.0])
KP = KD = 10.0
NUM_SAMPLES = 34
SIGMA_TAU = 0.1
SIGMA_ALPHA = np.pi / 180
DATA_HORIZON = 4 * np.pi
PRIOR = dict(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5))
METRIC_START = 10.0
GAIN_UPDATE_PERIOD = 0.01  # s: the variance-adaptive gain K(Sigma) is sampled at 100 Hz and held
BOUND_DELTA = 0.05  # failure probability of the uniform error bound
BOUND_GRID = 200  # reference points (one period) the bound is evaluated on = its covering number
# closed loop -> (controller, model); the first three are today's runs (PD+ with each model)
RUNS = {"parametric": ("pdp", "parametric"), "lgp": ("pdp", "lgp"), "exact": ("pdp", "exact"),
        "nat_param": ("nat", "parametric"), "nat_lgp": ("nat", "lgp"), "natvar_lgp": ("natvar", "lgp")}
# the comparison table's names (issue 17) -> closed loop
COMPARISON = {"pdp_param": "parametric", "pdp_lgp": "lgp", "nat_param": "nat_param",
              "nat_lgp": "nat_lgp", "natvar_lgp": "natvar_lgp", "exact": "exact"}


def reference(t, omega=1.0):
    """``(q_d, v_d, vdot_d)`` of ``q_d = pi/2 sin(omega t)`` on both joints; ``t`` scalar or (m,)."""
    t = np.asarray(t, dtype=float)
    s, c = np.sin(omega * t)[..., None] * np.ones(2), np.cos(omega * t)[..., None] * np.ones(2)
    return AMPLITUDE * s, AMPLITUDE * omega * c, -AMPLITUDE * omega ** 2 * s


def prior_model():
    """The parametric model of the study (module docstring: the two-link with its parameters off by
    ±50 %, ``PRIOR``), also the L-GP's prior: the closed-form :class:`~drake_pigp.models.TwoLinkModel`
    (the same values as ``MultibodyModel(make_two_link_plant(**PRIOR))`` to round-off, a few flops per
    call, and what lets the compiled L-GP fuse the projector law into one call). One constructor for
    this diagram and :mod:`diagrams.tracking_frequency_sweep`, so both are the same study."""
    from drake_pigp.models import TwoLinkModel

    return TwoLinkModel(**PRIOR)


def add_sine_reference(builder, omega=1.0):
    """``q_d = pi/2 sin(omega t)`` on both joints from Drake's ``Sine`` (C++; the values of
    :func:`reference`): returns ``(desired_state port [q_d; v_d], desired_acceleration port)``."""
    from pydrake.systems.primitives import Multiplexer, Sine

    sine = builder.AddSystem(Sine(np.full(2, AMPLITUDE), np.full(2, float(omega)), np.zeros(2)))
    mux = builder.AddSystem(Multiplexer([2, 2]))
    builder.Connect(sine.get_output_port(0), mux.get_input_port(0))  # a sin(w t)
    builder.Connect(sine.get_output_port(1), mux.get_input_port(1))  # a w cos(w t)
    return mux.get_output_port(0), sine.get_output_port(2)  # -a w^2 sin(w t)


def make_controller(kind, model, gain_update_period=GAIN_UPDATE_PERIOD):
    """``"pdp"`` (augmented PD / PD+), ``"nat"`` (projector PD+), ``"natvar"`` (variance-adaptive
    projector PD+, its gain ``K(Sigma)`` sampled every ``gain_update_period`` s and held; None: in
    every evaluation of the law, the source's static law), all with ``K_p = K_d = 10 I``."""
    from drake_pigp.systems import AugmentedPDController, ProjectorPDController

    if kind == "pdp":
        return AugmentedPDController(model, KP, KD)
    if kind == "nat":
        return ProjectorPDController(model, KP, KD)
    if kind == "natvar":
        return ProjectorPDController(model, KP, KD, adaptive_gain=True, variance_at="desired",
                                     gain_update_period=gain_update_period)
    raise ValueError(f"kind: expected 'pdp', 'nat' or 'natvar', found {kind!r}")


def closed_loop(model, duration, *, controller="pdp", meshcat=None, accuracy=1e-4, omega=1.0, x0=X0,
                gain_update_period=GAIN_UPDATE_PERIOD):
    """Simulate the ``controller`` loop (:func:`make_controller`) with ``model`` on the true plant.

    The state is logged at every integrator step (so logging forces no extra step boundaries);
    the torque is recomputed from the logged states with the controller's own ``control_law``
    after the run, so the timed ``AdvanceTo`` contains only the closed loop itself.

    Returns a dict with ``t`` (m,), ``x`` (4, m), ``tau`` (2, m), ``wall`` (s of ``AdvanceTo``),
    ``steps``, ``derivative_evaluations`` and the controller's non-finite input count.
    """
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import VectorLogSink

    from drake_pigp.plants import make_two_link_plant

    builder = DiagramBuilder()
    plant = make_two_link_plant(builder=builder) if meshcat is not None else \
        builder.AddSystem(make_two_link_plant())
    ctrl = builder.AddSystem(make_controller(controller, model, gain_update_period))
    desired_state, desired_acceleration = add_sine_reference(builder, omega)
    builder.Connect(plant.get_state_output_port(), ctrl.GetInputPort("state"))
    builder.Connect(desired_state, ctrl.GetInputPort("desired_state"))
    builder.Connect(desired_acceleration, ctrl.GetInputPort("desired_acceleration"))
    builder.Connect(ctrl.GetOutputPort("tau"), plant.get_actuation_input_port())
    x_log = builder.AddSystem(VectorLogSink(4))  # publish_period 0: every integrator step
    builder.Connect(plant.get_state_output_port(), x_log.get_input_port())
    gain_log = None
    if ctrl.HasOutputPort("gain") and getattr(ctrl, "gain_update_period", None) is not None:
        gain_log = builder.AddSystem(VectorLogSink(4))  # the held K(Sigma), for the torque afterwards
        builder.Connect(ctrl.GetOutputPort("gain"), gain_log.get_input_port())
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        MeshcatVisualizer.AddToBuilder(builder, builder.GetSubsystemByName("scene_graph"), meshcat)
    diagram = builder.Build()

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context), np.asarray(x0, dtype=float))
    integrator = simulator.get_mutable_integrator()
    integrator.set_target_accuracy(accuracy)
    simulator.Initialize()
    if meshcat is not None:
        meshcat.StartRecording()
    start, cpu_start = time.perf_counter(), time.process_time()
    simulator.AdvanceTo(duration)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    if meshcat is not None:
        meshcat.StopRecording()
        meshcat.PublishRecording()
    log = x_log.FindLog(context)
    t, x = log.sample_times().copy(), log.data().copy()
    q_d, v_d, vdot_d = reference(t, omega)
    gains = [None] * t.size
    if gain_log is not None:
        g_log = gain_log.FindLog(context)
        gains = [np.interp(t, g_log.sample_times(), row) for row in g_log.data()]
        gains = [np.array([row[k] for row in gains]).reshape(2, 2) for k in range(t.size)]
    tau = np.stack([ctrl.control_law(x[:, k], np.r_[q_d[k], v_d[k]], vdot_d[k], *([gains[k]] if gain_log else []))
                    for k in range(t.size)], axis=1)
    return {"t": t, "x": x, "tau": tau, "wall": wall, "cpu": cpu, "omega": float(omega),
            "steps": integrator.get_num_steps_taken(),
            "derivative_evaluations": integrator.get_num_derivative_evaluations(),
            "nonfinite": ctrl.nonfinite_count(ctrl.GetMyContextFromRoot(context)),
            "gain": None if gain_log is None else np.stack([g.reshape(-1) for g in gains], axis=1)}


def collect_data(true_model, prior_model, rng):
    """34 noisy samples of the parametric controller's run on the true plant (module docstring)."""
    run = closed_loop(prior_model, DATA_HORIZON, accuracy=1e-6)
    t_s = np.linspace(0.0, DATA_HORIZON, NUM_SAMPLES, endpoint=False)
    # Per-step log (steps of a few ms): interpolate the state at the sample times (an error far
    # below the noise); the applied torque is the controller's law at that state and vdot the
    # true plant's response to it, so each (q, v, vdot, tau) is exact physics.
    x = np.stack([np.interp(t_s, run["t"], row) for row in run["x"]], axis=1)
    q, v = x[:, :2], x[:, 2:]
    ctrl_model = prior_model
    q_d, v_d, vdot_d = reference(t_s)
    from drake_pigp.systems import AugmentedPDController

    law = AugmentedPDController(ctrl_model, KP, KD).control_law
    tau = np.stack([law(x[k], np.r_[q_d[k], v_d[k]], vdot_d[k]) for k in range(NUM_SAMPLES)])
    vdot = true_model.forward_dynamics(q, v, tau)
    return (q, v, vdot + SIGMA_ALPHA * rng.standard_normal(vdot.shape),
            tau + SIGMA_TAU * rng.standard_normal(tau.shape))


def model_errors(model, true_model, num=200):
    """Torque RMS (N m), relative mass-matrix error and gravity RMS along the reference.

    The model torque is ``M vdot + C v + g + tau_f`` from the protocol pieces (no covariance).
    """
    t = np.linspace(0.0, 2 * np.pi, num, endpoint=False)
    q, v, vdot = reference(t)
    tau_true = true_model.inverse_dynamics(q, v, vdot)[0]
    ev = model.compile() if callable(getattr(model, "compile", None)) else model
    M_hat = np.stack([ev.mass_matrix(x) for x in q])
    g_hat = np.stack([ev.gravity(x) for x in q])
    tau_hat = np.stack([M_hat[k] @ vdot[k] + ev.bias_term(q[k], v[k]) + g_hat[k]
                        + ev.dissipation(q[k], v[k]) for k in range(num)])
    M_true = true_model.mass_matrix(q)
    return {
        "tau_rms": float(np.sqrt(np.mean(np.sum((tau_hat - tau_true) ** 2, axis=1)))),
        "mass_rel_err": float(np.linalg.norm(M_hat - M_true) / np.linalg.norm(M_true)),
        "gravity_rms": float(np.sqrt(np.mean(np.sum((g_hat - true_model.gravity(q)) ** 2, axis=1)))),
    }


def tracking_metrics(run, metric_start=METRIC_START):
    """``||[e, edot]||`` over time; L2 (time RMS) and max for ``t >= metric_start`` (or the second half)."""
    t, x = run["t"], run["x"]
    q_d, v_d, _ = reference(t, run.get("omega", 1.0))
    err = np.vstack([x[:2] - q_d.T, x[2:] - v_d.T])
    norm = np.linalg.norm(err, axis=0)
    late = t >= min(metric_start, 0.5 * t[-1])
    tau_norm = np.linalg.norm(run["tau"], axis=0)
    e_norm, de_norm = np.linalg.norm(err[:2], axis=0), np.linalg.norm(err[2:], axis=0)
    tl, span = t[late], t[late][-1] - t[late][0]

    def time_mean(y):
        return float(np.trapezoid(y[late], tl) / span) if span > 0 else float(y[late].mean())

    def l2int(y):  # the authors' "L2": sqrt(integral y^2 dt)
        return float(np.sqrt(np.trapezoid(y[late] ** 2, tl)))

    return {"err_norm": norm, "err_l2": time_rms(tl, norm[late]),
            "err_max": float(norm[late].max()), "tau_rms": time_rms(tl, tau_norm[late]),
            "tau_max": float(tau_norm.max()), "metric_start": float(tl[0]),
            "tau_norm": tau_norm, "tau_max_ss": float(tau_norm[late].max()), "tau_mean": time_mean(tau_norm),
            "e_max": float(e_norm[late].max()), "e_mean": time_mean(e_norm),
            "de_max": float(de_norm[late].max()), "de_mean": time_mean(de_norm),
            "err_l2int": l2int(norm), "tau_l2int": l2int(tau_norm)}


def tracking_bound(lgp, prior_model, true_model, run):
    """The error bound at work (module docstring): seed 001's torque bound -> a tracking bound.

    ``Δ̄`` = the maximum over ``BOUND_GRID`` points of one period of the reference of
    ``lgp.torque_error_bound(q_d, v_d, vdot_d, delta=BOUND_DELTA)`` (jointly on those points with
    probability ``1 - δ``; ``d = 0``: the Lipschitz terms off the grid and the feed-forward's
    change between the reference and the closed-loop state are neglected, see
    :func:`~drake_pigp.models.error_bound.tracking_error_bound`). The plant's constants: ``λ_m``,
    ``λ_M`` of the true inertia and ``k_c`` (``‖C(q, v)‖ ≤ k_c ‖v‖``) on a grid of ``q``, ``k_C =
    k_c v̄`` with ``v̄`` the largest ``‖v‖`` of the L-GP PD+ loop (the region, checked a posteriori),
    the plant's joint damping ``D`` added to ``K_d``. Returns ``{"lgp": bound, "parametric":
    bound, "delta_tau": {...}, "constants": {...}}`` with the parametric model's *measured* error
    on the grid as its ``Δ̄`` (a deterministic bound).
    """
    from drake_pigp.models.error_bound import coriolis_gain, mass_matrix_bounds, tracking_error_bound

    t = np.linspace(0.0, 2 * np.pi, BOUND_GRID, endpoint=False)
    q_d, v_d, vdot_d = reference(t)
    bounds = lgp.torque_error_bound(q_d, v_d, vdot_d, delta=BOUND_DELTA)
    tau_true = true_model.inverse_dynamics(q_d, v_d, vdot_d)[0]
    ev = lgp.compile()
    tau_lgp = np.asarray(ev.torque_mean(q_d, v_d, vdot_d))
    tau_par = np.asarray(prior_model.inverse_dynamics(q_d, v_d, vdot_d)[0])
    g1, g2 = np.meshgrid(np.linspace(-np.pi, np.pi, 9), np.linspace(-np.pi, np.pi, 37), indexing="ij")
    q_grid = np.stack([g1.ravel(), g2.ravel()], axis=1)
    lm, lM = mass_matrix_bounds(true_model, q_grid)
    kc = coriolis_gain(true_model, q_grid)
    v_max = float(np.linalg.norm(run["x"][2:], axis=0).max())
    damping = np.stack([true_model.dissipation(np.zeros(2), u) for u in np.eye(2)], axis=1)
    damping = 0.5 * (damping + damping.T)
    kp, kd = KP * np.eye(2), KD * np.eye(2) + damping
    delta = {"lgp": float(np.max(bounds)),
             "lgp_actual": float(np.linalg.norm(tau_lgp - tau_true, axis=1).max()),
             "parametric_actual": float(np.linalg.norm(tau_par - tau_true, axis=1).max())}
    return {"lgp": tracking_error_bound(delta["lgp"], kp, kd, lm, lM, kc * v_max),
            "parametric": tracking_error_bound(delta["parametric_actual"], kp, kd, lm, lM, kc * v_max),
            "delta_tau": delta, "constants": {"mass_min": lm, "mass_max": lM, "coriolis_gain": kc,
                                              "v_max": v_max}}


def inside_fraction(bound, run, metrics):
    """The fraction of ``t >= METRIC_START`` that ``||[e, edot]||`` spends inside ``bound``'s envelope."""
    t, norm = run["t"], metrics["err_norm"]
    envelope = bound.envelope(t, norm[0])
    late = t >= metrics["metric_start"]
    inside = (norm <= envelope).astype(float)
    span = t[late][-1] - t[late][0]
    return float(np.trapezoid(inside[late], t[late]) / span) if span > 0 else float(inside[late].mean())


def plot(runs, metrics):
    """``{file stem: figure}``: joint angles, tracking-error norm, torques of the PD+ family (the
    three models), the projector family's error and torque norms, the error bound at work."""
    figures = _plot_projector_family(runs, metrics)
    figures.update(_plot_bound(runs, metrics))
    runs = {key: runs[key] for key in ("parametric", "lgp", "exact")}
    colors = {"parametric": "tab:red", "lgp": "tab:blue", "exact": "tab:green"}
    styles = {"parametric": dict(lw=1.2), "lgp": dict(lw=2.2, alpha=0.8),
              "exact": dict(lw=1.0, ls="--")}
    labels = {"parametric": "parametric PD (±50 %)", "lgp": "L-GP PD", "exact": "exact-model PD"}
    t = runs["exact"]["t"]
    q_d = reference(t)[0]
    fig_q, ax = new_figure(2, 1, figsize=(8, 5), sharex=True)
    for j in range(2):
        ax[j, 0].plot(t, q_d[:, j], color="k", ls=":", lw=1.5, label="reference $q_d$")
        for key, run in runs.items():
            ax[j, 0].plot(run["t"], run["x"][j], color=colors[key], label=labels[key], **styles[key])
        ax[j, 0].set_ylabel(f"$q_{j + 1}$ [rad]")
    ax[1, 0].legend(loc="upper center", bbox_to_anchor=(0.5, -0.3), ncol=4, fontsize=8)
    ax[1, 0].set_xlabel("t [s]")
    ax[0, 0].set_title("Joint angles: augmented PD, $K_p = K_d = 10 I$")

    fig_e, ax = new_figure(1, 1, figsize=(8, 3.5))
    for key, run in runs.items():
        ax[0, 0].semilogy(run["t"], np.maximum(metrics[key]["err_norm"], 1e-12), color=colors[key],
                          label=f"{labels[key]}: L2(t≥10) = {metrics[key]['err_l2']:.3g}")
    ax[0, 0].axvline(metrics["exact"]["metric_start"], color="gray", ls=":", lw=1)
    ax[0, 0].set_xlabel("t [s]")
    ax[0, 0].set_ylabel(r"$\|[e, \dot e]\|$")
    ax[0, 0].legend(fontsize=8)
    ax[0, 0].set_title("Tracking error norm")

    fig_u, ax = new_figure(3, 1, figsize=(8, 7), sharex=True)
    for j in range(2):
        for key, run in runs.items():
            ax[j, 0].plot(run["t"], run["tau"][j], color=colors[key], label=labels[key], **styles[key])
        ax[j, 0].set_ylabel(rf"$\tau_{j + 1}$ [N m]")
    ax[0, 0].set_title("Joint torques")
    t_ex, tau_ex = runs["exact"]["t"], runs["exact"]["tau"]
    for key in ("parametric", "lgp"):
        run = runs[key]
        tau_i = np.stack([np.interp(t_ex, run["t"], row) for row in run["tau"]])
        ax[2, 0].semilogy(t_ex, np.maximum(np.linalg.norm(tau_i - tau_ex, axis=0), 1e-6),
                          color=colors[key], label=labels[key], **styles[key])
    ax[2, 0].set_ylabel(r"$\|\tau - \tau_{exact}\|$ [N m]")
    ax[2, 0].set_xlabel("t [s]")
    ax[2, 0].legend(loc="upper center", bbox_to_anchor=(0.5, -0.3), ncol=3, fontsize=8)
    figures.update({"lgp_tracking_angles": fig_q, "lgp_tracking_error": fig_e, "lgp_tracking_torque": fig_u})
    return figures


FAMILY_LABELS = {"exact": "exact-model PD+", "nat_param": "projector PD+, parametric (±50 %)",
                 "nat_lgp": "projector PD+, L-GP", "natvar_lgp": "variance-adaptive projector PD+, L-GP",
                 "lgp": "PD+, L-GP (for reference)"}
FAMILY_COLORS = {"exact": "tab:green", "nat_param": "tab:red", "nat_lgp": "tab:blue",
                 "natvar_lgp": "tab:purple", "lgp": "tab:gray"}


def _plot_projector_family(runs, metrics):
    fig, ax = new_figure(3, 1, figsize=(8, 8), sharex=True)
    for key, label in FAMILY_LABELS.items():
        run, m = runs[key], metrics[key]
        style = dict(color=FAMILY_COLORS[key], lw=1.0 if key in ("exact", "lgp") else 1.6,
                     ls="--" if key in ("exact", "lgp") else "-")
        q_d, v_d, _ = reference(run["t"])
        ax[0, 0].semilogy(run["t"], np.maximum(np.linalg.norm(run["x"][:2] - q_d.T, axis=0), 1e-12), **style,
                          label=f"{label}: e_mean = {m['e_mean']:.3g}")
        ax[1, 0].semilogy(run["t"], np.maximum(np.linalg.norm(run["x"][2:] - v_d.T, axis=0), 1e-12), **style)
        ax[2, 0].plot(run["t"], m["tau_norm"], **style, label=f"{label}: L2 = {m['tau_rms']:.3g}")
    for axis in ax[:, 0]:
        axis.axvline(metrics["exact"]["metric_start"], color="gray", ls=":", lw=1)
    ax[0, 0].set_ylabel(r"$\|e\|$ [rad]")
    ax[1, 0].set_ylabel(r"$\|\dot e\|$ [rad/s]")
    ax[2, 0].set_ylabel(r"$\|\tau\|$ [N m]")
    ax[2, 0].set_xlabel("t [s]")
    ax[0, 0].legend(fontsize=7)
    ax[2, 0].legend(fontsize=7)
    ax[0, 0].set_title("Projector-based PD+ (Evangelisti, Della Santina & Hirche 2024), $K_p = K_d = 10 I$")
    return {"lgp_tracking_projector": fig}


def _plot_bound(runs, metrics):
    bound = metrics["bound"]
    fig, ax = new_figure(1, 1, figsize=(8, 3.8))
    for key, color, label in (("lgp", "tab:blue", "L-GP"), ("parametric", "tab:red", "parametric (±50 %)")):
        run, norm = runs[key], metrics[key]["err_norm"]
        envelope = bound[key].envelope(run["t"], norm[0])
        ax[0, 0].semilogy(run["t"], norm, color=color, label=rf"PD+ {label}: measured $\|[e, \dot e]\|$")
        ax[0, 0].semilogy(run["t"], envelope, color=color, ls="--",
                          label=f"its guaranteed envelope (ultimate {bound[key].ultimate:.3g})")
    ax[0, 0].axvline(metrics["exact"]["metric_start"], color="gray", ls=":", lw=1)
    ax[0, 0].set_xlabel("t [s]")
    ax[0, 0].set_ylabel(r"$\|[e, \dot e]\|$")
    ax[0, 0].legend(fontsize=7)
    ax[0, 0].set_title(rf"The error bound at work: L-GP $\bar\Delta\tau$ = {bound['lgp'].delta_tau:.3g} N m "
                       f"(δ = {BOUND_DELTA}), parametric: its measured {bound['parametric'].delta_tau:.3g} N m")
    return {"lgp_tracking_bound": fig}





def run(duration, seed, *, restarts=3, maxiter=200, accuracy=1e-4, meshcat=None):
    """Collect the data, fit the L-GP, close each loop of ``RUNS``; returns a dict of results.

    ``models``: ``{"parametric", "lgp" (compiled), "exact"}``, ``lgp`` the fitted model, ``runs``:
    each closed loop (:func:`closed_loop`), ``fit_time_s``, ``true_model``, ``prior_model``. With ``meshcat`` the L-GP loop is
    replayed afterwards as a recording.
    """
    from drake_pigp.models import LagrangianGP
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    rng = np.random.default_rng(seed)
    true_model = MultibodyModel(make_two_link_plant())
    prior = prior_model()

    progress(f"collecting {NUM_SAMPLES} noisy samples from the parametric controller's run")
    q, v, vdot, tau = collect_data(true_model, prior, rng)
    progress("fitting the L-GP (marginal likelihood, restarts) ...")
    with Timer() as fit_timer:
        lgp = LagrangianGP.fit(q, v, vdot, tau, prior=prior, dissipation="viscous",
                               seed=seed, restarts=restarts, maxiter=maxiter)
    progress(f"fitted in {fit_timer.seconds:.1f} s: {lgp}")
    models = {"parametric": prior, "lgp": lgp.compile(), "exact": true_model}
    runs = {}
    for key, (kind, model_key) in RUNS.items():
        progress(f"closed loop {key} ({kind} with the {model_key} model) for {duration:g} s ...")
        runs[key] = closed_loop(models[model_key], duration, controller=kind, accuracy=accuracy)
        progress(f"  {key}: wall {runs[key]['wall']:.2f} s, "
                 f"{runs[key]['derivative_evaluations']} derivative evaluations")
    if meshcat is not None:
        progress("replaying the L-GP loop in meshcat (recording) ...")
        closed_loop(models["lgp"], duration, accuracy=accuracy, meshcat=meshcat)
        import sys

        if sys.stdin.isatty():
            input(f"meshcat recording at {meshcat.web_url()} -- press Enter to exit ")
    return {"duration": duration, "seed": seed, "true_model": true_model, "prior_model": prior,
            "lgp": lgp, "models": models, "runs": runs, "fit_time_s": fit_timer.seconds,
            "meshcat": meshcat is not None}


def report(results):
    """The flat figures (module docstring) and the per-run tracking metrics: ``(figures, metrics)``."""
    duration, runs = results["duration"], results["runs"]
    figures = {"duration_s": duration, "seed": results["seed"], "num_samples": NUM_SAMPLES,
               "fit_time_s": results["fit_time_s"]}
    for key, model in results["models"].items():
        for name, value in model_errors(model, results["true_model"]).items():
            figures[f"model_{name}_{key}"] = value
    metrics = {key: tracking_metrics(run) for key, run in runs.items()}
    for key in ("parametric", "lgp", "exact"):  # today's keys, today's meaning
        for name in ("err_l2", "err_max", "tau_rms", "tau_max"):
            figures[f"{name}_{key}"] = metrics[key][name]
    for c, key in COMPARISON.items():  # issue 17's table, t >= 10 s
        m = metrics[key]
        for name, value in (("err_l2", m["err_l2"]), ("tau_l2", m["tau_rms"]), ("tau_max_ss", m["tau_max_ss"]),
                            ("tau_mean", m["tau_mean"]), ("e_max", m["e_max"]), ("e_mean", m["e_mean"]),
                            ("de_max", m["de_max"]), ("de_mean", m["de_mean"]),
                            ("err_l2int", m["err_l2int"]), ("tau_l2int", m["tau_l2int"])):
            figures[f"{name}_{c}"] = value
        if c != "exact":  # tau_max_exact keeps today's whole-run meaning
            figures[f"tau_max_{c}"] = m["tau_max_ss"]
    gain, t_nv = runs["natvar_lgp"]["gain"], runs["natvar_lgp"]["t"]
    if gain is not None:
        late = t_nv >= metrics["natvar_lgp"]["metric_start"]
        diag = gain[[0, 3]][:, late]
        figures["gain_mean_natvar_lgp"] = float(np.trapezoid(diag.mean(axis=0), t_nv[late]) / (t_nv[late][-1] - t_nv[late][0]))
        figures["gain_max_natvar_lgp"] = float(diag.max())
    bound = tracking_bound(results["lgp"], results["prior_model"], results["true_model"], runs["lgp"])
    metrics["bound"] = bound
    figures["bound_delta"] = BOUND_DELTA
    figures["bound_delta_tau_lgp"] = bound["delta_tau"]["lgp"]
    figures["delta_tau_max_lgp"] = bound["delta_tau"]["lgp_actual"]
    figures["delta_tau_max_parametric"] = bound["delta_tau"]["parametric_actual"]
    figures["bound_ultimate_lgp"] = bound["lgp"].ultimate
    figures["bound_ultimate_parametric"] = bound["parametric"].ultimate
    figures["bound_over_delta_tau"] = bound["lgp"].ultimate / max(bound["lgp"].delta_tau, 1e-300)
    figures["bound_inside_fraction"] = inside_fraction(bound["lgp"], runs["lgp"], metrics["lgp"])
    figures["bound_inside_fraction_parametric"] = inside_fraction(bound["parametric"], runs["parametric"],
                                                                  metrics["parametric"])
    for name, value in bound["constants"].items():
        figures[f"bound_{name}"] = value
    figures["metric_start_s"] = metrics["exact"]["metric_start"]
    lgp_run = runs["lgp"]
    figures["realtime_factor"] = duration / lgp_run["wall"]
    # CPU-time version: the machine is shared, so wall time includes waiting for a core.
    figures["realtime_factor_cpu"] = duration / max(lgp_run["cpu"], 1e-9)
    figures["realtime_factor_parametric"] = duration / runs["parametric"]["wall"]
    figures["realtime_factor_exact"] = duration / runs["exact"]["wall"]
    for key in ("nat_param", "nat_lgp", "natvar_lgp"):
        figures[f"realtime_factor_{key}"] = duration / runs[key]["wall"]
    figures["realtime_factor_cpu_natvar_lgp"] = duration / max(runs["natvar_lgp"]["cpu"], 1e-9)
    figures["lgp_loop_us_per_derivative"] = 1e6 * lgp_run["wall"] / lgp_run["derivative_evaluations"]
    for key, run in runs.items():  # where a loop's time goes: how many law evaluations, at what CPU cost
        figures[f"steps_{key}"] = run["steps"]
        figures[f"derivative_evaluations_{key}"] = run["derivative_evaluations"]
        figures[f"us_per_derivative_cpu_{key}"] = 1e6 * run["cpu"] / max(run["derivative_evaluations"], 1)
    figures["err_ratio_lgp_over_parametric"] = metrics["lgp"]["err_l2"] / metrics["parametric"]["err_l2"]
    figures["meshcat"] = bool(results["meshcat"])
    figures["nonfinite_inputs"] = sum(run["nonfinite"] for run in runs.values())
    return figures, metrics


def main(argv=None):
    parser = make_parser(NAME, default_duration=20.0, description=__doc__)
    parser.add_argument("--accuracy", type=float, default=1e-4,
                        help="RK3 target accuracy of the closed loops (default 1e-4)")
    parser.add_argument("--restarts", type=int, default=3,
                        help="L-GP marginal-likelihood restarts (default 3)")
    parser.add_argument("--maxiter", type=int, default=200,
                        help="L-BFGS-B iterations per restart (default 200)")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration: expected > 0, found {args.duration}")

    import jax

    jax.config.update("jax_enable_x64", True)
    meshcat = start_meshcat() if args.meshcat else None
    results = run(args.duration, args.seed, restarts=args.restarts, maxiter=args.maxiter,
                  accuracy=args.accuracy, meshcat=meshcat)
    figures, metrics = report(results)
    write_report(args.out, NAME, figures, plots=plot(results["runs"], metrics),
                 title="L-GP tracking control (seed 001): PD+, projector PD+, variance-adaptive projector PD+, two-link")
    return figures


if __name__ == "__main__":
    main()
