"""The N = 7 efficiency study (benchmarks/efficiency.py).

Measured facts: a job in a fresh spawned process sees its own memory (a 300 MB array raises the
peak by about 300 MB); crossovers of power laws land where the closed form puts them, and every
crossing of curves that cross several times is reported; the plan runs the exact models up to
n = 1000 and the scaling ones (sparse L-GP, DeLaN) also at 10⁴ and 10⁵; DeLaN's budget is a fixed
number of optimiser steps; the reduced study writes ``fit_s_<m>_n<n>``, ``predict_us_<m>_n<n>``,
``peak_mb_<m>_n<n>`` for the L-GP, the sparse L-GP and the GP.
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
    assert eff.crossovers(sizes, n, 2 * n) == []


def test_every_crossover_is_reported_and_the_unnumbered_key_is_the_first():
    """A curve that crosses a constant three times: up at √(10·100), down at √(1000·10⁴) (log-midpoints,
    the log-differences being ±1 at either end), and equal at a measured size."""
    sizes = [10, 100, 1000, 10_000, 100_000]
    y1, y2 = [1.0, np.e**2, np.e**2, 1.0, 2.0], [np.e] * 4 + [2.0]
    found = eff.crossovers(sizes, y1, y2)
    assert found == pytest.approx([np.sqrt(10 * 100), np.sqrt(1000 * 10_000), 100_000], rel=1e-12)
    rows = [{"model": m, "n": n, "test_tau_std": 1.0, **{k: y for k in ("fit_s", "fit_cpu_s", "predict_us",
                                                                      "predict_mean_us", "peak_mb", "peak_total_mb",
                                                                      "test_rms")}}
            for m, ys in (("sparse", y1), ("delan", y2)) for n, y in zip(sizes, ys)]
    figures = eff.figures_from_rows(rows, ["sparse", "delan"], sizes)
    assert figures["crossover_fit_s_sparse_delan"] == figures["crossover_fit_s_sparse_delan_1"] == found[0]
    assert [figures[f"crossover_fit_s_sparse_delan_{k}"] for k in (1, 2, 3)] == found
    assert "crossover_fit_s_sparse_delan_4" not in figures


def test_plan_runs_the_exact_models_up_to_1000_and_the_scaling_ones_at_log_scale():
    jobs = eff.study_jobs(list(eff.MODELS), eff.SIZES, eff.LARGE_SIZES)
    sizes = {m: sorted(dict(j.params)["n"] for j in jobs if dict(j.params)["model"] == m) for m in eff.MODELS}
    assert sizes["lgp"] == sizes["gp"] == list(eff.SIZES) and max(eff.SIZES) == eff.EXACT_MAX_N
    assert sizes["sparse"] == sizes["delan"] == list(eff.SIZES) + [10_000, 100_000]
    # the L-GP's job is unchanged: its key is the one revision 1 stored (job_grid's), the others are new
    from drake_pigp.studies import job_grid

    old = job_grid(eff.efficiency_job, seeds=[eff.SEED], name="efficiency", n=[50], model=["lgp", "gp"], quick=[False])
    new = {dict(j.params)["model"]: j.key for j in eff.study_jobs(["lgp", "gp"], [50], [])}
    assert new["lgp"] == old[0].key and new["gp"] != old[1].key


def test_delan_budget_is_a_fixed_number_of_steps_at_every_size():
    for n in (50, 511, 512, 1000, 10_000, 100_000):
        epochs = eff.job_options("delan", n)["epochs"]
        steps_per_epoch = max(n // 512, 1)  # DeLaN's minibatch 512, the incomplete one dropped
        assert eff.DELAN_STEPS <= epochs * steps_per_epoch < eff.DELAN_STEPS + steps_per_epoch
    assert eff.job_options("delan", 8, tiny=True)["epochs"] == eff.TINY_OPTIONS["delan"]["epochs"]


def test_robot_log_row_is_read_from_lgp_scale_json(tmp_path):
    stored = {"sparse_fit_s_n7_n100000": 600.0, "sparse_fit_cpu_s_n7_n100000": 380.0, "sparse_query_us_n7_n100000": 170.0,
              "sparse_peak_mb_n7_n100000": 1100.0, "sparse_rms_n7_n100000": 0.1, "exact_fit_s_n7_n2000": 9.0}
    path = tmp_path / "lgp_scale.json"
    path.write_text(json.dumps(stored))
    figures = eff.robot_log_figures(path)
    assert figures["robot_log_fit_s_sparse_n100000"] == 600.0 and figures["robot_log_test_rms_sparse_n100000"] == 0.1
    assert figures["robot_log_predict_us_sparse_n100000"] == 170.0
    assert not any("exact" in k or "n2000" in k for k in figures)
    assert eff.robot_log_figures(tmp_path / "absent.json") == {}


@pytest.mark.slow  # its reduced study takes about a minute, not the few seconds issue 12 asks; slow until it is
def test_quick_study_writes_the_issue_keys(tmp_path):
    figures = eff.main(["--quick", "--workers", "2", "--no-progress", "--out", str(tmp_path)])
    written = json.loads((tmp_path / "efficiency.json").read_text())
    assert written.keys() == figures.keys()
    assert written["models"] == "lgp,sparse,gp" and "fit_s_sparse_n400" in written and "fit_s_lgp_n400" not in written
    for m in ("lgp", "sparse", "gp"):
        for n in (20, 40):
            assert written[f"fit_s_{m}_n{n}"] > 0
            assert 0 < written[f"predict_us_{m}_n{n}"] < 1e6
            assert 0 <= written[f"peak_mb_{m}_n{n}"] <= written[f"peak_total_mb_{m}_n{n}"]
    assert written["test_rms_lgp_n40"] < written["test_tau_std"]  # the L-GP beats the zero predictor
    assert written["test_rms_sparse_n400"] < written["test_tau_std"]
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
