"""``python -m diagrams.tracking_frequency_sweep``: the cost model and the estimate on synthetic job
tables (fast), and the ``--quick`` run end to end (slow: a fit and ten closed loops)."""

import json

import numpy as np
import pytest

from diagrams import tracking_frequency_sweep as sweep


def _rows(omegas, controllers, starts, cost):
    """A synthetic job table: ``elapsed_s = cost(omega, c)``, ``err_l2 = omega * (1 + seed)``."""
    return [{"controller": c, "omega": w, "seed": s, "err_l2": w * (1 + s), "elapsed_s": cost(w, c),
             "simulated_s": sweep.PERIODS * 2 * np.pi / w, "nonfinite": 0}
            for c in controllers for w in omegas for s in range(starts)]


def test_plan_cost_exact_for_a_power_law():
    # job cost ∝ simulated time ∝ 1/ω is a line in log-log: the interpolation is exact inside the
    # measured range, so the estimate of any plan there is the plan's own sum
    controllers = ["pdp_param", "natvar_lgp"]
    rate = {"pdp_param": 10.0, "natvar_lgp": 2.0}  # simulated s per wall s
    cost = lambda w, c: sweep.PERIODS * 2 * np.pi / w / rate[c]
    rows = _rows(np.geomspace(0.1, 10, 3).tolist(), controllers, 2, cost)
    omegas = np.geomspace(0.1, 10, 20)
    expected = 20 * sum(cost(w, c) for c in controllers for w in omegas)
    assert sweep.plan_cost(rows, controllers, 20, 20, 0.1, 10.0) == pytest.approx(expected, rel=1e-12)
    # outside the measured range the cost is held flat (no extrapolation)
    assert sweep.plan_cost(rows, controllers, 1, 1, 0.01, 0.01) == pytest.approx(
        sum(cost(0.1, c) for c in controllers), rel=1e-12)


def test_report_figures_and_partial_table():
    controllers = list(sweep.CONTROLLERS)
    omegas = np.geomspace(0.1, 10, 3).tolist()
    rows = _rows(omegas, controllers, 3, lambda w, c: 1.0 + 5.0 / w)
    figures = sweep.report(rows, controllers, omegas, plan=(20, 20, 0.1, 10.0))
    for c in controllers:
        for w in omegas:
            assert figures[f"err_l2_median_{c}_w{sweep.omega_key(w)}"] == pytest.approx(2 * w)  # seeds 0..2
            assert figures[f"err_l2_q25_{c}_w{sweep.omega_key(w)}"] == pytest.approx(1.5 * w)
        # job_s = 1 + 5/ω = overhead + simulated / realtime with simulated = 8π/ω
        assert figures[f"job_overhead_s_{c}"] == pytest.approx(1.0)
        assert figures[f"job_realtime_{c}"] == pytest.approx(8 * np.pi / 5)
    assert figures["estimate_authors_s_1w"] == pytest.approx(16 * figures["estimate_authors_s_16w"])
    assert figures["estimate_authors_s_1w"] == figures["estimate_authors_total_cpu_s"]
    assert figures["estimate_plan_s"] > 0 and figures["num_runs"] == len(rows)
    assert "estimate_plan_loop_cpu_s" not in figures  # jobs stored without their CPU time
    # with the loops' CPU time (here a third of the job's time) the CPU estimates scale with it
    for r in rows:
        r["loop_cpu_s"] = r["elapsed_s"] / 3
    cpu = sweep.report(rows, controllers, omegas, plan=(20, 20, 0.1, 10.0))
    assert cpu["estimate_plan_loop_cpu_s"] == pytest.approx(cpu["estimate_plan_s"] / 3, rel=1e-12)
    assert cpu["estimate_authors_loop_cpu_s_16w"] == pytest.approx(cpu["estimate_authors_s_16w"] / 3, rel=1e-12)
    # a partial table (an interrupted run): the frequencies it lacks are left out, not NaN
    partial = [r for r in rows if r["omega"] != omegas[-1]]
    figures = sweep.report(partial, controllers, omegas)
    assert f"err_l2_median_pdp_param_w{sweep.omega_key(omegas[-1])}" not in figures
    assert "estimate_plan_s" not in figures


@pytest.mark.slow
def test_quick_sweep(tmp_path):
    figures = sweep.main(["--quick", "--workers", "1", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "tracking_frequency_sweep.json").read_text())
    assert saved["num_runs"] == 2 * 1 * len(sweep.CONTROLLERS) == figures["num_runs"]
    assert saved["complete"] and saved["executor"] == "process"
    for c in sweep.CONTROLLERS:
        for w in np.geomspace(5.0, 10.0, 2):
            key = f"err_l2_median_{c}_w{sweep.omega_key(w)}"
            assert np.isfinite(saved[key]) and saved[key] > 0, key
            assert saved[f"err_l2_q25_{c}_w{sweep.omega_key(w)}"] <= saved[key]
    assert saved["nonfinite_inputs"] == 0
    assert saved["estimate_authors_s_16w"] * 16 == saved["estimate_authors_s_1w"]
    assert saved["estimate_plan_loop_cpu_s"] > 0  # the closed loops' CPU time, stored with every job
    assert (tmp_path / "tracking_frequency_sweep.png").stat().st_size > 10_000
    # resumable: a rerun finds every job stored and runs none
    again = sweep.main(["--quick", "--workers", "1", "--out", str(tmp_path)])
    assert again["num_run"] == 0 and again["num_runs"] == saved["num_runs"] and again["fit_s"] == 0.0
    # the same jobs on a Dask local cluster give the same figures (the model is reused, the jobs rerun)
    import shutil

    shutil.rmtree(tmp_path / "jobs")
    dask = sweep.main(["--quick", "--dask", "1", "--out", str(tmp_path)])
    assert dask["executor"] == "dask" and dask["num_run"] == saved["num_runs"] and dask["complete"]
    for c in sweep.CONTROLLERS:
        key = f"err_l2_median_{c}_w{sweep.omega_key(10.0)}"
        assert dask[key] == pytest.approx(saved[key], rel=1e-9), key
