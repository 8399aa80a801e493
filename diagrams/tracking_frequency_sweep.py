"""Closed-loop Monte-Carlo over the reference frequency (issue 17 item 6; the authors' study).

Evangelisti, Della Santina & Hirche 2024 (public code ``two_link/tl_monte_carlo.m``): the unit
two-link tracks ``q_d = pi/2 sin(omega t)`` on both joints from random starts
``x0 ~ pi/4 U[-1, 1]^4``, for four reference periods; the metrics are taken after two. The
controllers and the L-GP are those of :mod:`diagrams.lgp_tracking` (same gains ``K_p = K_d = 10 I``,
the same fit for every job): ``pdp_param``, ``pdp_lgp``, ``nat_param``, ``nat_lgp``,
``natvar_lgp`` (``CONTROLLERS``). One difference, for cost: ``natvar_lgp`` evaluates its gain
``K(Sigma)`` in every evaluation of the law, as the authors' static law does
(``GAIN_UPDATE_PERIOD = None``), where :mod:`diagrams.lgp_tracking` samples it every 10 ms and holds
it. The sampling's events end an integrator step every 10 ms, and at low ``omega``, where RK3
otherwise takes longer steps, that multiplies the steps and the cost of the study's longest jobs
(the figures, measured, are in the README); the two give the same tracking error to well below the
spread over the starts.

One job = one closed loop ``(omega, controller, seed)`` on the study runner
(:mod:`drake_pigp.studies`): ``x0`` from ``derive_rng(seed, "start")`` (the same start for every
controller and frequency of a seed); the job fits nothing: the L-GP is fitted once by
:func:`fit_once`, saved with ``LagrangianGP.save`` and loaded in each worker with
``LagrangianGP.load(path, prior=...)`` (once per worker process, kept in a process-local cache).

Figures (``--out DIR`` writes ``DIR/tracking_frequency_sweep.json`` and the plot):
``err_l2_median_<c>_w<omega>`` (the median over the starts of ``||[e, edot]||``'s time RMS after
two periods; ``<omega>`` formatted ``%.3g``), ``err_l2_q25_..``/``err_l2_q75_..`` (the spread),
``num_runs``, ``wall_s`` (the study's wall time), ``fit_s``, ``job_s_mean``, and the per-job cost
model: a least-squares fit ``job_s = overhead_s + simulated_s / realtime_<c>`` per controller
(``job_overhead_s_<c>``, ``job_realtime_<c>``: descriptive), and ``estimate_authors_s_<W>w``: the
authors' 5 x 10^4 closed loops (100 log-spaced frequencies in [0.1, 10] x 100 starts x 5
controllers) on ``W`` = 1, 16, 256 workers, from the measured mean job cost per controller and
frequency interpolated log-log over ``omega`` (the total divided by ``W``: ideal scaling, no
start-up cost of the workers); ``estimate_plan_s``: the same estimate for this run's own plan
(``--frequencies`` x ``--starts`` x the controllers, one worker), so that a reduced run sizes the
full one. These use each job's wall time in its worker; ``estimate_authors_loop_cpu_s_<W>w`` and
``estimate_plan_loop_cpu_s`` the same from the closed loops' CPU time alone (``loop_cpu_s``; a
lower bound on an idle core, robust to a shared machine; absent for jobs stored without it). ``executor`` (``"process"`` or ``"dask"``) and ``workers`` say what ran the jobs.

Executors: by default a process pool of ``--workers`` spawned processes; ``--dask N`` runs the same
jobs on a Dask ``LocalCluster`` of ``N`` single-threaded worker processes (``dask[distributed]``).
The jobs run one start after another (every frequency and controller of start 0, then of start 1,
...), so an interrupted run holds whole starts; it resumes where it stopped. ``--report-only``
writes the figures of the jobs stored so far without running any (``complete`` says whether all
were there; the full run is only reported as such when ``complete`` is true).

    python -m diagrams.tracking_frequency_sweep --out out/tracking_frequency_sweep          # 20 x 20 x 5
    python -m diagrams.tracking_frequency_sweep --quick --out /tmp/sweep                    # the test's
    python -m diagrams.tracking_frequency_sweep --frequencies 4 --starts 2 --out /tmp/sweep # reduced
    python -m diagrams.tracking_frequency_sweep --frequencies 3 --starts 1 --dask 1 --out /tmp/sweep_dask
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from diagrams._common import new_figure, progress, write_report

NAME = "tracking_frequency_sweep"
CONTROLLERS = {"pdp_param": ("pdp", "parametric"), "pdp_lgp": ("pdp", "lgp"), "nat_param": ("nat", "parametric"),
               "nat_lgp": ("nat", "lgp"), "natvar_lgp": ("natvar", "lgp")}
PERIODS, METRIC_PERIODS = 4, 2
START_SCALE = np.pi / 4
GAIN_UPDATE_PERIOD = None  # natvar_lgp: K(Sigma) in every evaluation of the law (module docstring)
AUTHORS = dict(frequencies=100, starts=100, controllers=5, omega_min=0.1, omega_max=10.0)

_MODELS = {}  # per worker process: model_path -> {"parametric": ..., "lgp": compiled L-GP}


def _models(model_path):
    if model_path not in _MODELS:
        import jax

        jax.config.update("jax_enable_x64", True)
        from diagrams import lgp_tracking
        from drake_pigp.models import LagrangianGP

        prior = lgp_tracking.prior_model()
        _MODELS[model_path] = {"parametric": prior,
                               "lgp": LagrangianGP.load(model_path, prior=prior).compile()}
    return _MODELS[model_path]


def closed_loop_job(omega, controller, model_path, seed):
    """One closed loop of the sweep (module docstring); returns its figures."""
    from diagrams import lgp_tracking
    from drake_pigp.studies import derive_rng

    kind, model_key = CONTROLLERS[controller]
    x0 = START_SCALE * derive_rng(seed, "start").uniform(-1.0, 1.0, 4)
    period = 2 * np.pi / omega
    run = lgp_tracking.closed_loop(_models(model_path)[model_key], PERIODS * period, controller=kind,
                                   omega=omega, x0=x0, gain_update_period=GAIN_UPDATE_PERIOD)
    m = lgp_tracking.tracking_metrics(run, metric_start=METRIC_PERIODS * period)
    return {"err_l2": m["err_l2"], "tau_l2": m["tau_rms"], "e_max": m["e_max"],
            "simulated_s": PERIODS * period, "loop_wall_s": run["wall"], "loop_cpu_s": run["cpu"],
            "nonfinite": run["nonfinite"]}


def fit_once(out, seed=0, restarts=3, maxiter=200):
    """Fit the L-GP of :mod:`diagrams.lgp_tracking` once and save it; returns ``(path, seconds)``.

    A model already saved in ``out`` is reused (its stored jobs were computed with it): 0 s."""
    path = pathlib.Path(out) / "lgp_tracking_model.npz"
    if path.exists():
        return str(path), 0.0
    import jax

    jax.config.update("jax_enable_x64", True)
    from diagrams import lgp_tracking
    from drake_pigp.models import LagrangianGP
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    start = time.perf_counter()
    true_model = MultibodyModel(make_two_link_plant())
    prior = lgp_tracking.prior_model()
    q, v, vdot, tau = lgp_tracking.collect_data(true_model, prior, np.random.default_rng(seed))
    lgp = LagrangianGP.fit(q, v, vdot, tau, prior=prior, dissipation="viscous", seed=seed,
                           restarts=restarts, maxiter=maxiter)
    lgp.save(path)
    return str(path), time.perf_counter() - start


def omega_key(omega):
    return f"{omega:.3g}"


def plan_cost(rows, controllers, frequencies, starts, omega_min, omega_max, cost="elapsed_s"):
    """Estimated seconds of one worker for ``frequencies`` log-spaced ω in ``[omega_min, omega_max]`` x
    ``starts`` x ``controllers``: per controller the mean measured job cost (the rows' ``cost``
    column) at each measured ω, interpolated log-log over ω (flat outside the measured range),
    summed over the plan."""
    omegas = np.geomspace(omega_min, omega_max, frequencies)
    total = 0.0
    for c in controllers:
        sel = [r for r in rows if r["controller"] == c]
        w_meas = np.array(sorted({r["omega"] for r in sel}))
        mean = np.array([np.mean([r[cost] for r in sel if r["omega"] == w]) for w in w_meas])
        per_omega = np.exp(np.interp(np.log(omegas), np.log(w_meas), np.log(mean)))
        total += starts * float(np.sum(per_omega))
    return total


def report(rows, controllers, omegas, plan=None):
    """The figures (module docstring) from the study's table; ``plan``: ``(frequencies, starts,
    omega_min, omega_max)`` of the run, for ``estimate_plan_s``."""
    figures = {"num_runs": len(rows)}
    for c in controllers:
        for w in omegas:
            err = np.array([r["err_l2"] for r in rows if r["controller"] == c and r["omega"] == w])
            if err.size == 0:  # a partial (--report-only) table
                continue
            figures[f"err_l2_median_{c}_w{omega_key(w)}"] = float(np.median(err))
            figures[f"err_l2_q25_{c}_w{omega_key(w)}"] = float(np.quantile(err, 0.25))
            figures[f"err_l2_q75_{c}_w{omega_key(w)}"] = float(np.quantile(err, 0.75))
    elapsed = np.array([r["elapsed_s"] for r in rows])
    figures["job_s_mean"] = float(elapsed.mean())
    figures["nonfinite_inputs"] = int(sum(r["nonfinite"] for r in rows))
    # per-job cost: job_s = overhead + simulated / realtime (least squares per controller)
    for c in controllers:
        sel = [r for r in rows if r["controller"] == c]
        sim = np.array([r["simulated_s"] for r in sel])
        job = np.array([r["elapsed_s"] for r in sel])
        if np.ptp(sim) > 0:
            slope, overhead = np.polyfit(sim, job, 1)
        else:
            slope, overhead = float(np.mean(job / sim)), 0.0
        figures[f"job_overhead_s_{c}"] = float(overhead)
        figures[f"job_realtime_{c}"] = 1.0 / slope if slope > 0 else float("inf")
    total = plan_cost(rows, controllers, AUTHORS["frequencies"], AUTHORS["starts"],
                      AUTHORS["omega_min"], AUTHORS["omega_max"])
    total *= AUTHORS["controllers"] / len(controllers)  # their five controllers at our mean cost
    figures["estimate_authors_total_cpu_s"] = total
    for w in (1, 16, 256):
        figures[f"estimate_authors_s_{w}w"] = total / w
    if plan is not None:
        figures["estimate_plan_s"] = plan_cost(rows, controllers, *plan)
    if all("loop_cpu_s" in r for r in rows):  # the closed loops' CPU time: robust to a shared machine
        cpu = plan_cost(rows, controllers, AUTHORS["frequencies"], AUTHORS["starts"], AUTHORS["omega_min"],
                        AUTHORS["omega_max"], cost="loop_cpu_s") * AUTHORS["controllers"] / len(controllers)
        for w in (1, 16, 256):
            figures[f"estimate_authors_loop_cpu_s_{w}w"] = cpu / w
        if plan is not None:
            figures["estimate_plan_loop_cpu_s"] = plan_cost(rows, controllers, *plan, cost="loop_cpu_s")
    return figures


def plot(rows, controllers, omegas):
    fig, ax = new_figure(1, 1, figsize=(8, 4.5))
    for c in controllers:
        med, lo, hi = [], [], []
        for w in omegas:
            err = np.array([r["err_l2"] for r in rows if r["controller"] == c and r["omega"] == w])
            if err.size == 0:
                err = np.array([np.nan])
            med.append(np.median(err))
            lo.append(np.quantile(err, 0.25))
            hi.append(np.quantile(err, 0.75))
        line, = ax[0, 0].loglog(omegas, med, marker="o", ms=3, label=c)
        ax[0, 0].fill_between(omegas, lo, hi, color=line.get_color(), alpha=0.2)
    ax[0, 0].set_xlabel(r"reference frequency $\omega$ [rad/s]")
    ax[0, 0].set_ylabel(r"$\|[e, \dot e]\|$ RMS after two periods")
    ax[0, 0].set_title("Tracking over the reference frequency: median and quartiles over the starts")
    ax[0, 0].legend(fontsize=8)
    return {NAME: fig}


def _run_on_dask(jobs, directory, workers):
    """:func:`~drake_pigp.studies.run_study` on a Dask ``LocalCluster`` of ``workers`` single-threaded
    processes; returns the number of jobs run."""
    from distributed import Client, LocalCluster

    from drake_pigp.studies import run_study

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        return run_study(jobs, directory, executor=client.get_executor()).num_run


def main(argv=None):
    parser = argparse.ArgumentParser(prog=f"python -m diagrams.{NAME}", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out") / NAME)
    parser.add_argument("--frequencies", type=int, default=20, help="log-spaced in [0.1, 10] (default 20)")
    parser.add_argument("--omega-min", type=float, default=0.1)
    parser.add_argument("--omega-max", type=float, default=10.0)
    parser.add_argument("--starts", type=int, default=20, help="random starts per frequency (default 20)")
    parser.add_argument("--controllers", default=",".join(CONTROLLERS))
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    parser.add_argument("--dask", type=int, default=None, metavar="N",
                        help="run on a Dask LocalCluster of N single-threaded worker processes instead")
    parser.add_argument("--report-only", action="store_true",
                        help="report the jobs stored so far, run none (complete: whether all were there)")
    parser.add_argument("--seed", type=int, default=0, help="the L-GP fit's seed (default 0)")
    parser.add_argument("--quick", action="store_true",
                        help="2 frequencies in [5, 10], 1 start, a cheap fit: the test suite's run")
    args = parser.parse_args(argv)
    restarts, maxiter = 3, 200
    if args.quick:
        args.frequencies, args.omega_min, args.omega_max, args.starts = 2, 5.0, 10.0, 1
        restarts, maxiter = 1, 30
    controllers = [c for c in args.controllers.split(",") if c]
    unknown = sorted(set(controllers) - set(CONTROLLERS))
    if unknown:
        parser.error(f"--controllers: unknown {unknown}; expected some of {list(CONTROLLERS)}")
    if args.frequencies < 1 or args.starts < 1:
        parser.error("--frequencies, --starts: expected ≥ 1")

    from drake_pigp.studies import collect, job_grid, run_study

    args.out.mkdir(parents=True, exist_ok=True)
    progress("fitting the L-GP once ...")
    model_path, fit_s = fit_once(args.out, args.seed, restarts, maxiter)
    omegas = np.geomspace(args.omega_min, args.omega_max, args.frequencies).tolist()
    jobs = job_grid(closed_loop_job, seeds=range(args.starts), omega=omegas, controller=controllers,
                    model_path=[model_path])
    jobs.sort(key=lambda job: job.seed)  # one start after another: a partial run holds whole starts
    executor, workers = ("dask", args.dask) if args.dask else ("process", args.workers)
    num_run, wall = 0, 0.0
    if not args.report_only:
        progress(f"{len(jobs)} closed loops on {executor} ({workers or 'all cores'} workers) ...")
        start = time.perf_counter()
        if args.dask:
            num_run = _run_on_dask(jobs, args.out / "jobs", args.dask)
        else:
            num_run = run_study(jobs, args.out / "jobs", max_workers=args.workers).num_run
        wall = time.perf_counter() - start
    rows = collect(jobs, args.out / "jobs", include_elapsed=True, missing="skip")
    if not rows:
        parser.error(f"--report-only: no stored job in {args.out / 'jobs'}")
    figures = {"wall_s": wall, "fit_s": fit_s, "num_run": num_run, "frequencies": args.frequencies,
               "starts": args.starts, "executor": executor, "workers": workers or 0,
               "complete": len(rows) == len(jobs), "num_jobs": len(jobs),
               **report(rows, controllers, omegas, (args.frequencies, args.starts, args.omega_min, args.omega_max))}
    write_report(args.out, NAME, figures, plots=plot(rows, controllers, omegas),
                 title="Closed-loop Monte-Carlo over the reference frequency (two-link)")
    return figures


if __name__ == "__main__":
    main()
