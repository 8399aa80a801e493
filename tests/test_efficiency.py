"""The N = 7 efficiency study (benchmarks/efficiency.py).

Measured facts: a job in a fresh spawned process sees its own memory (a 300 MB array raises the
peak by about 300 MB); crossovers of power laws land where the closed form puts them; the reduced
study writes ``fit_s_<m>_n<n>``, ``predict_us_<m>_n<n>``, ``peak_mb_<m>_n<n>`` for the L-GP and the GP.
"""

import json
import os
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # the repo root, for `benchmarks`

pytest.importorskip("pydrake")
from benchmarks import efficiency as eff  # noqa: E402
from drake_pigp.studies import collect, job_grid, run_study  # noqa: E402


def allocate(mb, seed):
    """A job that touches an ``mb`` MB array inside :class:`PeakMemory` (in a worker started from this big process)."""
    with eff.PeakMemory() as peak:
        x = np.ones(int(mb * 2**20 / 8))
        total = float(x.sum())
        del x
    return {"rise_mb": peak.rise_mb, "total": total, "pid": os.getpid()}


def test_peak_memory_of_a_fresh_process_sees_the_jobs_allocation(tmp_path):
    jobs = job_grid(allocate, seeds=[0, 1], mb=[300])
    ballast = np.ones(int(600 * 2**20 / 8))  # a big parent: ru_maxrss of a spawned child would carry it
    with eff.fresh_process_pool(1) as executor:
        run_study(jobs, tmp_path, executor=executor, progress=False)
    del ballast
    rows = collect(jobs, tmp_path)
    assert rows[0]["pid"] != rows[1]["pid"] != os.getpid()  # one fresh process per job
    for row in rows:
        assert 290 <= row["rise_mb"] <= 340  # 300 MB of float64, plus at most some interpreter pages


def test_crossover_of_power_laws_is_where_they_meet():
    sizes = [100, 1000, 10_000, 100_000]
    n = np.asarray(sizes, dtype=float)
    assert eff.crossover(sizes, 1e-3 * n**2, 10 * n) == pytest.approx(1e4, rel=1e-12)
    assert eff.crossover(sizes, n, 2 * n) is None


@pytest.mark.slow  # its reduced study takes about a minute, not the few seconds issue 12 asks; slow until it is
def test_quick_study_writes_the_issue_keys(tmp_path):
    figures = eff.main(["--quick", "--workers", "2", "--no-progress", "--out", str(tmp_path)])
    written = json.loads((tmp_path / "efficiency.json").read_text())
    assert written.keys() == figures.keys()
    for m in ("lgp", "gp"):
        for n in (20, 40):
            assert written[f"fit_s_{m}_n{n}"] > 0
            assert 0 < written[f"predict_us_{m}_n{n}"] < 1e6
            assert 0 <= written[f"peak_mb_{m}_n{n}"] <= written[f"peak_total_mb_{m}_n{n}"]
    assert written["test_rms_lgp_n40"] < written["test_tau_std"]  # the L-GP beats the zero predictor
    assert (tmp_path / "efficiency.png").stat().st_size > 0



def _check_tiny_study(tmp_path, models):
    extra = [] if models is None else ["--models", *models]
    figures = eff.main(["--tiny", "--workers", "2", "--no-progress", "--out", str(tmp_path), *extra])
    written = json.loads((tmp_path / "efficiency.json").read_text())
    assert written.keys() == figures.keys()
    ran = written["models"].split(",")
    assert written["num_run"] == len(ran) and (models is None or ran == list(models))
    for m in ran:
        assert written[f"fit_s_{m}_n8"] > 0 and written[f"fit_cpu_s_{m}_n8"] > 0
        assert 0 < written[f"predict_us_{m}_n8"] < 1e6
        assert 0 <= written[f"peak_mb_{m}_n8"] <= written[f"peak_total_mb_{m}_n8"]
        assert np.isfinite(written[f"test_rms_{m}_n8"])
    assert (tmp_path / "efficiency.png").stat().st_size > 0
    return ran


def test_tiny_study_of_the_black_box_gp_writes_the_issue_keys(tmp_path):
    """The default suite's run: one job (n = 8, a token budget) in a fresh process, through the whole
    pipeline (spawn, peak memory, JSON, plot). The GP: the L-GP and DeLaN spend about 9 s of CPU each
    compiling their JAX code in a fresh process, however small the budget."""
    assert _check_tiny_study(tmp_path, ["gp"]) == ["gp"]


@pytest.mark.slow  # three fresh processes that each compile a model: about 30 s of CPU
def test_tiny_study_runs_every_model(tmp_path):
    from benchmarks._models import available

    assert _check_tiny_study(tmp_path, None) == [m for m in eff.MODELS if available(m)]
