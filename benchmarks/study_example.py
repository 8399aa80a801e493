"""A small example study: PD regulation of the seed's two-link to ``q_d`` from random starts, over the gain.

    python -m benchmarks.study_example --out out/study_example              # spawned process pool
    python -m benchmarks.study_example --out out/study_example --dask 2     # Dask local cluster
    python -m benchmarks.study_example --quick                              # a few jobs

It shows the shape of every study on :mod:`drake_pigp.studies`: a module-level job function
that builds its own plant and diagram inside its worker (Python Drake systems must not run in
several threads, so nothing Drake-made crosses a process boundary), seeds drawn from the
reported set, results on disk per job (rerun the command after a Ctrl-C: only the missing jobs
run), and one table gathered in job order. The controller is Drake's ``PidController`` without
gravity compensation, regulating to ``q_d = (π/4, 0)`` away from the hanging equilibrium, so
gravity leaves a steady-state error that falls as the gain grows.

Figures (``DIR/study_example.json``): ``num_jobs``, ``num_run`` (jobs computed by this call),
``wall_s``, and ``final_error_median_kp<kp>`` / ``final_error_max_kp<kp>`` (rad, ``‖q(T) − q_d‖``
over the seeds). Job results in ``DIR/study_example_jobs/``.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from drake_pigp.studies import Seeds, as_columns, collect, derive_rng, job_grid, run_study

SEEDS = Seeds(tune=(100,), report=tuple(range(10)))  # nothing here is tuned; the split is shown anyway
GAINS = [10.0, 30.0, 100.0]
Q_D = np.array([np.pi / 4, 0.0])


def pd_regulation(kp, duration, seed):
    """Simulate PD regulation to ``Q_D`` from a start drawn uniformly in [−π/4, π/4]^4."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.controllers import PidController
    from pydrake.systems.framework import DiagramBuilder

    from drake_pigp.plants import make_two_link_plant

    builder = DiagramBuilder()
    plant = builder.AddSystem(make_two_link_plant())
    pd = builder.AddSystem(PidController(kp=np.full(2, kp), ki=np.zeros(2), kd=np.full(2, 2 * np.sqrt(kp))))
    builder.Connect(plant.get_state_output_port(), pd.get_input_port_estimated_state())
    builder.Connect(pd.get_output_port_control(), plant.get_actuation_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    x0 = derive_rng(seed, "start").uniform(-np.pi / 4, np.pi / 4, size=4)  # the same start for every gain
    plant.SetPositionsAndVelocities(plant.GetMyMutableContextFromRoot(context), x0)
    pd.get_input_port_desired_state().FixValue(pd.GetMyMutableContextFromRoot(context), np.r_[Q_D, 0, 0])
    simulator.AdvanceTo(duration)
    q = plant.GetPositions(plant.GetMyContextFromRoot(context))
    return {"final_error": float(np.linalg.norm(q - Q_D))}


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.study_example", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("out/study_example"))
    parser.add_argument("--workers", type=int, default=None, help="process-pool size (default: all cores)")
    parser.add_argument("--dask", type=int, default=0, metavar="N", help="run on a Dask local cluster of N processes")
    parser.add_argument("--quick", action="store_true", help="3 seeds, 1 s each")
    args = parser.parse_args(argv)

    seeds = SEEDS.report[:3] if args.quick else SEEDS.report
    jobs = job_grid(pd_regulation, seeds=seeds, kp=GAINS, duration=[1.0 if args.quick else 5.0])
    directory = args.out / "study_example_jobs"
    if args.dask:
        from distributed import Client, LocalCluster

        with LocalCluster(n_workers=args.dask, threads_per_worker=1) as cluster, Client(cluster) as client:
            report = run_study(jobs, directory, executor=client.get_executor())
    else:
        report = run_study(jobs, directory, max_workers=args.workers)
    table = as_columns(collect(jobs, directory))

    figures = {"num_jobs": report.num_jobs, "num_run": report.num_run, "wall_s": report.wall_s}
    kp, error = np.array(table["kp"]), np.array(table["final_error"])
    for gain in GAINS:
        figures[f"final_error_median_kp{gain:g}"] = float(np.median(error[kp == gain]))
        figures[f"final_error_max_kp{gain:g}"] = float(np.max(error[kp == gain]))
    (args.out / "study_example.json").write_text(json.dumps(figures, indent=1))
    for name, value in figures.items():
        print(f"{name:28s} {value:.4g}")


if __name__ == "__main__":
    main()
