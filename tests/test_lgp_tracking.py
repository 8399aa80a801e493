"""Smoke test of ``python -m diagrams.lgp_tracking`` (short duration, a cheap L-GP fit)."""

import json

import numpy as np

from diagrams import lgp_tracking


def test_lgp_tracking_smoke(tmp_path):
    # 3 s of closed loop and a 1-restart, 30-iteration fit: the full pipeline, cheaply.
    lgp_tracking.main(["--duration", "3", "--seed", "1", "--out", str(tmp_path),
                       "--restarts", "1", "--maxiter", "30"])
    figures = json.loads((tmp_path / "lgp_tracking.json").read_text())
    for key in ("err_l2_parametric", "err_l2_lgp", "err_l2_exact", "err_max_parametric",
                "err_max_lgp", "err_max_exact", "realtime_factor", "fit_time_s",
                "model_tau_rms_lgp", "model_tau_rms_parametric", "tau_rms_lgp"):
        assert key in figures and np.isfinite(figures[key]), key
    # With 3 s the metric window (t >= 1.5 s) still holds the transient from x0, yet the exact
    # model must beat the ±50 % one there.
    assert figures["err_l2_exact"] < figures["err_l2_parametric"]
    assert figures["err_max_exact"] < figures["err_max_parametric"]
    assert figures["model_tau_rms_exact"] == 0.0
    assert figures["nonfinite_inputs"] == 0
    for stem in ("lgp_tracking_angles", "lgp_tracking_error", "lgp_tracking_torque"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 10_000
