"""Smoke test of ``python -m diagrams.lgp_tracking`` (short duration, a cheap L-GP fit)."""

import json

import numpy as np
import pytest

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
    for stem in ("lgp_tracking_angles", "lgp_tracking_error", "lgp_tracking_torque",
                 "lgp_tracking_projector", "lgp_tracking_bound"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 10_000
    # issue 17's comparison: six controllers, the same figures each
    for c in ("pdp_param", "pdp_lgp", "nat_param", "nat_lgp", "natvar_lgp", "exact"):
        for name in ("err_l2", "tau_l2", "tau_max_ss", "e_max", "e_mean", "de_mean", "err_l2int"):
            assert np.isfinite(figures[f"{name}_{c}"]), (name, c)
        assert figures[f"e_mean_{c}"] <= figures[f"e_max_{c}"]
    assert figures["err_l2_pdp_param"] == figures["err_l2_parametric"]  # the same closed loop
    assert figures["err_l2_pdp_lgp"] == figures["err_l2_lgp"]
    assert "tau_max_exact" in figures and "tau_max_pdp_lgp" in figures
    # the exact model beats the ±50 % one under the projector law too
    assert figures["err_l2_exact"] < figures["err_l2_nat_param"]
    # the variance-adaptive gain lies between its limits, K(0) = 1 and K_1 = 100
    assert 1.0 - 1e-9 <= figures["gain_mean_natvar_lgp"] <= figures["gain_max_natvar_lgp"] < 100.0
    # the error bound at work: a positive Δ̄, an ultimate bound ∝ Δ̄, a fraction in [0, 1]
    assert figures["bound_delta_tau_lgp"] > 0
    assert figures["bound_ultimate_lgp"] == pytest.approx(
        figures["bound_over_delta_tau"] * figures["bound_delta_tau_lgp"], rel=1e-12)
    assert 0.0 <= figures["bound_inside_fraction"] <= 1.0
    assert np.isfinite(figures["realtime_factor_natvar_lgp"])
    for key in lgp_tracking.RUNS:  # the loop's work: every law evaluation is a derivative evaluation
        assert figures[f"derivative_evaluations_{key}"] >= 3 * figures[f"steps_{key}"] > 0, key
        assert figures[f"us_per_derivative_cpu_{key}"] > 0, key
