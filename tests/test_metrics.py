"""``drake_pigp.metrics``: the error statistics the studies report."""

import subprocess
import sys

import numpy as np
import pytest

from drake_pigp.metrics import estimation_error_std, rms, time_rms


def test_rms_and_time_rms_against_closed_forms():
    assert rms([3.0, -4.0]) == pytest.approx(np.sqrt(12.5), rel=1e-15)
    np.testing.assert_allclose(rms([[1.0, 2.0], [3.0, 4.0]], axis=0), [np.sqrt(5.0), np.sqrt(10.0)], rtol=1e-15)
    # y = t on [0, 1]: RMS over time sqrt(1/3); the trapezoid rule on a non-uniform grid of y^2 = t^2
    # overestimates by sum h^3 / 6 over the intervals
    t = np.sort(np.r_[0.0, np.random.default_rng(0).uniform(0, 1, 400), 1.0])
    h = np.diff(t)
    expected = np.sqrt(1.0 / 3.0 + np.sum(h**3) / 6.0)
    assert time_rms(t, t) == pytest.approx(expected, rel=1e-12)
    assert time_rms(np.array([0.5]), np.array([-2.0])) == 2.0
    with pytest.raises(ValueError, match="t, y"):
        time_rms(t, t[:-1])


def test_estimation_error_std_leaves_out_the_bias_and_the_start_up():
    t = np.arange(0.0, 2.0, 0.001)
    truth = np.zeros((t.size, 2))
    estimate = np.column_stack([0.3 + np.sin(2 * np.pi * t), np.full(t.size, -0.5)])
    estimate[t < 1.0] = 100.0  # the start-up, left out
    std, err_rms = estimation_error_std(estimate, truth, t, skip=1.0)
    # joint 1: std of a full-period sine sqrt(1/2), joint 2: 0; joint 1's RMS adds its bias 0.3
    assert std == pytest.approx(np.sqrt(0.5 / 2), rel=1e-9)
    assert err_rms == pytest.approx(np.sqrt((0.5 + 0.09 + 0.25) / 2), rel=1e-9)
    # the shorter of the two records is compared
    assert estimation_error_std(estimate[:-10], truth, t, skip=1.0)[0] == pytest.approx(std, rel=1e-2)


def test_metrics_import_without_pydrake():
    code = "import sys, drake_pigp.metrics; print(sum(m.startswith('pydrake') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "0"
