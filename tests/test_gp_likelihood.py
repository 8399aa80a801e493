"""The custom-JVP log marginal likelihood: value and gradient against plain JAX autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drake_pigp.gp import (
    AffineMean,
    GaussianProcess,
    Linear,
    Periodic,
    SquaredExponential,
    cho_inverse,
    gaussian_log_likelihood,
    naive_gaussian_log_likelihood,
)
from drake_pigp.gp import likelihood


def _naive_lml(gp, X, y):
    """log N(y | m(X), K) with JAX's own (reverse-mode Cholesky) derivative."""
    K = gp.noisy_gram(X)
    return naive_gaussian_log_likelihood(K, y - gp.mean.batch(X))


@pytest.mark.parametrize("n, lapack", [(60, False), (60, True)])
def test_custom_gradient_equals_autodiff_of_naive_lml(n, lapack, monkeypatch):
    # Both K⁻¹ routes (JAX solves below LAPACK_INVERSE_MIN_SIZE, dpotri above) are exercised.
    monkeypatch.setattr(likelihood, "LAPACK_INVERSE_MIN_SIZE", 1 if lapack else 10**9)
    rng = np.random.default_rng(5)
    X = rng.uniform(-2, 2, (n, 3))
    y = np.sin(X @ [1.0, -0.5, 0.3]) + 0.1 * rng.standard_normal(n)
    kernel = SquaredExponential([0.9, 1.4, 2.0], 1.2) * Periodic(3.0, 1.1, 0.8) + Linear(0.2)
    gp = GaussianProcess(kernel, mean=AffineMean([0.1, 0.0, -0.2], 0.3), noise=0.15)
    theta = gp.to_vector()
    fast = lambda th: gp.from_vector(th).log_marginal_likelihood(X, y)  # noqa: E731
    naive = lambda th: _naive_lml(gp.from_vector(th), X, y)  # noqa: E731
    v1, g1 = jax.jit(jax.value_and_grad(fast))(theta)
    v2, g2 = jax.jit(jax.value_and_grad(naive))(theta)
    np.testing.assert_allclose(v1, v2, rtol=1e-12)
    np.testing.assert_allclose(v1, gp.log_marginal_likelihood(X, y), rtol=1e-12)
    # Both gradients are exact; they differ by round-off only (~cond(K)·eps ~ 1e-12).
    np.testing.assert_allclose(g1, g2, rtol=1e-8, atol=1e-8 * np.max(np.abs(g2)))


def test_gradient_with_respect_to_K_and_r_on_symmetric_directions():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((20, 20))
    K = A @ A.T / 20 + np.eye(20)
    r = rng.standard_normal(20)
    S = rng.standard_normal((20, 20))
    S = S + S.T  # the JVP is exact for symmetric directions (every Gram matrix's dK)
    dr = rng.standard_normal(20)
    f = lambda t: gaussian_log_likelihood(K + t * S, r + t * dr)  # noqa: E731
    g = lambda t: naive_gaussian_log_likelihood(K + t * S, r + t * dr)  # noqa: E731
    reference = jax.jit(jax.grad(g))(0.0)
    np.testing.assert_allclose(jax.jit(jax.grad(f))(0.0), reference, rtol=1e-10)
    np.testing.assert_allclose(jax.jit(lambda t: jax.jvp(f, (t,), (1.0,))[1])(0.0), reference, rtol=1e-10)


def test_cho_inverse_routes_agree_with_numpy():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((30, 30))
    K = A @ A.T / 30 + 0.5 * np.eye(30)
    L = jnp.linalg.cholesky(K)
    ref = np.linalg.inv(K)
    np.testing.assert_allclose(cho_inverse(L, "lapack"), ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jax.jit(cho_inverse)(L), ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(cho_inverse(L, "jax"), ref, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="method: expected 'lapack' or 'jax'"):
        cho_inverse(L, "qr")


def test_not_positive_definite_gives_nan_under_tracing_not_a_wrong_number():
    K = jnp.array([[1.0, 2.0], [2.0, 1.0]])  # indefinite
    value = jax.jit(gaussian_log_likelihood)(K, jnp.ones(2))
    assert np.isnan(value)
