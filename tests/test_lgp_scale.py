"""``benchmarks.lgp_scale``: the guarantee residuals on ground truth, the figures' names, and the
``--quick`` run (slow: a fresh process per fit; its sparse parts run when
``drake_pigp.models.SparseLagrangianGP`` exists, the exact parts always).

Ground truth for the residuals: ``MultibodyModel`` of the two-link plant, whose kinetic energy is an
exact quadratic form and whose unforced undamped motion conserves energy.
"""

import json

import numpy as np
import pytest

from benchmarks import lgp_scale


@pytest.fixture(scope="module")
def two_link():
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    return MultibodyModel(make_two_link_plant())  # with joint damping: energy_drift must cancel it


def test_quadratic_form_error_of_a_rigid_body_model(two_link):
    rng = np.random.default_rng(0)
    q, v = rng.uniform(-2, 2, (2, 10, 2))
    assert lgp_scale.quadratic_form_error(two_link, q, v, rng.uniform(-5, 5, 10)) <= 1e-12


def test_energy_drift_is_integrator_error_on_the_undamped_truth(two_link):
    """The plant has joint damping; ``energy_drift`` applies ``tau = tau_f(q, v)`` so the motion is the
    undamped one: the drift falls with the tolerance (thresholds of ``tests/test_lgp.py``)."""
    q0, v0 = np.array([0.6, -0.4]), np.array([0.5, 0.3])
    loose, e0 = lgp_scale.energy_drift(two_link, q0, v0, 3.0, 1e-5)
    tight, _ = lgp_scale.energy_drift(two_link, q0, v0, 3.0, 1e-9)
    assert abs(e0) > 1.0
    assert tight < 1e-6 and tight < 1e-2 * loose, (loose, tight)


def test_anchor_residuals_measure_the_potential_and_its_gradient(two_link):
    """``V`` and ``g`` at the anchor are the model's own (the hanging two-link: ``g(0) = 0``)."""
    anchor = np.zeros(2)
    assert lgp_scale.potential_at_anchor(two_link, anchor) == pytest.approx(abs(float(two_link.potential_energy(anchor))))
    assert lgp_scale.gravity_at_anchor(two_link, anchor) < 1e-12
    assert lgp_scale.gravity_at_anchor(two_link, np.array([0.5, 0.0])) > 1.0


def test_figures_carry_the_issues_names():
    """With the issue's sizes, the rows of the jobs give the keys issue 16 names (and the ratio)."""
    p = lgp_scale.plan(quick=False)
    rows = [{"key": "k1", "name": "lgp_scale_exact", "n": 2000, "seed": 0, "exact_rms_n7_n2000": 0.2},
            {"key": "k2", "name": "lgp_scale_sparse", "n": 2000, "seed": 0, "sparse_rms_n7_n2000": 0.21,
             "sparse_exact_hp_rms_n7_n2000": 0.2, "sparse_query_us_n7_n2000": 50.0},
            {"key": "k3", "name": "lgp_scale_sparse", "n": 100_000, "seed": 0, "sparse_rms_n7_n100000": 0.1,
             "sparse_fit_s_n7_n100000": 300.0, "sparse_peak_mb_n7_n100000": 2000.0,
             "sparse_query_us_n7_n100000": 60.0}]
    figures = lgp_scale.figures_from_rows(rows, p)
    assert figures["sparse_over_exact_rms_n7_n2000"] == pytest.approx(1.05)
    assert figures["sparse_exact_hp_over_exact_rms_n7_n2000"] == pytest.approx(1.0)
    assert figures["sparse_query_us_n7"] == 60.0
    for name in ("sparse_fit_s_n7_n100000", "sparse_peak_mb_n7_n100000", "sparse_rms_n7_n100000", "exact_rms_n7_n2000"):
        assert name in figures
    assert not {"key", "name", "n", "seed"} & set(figures)


def test_hyperparameters_handed_to_the_sparse_job_load_back_exactly(tmp_path):
    from drake_pigp.models import LagrangianGP

    rng = np.random.default_rng(0)
    q, v, a, tau = (rng.uniform(-1, 1, (6, 2)) for _ in range(4))
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau)
    path = tmp_path / "hp.npz"
    lgp_scale.save_hyperparameters(hp, path)
    back = lgp_scale.load_hyperparameters(hp, path)
    assert np.array_equal(np.asarray(back.to_vector()), np.asarray(hp.to_vector()))
    path.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="corrupt"):
        lgp_scale.load_hyperparameters(hp, path)
    np.savez(tmp_path / "foreign.npz", vector=np.zeros(3))
    with pytest.raises(ValueError, match="not a lgp_scale hyperparameter file"):
        lgp_scale.load_hyperparameters(hp, tmp_path / "foreign.npz")


@pytest.mark.slow
def test_quick_run_writes_the_figures(tmp_path):
    figures = lgp_scale.main(["--quick", "--out", str(tmp_path), "--no-progress"])
    stored = json.loads((tmp_path / "lgp_scale.json").read_text())
    assert (tmp_path / "lgp_scale.png").exists()
    p = lgp_scale.plan(quick=True)
    n = p["exact_size"]
    for name in (f"exact_fit_s_n7_n{n}", f"exact_peak_mb_n7_n{n}", f"exact_rms_n7_n{n}",
                 f"exact_query_us_n7_n{p['exact_query_size']}", "log_generation_s", "exact_quadratic_form_err"):
        assert np.isfinite(stored[name]), name
    # the exact L-GP's guarantees at the tolerances of tests/test_lgp.py
    assert stored["exact_quadratic_form_err"] <= 1e-12
    assert stored["exact_V0"] < 1e-10 and stored["exact_gradV0"] < 1e-10
    assert stored["exact_energy_drift"] < 1e-6
    # the held-out error is a fraction of the torque's spread even at these sizes
    assert stored[f"exact_rms_n7_n{n}"] < 0.3 * stored["test_tau_std"]
    if lgp_scale.sparse_available():
        largest = max(p["sparse_sizes"])
        for name in (f"sparse_fit_s_n7_n{largest}", f"sparse_peak_mb_n7_n{largest}", "sparse_query_us_n7",
                     f"sparse_over_exact_rms_n7_n{n}", f"sparse_rms_n7_n{largest}"):
            assert np.isfinite(stored[name]), name
        assert stored["sparse_quadratic_form_err"] <= 1e-12
        assert stored["sparse_V0"] < 1e-10 and stored["sparse_gradV0"] < 1e-10
        assert stored["sparse_energy_drift"] < 1e-6
    else:
        assert not any(name.startswith("sparse_") for name in stored if name != "sparse_available")
    assert set(figures) == set(stored)

