"""Multi-output GPs: independent outputs equal separate scalar GPs; coregionalised GP equals a
direct NumPy solve of the stacked system; matrix-kernel interface (a user subclass)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drake_pigp.gp import (
    Coregionalization,
    GaussianProcess,
    IndependentOutputs,
    MatrixKernel,
    MultiOutputGP,
    Periodic,
    SquaredExponential,
)

TOL = dict(rtol=1e-10, atol=1e-10)


@pytest.fixture
def data():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (20, 2))
    Y = np.stack([np.sin(X[:, 0]), np.cos(X[:, 1]) * X[:, 0]], axis=1) + 0.05 * rng.standard_normal((20, 2))
    Xs = rng.uniform(-2.5, 2.5, (7, 2))
    return X, Y, Xs


def test_independent_outputs_equal_separate_scalar_gps(data):
    X, Y, Xs = data
    k0 = SquaredExponential([0.8, 1.2], 1.1)
    k1 = Periodic(period=3.0, lengthscale=0.9, variance=0.7) + SquaredExponential(1.5, 0.2)
    noise = np.array([0.1, 0.2])
    mo = MultiOutputGP(IndependentOutputs([k0, k1]), noise=noise)
    mean, var = mo.condition(X, Y).predict(Xs)
    lml = 0.0
    for a, k in enumerate([k0, k1]):
        gp = GaussianProcess(k, noise=noise[a])
        m_a, v_a = gp.condition(X, Y[:, a]).predict(Xs)
        np.testing.assert_allclose(mean[:, a], m_a, **TOL)
        np.testing.assert_allclose(var[:, a], v_a, **TOL)
        lml += gp.log_marginal_likelihood(X, Y[:, a])
    np.testing.assert_allclose(mo.log_marginal_likelihood(X, Y), lml, **TOL)
    assert mo.vector_names()[:2] == ["kernel.k0.lengthscale[0]", "kernel.k0.lengthscale[1]"]
    assert mo.vector_names()[-2:] == ["noise[0]", "noise[1]"]


def test_coregionalized_gp_equals_numpy_stacked_solve(data):
    X, Y, Xs = data
    k = SquaredExponential(0.9, 1.0)
    W = np.array([[1.0], [0.6]])
    kappa = np.array([0.1, 0.3])
    kernel = Coregionalization(k, W, kappa)
    mean_fn = lambda x: jnp.array([0.1 * x[0], -0.2])  # noqa: E731
    mo = MultiOutputGP(kernel, mean=mean_fn, noise=0.1)
    B = W @ W.T + np.diag(kappa)
    G = np.asarray(k.gram(X))
    K = np.kron(G, B) + 0.01 * np.eye(40)  # point-major = kron(points, outputs)
    np.testing.assert_allclose(mo.noisy_gram(X), K, rtol=1e-14, atol=1e-14)
    M = np.stack([0.1 * X[:, 0], -0.2 * np.ones(20)], 1)
    Ms = np.stack([0.1 * Xs[:, 0], -0.2 * np.ones(7)], 1)
    r = (Y - M).reshape(-1)
    Ks = np.kron(np.asarray(k.gram(Xs, X)), B)
    ref_mean = Ms + (Ks @ np.linalg.solve(K, r)).reshape(7, 2)
    ref_cov = np.kron(np.asarray(k.gram(Xs)), B) - Ks @ np.linalg.solve(K, Ks.T)
    post = mo.condition(X, Y)
    mean, var = post.predict(Xs)
    np.testing.assert_allclose(mean, ref_mean, **TOL)
    np.testing.assert_allclose(var, np.diag(ref_cov).reshape(7, 2), **TOL)
    np.testing.assert_allclose(post.predict(Xs, full_cov=True)[1], ref_cov, **TOL)
    sign, logdet = np.linalg.slogdet(K)
    ref_lml = -0.5 * r @ np.linalg.solve(K, r) - 0.5 * logdet - 20 * np.log(2 * np.pi)
    np.testing.assert_allclose(mo.log_marginal_likelihood(X, Y), ref_lml, **TOL)
    # the gram is symmetric PSD
    Kb = np.asarray(kernel.gram(X))
    np.testing.assert_array_equal(Kb, Kb.T)
    assert np.linalg.eigvalsh(Kb)[0] >= -1e-10 * np.max(np.abs(Kb))


class CurlFreeKernel(MatrixKernel):
    """A user subclass: covariance of the gradient of a scalar SE GP, K = ∇∇'ᵀ k (2-D)."""

    _children = ("base",)

    def __init__(self, base):
        self._set(base=base)

    @property
    def num_outputs(self):
        return 2

    def evaluate(self, x, x2):
        return jax.jacfwd(jax.grad(self.base.evaluate, argnums=0), argnums=1)(x, x2)


def test_matrix_kernel_subclass_gram_blocks_and_training(data):
    X, _, Xs = data
    kernel = CurlFreeKernel(SquaredExponential(1.0, 1.0))
    G = np.asarray(kernel.gram(X[:5], X[:4]))
    assert G.shape == (10, 8)
    np.testing.assert_allclose(G[4:6, 6:8], kernel(X[2], X[3]), rtol=1e-14)
    # gradient data of f(x) = sin(x0) + 0.5 x1², fit the lengthscale by the generic trainer
    Y = np.stack([np.cos(X[:, 0]), X[:, 1]], 1)
    mo = MultiOutputGP(kernel, noise=0.05)
    fitted = mo.fit(X, Y, restarts=1)
    assert fitted.log_marginal_likelihood(X, Y) > mo.log_marginal_likelihood(X, Y)
    mean, var = fitted.condition(X, Y).predict(Xs)
    np.testing.assert_allclose(mean, np.stack([np.cos(Xs[:, 0]), Xs[:, 1]], 1), atol=0.15)
    assert np.all(var > -1e-12)


def test_multioutput_bad_input():
    kernel = IndependentOutputs([SquaredExponential(), SquaredExponential()])
    mo = MultiOutputGP(kernel, noise=0.1)
    with pytest.raises(ValueError, match=r"Y: expected shape \(3, 2\) \(points x outputs\), found \(3,\)"):
        mo.condition(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"MultiOutputGP: noise must be a scalar or shape \(2,\)"):
        MultiOutputGP(kernel, noise=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="MultiOutputGP: noise must be positive"):
        MultiOutputGP(kernel, noise=0.0)
    with pytest.raises(ValueError, match="Coregionalization: diagonal must be positive"):
        Coregionalization(SquaredExponential(), np.ones((2, 1)), [0.1, -0.1])
    with pytest.raises(TypeError, match=r"kernels\[1\] must be a Kernel"):
        IndependentOutputs([SquaredExponential(), 3.0])
    with pytest.raises(ValueError, match="Y: expected finite values"):
        mo.condition(np.arange(3.0), np.full((3, 2), np.nan))
