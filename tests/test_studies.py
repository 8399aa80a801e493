"""The study runner (drake_pigp.studies): resumable, seeded studies over any Executor.

Measured facts: a study killed halfway and rerun computes exactly the missing jobs (counted by
marker files the job function writes) and ends with the same table as an uninterrupted run; a
Dask local cluster gives the process pool's table; the default pool's workers are fresh
(spawned) interpreters; failures are recorded and retried; the seed helpers refuse overlaps.

The job functions live at module level so that spawned workers (which import this module as
``test_studies``) and Dask workers can import them by name. Sleeps and markers are set through
the environment, not through params, so that they do not change the jobs' keys.
"""

import concurrent.futures as cf
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from drake_pigp.studies import (
    Job,
    Seeds,
    StudyFailed,
    as_columns,
    collect,
    default_executor,
    derive_rng,
    job_grid,
    run_study,
)

REPO = pathlib.Path(__file__).resolve().parents[1]
_PARENT_MARK = None  # set by a test in the parent process; a spawned worker imports a fresh copy


def draw(n, scale, seed):
    """A deterministic job: statistics of n draws from the job's own stream.

    Writes a marker file per call (``$STUDY_MARKERS``) and sleeps ``$STUDY_SLEEP_S`` seconds.
    """
    markers = os.environ.get("STUDY_MARKERS")
    if markers:
        pathlib.Path(markers, f"{n}-{seed}-{os.getpid()}-{time.perf_counter_ns()}").touch()
    time.sleep(float(os.environ.get("STUDY_SLEEP_S", "0")))
    x = scale * derive_rng(seed, "draw", n).standard_normal(n)
    return {"mean": x.mean(), "max": np.max(x), "n_draws": np.int64(n), "sees_parent_state": _PARENT_MARK == "parent"}


def flaky(x, seed):
    """Raises for x == 2 while the file ``$STUDY_FAIL_FLAG`` exists."""
    if x == 2 and pathlib.Path(os.environ["STUDY_FAIL_FLAG"]).exists():
        raise RuntimeError(f"flaky job x={x} seed={seed}")
    return {"y": 10 * x + seed}


def exits(x, seed):
    """Kills its worker process for x == 1 (a crash the worker cannot report)."""
    if x == 1:
        os._exit(3)
    return {"y": x}


def returns_array(seed):
    return {"trace": np.zeros(3)}


def _draw_jobs(num_n=6, seeds=(0, 1)):
    return job_grid(draw, seeds=seeds, n=[10 * (i + 1) for i in range(num_n)], scale=[0.5])


def _threads(num=4):
    return cf.ThreadPoolExecutor(max_workers=num)


# --- Jobs and keys -------------------------------------------------------------------------------


def test_job_key_is_stable_and_ignores_param_order_and_numpy_types():
    a = Job(draw, {"n": 10, "scale": 0.5}, seed=3)
    b = Job(draw, {"scale": np.float64(0.5), "n": np.int64(10)}, seed=np.int64(3))
    # SHA-256 of the canonical JSON: a result directory written by an earlier version stays valid
    assert a.key == b.key == "draw-s3-d3e513415d490309"
    assert a.kwargs == {"n": 10, "scale": 0.5, "seed": 3}
    assert Job(draw, {"n": 10, "scale": 1}, seed=3).key != Job(draw, {"n": 10, "scale": 1.0}, seed=3).key
    assert Job(draw, {"n": 10, "scale": 0.5}, seed=4).key != a.key
    assert Job(draw, {"n": 10, "scale": 0.5}, seed=3, name="other").key != a.key


def test_job_key_is_the_same_in_a_fresh_interpreter_which_loads_neither_drake_nor_jax():
    # Workers import drake_pigp.studies: it must stay light (job functions import Drake themselves).
    code = ("import sys, test_studies as t; from drake_pigp.studies import Job; "
            "print(Job(t.draw, {'n': 10, 'scale': 0.5, 'tag': ('a', 1)}, seed=3).key); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pydrake', 'jax')))")
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": f"{REPO}{os.pathsep}{REPO / 'tests'}"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    key, loaded = out.stdout.split("\n")[:2]
    assert key == Job(draw, {"n": 10, "scale": 0.5, "tag": ("a", 1)}, seed=3).key
    assert loaded == "[]"


def test_job_rejects_bad_input_naming_it():
    with pytest.raises(ValueError, match="name"):
        Job(draw, {"n": 1}, seed=0, name="a/b")
    with pytest.raises(ValueError, match="'seed' is a field"):
        Job(draw, {"n": 1, "seed": 2}, seed=0)
    with pytest.raises(ValueError, match="'key' is a field"):
        Job(draw, {"n": 1, "key": 2}, seed=0)
    with pytest.raises(TypeError, match=r"params\['n'\]"):
        Job(draw, {"n": np.zeros(3)}, seed=0)
    with pytest.raises(ValueError, match=r"params\['n'\]"):
        Job(draw, {"n": float("nan")}, seed=0)
    with pytest.raises(TypeError, match="seed"):
        Job(draw, {"n": 1}, seed=1.5)
    with pytest.raises(ValueError, match="same key"):
        run_study([Job(draw, {"n": 1}, 0), Job(draw, {"n": 1}, 0)], "unused", progress=False)


def test_job_grid_is_the_product_with_seeds_varying_fastest():
    jobs = job_grid(draw, seeds=(0, 1, 2), n=[5, 6], scale=[1.0, 2.0])
    assert len(jobs) == 12
    assert [j.kwargs for j in jobs[:4]] == [
        {"n": 5, "scale": 1.0, "seed": 0}, {"n": 5, "scale": 1.0, "seed": 1},
        {"n": 5, "scale": 1.0, "seed": 2}, {"n": 5, "scale": 2.0, "seed": 0}]


# --- Seeds ---------------------------------------------------------------------------------------


def test_seeds_refuse_overlap_between_tuning_and_reporting():
    seeds = Seeds(tune=(100, 101, 102), report=range(5))
    assert seeds.tune == (100, 101, 102) and seeds.report == (0, 1, 2, 3, 4)
    with pytest.raises(ValueError, match=r"\[2\] in both"):
        Seeds(tune=(2, 100), report=(0, 1, 2))
    with pytest.raises(ValueError, match="report"):
        Seeds(tune=(100,), report=(0, 0, 1))
    with pytest.raises(TypeError, match="tune"):
        Seeds(tune=100, report=(0,))
    with pytest.raises(ValueError, match="tune"):
        Seeds(tune=(), report=(0,))


def test_derive_rng_streams_are_reproducible_and_independent():
    a = derive_rng(7, "data", 50).standard_normal(10_000)
    assert np.array_equal(a, derive_rng(7, "data", 50).standard_normal(10_000))
    others = [derive_rng(7, "data", 51), derive_rng(7, 50, "data"), derive_rng(8, "data", 50), derive_rng(7)]
    for other in others:
        b = other.standard_normal(10_000)
        assert not np.array_equal(a, b)
        # uncorrelated streams: |r| has a standard deviation of 1/sqrt(10^4) = 0.01
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.05
    # no labels: the plain seed's stream
    assert np.array_equal(derive_rng(7).standard_normal(5), np.random.default_rng(7).standard_normal(5))
    with pytest.raises(ValueError, match="seed"):
        derive_rng(-1, "a")


# --- Running, resuming, failing -------------------------------------------------------------------


def _wait_for_results(directory, count, process, timeout_s=120):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if len(list(directory.glob("*.json"))) >= count:
            return
        if process.poll() is not None:
            pytest.fail(f"the study process ended early (rc {process.returncode}): {process.stderr.read()}")
        time.sleep(0.01)
    pytest.fail(f"no {count} results in {directory} after {timeout_s} s")


def test_killed_study_reruns_only_the_missing_jobs_and_ends_with_the_uninterrupted_table(tmp_path, monkeypatch):
    jobs = _draw_jobs(num_n=6, seeds=(0, 1))  # 12 jobs
    killed_dir, first_markers, rerun_markers = tmp_path / "killed", tmp_path / "m1", tmp_path / "m2"
    first_markers.mkdir(), rerun_markers.mkdir()
    # The study runs in a child process on the default (spawn) pool of 2 workers; its whole
    # process group (parent and workers) is killed with SIGKILL once 4 results are on disk.
    code = ("import sys, test_studies as t; from drake_pigp.studies import run_study; "
            "run_study(t._draw_jobs(num_n=6, seeds=(0, 1)), sys.argv[1], max_workers=2, progress=False)")
    env = {**os.environ, "STUDY_MARKERS": str(first_markers), "STUDY_SLEEP_S": "0.3",
           "PYTHONPATH": f"{REPO}{os.pathsep}{REPO / 'tests'}"}
    child = subprocess.Popen([sys.executable, "-c", code, str(killed_dir)], env=env, start_new_session=True,
                             stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_results(killed_dir, 4, child)
    finally:
        os.killpg(child.pid, signal.SIGKILL)
        child.wait(timeout=60)
    assert child.returncode == -signal.SIGKILL
    stored = {p.stem for p in killed_dir.glob("*.json")}
    assert 4 <= len(stored) < len(jobs), "the kill must land halfway for the test to mean anything"
    missing = [j for j in jobs if j.key not in stored]

    monkeypatch.setenv("STUDY_MARKERS", str(rerun_markers))
    with _threads() as executor:
        report = run_study(jobs, killed_dir, executor=executor, progress=False)
    assert (report.num_stored, report.num_run) == (len(stored), len(missing))
    ran = sorted(tuple(int(s) for s in p.name.split("-")[:2]) for p in rerun_markers.iterdir())
    assert ran == sorted((j.kwargs["n"], j.seed) for j in missing)  # only the missing jobs, once each

    # an uninterrupted run of the same study, in another directory
    monkeypatch.delenv("STUDY_MARKERS")
    with _threads() as executor:
        run_study(jobs, tmp_path / "whole", executor=executor, progress=False)
    assert collect(jobs, killed_dir) == collect(jobs, tmp_path / "whole")

    # a third run finds everything on disk and submits nothing
    report = run_study(jobs, killed_dir, executor=cf.ThreadPoolExecutor(1), progress=False)
    assert (report.num_stored, report.num_run) == (len(jobs), 0)


def test_table_is_in_job_order_whatever_the_completion_order(tmp_path):
    jobs = _draw_jobs(num_n=4, seeds=(0,))
    with _threads() as executor:
        run_study(list(reversed(jobs)), tmp_path, executor=executor, progress=False)
    rows = collect(jobs, tmp_path)
    assert [r["key"] for r in rows] == [j.key for j in jobs]
    assert rows[0] == {"key": jobs[0].key, "name": "draw", "n": 10, "scale": 0.5, "seed": 0,
                       "mean": rows[0]["mean"], "max": rows[0]["max"], "n_draws": 10, "sees_parent_state": False}
    record = json.loads((tmp_path / f"{jobs[0].key}.json").read_text())
    assert record["params"] == {"n": 10, "scale": 0.5} and record["seed"] == 0 and record["status"] == "ok"
    assert as_columns(rows)["n"] == [10, 20, 30, 40]


def test_failing_job_is_recorded_reported_and_retried(tmp_path, monkeypatch):
    flag = tmp_path / "fail"
    flag.touch()
    monkeypatch.setenv("STUDY_FAIL_FLAG", str(flag))
    jobs = job_grid(flaky, seeds=(0, 1), x=[1, 2, 3])
    failing = {j.key for j in jobs if j.kwargs["x"] == 2}
    with _threads() as executor, pytest.raises(StudyFailed, match="2 of 6 jobs failed") as info:
        run_study(jobs, tmp_path / "r", executor=executor, progress=False)
    report = info.value.report
    assert set(report.failed) == failing and report.num_run == 6
    assert report.failed[min(failing)].startswith("RuntimeError: flaky job x=2")
    record = json.loads((tmp_path / "r" / f"{min(failing)}.json").read_text())
    assert record["status"] == "failed" and "in flaky" in record["traceback"]
    with pytest.raises(ValueError, match="2 of 6 jobs .* have no result"):
        collect(jobs, tmp_path / "r")
    assert [r["y"] for r in collect(jobs, tmp_path / "r", missing="skip")] == [10, 11, 30, 31]

    flag.unlink()  # the cause is fixed: a rerun retries the failed jobs only
    with _threads() as executor:
        report = run_study(jobs, tmp_path / "r", executor=executor, progress=False)
    assert (report.num_stored, report.num_run, report.failed) == (4, 2, {})
    assert [r["y"] for r in collect(jobs, tmp_path / "r")] == [10, 11, 20, 21, 30, 31]


def test_non_flat_result_is_a_recorded_failure_naming_the_entry(tmp_path):
    report = run_study([Job(returns_array, {}, 0)], tmp_path, executor=cf.ThreadPoolExecutor(1),
                       progress=False, raise_on_failure=False)
    (error,) = report.failed.values()
    assert error.startswith("TypeError: job result['trace']")


def test_corrupt_result_file_is_named_then_recomputed(tmp_path):
    jobs = _draw_jobs(num_n=3, seeds=(0,))
    with _threads() as executor:
        run_study(jobs, tmp_path, executor=executor, progress=False)
    before = collect(jobs, tmp_path)
    bad = tmp_path / f"{jobs[1].key}.json"
    bad.write_text('{"format": 1, "key": "tru')  # e.g. a file truncated by hand
    with pytest.raises(ValueError, match=str(bad)):
        collect(jobs, tmp_path)
    with pytest.warns(UserWarning, match=str(bad)), _threads() as executor:
        report = run_study(jobs, tmp_path, executor=executor, progress=False)
    assert (report.num_stored, report.num_run) == (2, 1)
    assert collect(jobs, tmp_path) == before


def test_executor_must_be_a_concurrent_futures_executor(tmp_path):
    with pytest.raises(TypeError, match="get_executor"):
        run_study(_draw_jobs(num_n=1, seeds=(0,)), tmp_path, executor=object(), progress=False)


# --- Default process pool and Dask ------------------------------------------------------------------


@pytest.fixture(scope="module")
def pool_study(tmp_path_factory):
    """A 6-job study on the default executor (2 spawned workers), run once for the tests below."""
    global _PARENT_MARK
    jobs = _draw_jobs(num_n=3, seeds=(0, 1))
    directory = tmp_path_factory.mktemp("pool")
    _PARENT_MARK = "parent"
    try:
        report = run_study(jobs, directory, max_workers=2, progress=False)
    finally:
        _PARENT_MARK = None
    return jobs, collect(jobs, directory), report


def test_default_pool_spawns_fresh_workers(pool_study, tmp_path, monkeypatch):
    jobs, rows, report = pool_study
    assert report.num_run == len(jobs) and report.ok
    assert default_executor(1)._mp_context.get_start_method() == "spawn"
    # The probe detects inherited state: in a thread of this process it sees the mark ...
    monkeypatch.setattr(sys.modules[__name__], "_PARENT_MARK", "parent")
    with _threads(1) as executor:
        run_study(jobs[:1], tmp_path, executor=executor, progress=False)
    assert collect(jobs[:1], tmp_path)[0]["sees_parent_state"] is True
    # ... while the default pool's workers imported this module afresh (no fork of the parent)
    assert [r["sees_parent_state"] for r in rows] == [False] * len(jobs)


def test_dask_local_cluster_gives_the_process_pool_table(pool_study, tmp_path):
    distributed = pytest.importorskip("distributed")
    jobs, pool_rows, _ = pool_study
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        report = run_study(jobs, tmp_path, executor=client.get_executor(), progress=False)
    assert report.num_run == len(jobs) and report.ok
    assert collect(jobs, tmp_path) == pool_rows


def test_dead_worker_loses_its_jobs_without_recording_them(tmp_path):
    jobs = job_grid(exits, seeds=(0,), x=[1, 2])
    with pytest.raises(StudyFailed) as info:
        run_study(jobs, tmp_path, max_workers=1, progress=False)
    report = info.value.report
    assert jobs[0].key in report.lost and not report.failed
    assert not (tmp_path / f"{jobs[0].key}.json").exists()  # a rerun will run it again
