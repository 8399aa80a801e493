"""``drake_pigp.gp.linalg``'s small-block routines against NumPy/LAPACK and autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drake_pigp.gp.linalg import small_cholesky, small_forward_solve, small_spd_trace_solve

jax.config.update("jax_enable_x64", True)


def _spd_batch(rng, batch, n):
    A = rng.standard_normal((batch, n, n))
    return A @ np.swapaxes(A, 1, 2) + n * np.eye(n)


@pytest.mark.parametrize("n,batch,seed", [(1, 3, 0), (3, 2, 1), (7, 4, 2)])
def test_small_block_routines_equal_lapack(n, batch, seed):
    rng = np.random.default_rng(seed)
    S, B = _spd_batch(rng, batch, n), rng.standard_normal((batch, n, 3))
    K = _spd_batch(rng, batch, n)
    L = np.asarray(jax.jit(small_cholesky)(jnp.asarray(S)))
    np.testing.assert_allclose(L, np.linalg.cholesky(S), rtol=1e-12, atol=1e-12)
    assert np.all(np.triu(L, 1) == 0.0)
    np.testing.assert_allclose(np.asarray(small_forward_solve(jnp.asarray(L), jnp.asarray(B))),
                               np.linalg.solve(L, B), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(small_spd_trace_solve(jnp.asarray(L), jnp.asarray(K))),
                               np.trace(np.linalg.solve(S, K), axis1=1, axis2=2), rtol=1e-10)


def test_small_cholesky_gradient_equals_lapack_gradient_and_nan_when_indefinite():
    rng = np.random.default_rng(0)
    S = jnp.asarray(_spd_batch(rng, 2, 4))
    f_small = lambda X: jnp.sum(jnp.log(jnp.diagonal(small_cholesky(X), axis1=1, axis2=2)))  # noqa: E731
    f_lapack = lambda X: jnp.sum(jnp.log(jnp.diagonal(jnp.linalg.cholesky(X), axis1=1, axis2=2)))  # noqa: E731
    np.testing.assert_allclose(jax.jit(jax.grad(f_small))(S), jax.jit(jax.grad(f_lapack))(S), rtol=1e-9, atol=1e-12)
    assert np.isnan(np.asarray(jax.jit(small_cholesky)(-jnp.eye(3)))).any()
