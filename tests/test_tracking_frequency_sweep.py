"""Smoke test of ``python -m diagrams.tracking_frequency_sweep --quick`` (2 frequencies, 1 start)."""

import json

import numpy as np

from diagrams import tracking_frequency_sweep as sweep


def test_quick_sweep(tmp_path):
    figures = sweep.main(["--quick", "--workers", "1", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "tracking_frequency_sweep.json").read_text())
    assert saved["num_runs"] == 2 * 1 * len(sweep.CONTROLLERS) == figures["num_runs"]
    for c in sweep.CONTROLLERS:
        for w in np.geomspace(5.0, 10.0, 2):
            key = f"err_l2_median_{c}_w{sweep.omega_key(w)}"
            assert np.isfinite(saved[key]) and saved[key] > 0, key
            assert saved[f"err_l2_q25_{c}_w{sweep.omega_key(w)}"] <= saved[key]
    assert saved["nonfinite_inputs"] == 0
    assert saved["estimate_authors_s_16w"] * 16 == saved["estimate_authors_s_1w"]
    assert (tmp_path / "tracking_frequency_sweep.png").stat().st_size > 10_000
    # resumable: a rerun finds every job stored and runs none
    again = sweep.main(["--quick", "--workers", "1", "--out", str(tmp_path)])
    assert again["num_run"] == 0 and again["num_runs"] == saved["num_runs"] and again["fit_s"] == 0.0
