"""Run a study's jobs through any ``concurrent.futures.Executor``; gather their results in job order.

:func:`run_study` skips every job whose result is already on disk, submits the rest to the
executor, and writes each job's record the moment it finishes (see :mod:`.store`), with a tqdm
progress bar over the finished jobs. Killing a study therefore loses only the jobs that were
running, and a rerun computes only the jobs without a stored result (failed jobs are retried).
The results are written by the calling process, so the workers need no shared file system.

The executor:

* default: a :class:`~concurrent.futures.ProcessPoolExecutor` with the ``spawn`` start method and
  ``max_workers`` (``os.cpu_count()`` by default, never more than the jobs left). Each job
  builds its own models, plants and diagrams inside its worker: Python-implemented Drake
  systems must not be evaluated from several threads at once, and ``fork`` would copy the
  parent's JAX/Drake thread state into the child. With ``spawn`` the job function must be
  importable by name (a module-level function; in a script, guard the call of ``run_study``
  with ``if __name__ == "__main__":``). Pin the numerical libraries to one thread per worker
  (``OMP_NUM_THREADS=1``, ``OPENBLAS_NUM_THREADS=1`` in the environment) so that the workers
  do not oversubscribe the cores.
* a Dask cluster: ``run_study(jobs, directory, executor=client.get_executor())`` with a
  ``distributed.Client`` (``pip install drake_pigp[cluster]``) spreads the same study over the
  cluster's workers. Dask's ``ClientExecutor`` is a ``concurrent.futures.Executor`` whose
  ``submit`` returns ``concurrent.futures.Future`` objects, so one code path
  (``concurrent.futures.as_completed``) serves both. Pass the executor, not the ``Client``:
  the client's own futures are not ``concurrent.futures`` futures. The cluster's workers need
  ``drake_pigp`` and the job function's module importable; results come back to this process.
* any other ``concurrent.futures.Executor`` (e.g. a ``ThreadPoolExecutor`` for pure-NumPy jobs
  in tests). An executor passed in is left running; the default one is shut down.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import pickle
import time
import traceback
import uuid
import warnings
from dataclasses import dataclass, field

from tqdm.auto import tqdm

from drake_pigp.studies.jobs import Job
from drake_pigp.studies.store import CorruptResultError, ResultStore, as_result

__all__ = ["StudyFailed", "StudyReport", "as_columns", "collect", "default_executor", "run_study"]


def _as_max_workers(max_workers):
    if max_workers is None:
        return os.cpu_count() or 1
    if isinstance(max_workers, bool) or not isinstance(max_workers, int) or max_workers < 1:
        raise ValueError(f"max_workers: expected a positive integer, found {max_workers!r}")
    return max_workers


def default_executor(max_workers: int | None = None) -> cf.ProcessPoolExecutor:
    """A process pool of ``max_workers`` (``os.cpu_count()`` by default) ``spawn``-ed workers."""
    max_workers = _as_max_workers(max_workers)
    return cf.ProcessPoolExecutor(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"))


def _execute(fn, kwargs, run_token=None):
    """Run one job inside a worker; an exception becomes a record, with the worker's traceback.

    ``run_token`` is unused: it differs between calls of :func:`run_study` so that Dask, which
    treats submitted calls as pure by default and hands back the cached outcome of an identical
    call, runs a retried job again instead of returning its earlier failure.
    """
    start = time.perf_counter()
    try:
        result = as_result(fn(**kwargs))
    except Exception as error:
        return {"status": "failed", "error": f"{type(error).__name__}: {error}",
                "traceback": traceback.format_exc(), "elapsed_s": time.perf_counter() - start}
    return {"status": "ok", "result": result, "elapsed_s": time.perf_counter() - start}


@dataclass(frozen=True)
class StudyReport:
    """What one call of :func:`run_study` did.

    Attributes:
        directory: the study's result directory.
        num_jobs: jobs in the study.
        num_stored: jobs whose result was on disk already (not run again).
        num_run: jobs submitted by this call.
        failed: ``{key: error}`` of the jobs that raised (their records hold the traceback).
        lost: keys of the jobs whose worker died (a crash, ``os._exit``, out of memory): no
            record is written for them, so a rerun runs them again.
        wall_s: wall time of the call.
    """

    directory: str
    num_jobs: int
    num_stored: int
    num_run: int
    failed: dict = field(default_factory=dict)
    lost: tuple = ()
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.failed and not self.lost


class StudyFailed(RuntimeError):
    """Some jobs raised or lost their worker; ``report`` says which. Every other result is stored."""

    def __init__(self, report: StudyReport):
        self.report = report
        lines = [f"{len(report.failed)} of {report.num_jobs} jobs failed and {len(report.lost)} lost their "
                 f"worker in {report.directory} (the other results are stored; a rerun retries these):"]
        lines += [f"  {key}: {error}" for key, error in list(report.failed.items())[:5]]
        lines += [f"  {key}: not finished, the executor broke or cancelled it (a worker died?)" for key in report.lost[:5]]
        if len(report.failed) > 5 or len(report.lost) > 5:
            lines.append("  ...")
        super().__init__("\n".join(lines))


def _check_jobs(jobs):
    jobs = list(jobs)
    seen = {}
    for i, job in enumerate(jobs):
        if not isinstance(job, Job):
            raise TypeError(f"jobs[{i}]: expected a Job, found {type(job).__name__}")
        if job.key in seen:
            raise ValueError(f"jobs[{i}]: same key {job.key} as jobs[{seen[job.key]}] (same name, params and seed)")
        seen[job.key] = i
    return jobs


def _check_picklable(jobs):
    for fn in {id(job.fn): job.fn for job in jobs}.values():
        try:
            pickle.dumps(fn)
        except Exception as error:
            raise TypeError(
                f"fn: {getattr(fn, '__qualname__', fn)!r} cannot be sent to a spawned worker ({error}); "
                "define the job function at module level"
            ) from None


def _outcome(future):
    """A finished future's record; ``None`` when its worker died or the executor cancelled it."""
    try:
        error = future.exception()
    except cf.CancelledError:
        return None
    if error is None:
        return future.result()
    if isinstance(error, cf.BrokenExecutor):
        return None
    # Raised outside _execute: SystemExit in the job, a pickling error, a Dask worker error, ...
    return {"status": "failed", "error": f"{type(error).__name__}: {error}",
            "traceback": "".join(traceback.format_exception(error)), "elapsed_s": None}


def run_study(jobs, directory, executor: cf.Executor | None = None, *, max_workers: int | None = None,
              progress: bool = True, raise_on_failure: bool = True) -> StudyReport:
    """Run the jobs of ``jobs`` that have no stored result in ``directory``; store each as it ends.

    Args:
        jobs: :class:`Job` s with distinct keys.
        directory: the study's result directory (created if missing), one JSON file per job.
        executor: any ``concurrent.futures.Executor``; by default :func:`default_executor`
            (spawned processes), shut down on return. ``client.get_executor()`` runs on Dask.
        max_workers: size of the default pool (ignored when ``executor`` is given).
        progress: show a tqdm bar over the finished jobs (on stderr).
        raise_on_failure: raise :class:`StudyFailed` at the end if a job raised or lost its
            worker (after every other job has run and been stored); else only return the report.

    Returns:
        a :class:`StudyReport`. Gather the table with :func:`collect`.
    """
    start = time.perf_counter()
    jobs = _check_jobs(jobs)
    store = ResultStore(directory)
    todo = []
    for job in jobs:
        try:
            record = store.read(job)
        except CorruptResultError as error:
            warnings.warn(f"{error}; recomputing its job", stacklevel=2)
            record = None
        if record is None or record["status"] != "ok":
            todo.append(job)
    failed, lost = {}, []
    if todo:
        owned = executor is None
        if owned:
            _check_picklable(todo)
            executor = default_executor(min(_as_max_workers(max_workers), len(todo)))
        elif not isinstance(executor, cf.Executor):
            raise TypeError(
                f"executor: expected a concurrent.futures.Executor, found {type(executor).__name__} "
                "(for Dask, pass client.get_executor(), not the Client)")
        bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc=store.directory.name,
                   unit="job", disable=not progress, dynamic_ncols=True)
        futures = {}
        run_token = uuid.uuid4().hex
        try:
            for job in todo:
                futures[executor.submit(_execute, job.fn, job.kwargs, run_token)] = job
            for future in cf.as_completed(futures):
                job = futures.pop(future)
                outcome = _outcome(future)
                if outcome is None:
                    lost.append(job.key)
                elif outcome["status"] == "ok":
                    store.write_ok(job, outcome["result"], outcome["elapsed_s"])
                else:
                    store.write_failed(job, outcome["error"], outcome["traceback"], outcome["elapsed_s"])
                    failed[job.key] = outcome["error"]
                bar.update(1)
                if failed or lost:
                    bar.set_postfix(failed=len(failed) + len(lost))
        finally:
            for future in futures:  # only left over when interrupted
                future.cancel()
            bar.close()
            if owned:
                executor.shutdown(wait=not futures, cancel_futures=True)
    report = StudyReport(directory=str(store.directory), num_jobs=len(jobs), num_stored=len(jobs) - len(todo),
                         num_run=len(todo), failed=failed, lost=tuple(lost), wall_s=time.perf_counter() - start)
    if raise_on_failure and not report.ok:
        raise StudyFailed(report)
    return report


def collect(jobs, directory, *, missing: str = "raise", include_elapsed: bool = False) -> list[dict]:
    """The study's table: one row per job, in the order of ``jobs``, whatever the order they ran in.

    A row is ``{"key", "name", <params>, "seed", <result>}`` (plus ``"elapsed_s"``, the job
    function's wall time in its worker, with ``include_elapsed``). ``missing="raise"`` (default)
    raises a ``ValueError`` naming the jobs without a stored result or with a failed one;
    ``missing="skip"`` leaves their rows out. A corrupt result file always raises, naming the file.
    """
    if missing not in ("raise", "skip"):
        raise ValueError(f"missing: expected 'raise' or 'skip', found {missing!r}")
    jobs = _check_jobs(jobs)
    store = ResultStore(directory)
    rows, absent = [], []
    for job in jobs:
        record = store.read(job)
        if record is None or record["status"] != "ok":
            absent.append(f"{job.key} ({'no result' if record is None else 'failed: ' + record['error']})")
            continue
        row = {"key": job.key, "name": job.name, **dict(job.params), "seed": job.seed}
        extra = dict(record["result"])
        if include_elapsed:
            extra["elapsed_s"] = record["elapsed_s"]
        clash = sorted(set(row) & set(extra))
        if clash:
            raise ValueError(f"{store.path(job)}: result names {clash} clash with the job's params or fields")
        rows.append({**row, **extra})
    if absent and missing == "raise":
        shown = "\n  ".join(absent[:10]) + ("\n  ..." if len(absent) > 10 else "")
        raise ValueError(f"{len(absent)} of {len(jobs)} jobs in {store.directory} have no result:\n  {shown}")
    return rows


def as_columns(rows) -> dict[str, list]:
    """Rows (from :func:`collect`) as columns ``{name: [value per row]}``; ``None`` where a row
    lacks a column. Columns appear in the order they are first met."""
    names = {}
    for row in rows:
        names.update(dict.fromkeys(row))
    return {name: [row.get(name) for row in rows] for name in names}
