"""The generalisation study (benchmarks/generalisation.py) and its scores (drake_pigp.metrics).

Measured facts: the batched closed-form two-link torque equals ``MultibodyPlant``'s inverse
dynamics; coverage and NLPD equal their closed forms (exact interval cases, SciPy's Gaussian log
density, Gauss–Hermite quadrature over the measurement noise) and a calibrated Gaussian covers
95 %; the reduced study writes the issue's keys, and the L-GP trained on ``q̇ = q̈ = 1`` data
beats the zero predictor on the ``a = 1`` grid.
"""

import json
import pathlib
import sys

import numpy as np
import pytest
from scipy.stats import multivariate_normal

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # the repo root, for `benchmarks`

from drake_pigp.metrics import gaussian_nlpd, interval_coverage, torque_rms  # noqa: E402

Z95 = 1.959963984540054


# --- metrics against closed forms -----------------------------------------------------------------
def test_torque_rms_is_the_root_mean_square_over_states_and_joints():
    mean = np.array([[1.0, 2.0], [3.0, 4.0]])
    truth = mean + np.array([[1.0, -1.0], [3.0, 0.0]])
    assert torque_rms(mean, truth) == pytest.approx(np.sqrt((1 + 1 + 9 + 0) / 4), rel=1e-15)


def test_interval_coverage_counts_entries_inside_the_95_percent_interval():
    sigma = np.array([[0.5, 2.0], [1.0, 3.0]])
    cov = np.zeros((2, 2, 2))
    cov[:, [0, 1], [0, 1]] = sigma**2
    cov[:, 0, 1] = cov[:, 1, 0] = 0.3 * sigma[:, 0] * sigma[:, 1]  # off-diagonals play no part
    mean = np.zeros((2, 2))
    inside, outside = (Z95 - 1e-6) * sigma, (Z95 + 1e-6) * sigma
    truth = np.array([[inside[0, 0], -outside[0, 1]], [-inside[1, 0], inside[1, 1]]])
    assert interval_coverage(mean, cov, truth) == 0.75
    # a noise variance widens the interval: σ_n² = 3 σ² doubles row 0's (to 2 z σ ∋ 1.9 z σ), while
    # row 1's σ = (1, 3) only grows to sqrt(1.75) and sqrt(21) < 1.9 σ
    far = 1.9 * Z95 * sigma
    assert interval_coverage(mean, cov, far) == 0.0
    assert interval_coverage(mean, cov, far, noise_var=3 * sigma[0] ** 2) == 0.5
    assert interval_coverage(mean, cov, truth, level=0.5) == 0.0


def test_interval_coverage_of_a_calibrated_gaussian_is_its_level():
    rng = np.random.default_rng(0)
    b = 200_000
    A = rng.standard_normal((b, 2, 2))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(2)
    mean = rng.standard_normal((b, 2))
    truth = mean + np.einsum("bij,bj->bi", np.linalg.cholesky(cov), rng.standard_normal((b, 2)))
    # binomial std of the fraction: sqrt(0.95 · 0.05 / (2 b)) ≈ 3.4e-4; 5 std
    assert interval_coverage(mean, cov, truth) == pytest.approx(0.95, abs=1.8e-3)


def test_gaussian_nlpd_equals_scipys_log_density_without_noise():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((5, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 0.2 * np.eye(3)
    mean, truth = rng.standard_normal((5, 3)), rng.standard_normal((5, 3))
    expected = -np.mean([multivariate_normal(mean[i], cov[i]).logpdf(truth[i]) for i in range(5)])
    assert gaussian_nlpd(mean, cov, truth) == pytest.approx(expected, rel=1e-12)


def test_gaussian_nlpd_with_noise_is_the_expected_density_of_a_measurement():
    """E_ε[−log N(τ + ε; τ̂, Σ + diag σ²)] by Gauss–Hermite quadrature (exact: the integrand is quadratic)."""
    rng = np.random.default_rng(2)
    A = rng.standard_normal((4, 2, 2))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(2)
    mean, truth = rng.standard_normal((4, 2)), rng.standard_normal((4, 2))
    noise_var = np.array([0.3, 1.7])
    nodes, weights = np.polynomial.hermite_e.hermegauss(3)  # ∫ f(x) exp(−x²/2) dx
    weights = weights / weights.sum()
    expected = 0.0
    for i in range(4):
        density = multivariate_normal(mean[i], cov[i] + np.diag(noise_var))
        for x1, w1 in zip(nodes, weights):
            for x2, w2 in zip(nodes, weights):
                eps = np.sqrt(noise_var) * np.array([x1, x2])
                expected -= w1 * w2 * density.logpdf(truth[i] + eps) / 4
    assert gaussian_nlpd(mean, cov, truth, noise_var=noise_var) == pytest.approx(expected, rel=1e-12)


def test_metrics_name_the_bad_argument():
    mean = np.zeros((3, 2))
    with pytest.raises(ValueError, match="truth"):
        torque_rms(mean, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="cov"):
        interval_coverage(mean, np.zeros((3, 2)), mean)
    with pytest.raises(ValueError, match="level"):
        interval_coverage(mean, np.zeros((3, 2, 2)), mean, level=1.5)
    with pytest.raises(ValueError, match="noise_var"):
        gaussian_nlpd(mean, np.zeros((3, 2, 2)), mean, noise_var=-1.0)


# --- the study's ground truth and plan ------------------------------------------------------------
pytest.importorskip("pydrake")
from benchmarks import generalisation as gen  # noqa: E402


def test_two_link_closed_form_equals_multibody_plant_inverse_dynamics():
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    true = MultibodyModel(make_two_link_plant(masses=gen.MASSES, lengths=gen.LENGTHS, gravity=gen.GRAVITY,
                                              damping=(0.0, 0.0)))
    rng = np.random.default_rng(3)
    q, v, vdot = (rng.uniform(-3, 3, (20, 2)) for _ in range(3))
    expected = np.asarray(true.inverse_dynamics(q, v, vdot)[0])
    np.testing.assert_allclose(gen.two_link_inverse_dynamics(q, v, vdot), expected, rtol=1e-12, atol=1e-11)


def test_data_sets_are_shared_by_models_and_noise_levels_and_the_grid_by_every_job():
    q0, v0, a0, tau0, s0 = gen.make_dataset(3, 20, "uniform", 0)
    q1, v1, a1, tau1, s1 = gen.make_dataset(3, 20, "uniform", 10)
    np.testing.assert_array_equal(q0, q1)
    np.testing.assert_array_equal(v0, v1)
    assert np.all(s0 == 0) and np.allclose(s1, 0.1 * gen.torque_std("uniform"))
    assert np.std(tau1 - tau0) == pytest.approx(np.mean(s1), rel=0.6)  # 40 draws of the noise
    qf, vf, af, _, _ = gen.make_dataset(3, 20, "fixed", 0)
    assert np.all(vf == 1) and np.all(af == 1) and np.all(np.abs(qf) <= 1)
    first = next(gen.grid_chunks(25_000))
    again = next(gen.grid_chunks(25_000))
    assert first[0].shape == (gen.CHUNK, 2)
    np.testing.assert_array_equal(first[2], again[2])
    assert sum(c[0].shape[0] for c in gen.grid_chunks(25_000)) == 25_000


def test_plan_cuts_the_ensemble_and_the_noise_axes_to_the_headline_size():
    jobs = gen.study_jobs(["lgp", "ensemble"], sizes=(10, 50), noises=(0, 1, 10), families=("fixed", "uniform"),
                          seeds=(0, 1), headline_D=50)
    cells = {(j.kwargs["model"], j.kwargs["D"], j.kwargs["family"], j.kwargs["noise"]) for j in jobs}
    assert {c for c in cells if c[0] == "lgp"} == {("lgp", 10, "fixed", 0), ("lgp", 50, "fixed", 0), ("lgp", 50, "fixed", 1),
                                                   ("lgp", 50, "fixed", 10), ("lgp", 50, "uniform", 0)}
    assert {c for c in cells if c[0] == "ensemble"} == {("ensemble", 50, "fixed", 0), ("ensemble", 50, "fixed", 10)}
    assert len(jobs) == 2 * (len(cells))
    full = gen.study_jobs(["lgp"], sizes=(10, 50), noises=(0, 10), families=("fixed", "uniform"), seeds=(0,),
                          all_cells=True)
    assert len(full) == 2 * 2 * 2


def test_cost_estimate_prices_each_job_at_its_nearest_measured_size():
    jobs = gen.study_jobs(["lgp", "mlp"], sizes=(10, 20, 200), noises=(0,), families=("fixed",), seeds=(0, 1))
    rows = [{"model": "lgp", "D": 10, "fit_cpu_s": 1.0, "eval_cpu_s": 2.0},
            {"model": "lgp", "D": 10, "fit_cpu_s": 1.0, "eval_cpu_s": 4.0},
            {"model": "lgp", "D": 100, "fit_cpu_s": 10.0, "eval_cpu_s": 40.0},
            {"model": "lgp", "D": 10, "fit_cpu_s": 1.0, "eval_cpu_s": 2.0, "eval_version": 2},
            {"model": "lgp", "D": 10, "fit_cpu_s": 1.0, "eval_cpu_s": 5.0, "eval_version": 2},
            {"model": "lgp", "D": 10, "fit_cpu_s": 1.0, "eval_cpu_s": 300.0}]  # an older, slower evaluation
    costs = gen.job_cost_s(rows)
    assert costs == {("lgp", 10): 4.5, ("lgp", 100): 50.0}  # D = 10: the median of the two newer jobs
    # D = 10, 20 at the D = 10 median (20 is nearer 10 than 100 on a log scale), D = 200 at D = 100's; mlp unknown
    assert gen.estimate_cpu_s(jobs, costs) == (2 * 4.5 + 2 * 4.5 + 2 * 50.0, 6)


def test_unavailable_models_are_refused_by_name():
    from benchmarks._models import ModelUnavailable, available, fit_model

    assert available("lgp") and available("gp")
    with pytest.raises(ValueError, match="name"):
        fit_model("nope", np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), seed=0)
    if not available("delan"):
        with pytest.raises(ModelUnavailable, match="drake_pigp.models.delan"):
            fit_model("delan", np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), seed=0)


def test_quick_study_writes_the_issue_keys_and_the_lgp_beats_the_zero_predictor(tmp_path):
    figures = gen.main(["--quick", "--in-process", "--no-progress", "--out", str(tmp_path)])
    written = json.loads((tmp_path / "generalisation.json").read_text())
    assert written.keys() == figures.keys()
    assert written["num_datasets"] == 2 and written["num_grid_points"] == 2000
    for m in ("lgp", "gp"):
        for D in (10, 20):
            for a in ("a1", "a2", "a3"):
                assert np.isfinite(written[f"rms_{m}_D{D}_s0_{a}"])
        assert 0.0 <= written[f"coverage_{m}_D10_s10_a1"] <= 1.0
        assert np.isfinite(written[f"nlpd_{m}_D10_s10_a1"])
    assert written["rms_lgp_D10_s0_a1"] < written["rms_zero_a1"]
    assert "coverage_lgp_a1" in written
    assert "lgp_over_delan_rms_a1" not in written  # DeLaN did not run here
    for name in ("rms_vs_a", "rms_vs_D", "coverage_vs_a"):
        assert (tmp_path / f"generalisation_{name}.png").stat().st_size > 0
    # a rerun finds every job on disk
    again = gen.main(["--quick", "--in-process", "--no-progress", "--out", str(tmp_path)])
    assert again["num_run"] == 0 and again["rms_lgp_D10_s0_a1"] == written["rms_lgp_D10_s0_a1"]


# --- the L-GP's batched grid evaluation -----------------------------------------------------------
@pytest.fixture(scope="module")
def conditioned_lgp():
    """A conservative L-GP conditioned (not trained: initial hyperparameters) on a D = 12 data set."""
    from drake_pigp.models import LagrangianGP

    q, v, vdot, tau, _ = gen.make_dataset(5, 12, "uniform", 0)
    hp = LagrangianGP.initial_hyperparameters(q, v, vdot, tau, None, dissipation=None)
    return LagrangianGP.condition(hp, q, v, vdot, tau, None)


def test_batched_lgp_mean_equals_the_compiled_per_state_evaluator(conditioned_lgp):
    """The study's grid path (whole chunks through JAX) against the per-state NumPy evaluator it replaced."""
    from benchmarks._models import BatchedLagrangianGPMean

    batched = BatchedLagrangianGPMean(conditioned_lgp, chunk=64)  # several chunks and a padded last one
    compiled = conditioned_lgp.compile()
    qu, vu, au = next(gen.grid_chunks(150, chunk=150))
    for a in (1.0, 3.0):
        expected = compiled.torque_mean(a * qu, a * vu, a * au)
        found = batched.torque(a * qu, a * vu, a * au)
        assert np.max(np.abs(found - expected)) <= 1e-9 * np.max(np.abs(expected))


def test_batched_lgp_mean_refuses_what_it_does_not_cover(conditioned_lgp):
    from types import SimpleNamespace

    from benchmarks._models import BatchedLagrangianGPMean

    with pytest.raises(ValueError, match="chunk"):
        BatchedLagrangianGPMean(conditioned_lgp, chunk=0)
    with pytest.raises(ValueError, match="vdot"):
        BatchedLagrangianGPMean(conditioned_lgp).torque(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((4, 2)))
    with_prior = SimpleNamespace(prior=object(), hyperparameters=conditioned_lgp.hyperparameters,
                                 dissipation_kind="rayleigh")
    with pytest.raises(ValueError, match="a prior, dissipation 'rayleigh'"):
        BatchedLagrangianGPMean(with_prior)
