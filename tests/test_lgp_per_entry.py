"""The seed's per-entry matrix kernel (seed 001, "L-GP Modeling Framework": ``h_knm ~ GP(η_knm, θ_knm)``).

Ground truths: JAX autodiff of the scalar Lagrangian kernel (``𝓛 𝓛'ᵀ k_L``), the shared form (the
per-entry form with equal lengthscales is it), and the posterior mean taken straight from the
kernel (``k_τ(x*, X) α``) against the closed-form means of M̂, Ĉ, ĝ in JAX and in NumPy.
"""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from drake_pigp.models import LagrangianGP
from drake_pigp.models.lgp_hyperparameters import (
    ElasticEnergyKernel, KineticEnergyKernel, LagrangianGPHyperparameters, PerEntryElasticEnergyKernel,
    PerEntryKineticEnergyKernel, PotentialEnergyKernel,
)
from drake_pigp.models.lgp_kernels import autodiff_torque_gram, per_entry_quadratic_gram, torque_gram


def _hyper(rng, N, *, per_entry, elastic, shared_lengthscale=None):
    m = N * (N + 1) // 2
    factor = np.tril(rng.uniform(0.2, 1.0, (N, N)))[np.tril_indices(N)]
    if per_entry:
        ell = rng.uniform(0.5, 2.0, (m, N)) if shared_lengthscale is None else shared_lengthscale
        kin = PerEntryKineticEnergyKernel(factor, ell)
        el = PerEntryElasticEnergyKernel(0.7 * factor, rng.uniform(0.5, 2.0, (m, N)) if shared_lengthscale is None
                                         else shared_lengthscale) if elastic else None
    else:
        kin = KineticEnergyKernel(factor, shared_lengthscale)
        el = ElasticEnergyKernel(0.7 * factor, shared_lengthscale) if elastic else None
    return LagrangianGPHyperparameters(kin, PotentialEnergyKernel(1.5, rng.uniform(0.5, 2.0, N)), elastic=el)


@pytest.mark.parametrize("elastic", [False, True])
@pytest.mark.parametrize("N", [2, 3])
def test_per_entry_gram_matches_autodiff(N, elastic):
    rng = np.random.default_rng(N + 10 * elastic)
    X1 = tuple(jnp.asarray(rng.uniform(-1, 1, (9, N))) for _ in range(3))  # > one chunk of rows, padded
    X2 = tuple(jnp.asarray(rng.uniform(-1, 1, (5, N))) for _ in range(3))
    hp = _hyper(rng, N, per_entry=True, elastic=elastic)
    K = np.asarray(torque_gram(hp, X1, X2))
    K_ad = np.asarray(autodiff_torque_gram(hp, X1, X2))
    assert np.abs(K_ad).max() > 0.1
    np.testing.assert_allclose(K, K_ad, atol=1e-10, rtol=0)
    np.testing.assert_allclose(K, K_ad, atol=1e-12 * np.abs(K_ad).max(), rtol=0)  # 1e-12 relative


@pytest.mark.parametrize("N, n, elastic", [(3, 7, False), (2, 6, True)])
def test_per_entry_self_gram_computes_half_and_mirrors(N, n, elastic):
    """``K(X, X)`` (the same arrays on both sides) computes the blocks of about half the pairs and
    mirrors the rest; it equals the general path (copies of ``X``, tested against autodiff above)
    to 1e-12 relative (odd and even ``n``)."""
    rng = np.random.default_rng(20 + n)
    X = tuple(jnp.asarray(rng.uniform(-1, 1, (n, N))) for _ in range(3))
    copies = tuple(jnp.array(x, copy=True) for x in X)
    hp = _hyper(rng, N, per_entry=True, elastic=elastic)
    K = np.asarray(torque_gram(hp, X, X))
    K_cross = np.asarray(torque_gram(hp, X, copies))
    scale = np.abs(K_cross).max()
    assert scale > 0.1
    np.testing.assert_allclose(K, K_cross, atol=1e-12 * scale, rtol=0)
    q, v, a = X
    kin = hp.kinetic
    with pytest.raises(ValueError, match="layout"):
        per_entry_quadratic_gram(kin.sigma, kin.weights, q, a, v, v, q, a, v, v, layout="blocks")


@pytest.mark.slow  # a minute on a loaded 2-core machine (two reverse-mode compilations); the slow fit uses it too
def test_per_entry_self_gram_gradient_matches_the_general_path():
    """The likelihood differentiates through the half-computed self-Gram (its gather and mirror):
    the gradient of a weighted sum of ``K(X, X)`` w.r.t. every hyperparameter equals that of the
    general path to 1e-12 relative."""
    rng = np.random.default_rng(5)
    N, n = 2, 4
    X = tuple(jnp.asarray(rng.uniform(-1, 1, (n, N))) for _ in range(3))
    copies = tuple(jnp.array(x, copy=True) for x in X)
    hp = _hyper(rng, N, per_entry=True, elastic=True)
    Wt = jnp.asarray(rng.standard_normal((n * N, n * N)))
    theta = hp.to_vector()
    grad = jax.jit(jax.grad(lambda t, X1, X2: jnp.sum(Wt * torque_gram(hp.from_vector(t), X1, X2))))
    grad_self = np.asarray(jax.jit(lambda t, X: grad(t, X, X))(theta, X))
    grad_cross = np.asarray(grad(theta, X, copies))
    assert np.abs(grad_cross).min() > 1e-6  # every hyperparameter moves the Gram
    np.testing.assert_allclose(grad_self, grad_cross, atol=1e-12 * np.abs(grad_cross).max(), rtol=0)


@pytest.mark.parametrize("elastic", [False, True])
def test_per_entry_with_equal_lengthscales_is_the_shared_form(elastic):
    rng = np.random.default_rng(3)
    N = 3
    X1 = tuple(jnp.asarray(rng.uniform(-1, 1, (4, N))) for _ in range(3))
    X2 = tuple(jnp.asarray(rng.uniform(-1, 1, (3, N))) for _ in range(3))
    ell = rng.uniform(0.5, 2.0, N)
    shared = _hyper(np.random.default_rng(4), N, per_entry=False, elastic=elastic, shared_lengthscale=ell)
    per_entry = shared.replace(kinetic=PerEntryKineticEnergyKernel.from_shared(shared.kinetic),
                               elastic=PerEntryElasticEnergyKernel.from_shared(shared.elastic) if elastic else None)
    np.testing.assert_allclose(np.asarray(torque_gram(per_entry, X1, X2)), np.asarray(torque_gram(shared, X1, X2)),
                               atol=1e-13, rtol=0)


def test_per_entry_lengthscale_shape_is_checked():
    with pytest.raises(ValueError, match="lengthscale must have shape"):
        PerEntryKineticEnergyKernel(np.ones(3), np.ones((2, 2)))
    with pytest.raises(ValueError, match="kernel_form"):
        LagrangianGP.initial_hyperparameters(np.zeros((3, 2)), np.ones((3, 2)), np.ones((3, 2)), np.ones((3, 2)),
                                             kernel_form="entrywise")


@pytest.mark.parametrize("elastic", [False, True])
def test_per_entry_means_jax_numpy_and_kernel_agree(elastic, tmp_path):
    rng = np.random.default_rng(7 + elastic)
    N, n = 2, 12
    q, v, a = (rng.uniform(-1, 1, (n, N)) for _ in range(3))
    tau = rng.standard_normal((n, N))
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau, elastic=elastic, kernel_form="per_entry")
    assert isinstance(hp.kinetic, PerEntryKineticEnergyKernel)
    hp = hp.replace(kinetic=PerEntryKineticEnergyKernel(hp.kinetic.factor, rng.uniform(0.5, 2.0, (3, N))),
                    elastic=PerEntryElasticEnergyKernel(hp.elastic.factor, rng.uniform(0.5, 2.0, (3, N)))
                    if elastic else None)
    lgp = LagrangianGP.condition(hp, q, v, a, tau)
    assert lgp.kernel_form == "per_entry"
    qs, vs, as_ = (rng.uniform(-1, 1, (6, N)) for _ in range(3))
    tau_hat, cov = lgp.inverse_dynamics(qs, vs, as_)
    # closed-form means (M̂ q̈ + Ĉ q̇ + ĝ) against the kernel's k_τ(x*, X) α
    np.testing.assert_allclose(tau_hat, lgp.torque_mean_direct(qs, vs, as_), atol=1e-11, rtol=0)
    ev = lgp.compile()
    for name, args in (("mass_matrix", (qs,)), ("bias_term", (qs, vs)), ("gravity", (qs,)),
                       ("coriolis_matrix", (qs, vs)), ("potential_energy", (qs,))):
        np.testing.assert_allclose(np.asarray(getattr(ev, name)(*args)), getattr(lgp, name)(*args),
                                   atol=1e-12, rtol=0, err_msg=name)
    w = rng.uniform(-1, 1, (6, N))
    _, Cw, _ = ev.control_terms(qs, vs, w)
    np.testing.assert_allclose(Cw, np.einsum("bij,bj->bi", lgp.coriolis_matrix(qs, vs), w), atol=1e-12, rtol=0)
    np.testing.assert_allclose(ev.torque_mean(qs, vs, as_), tau_hat, atol=1e-12, rtol=0)
    np.testing.assert_allclose(ev.torque_variance(qs, vs, as_), cov, atol=1e-14, rtol=0)
    path = tmp_path / "per_entry.npz"
    lgp.save(path)
    loaded = LagrangianGP.load(path)
    assert loaded.kernel_form == "per_entry"
    np.testing.assert_array_equal(loaded.inverse_dynamics(qs, vs, as_)[0], tau_hat)


@pytest.mark.slow  # a per-entry fit; the kernel's closed forms are tested against autodiff in the default suite
def test_per_entry_fit_trains_every_entry_lengthscale():
    """``fit(kernel_form="per_entry")``: the likelihood's gradient reaches every entry's lengthscales
    (training moves them apart from the shared start) and the fit interpolates its data."""
    rng = np.random.default_rng(11)
    N, n = 2, 10  # > one chunk of rows of the per-entry Gram (the likelihood's gradient through lax.map)
    q, v, a = (rng.uniform(-1, 1, (n, N)) for _ in range(3))
    M = lambda x: np.array([[2.0 + np.cos(x[1]), 0.3 * np.cos(x[1])], [0.3 * np.cos(x[1]), 1.0]])  # noqa: E731
    tau = np.stack([M(x) @ y for x, y in zip(q, a)])
    model = LagrangianGP.fit(q, v, a, tau, kernel_form="per_entry", restarts=1, maxiter=15, torque_noise=1e-2)
    assert model.kernel_form == "per_entry"
    ell = np.asarray(model.hyperparameters.kinetic.lengthscale)
    assert ell.shape == (3, N) and np.ptp(ell, axis=0).max() > 1e-3
    assert np.isfinite(model.info["nlml"])
    np.testing.assert_allclose(model.inverse_dynamics(q, v, a)[0], tau, atol=0.1)
