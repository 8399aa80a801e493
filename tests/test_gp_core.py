"""Exact GP regression against direct NumPy formulas, training, samples, and bad input.

Ground truth: the seed's posterior and log-marginal-likelihood formulas (seed 000, slides
"Gaussian Process Posteriors" / "Hyperparameter Learning") evaluated with np.linalg.solve and
np.linalg.slogdet on kernels written out independently in NumPy below.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drake_pigp.gp import (
    AffineMean,
    CallableMean,
    CholeskyError,
    ConstantMean,
    GaussianProcess,
    JitterWarning,
    Kernel,
    Linear,
    Periodic,
    QuadraticMean,
    SquaredExponential,
)

# --- independent NumPy kernels ------------------------------------------------------------


def np_se(X, X2, ell, var):
    D = (X[:, None, :] - X2[None, :, :]) / np.asarray(ell)
    return var * np.exp(-0.5 * np.sum(D**2, axis=-1))


def np_periodic(X, X2, T, ell, var):
    S = np.sin(np.pi * (X[:, None, :] - X2[None, :, :]) / np.asarray(T)) / np.asarray(ell)
    return var * np.exp(-2.0 * np.sum(S**2, axis=-1))


def np_linear(X, X2, var):
    return var * X @ X2.T


def np_posterior(Kxx, Ksx, Kss, r, m_s, noise):
    A = Kxx + noise**2 * np.eye(len(r))
    mean = m_s + Ksx @ np.linalg.solve(A, r)
    cov = Kss - Ksx @ np.linalg.solve(A, Ksx.T)
    return mean, cov


def np_lml(Kxx, r, noise):
    A = Kxx + noise**2 * np.eye(len(r))
    sign, logdet = np.linalg.slogdet(A)
    assert sign > 0
    return -0.5 * r @ np.linalg.solve(A, r) - 0.5 * logdet - 0.5 * len(r) * np.log(2 * np.pi)


@pytest.fixture
def data():
    rng = np.random.default_rng(42)
    X = rng.uniform(-3, 3, (40, 2))
    y = np.sin(X[:, 0]) * np.cos(0.5 * X[:, 1]) + 0.1 * rng.standard_normal(40)
    Xs = rng.uniform(-4, 4, (25, 2))
    return X, y, Xs


# Conditioning: noise 0.1 on a unit-variance kernel keeps cond(K) below ~1e4 here, so the
# two computations (Cholesky vs LU solve) agree to ~1e-13; 1e-10 is the bar.
TOL = dict(rtol=1e-10, atol=1e-10)


def test_posterior_and_lml_equal_numpy_se_ard(data):
    X, y, Xs = data
    ell, var, noise = np.array([0.8, 1.7]), 1.3, 0.1
    gp = GaussianProcess(SquaredExponential(lengthscale=ell, variance=var), noise=noise)
    post = gp.condition(X, y)
    mean, var_s = post.predict(Xs)
    mean_f, cov_f = post.predict(Xs, full_cov=True)
    ref_mean, ref_cov = np_posterior(np_se(X, X, ell, var), np_se(Xs, X, ell, var), np_se(Xs, Xs, ell, var),
                                     y, np.zeros(len(Xs)), noise)
    np.testing.assert_allclose(mean, ref_mean, **TOL)
    np.testing.assert_allclose(var_s, np.diag(ref_cov), **TOL)
    np.testing.assert_allclose(mean_f, ref_mean, **TOL)
    np.testing.assert_allclose(cov_f, ref_cov, **TOL)
    _, var_noisy = post.predict(Xs, include_noise=True)
    np.testing.assert_allclose(var_noisy, np.diag(ref_cov) + noise**2, **TOL)
    lml = gp.log_marginal_likelihood(X, y)
    assert isinstance(lml, float)
    np.testing.assert_allclose(lml, np_lml(np_se(X, X, ell, var), y, noise), **TOL)
    np.testing.assert_allclose(post.log_marginal_likelihood(), lml, **TOL)


def test_posterior_and_lml_equal_numpy_composite_with_mean(data):
    X, y, Xs = data
    k = SquaredExponential(0.9, 1.1) * Periodic(period=[2.0, 3.0], lengthscale=[0.7, 1.2], variance=0.8) \
        + 0.5 * Linear(0.3)
    slope, intercept = np.array([0.2, -0.4]), 0.3
    gp = GaussianProcess(k, mean=AffineMean(slope, intercept), noise=0.15)

    def np_k(A, B):
        return np_se(A, B, 0.9, 1.1) * np_periodic(A, B, [2.0, 3.0], [0.7, 1.2], 0.8) + 0.5 * np_linear(A, B, 0.3)

    m = lambda A: A @ slope + intercept  # noqa: E731
    mean, var_s = gp.condition(X, y).predict(Xs)
    ref_mean, ref_cov = np_posterior(np_k(X, X), np_k(Xs, X), np_k(Xs, Xs), y - m(X), m(Xs), 0.15)
    np.testing.assert_allclose(mean, ref_mean, **TOL)
    np.testing.assert_allclose(var_s, np.diag(ref_cov), **TOL)
    np.testing.assert_allclose(gp.log_marginal_likelihood(X, y), np_lml(np_k(X, X), y - m(X), 0.15), **TOL)


def test_physics_mean_is_learned_residual():
    """m(ξ) = φ̄(ξ): far from the data the posterior returns to the nominal model."""
    phi_bar = lambda x: 2.0 * jnp.sin(x[0])  # noqa: E731
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 3, 30)
    y = 2.0 * np.sin(X) + 0.3 * X  # nominal model + an unmodelled residual
    gp = GaussianProcess(SquaredExponential(0.5, 0.2), mean=phi_bar, noise=0.01)
    assert isinstance(gp.mean, CallableMean)
    post = gp.condition(X, y)
    far = np.array([20.0, 25.0])
    mean, var = post.predict(far)
    # k(far, X) ~ exp(-½(17/0.5)²) = 0 to double precision, so the mean IS the nominal model.
    np.testing.assert_allclose(mean, 2.0 * np.sin(far), rtol=0, atol=1e-12)
    np.testing.assert_allclose(var, 0.2, rtol=1e-12)
    # Inside the data the residual 0.3 x is learned (noise 0.01, dense data).
    mean_in, _ = post.predict(np.array([1.5]))
    np.testing.assert_allclose(mean_in, 2.0 * np.sin(1.5) + 0.45, atol=5e-3)


def test_means_evaluate_their_formulas():
    X = np.array([[1.0, 2.0], [-0.5, 3.0]])
    np.testing.assert_allclose(ConstantMean(1.5).batch(X), [1.5, 1.5])
    np.testing.assert_allclose(AffineMean([1.0, -2.0], 0.5).batch(X), X @ [1.0, -2.0] + 0.5)
    np.testing.assert_allclose(QuadraticMean([0.5, 2.0]).batch(X), (X**2) @ [0.5, 2.0])
    np.testing.assert_allclose(QuadraticMean(3.0)(2.0), 12.0)


def test_vector_round_trip_and_names():
    gp = GaussianProcess(Periodic(period=2.0, lengthscale=[0.5], variance=1.5) + Linear(0.2),
                         mean=ConstantMean(-0.3), noise=0.05)
    names = gp.vector_names()
    assert names == ["kernel.k1.period", "kernel.k1.lengthscale[0]", "kernel.k1.variance",
                     "kernel.k2.variance", "mean.constant", "noise"]
    theta = gp.to_vector()
    expected = [np.log(2.0), np.log(0.5), np.log(1.5), np.log(0.2), -0.3, np.log(0.05)]
    np.testing.assert_allclose(theta, expected, rtol=1e-15)
    back = gp.from_vector(theta)
    np.testing.assert_allclose(back.to_vector(), theta, rtol=0, atol=1e-15)
    assert back.kernel.k1.lengthscale.shape == (1,)
    np.testing.assert_allclose(back.kernel.k1.period, 2.0, rtol=1e-15)
    # JAX-traceable
    jax.jit(lambda th: gp.from_vector(th).kernel.k1.period)(theta)


def test_noise_free_gp_fixes_noise_and_interpolates():
    X = np.linspace(0, 1, 6)
    y = X**2
    gp = GaussianProcess(SquaredExponential(0.5), noise=0.0)
    assert "noise" not in gp.vector_names()
    assert float(gp.from_vector(gp.to_vector()).noise) == 0.0
    mean, var = gp.condition(X, y).predict(X)
    np.testing.assert_allclose(mean, y, atol=1e-8)
    np.testing.assert_allclose(var, 0.0, atol=1e-8)


# --- training ------------------------------------------------------------------------------


def _fisher_std_log(X, ell, var, noise):
    """Asymptotic std of the MLE of (log ℓ, log σ², log σ_n) from the Fisher information
    I_ij = ½ tr(K⁻¹ ∂_iK K⁻¹ ∂_jK) at the true values (Mardia & Marshall 1984)."""
    gp = GaussianProcess(SquaredExponential(ell, var), noise=noise)
    theta = gp.to_vector()
    K = gp.noisy_gram(X)
    dK = jax.jacfwd(lambda th: gp.from_vector(th).noisy_gram(X))(theta)  # (n, n, p)
    Kinv = np.linalg.inv(np.asarray(K))
    M = np.einsum("ij,jkp->ikp", Kinv, np.asarray(dK))
    info = 0.5 * np.einsum("ijp,jiq->pq", M, M)
    return np.sqrt(np.diag(np.linalg.inv(info)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_recovers_prior_hyperparameters(seed):
    """Data drawn from the prior (n = 300 on [0, 10], ℓ = 0.6: about 17 lengthscales).

    Tolerance: the MLE is asymptotically normal with the inverse Fisher information as
    covariance, so every hyperparameter must lie within 3 of its Fisher standard deviations
    (a 0.27% two-sided event per parameter; the seeds are fixed, so the test is
    deterministic). For the lengthscale 3 std is about 20% here (asserted), so the issue's
    "lengthscale within 25%" is implied and tested too. The variance is the least
    determined (std of log σ² ≈ 0.4 over a 10-unit window), which the Fisher bar accounts for.
    """
    ell, var, noise, n = 0.6, 1.5, 0.1, 300
    rng = np.random.default_rng(seed)
    X = np.sort(rng.uniform(0, 10, n))
    true = GaussianProcess(SquaredExponential(ell, var), noise=noise)
    f = true.sample_prior(X, 1, seed=1000 + seed)[0]  # a stream independent of X
    y = np.asarray(f) + noise * rng.standard_normal(n)
    start = GaussianProcess(SquaredExponential(2.0, 0.5), noise=0.5)
    fitted = start.fit(X, y, restarts=2, seed=seed)
    est = np.array([float(fitted.kernel.lengthscale), float(fitted.kernel.variance), float(fitted.noise)])
    std = _fisher_std_log(X, ell, var, noise)
    err = np.abs(np.log(est) - np.log([ell, var, noise]))
    assert 3 * std[0] < np.log(1.25), std
    assert np.all(err < 3 * std), (est, err, std)
    assert abs(est[0] / ell - 1) < 0.25
    # The fit is a maximum: the likelihood beats the truth's.
    assert fitted.log_marginal_likelihood(X, y) >= true.log_marginal_likelihood(X, y) - 1e-9


def test_fit_fixed_and_bounds():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0, 6, 80))
    y = np.sin(2 * np.pi * t / 2.0) + 0.05 * rng.standard_normal(80)
    gp = GaussianProcess(Periodic(period=2.0, lengthscale=1.0, variance=1.0), noise=0.2)
    fitted = gp.fit(t, y, restarts=2, fixed=("kernel.period",), bounds={"noise": (0.01, 1.0)})
    assert float(fitted.kernel.period) == 2.0
    assert 0.01 <= float(fitted.noise) <= 1.0
    np.testing.assert_allclose(float(fitted.noise), 0.05, rtol=0.3)
    assert fitted.log_marginal_likelihood(t, y) > gp.log_marginal_likelihood(t, y)
    with pytest.raises(ValueError, match="fixed: 'kernel.nope' matches no hyperparameter"):
        gp.fit(t, y, fixed=("kernel.nope",))
    with pytest.raises(ValueError, match="bounds: noise is positive"):
        gp.fit(t, y, bounds={"noise": (-1.0, 1.0)})


def test_shared_trainer_returns_every_restart_and_takes_per_entry_bounds():
    """``train_hyperparameters``: any objective over a Module's vector, every run returned (in the
    order of the starting points), the best one is the lowest, bounds per matched entry."""
    from drake_pigp.gp.regression import _scaled_negative_log_likelihood, train_hyperparameters, unconstrained_bounds

    rng = np.random.default_rng(4)
    X = rng.uniform(-2, 2, (40, 2))
    y = np.sin(X[:, 0]) + 0.1 * X[:, 1] + 0.05 * rng.standard_normal(40)
    gp = GaussianProcess(SquaredExponential(lengthscale=[1.0, 1.0]), noise=0.1)
    theta0 = np.asarray(gp.to_vector())
    starts = [theta0, theta0 + 0.5, theta0 - 0.5]
    result = train_hyperparameters(gp, _scaled_negative_log_likelihood, (jnp.asarray(X), jnp.asarray(y)),
                                   initial_points=starts, fixed=("noise",),
                                   bounds={"kernel.lengthscale": ([0.5, 2.0], [3.0, 50.0])}, maxiter=50)
    assert len(result.runs) == 3 and result.fun == min(r.fun for r in result.runs)
    for run in result.runs:
        trained = gp.from_vector(run.x)
        ell = np.asarray(trained.kernel.lengthscale)
        assert 0.5 <= ell[0] <= 3.0 * (1 + 1e-12) and 2.0 * (1 - 1e-12) <= ell[1] <= 50.0
        assert float(trained.noise) == pytest.approx(0.1, rel=1e-15)  # fixed: held at its value
        assert run.fun == pytest.approx(float(_scaled_negative_log_likelihood(trained, (X, y))), rel=1e-10)
    lo, hi = unconstrained_bounds(gp, {"kernel.lengthscale": ([0.5, 2.0], None)}, np.arange(4))
    np.testing.assert_allclose(lo[:2], np.log([0.5, 2.0]))  # kernel.lengthscale[0], [1]
    assert np.all(np.isinf(hi))
    with pytest.raises(ValueError, match="one per matched entry"):
        unconstrained_bounds(gp, {"kernel.lengthscale": ([0.5, 2.0, 3.0], None)}, np.arange(4))
    with pytest.raises(ValueError, match="low <= high"):
        unconstrained_bounds(gp, {"kernel.variance": (2.0, 1.0)}, np.arange(4))


# --- samples -------------------------------------------------------------------------------


def test_posterior_samples_are_seeded_and_have_the_posterior_moments():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 5, 15)
    y = np.sin(X)
    post = GaussianProcess(SquaredExponential(1.0, 1.0), noise=0.1).condition(X, y)
    Xs = np.array([0.5, 2.5, 6.0])
    S1 = post.sample(Xs, 4000, seed=7)
    S2 = post.sample(Xs, 4000, seed=7)
    np.testing.assert_array_equal(S1, S2)
    assert not np.array_equal(S1, post.sample(Xs, 4000, seed=8))
    mean, cov = post.predict(Xs, full_cov=True)
    sd = np.sqrt(np.diag(cov))
    # Monte-Carlo error of the sample mean: sd / sqrt(4000); 5 of those is a safe bar.
    assert np.all(np.abs(S1.mean(0) - mean) < 5 * sd / np.sqrt(4000))
    # Sample variance: relative std sqrt(2/N) = 2.2%; allow 12%.
    np.testing.assert_allclose(S1.var(0), np.diag(cov), rtol=0.12)


# --- bad input -------------------------------------------------------------------------------


def test_bad_hyperparameters_name_argument():
    with pytest.raises(ValueError, match="SquaredExponential: lengthscale must be positive, found -1.0"):
        SquaredExponential(lengthscale=-1.0)
    with pytest.raises(ValueError, match="SquaredExponential: variance must be positive, found 0.0"):
        SquaredExponential(variance=0.0)
    with pytest.raises(ValueError, match=r"Periodic: period must be positive, found \[2.0, 0.0\]"):
        Periodic(period=[2.0, 0.0])
    with pytest.raises(ValueError, match="Linear: variance must be positive"):
        Linear(variance=-2.0)
    with pytest.raises(ValueError, match="lengthscale must be finite"):
        SquaredExponential(lengthscale=np.nan)
    with pytest.raises(ValueError, match="GaussianProcess: noise must be non-negative, found -0.1"):
        GaussianProcess(SquaredExponential(), noise=-0.1)
    with pytest.raises(ValueError, match="Scaled: scale must be a positive"):
        -2.0 * SquaredExponential()
    with pytest.raises(TypeError, match="kernel must be a Kernel"):
        GaussianProcess("rbf")
    with pytest.raises(ValueError, match=r"theta: expected shape \(3,\)"):
        GaussianProcess(SquaredExponential()).from_vector(np.zeros(4))
    with pytest.raises(ValueError, match=r"theta: expected finite values, found NaN or inf for \['kernel.variance'\]"):
        GaussianProcess(SquaredExponential()).from_vector(np.array([0.0, np.nan, 0.0]))


def test_bad_data_names_argument_and_shape():
    gp = GaussianProcess(SquaredExponential(lengthscale=[1.0, 1.0]), noise=0.1)
    X = np.zeros((5, 2)) + np.arange(5)[:, None]
    y = np.ones(5)
    with pytest.raises(ValueError, match=r"X: expected finite values, found NaN or inf at index \(2, 1\)"):
        Xb = X.copy()
        Xb[2, 1] = np.nan
        gp.condition(Xb, y)
    with pytest.raises(ValueError, match="y: expected finite values, found NaN or inf at index 3"):
        yb = y.copy()
        yb[3] = np.inf
        gp.log_marginal_likelihood(X, yb)
    with pytest.raises(ValueError, match=r"y: expected shape \(5,\) to match the inputs, found shape \(4,\)"):
        gp.condition(X, y[:4])
    with pytest.raises(ValueError, match=r"y: expected shape \(5,\) to match the inputs, found shape \(5, 1\)"):
        gp.condition(X, y[:, None])
    with pytest.raises(ValueError, match=r"X: expected at least one point, found shape \(0, 2\)"):
        gp.condition(np.zeros((0, 2)), np.zeros(0))
    with pytest.raises(ValueError, match=r"X: expected shape \(n, d\) or \(n,\), found shape \(5, 2, 1\)"):
        gp.condition(X[:, :, None], y)
    with pytest.raises(ValueError, match=r"lengthscale has shape \(2,\).*inputs have dimension d = 3"):
        gp.condition(np.zeros((5, 3)), y)
    post = gp.condition(X, y)
    with pytest.raises(ValueError, match=r"Xs: expected input dimension d = 2, found shape \(3, 1\)"):
        post.predict(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="predict_derivatives: needs a GP on 1-D inputs"):
        post.predict_derivatives(np.zeros(3))
    with pytest.raises(ValueError, match="order: expected a non-negative integer"):
        GaussianProcess(SquaredExponential()).condition(np.arange(3.0), np.zeros(3)).predict_derivatives([0.0], -1)


def test_duplicate_points_with_zero_noise_jitter_with_warning():
    X = np.array([0.0, 1.0, 1.0, 2.0])  # a duplicate: K is singular without noise
    y = np.array([0.0, 1.0, 1.0, 0.5])
    gp = GaussianProcess(SquaredExponential(1.0), noise=0.0)
    with pytest.warns(JitterWarning, match=r"K\(X, X\) \+ noise² I: Cholesky needed jitter"):
        post = gp.condition(X, y)
    mean, var = post.predict(X)
    # jitter ~1e-10 relative: the interpolation error is of that order, not silently large
    np.testing.assert_allclose(mean, y, atol=1e-6)
    assert np.all(np.isfinite(var))
    with pytest.warns(JitterWarning):
        lml = gp.log_marginal_likelihood(X, y)
    assert np.isfinite(lml)


class _NotPositiveDefinite(Kernel):
    """A broken user kernel (negative variance): must fail loudly, never silently."""

    def evaluate(self, x, x2):
        return -jnp.exp(-jnp.sum((x - x2) ** 2))


def test_indefinite_gram_raises_cholesky_error_with_condition_number():
    gp = GaussianProcess(_NotPositiveDefinite(), noise=0.0)
    with pytest.raises(CholeskyError, match=r"K\(X, X\) \+ noise² I: not positive definite.*condition number"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", JitterWarning)
            gp.condition(np.array([0.0, 1.0, 2.0]), np.zeros(3))


def test_posterior_covariance_clips_round_off_below_zero_on_the_diagonal():
    from drake_pigp.gp.linalg import posterior_covariance

    rng = np.random.default_rng(0)
    Z = rng.standard_normal((2, 5, 3))
    prior = np.swapaxes(Z, -1, -2) @ Z  # exactly explained: the true posterior is 0
    prior[0] += 1e-3 * np.eye(3)
    prior[1, 0, 0] -= 1e-15  # round-off below the explained part
    cov = posterior_covariance(prior, Z)
    np.testing.assert_allclose(cov[0], 1e-3 * np.eye(3), atol=1e-13)
    assert cov[1, 0, 0] == 0.0 and np.all(np.diagonal(cov, axis1=1, axis2=2) >= 0)
    np.testing.assert_array_equal(cov, np.swapaxes(cov, -1, -2))
