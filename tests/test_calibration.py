"""The L-GP's model-discrepancy term and its choice on validation data (benchmarks.calibration)."""

import json

import numpy as np
import pytest

from drake_pigp.models import LagrangianGP
from drake_pigp.models.lgp_fit import calibrate_discrepancy, select_discrepancy_by_validation, validation_nlpd
from drake_pigp.models.lgp_hyperparameters import LagrangianGPHyperparameters


@pytest.fixture(scope="module")
def two_link():
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    true = MultibodyModel(make_two_link_plant(masses=(1.0, 1.0), lengths=(1.0, 1.0), gravity=10.0, damping=(1.0, 1.0)))
    prior = MultibodyModel(make_two_link_plant(masses=(1.5, 0.5), lengths=(1.5, 0.5), gravity=10.0, damping=(1.5, 0.5)))
    return true, prior


def _samples(true, n, rng, coulomb=0.0, noise=0.05):
    q, v, a = (rng.uniform(-1, 1, (n, 2)) for _ in range(3))
    tau = np.stack([true.inverse_dynamics(*x)[0] for x in zip(q, v, a)]) + coulomb * np.tanh(v / 0.05)
    return q, v, a, tau, tau + noise * rng.standard_normal(tau.shape)


def test_discrepancy_enters_the_gram_and_the_torque_covariance(two_link):
    true, prior = two_link
    rng = np.random.default_rng(0)
    q, v, a, _, tau = _samples(true, 12, rng)
    hp0 = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior, "viscous", torque_noise=0.05, accel_noise=0.01)
    delta = np.array([0.2, 0.07])
    hp = hp0.replace(discrepancy=delta)
    assert "discrepancy[1]" in hp.vector_names()
    M0 = np.stack([np.eye(2)] * 3)
    # the Gram's per-sample blocks: σ_τ² I + σ_α² M0 M0ᵀ + diag δ²
    np.testing.assert_allclose(np.asarray(hp.noise_blocks(M0)) - np.asarray(hp0.noise_blocks(M0)),
                               np.stack([np.diag(delta ** 2)] * 3), atol=1e-15)
    with pytest.raises(ValueError, match="discrepancy"):
        hp0.replace(discrepancy=np.ones(3))
    with pytest.raises(ValueError, match="discrepancy"):
        hp0.replace(discrepancy=np.array([0.1, -1.0]))
    model = LagrangianGP.condition(hp, q, v, a, tau, prior)
    # the same posterior with δ moved into a per-joint torque noise: only the prediction differs, by diag δ²
    qs, vs, as_ = (rng.uniform(-1, 1, (5, 2)) for _ in range(3))
    cov = model.torque_variance(qs, vs, as_)
    mean, cov_id = model.inverse_dynamics(qs, vs, as_)
    np.testing.assert_array_equal(cov, cov_id)
    lagrangian_part = cov - np.diag(delta ** 2)
    assert np.all(np.linalg.eigvalsh(lagrangian_part) > -1e-12)  # still a covariance without the term
    assert np.all(np.diagonal(cov, axis1=1, axis2=2) >= delta ** 2)


def test_saved_model_keeps_the_discrepancy(two_link, tmp_path):
    true, prior = two_link
    rng = np.random.default_rng(1)
    q, v, a, _, tau = _samples(true, 10, rng)
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior, "viscous", torque_noise=0.05,
                                              discrepancy=[0.1, 0.3])
    model = LagrangianGP.condition(hp, q, v, a, tau, prior)
    model.save(tmp_path / "m.npz")
    loaded = LagrangianGP.load(tmp_path / "m.npz", prior=prior)
    np.testing.assert_array_equal(np.asarray(loaded.hyperparameters.discrepancy), [0.1, 0.3])
    x = rng.uniform(-1, 1, (3, 2))
    np.testing.assert_allclose(loaded.torque_variance(x, x, x), model.torque_variance(x, x, x), rtol=1e-12)


@pytest.mark.slow  # a validation-NLPD fit on the two-link
def test_validation_nlpd_is_the_models_predictive_density(two_link):
    """The JAX objective equals the Gaussian NLPD of the model's own prediction plus the noise blocks."""
    import jax.numpy as jnp

    from drake_pigp.models.lgp_posterior import prior_mass_matrices, prior_torque_mean, virtual_observations

    true, prior = two_link
    rng = np.random.default_rng(2)
    q, v, a, _, tau = _samples(true, 15, rng)
    qv, vv, av, _, tv = _samples(true, 7, rng)
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior, "viscous", torque_noise=0.05, accel_noise=0.02,
                                              discrepancy=[0.15, 0.05])
    model = LagrangianGP.condition(hp, q, v, a, tau, prior)
    mean, cov = model.inverse_dynamics(qv, vv, av)
    M0v = prior_mass_matrices(prior, qv)
    S = cov + 0.05 ** 2 * np.eye(2) + 0.02 ** 2 * np.einsum("nij,nkj->nik", M0v, M0v)
    r = tv - mean
    expected = np.mean([0.5 * (2 * np.log(2 * np.pi) + np.linalg.slogdet(S[i])[1] + r[i] @ np.linalg.solve(S[i], r[i]))
                        for i in range(len(r))])
    data = (tuple(jnp.asarray(x) for x in (q, v, a, tau, prior_torque_mean(prior, q, v, a, "viscous"),
                                           prior_mass_matrices(prior, q), np.zeros(2),
                                           virtual_observations(prior, np.zeros(2), True))),
            tuple(jnp.asarray(x) for x in (qv, vv, av, tv, prior_torque_mean(prior, qv, vv, av, "viscous"), M0v)))
    assert float(validation_nlpd(hp, data)) == pytest.approx(expected, rel=1e-9, abs=1e-9)


@pytest.mark.slow  # over a minute: fits the friction-less two-link twice
def test_validation_choice_calibrates_a_model_that_lacks_the_friction(two_link):
    """Coulomb friction (0.3 N·m) that the viscous model class lacks: the likelihood puts it into σ_τ,
    the posterior is overconfident against the true torque; δ chosen on validation data fixes that."""
    true, prior = two_link
    rng = np.random.default_rng(3)
    q, v, a, _, tau = _samples(true, 40, rng, coulomb=0.3)
    val = _samples(true, 40, rng, coulomb=0.3)
    qt, vt, at, tt, _ = _samples(true, 300, rng, coulomb=0.3)
    model = LagrangianGP.fit(q, v, a, tau, prior=prior, dissipation="viscous", seed=0, restarts=1, maxiter=80,
                             torque_noise=0.05, accel_noise=1e-3)

    def z_rms(m):
        mean, cov = m.inverse_dynamics(qt, vt, at)
        return float(np.sqrt(np.mean((mean - tt) ** 2 / np.diagonal(cov, axis1=1, axis2=2))))

    before = z_rms(model)
    assert before > 1.5  # overconfident: the friction misfit is not in the torque covariance
    validation = val[:3] + (val[4],)
    # the exact choice (gradient through the re-conditioned posterior) and the cheap fixed-point one
    exact = select_discrepancy_by_validation(model, validation)
    cheap = calibrate_discrepancy(model, validation)
    for calibrated in (exact, cheap):
        assert 0.7 <= z_rms(calibrated) <= 1.5
        nlpd_before, nlpd_after = calibrated.info["validation_nlpd"]
        assert nlpd_after < nlpd_before
        # Coulomb 0.3 N·m at |v| ≫ 0.05 rad/s: the misfit's std is about 0.3 on both joints
        assert np.all(np.asarray(calibrated.hyperparameters.discrepancy) > 0.1)
    # two estimators of one δ from 40 validation samples (per-joint marginal vs the joint density with
    # the posterior re-conditioned inside the objective): the same size, not the same value
    # (measured 0.16 / 0.17 against 0.12 / 0.13 N·m; a variance estimate from 40 samples alone has
    # ~22 % relative std)
    np.testing.assert_allclose(np.asarray(cheap.hyperparameters.discrepancy),
                               np.asarray(exact.hyperparameters.discrepancy), rtol=0.5)
    with pytest.raises(ValueError, match="validation"):
        select_discrepancy_by_validation(model, (qt[:, :1], vt, at, tt))
    with pytest.raises(ValueError, match="validation"):
        calibrate_discrepancy(model, (qt, vt, at, tt[:-1]))


@pytest.mark.slow  # a minute: the benchmark's own run; the model's calibration properties stay in the default suite
def test_reduced_benchmark_two_link(tmp_path):
    from benchmarks import calibration

    figures = calibration.main(["--quick", "--tasks", "two_link", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "calibration.json").read_text())
    assert (tmp_path / "calibration.png").exists()
    for key in ("z_rms_two_link", "coverage95_two_link", "nlpd_two_link", "z_rms_two_link_before",
                "coverage95_two_link_before", "nlpd_two_link_before"):
        assert np.isfinite(data[key]) and data[key] == figures[key]
    # the test grid is interpolation inside the training box: calibrated before and after
    assert 0.7 <= data["z_rms_two_link"] <= 1.5
    assert 0.90 <= data["coverage95_two_link"] <= 0.99
    assert data["nlpd_two_link"] <= data["nlpd_two_link_before"] + 0.05


def _low_speed_hyperparameters(two_link, rng, n=12):
    true, prior = two_link
    q, v, a, _, tau = _samples(true, n, rng)
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior, "viscous", torque_noise=0.05, accel_noise=0.01,
                                              discrepancy=[0.05, 0.02])
    return (q, v, a, tau), hp.replace(discrepancy_low_speed=np.array([0.3, 0.1]),
                                      discrepancy_velocity=np.array([0.1, 0.2]))


def test_low_speed_discrepancy_is_the_closed_form_in_the_gram_and_the_covariance(two_link, tmp_path):
    """``δ_j(q̇_j)² = δ_j² + δ_s,j² exp(-q̇_j² / (2 v_δ,j²))`` in the Gram's blocks and the torque
    covariance, JAX and compiled NumPy alike, kept by save/load; the constant ``δ`` is its special case."""
    true, prior = two_link
    rng = np.random.default_rng(4)
    (q, v, a, tau), hp = _low_speed_hyperparameters(two_link, rng)
    assert "discrepancy_velocity[1]" in hp.vector_names() and hp.state_dependent_discrepancy
    constant = hp.replace(discrepancy_low_speed=None, discrepancy_velocity=None)
    assert not constant.state_dependent_discrepancy
    M0 = np.stack([np.eye(2)] * 3)
    vs = np.array([[0.0, 0.0], [0.1, -0.2], [3.0, 5.0]])
    expected = np.array([0.05, 0.02]) ** 2 + np.array([0.3, 0.1]) ** 2 * np.exp(-0.5 * (vs / [0.1, 0.2]) ** 2)
    np.testing.assert_allclose(np.asarray(hp.discrepancy_variance(vs)), expected, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(hp.noise_blocks(M0, vs)) - np.asarray(constant.noise_blocks(M0, vs)),
                               np.stack([np.diag(e) for e in expected - [0.05 ** 2, 0.02 ** 2]]), atol=1e-15)
    np.testing.assert_allclose(np.asarray(hp.discrepancy_variance(vs))[0], [0.05 ** 2 + 0.09, 0.02 ** 2 + 0.01])
    with pytest.raises(ValueError, match="v:"):
        hp.noise_blocks(M0)
    with pytest.raises(ValueError, match="both or neither"):
        constant.replace(discrepancy_low_speed=np.ones(2))
    with pytest.raises(ValueError, match="discrepancy_low_speed"):
        hp.replace(discrepancy=None)
    with pytest.raises(ValueError, match="discrepancy_velocity"):
        hp.replace(discrepancy_velocity=np.ones(3))
    model = LagrangianGP.condition(hp, q, v, a, tau, prior)
    qs, vs, as_ = (rng.uniform(-1, 1, (6, 2)) for _ in range(3))
    vs[0] = 0.0
    cov = model.torque_variance(qs, vs, as_)
    lagrangian_part = cov - np.asarray(hp.discrepancy_covariance(vs))
    assert np.all(np.linalg.eigvalsh(lagrangian_part) > -1e-12)
    np.testing.assert_allclose(model.compile().torque_variance(qs, vs, as_), cov, rtol=0, atol=1e-10)
    model.save(tmp_path / "m.npz")
    loaded = LagrangianGP.load(tmp_path / "m.npz", prior=prior)
    np.testing.assert_array_equal(np.asarray(loaded.hyperparameters.discrepancy_velocity), [0.1, 0.2])
    np.testing.assert_allclose(loaded.torque_variance(qs, vs, as_), cov, rtol=1e-12)


@pytest.mark.slow  # half a minute on a loaded machine: two calibrations on 300 validation samples
def test_low_speed_calibration_finds_a_misfit_at_low_speed(two_link):
    """A Stribeck-like misfit ``0.4 exp(-(q̇/0.1)²) tanh(q̇/0.02)`` N·m that only low speeds see: the
    low-speed form puts its variance there (v_δ about the misfit's width, δ_s about its size) and
    scores a better validation likelihood than the constant δ, which spreads it over every speed."""
    true, prior = two_link
    rng = np.random.default_rng(5)

    def with_misfit(n, slow_fraction=0.5):
        q, v, a, tau, tau_m = _samples(true, n, rng)
        slow = rng.random(n) < slow_fraction
        v[slow] *= 0.15
        tau = np.stack([true.inverse_dynamics(*x)[0] for x in zip(q, v, a)])
        tau = tau + 0.4 * np.exp(-(v / 0.1) ** 2) * np.tanh(v / 0.02)
        return q, v, a, tau + 0.02 * rng.standard_normal(tau.shape)

    q, v, a, tau = with_misfit(20)
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior, "viscous", torque_noise=0.02, accel_noise=1e-3,
                                              discrepancy=0.05)
    model = LagrangianGP.condition(hp, q, v, a, tau, prior)
    validation = with_misfit(300)
    constant = calibrate_discrepancy(model, validation, iterations=1)
    low_speed = calibrate_discrepancy(model, validation, iterations=1, form="low_speed")
    assert low_speed.info["validation_nlpd"][1] < constant.info["validation_nlpd"][1] - 0.1
    hp_l = low_speed.hyperparameters
    assert np.all((np.asarray(hp_l.discrepancy_velocity) > 0.02) & (np.asarray(hp_l.discrepancy_velocity) < 0.3))
    assert np.all(np.asarray(hp_l.discrepancy_low_speed) > 0.1)
    with pytest.raises(ValueError, match="form"):
        calibrate_discrepancy(model, validation, form="quadratic")
