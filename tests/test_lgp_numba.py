"""The compiled L-GP's numba kernels (:mod:`drake_pigp.models._lgp_numba`) against its NumPy reference
path: the same numbers to round-off at random states, for the shared and the per-entry kinetic
kernels, with and without a prior, for the dissipation kinds whose covariance is in NumPy; and the
switch back to NumPy (``use_numba=False``, ``DRAKE_PIGP_NO_NUMBA=1``)."""

import numpy as np
import pytest

from drake_pigp.models import LagrangianGP, _lgp_numba
from drake_pigp.models.lgp_compiled import CompiledLagrangianGP
from drake_pigp.models.lgp_posterior import LagrangianGPPosterior
from drake_pigp.models.lgp_hyperparameters import (
    KineticEnergyKernel, LagrangianGPHyperparameters, PerEntryKineticEnergyKernel, PotentialEnergyKernel,
    ViscousCoulombDissipation, ViscousDissipation,
)
from drake_pigp.plants import MultibodyModel, make_two_link_plant

pytestmark = pytest.mark.skipif(not _lgp_numba.available(), reason="numba is not importable")

RTOL = 1e-12  # relative to each quantity's largest entry: only the summation order differs


def _hyperparameters(rng, N, *, per_entry, dissipation, m0=None, discrepancy=None):
    """Random hyperparameters (every entry of a per-entry kernel its own lengthscales)."""
    m = N * (N + 1) // 2
    factor = np.tril(rng.uniform(0.2, 1.0, (N, N)))[np.tril_indices(N)]
    kinetic = PerEntryKineticEnergyKernel(factor, rng.uniform(0.5, 2.0, (m, N))) if per_entry else \
        KineticEnergyKernel(factor, rng.uniform(0.5, 2.0, N))
    diss = {None: None, "viscous": ViscousDissipation(rng.uniform(0.1, 1.0, N)),
            "viscous_coulomb": ViscousCoulombDissipation(rng.uniform(0.1, 1.0, N), rng.uniform(0.1, 1.0, N),
                                                         coulomb_width=0.3)}[dissipation]
    return LagrangianGPHyperparameters(kinetic, PotentialEnergyKernel(1.5, rng.uniform(0.5, 2.0, N)),
                                       dissipation=diss, noise_tau=0.1, noise_acc=0.01, m0=m0,
                                       discrepancy=discrepancy)


def _random_posterior(rng, hyperparameters, num_samples, prior, equilibrium):
    """A posterior with random weights, anchor and Cholesky factor: the NumPy and the numba paths
    evaluate the same closed forms of any such weights (no conditioning needed to compare them)."""
    N = hyperparameters.num_dof
    n_e = 1 + N if equilibrium else 1
    q, v, a, tau, alpha = (rng.uniform(-1.5, 1.5, (num_samples, N)) for _ in range(5))
    L = np.tril(rng.uniform(-0.3, 0.3, (num_samples * N + n_e,) * 2), -1) + np.diag(
        rng.uniform(4.0, 8.0, num_samples * N + n_e))  # k** - k*ᵀK⁻¹k* well inside (0, k**)
    return LagrangianGPPosterior(hyperparameters=hyperparameters, q=q, v=v, vdot=a, tau=tau, alpha=alpha,
                                 anchor=rng.uniform(-0.5, 0.5, N), alpha_anchor=rng.standard_normal(n_e),
                                 equilibrium=equilibrium, cholesky=L, prior=prior)


@pytest.fixture(scope="module")
def prior():
    return MultibodyModel(make_two_link_plant(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5)))


# (label, num_dof, per_entry, dissipation, with the prior, equilibrium): the tracking diagram's case first
CASES = [("shared-viscous-prior", 2, False, "viscous", True, True),
         ("shared-coulomb-gauge", 3, False, "viscous_coulomb", False, False),
         ("per_entry-viscous-prior", 2, True, "viscous", True, True),
         ("per_entry-none", 3, True, None, False, True)]


@pytest.fixture(scope="module")
def posteriors(prior):
    """One random posterior per case (12 training points), built on first use."""
    cache = {}

    def get(case):
        if case not in cache:
            label, N, per_entry, dissipation, with_prior, equilibrium = case
            rng = np.random.default_rng(len(label))
            hp = _hyperparameters(rng, N, per_entry=per_entry, dissipation=dissipation,
                                  m0=None if with_prior else 2.0, discrepancy=None if with_prior else 0.1 * np.ones(N))
            cache[case] = _random_posterior(rng, hp, 12, prior if with_prior else None, equilibrium)
        return cache[case]
    return get


@pytest.fixture(scope="module", params=CASES, ids=[c[0] for c in CASES])
def evaluators(request, posteriors):
    """``(NumPy evaluator, numba evaluator, num_dof)`` of one posterior."""
    post = posteriors(request.param)
    reference, fast = (CompiledLagrangianGP(post, use_numba=flag) for flag in (False, True))
    assert not reference.use_numba and fast.use_numba
    # the tracking diagram's case takes projector_terms' one-call path (the others the composed one)
    assert (fast._nb_projector is not None) == (request.param[0] == "shared-viscous-prior")
    return reference, fast, request.param[1]


def _assert_close(got, want):
    for g, w in zip(got if isinstance(got, tuple) else (got,), want if isinstance(want, tuple) else (want,)):
        np.testing.assert_allclose(g, w, rtol=0, atol=RTOL * max(np.abs(w).max(), 1e-300))


def test_numba_kinetic_gravity_and_law_terms_equal_numpy(evaluators):
    reference, fast, N = evaluators
    rng = np.random.default_rng(1)
    for _ in range(4):
        q, v, w, e, de = (rng.uniform(-1.5, 1.5, N) for _ in range(5))
        _assert_close(fast._kinetic(q, v, w), reference._kinetic(q, v, w))
        _assert_close(fast._kinetic(q), reference._kinetic(q))
        _assert_close(fast._gravity_gp_rows(np.stack([q, e])), reference._gravity_gp_rows(np.stack([q, e])))
        _assert_close(fast.projector_terms(q, v, w, e, de), reference.projector_terms(q, v, w, e, de))
        _assert_close(fast.control_terms(q, v, w), reference.control_terms(q, v, w))
        _assert_close(fast.coriolis_matrix(q, v), reference.coriolis_matrix(q, v))
    Q, V = rng.uniform(-1, 1, (3, N)), rng.uniform(-1, 1, (3, N))  # the batched protocol loops the kernels
    _assert_close(fast.dynamics_terms(Q, V), reference.dynamics_terms(Q, V))
    bad = rng.uniform(-1, 1, N)
    bad[-1] = np.nan
    with pytest.raises(ValueError, match="e: expected finite"):  # the numba path checks finiteness too
        fast.projector_terms(q, v, w, bad, de)


def test_numba_torque_covariance_equals_numpy(evaluators):
    reference, fast, N = evaluators
    if reference._jax_covariance():
        pytest.skip("this model's covariance goes through the JAX model")
    rng = np.random.default_rng(2)
    Q, V, A = (rng.uniform(-1.5, 1.5, (4, N)) for _ in range(3))
    batched = fast.torque_variance(Q, V, A)  # builds the Cholesky factor, then the single-state path
    np.testing.assert_allclose(batched, reference.torque_variance(Q, V, A), rtol=0,
                               atol=RTOL * np.abs(reference.torque_prior_variance(Q, V, A)).max())
    for q, v, a in zip(Q, V, A):
        want = reference.torque_variance(q, v, a)
        got = fast.torque_variance(q, v, a)
        # k** - k*ᵀK⁻¹k* subtracts two numbers of the prior's size: round-off is relative to k**
        np.testing.assert_allclose(got, want, rtol=0, atol=RTOL * np.abs(reference.torque_prior_variance(q, v, a)).max())
        np.testing.assert_array_equal(got, got.T)
        prior_diag = np.diag(reference.torque_prior_variance(q, v, a))
        assert np.all((np.diag(got) > 0) & (np.diag(got) < prior_diag))  # nothing clipped: a real comparison


def test_the_numpy_switch(posteriors, monkeypatch):
    lgp = LagrangianGP(posteriors(CASES[0]))
    assert lgp.compile().use_numba  # the default where numba is importable
    for value in ("1", "true"):
        monkeypatch.setenv(_lgp_numba.DISABLE_ENV, value)
        assert not lgp.compile().use_numba
    monkeypatch.setenv(_lgp_numba.DISABLE_ENV, "0")
    assert lgp.compile().use_numba
    monkeypatch.setattr(_lgp_numba, "numba", None)  # numba not importable
    assert not CompiledLagrangianGP(lgp.posterior).use_numba
    with pytest.raises(ImportError, match="use_numba"):
        CompiledLagrangianGP(lgp.posterior, use_numba=True)
