"""Seeded, resumable studies over any ``concurrent.futures.Executor``.

A study is a list of independent :class:`Job` s, each one call ``fn(**params, seed=seed)`` that
builds its own models and diagrams and returns a flat mapping of figures. :func:`run_study`
runs the jobs that have no result on disk yet (by default in ``spawn``-ed worker processes),
writing each result as its job finishes, so an interrupted study loses nothing and a rerun
computes only the missing jobs. :func:`collect` gathers the table in job order::

    from drake_pigp.studies import Seeds, job_grid, run_study, collect, derive_rng

    def closed_loop(omega, controller, seed):        # at module level: workers import it by name
        rng = derive_rng(seed, "start")              # the same start for every controller
        ...
        return {"err_l2": err_l2, "tau_l2": tau_l2}

    seeds = Seeds(tune=(100, 101), report=tuple(range(20)))
    jobs = job_grid(closed_loop, seeds=seeds.report, omega=[0.1, 1.0, 10.0], controller=["pdp", "nat"])
    if __name__ == "__main__":
        run_study(jobs, "out/sweep")                 # or executor=dask_client.get_executor()
        rows = collect(jobs, "out/sweep")            # [{"key", "name", "controller", "omega", "seed", "err_l2", ...}]

This package never imports pydrake; the job functions do, inside their workers.
"""

from drake_pigp.studies.jobs import Job, job_grid
from drake_pigp.studies.runner import StudyFailed, StudyReport, as_columns, collect, default_executor, run_study
from drake_pigp.studies.seeds import Seeds, derive_rng, derive_seed_sequence
from drake_pigp.studies.store import CorruptResultError, ResultStore

__all__ = [
    "CorruptResultError",
    "Job",
    "ResultStore",
    "Seeds",
    "StudyFailed",
    "StudyReport",
    "as_columns",
    "collect",
    "default_executor",
    "derive_rng",
    "derive_seed_sequence",
    "job_grid",
    "run_study",
]
