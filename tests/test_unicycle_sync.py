"""Issue 5, closed loop 1: the unicycle synchronisation diagram (smoke test) and its small systems."""

import json

import numpy as np
import pytest

from drake_pigp.models.unicycle import unicycle_dynamics


def test_ego_unicycle_derivatives_equal_the_jax_model():
    from diagrams.unicycle_sync import EgoUnicycle

    ego = EgoUnicycle()
    ctx = ego.CreateDefaultContext()
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u = rng.standard_normal(3), rng.standard_normal(2)
        ctx.SetContinuousState(x)
        ego.GetInputPort("u").FixValue(ctx, u)
        xdot = ego.EvalTimeDerivatives(ctx).CopyToVector()
        np.testing.assert_allclose(xdot, unicycle_dynamics(x, u), atol=1e-15)
        np.testing.assert_array_equal(ego.GetOutputPort("state").Eval(ctx), x)


def test_heading_aligner_picks_the_branch_nearest_the_ego():
    from diagrams.unicycle_sync import HeadingAligner

    al = HeadingAligner(horizon=2)
    ctx = al.CreateDefaultContext()
    ref = np.array([[0.0, 0.0, 3.0], [0.1, 0.0, 3.1], [0.2, 0.0, 3.2]])
    al.GetInputPort("state_reference").FixValue(ctx, ref.reshape(-1))
    al.GetInputPort("state").FixValue(ctx, np.array([0.0, 0.0, -3.0 + 4 * np.pi]))
    out = al.GetOutputPort("reference").Eval(ctx).reshape(3, 3)
    np.testing.assert_allclose(out[:, 2], ref[:, 2] + 2 * np.pi * 1, atol=1e-12)  # 3.0 + 2π nearest to 4π − 3
    np.testing.assert_array_equal(out[:, :2], ref[:, :2])


def test_unicycle_sync_smoke(tmp_path):
    from diagrams.unicycle_sync import main

    figures = main(["--duration", "1.0", "--grid-points", "61", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "unicycle_sync.json").read_text())
    for key in ("tracking_rms_constrained", "tracking_rms_unconstrained", "violations_constrained",
                "violations_unconstrained", "reference_violation_u_constrained", "constrained_status"):
        assert key in data, key
    assert data == json.loads(json.dumps(figures))
    assert data["constrained_success"] is True
    # the constrained reference is trackable on the dense grid; the plain ML one is not
    assert data["reference_violation_u_constrained"] == 0.0
    assert data["reference_violation_u_unconstrained"] > 0.1
    # closed loop: inputs and states within their boxes (constrained: none)
    assert data["violations_constrained"] == 0
    assert data["max_input_excess_constrained"] <= 1e-6
    for stem in ("unicycle_sync_outputs", "unicycle_sync_inputs", "unicycle_sync_tracking"):
        assert (tmp_path / f"{stem}.png").stat().st_size > 1000


def test_unicycle_sync_rejects_bad_duration(tmp_path):
    from diagrams.unicycle_sync import main

    with pytest.raises(SystemExit):
        main(["--duration", "-1", "--out", str(tmp_path)])
