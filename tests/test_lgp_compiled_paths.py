"""The compiled L-GP's fused paths for the projector-based PD+ law (speed), against the separate calls
and the JAX model: the same values to round-off."""

import numpy as np
import pytest

from drake_pigp.models import LagrangianGP
from drake_pigp.plants import MultibodyModel, make_two_link_plant


@pytest.fixture(scope="module")
def two_link_lgp():
    rng = np.random.default_rng(0)
    true = MultibodyModel(make_two_link_plant())
    prior = MultibodyModel(make_two_link_plant(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5)))
    q, v, a = (rng.uniform(-1.5, 1.5, (20, 2)) for _ in range(3))
    tau = true.inverse_dynamics(q, v, a)[0] + 0.1 * rng.standard_normal((20, 2))
    hp = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior=prior, dissipation="viscous")
    return LagrangianGP.condition(hp, q, v, a, tau, prior=prior)


def test_projector_terms_equal_the_separate_calls(two_link_lgp):
    ev = two_link_lgp.compile()
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, v, w, e, de = (rng.uniform(-1.5, 1.5, 2) for _ in range(5))
        M, Cw, g, g_e, d, d_e = ev.projector_terms(q, v, w, e, de)
        M0, Cw0, g0 = ev.control_terms(q, v, w)
        for got, want in ((M, M0), (Cw, Cw0), (g, g0), (g_e, ev.gravity(e)), (d, ev.dissipation(q, v)),
                          (d_e, ev.dissipation(q, de))):
            np.testing.assert_allclose(got, want, atol=1e-12, rtol=0)
        np.testing.assert_allclose(g_e, two_link_lgp.gravity(e), atol=1e-11, rtol=0)
    with pytest.raises(ValueError, match="single states"):
        ev.projector_terms(*(np.zeros((2, 2)) for _ in range(5)))


def test_compiled_covariances_match_jax(two_link_lgp):
    ev = two_link_lgp.compile()
    rng = np.random.default_rng(2)
    q, v, a = (rng.uniform(-1.5, 1.5, (8, 2)) for _ in range(3))
    prior_cov = two_link_lgp.torque_prior_variance(q, v, a)
    np.testing.assert_allclose(ev.torque_prior_variance(q, v, a), prior_cov, atol=1e-12 * np.abs(prior_cov).max(),
                               rtol=0)
    cov = two_link_lgp.torque_variance(q, v, a)
    np.testing.assert_allclose(ev.torque_variance(q, v, a), cov, atol=1e-11 * np.abs(prior_cov).max(), rtol=0)


def test_projector_law_with_and_without_the_fused_path(two_link_lgp):
    from drake_pigp.systems import ProjectorPDController

    fused = ProjectorPDController(two_link_lgp, 10.0, 10.0, adaptive_gain=True)
    plain = ProjectorPDController(two_link_lgp, 10.0, 10.0, adaptive_gain=True)
    plain._projector_terms = None  # the protocol calls one by one
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, x_d, a = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 2)
        np.testing.assert_allclose(fused.control_law(x, x_d, a), plain.control_law(x, x_d, a), atol=1e-11, rtol=0)


def test_compiled_torque_variance_includes_the_discrepancy():
    """The NumPy evaluator's ``torque_variance`` is the JAX model's, model-discrepancy term
    ``diag δ²`` included (the Drake blocks read the compiled path)."""
    import numpy as np

    from drake_pigp.models import LagrangianGP

    rng = np.random.default_rng(3)
    q, v, vdot = (rng.uniform(-1, 1, (12, 2)) for _ in range(3))
    tau = np.column_stack([2 * vdot[:, 0] + 5 * np.sin(q[:, 0]), vdot[:, 1] + 2 * np.sin(q[:, 1])])
    model = LagrangianGP.fit(q, v, vdot, tau, seed=0, restarts=1, maxiter=5, torque_noise=0.05,
                             discrepancy=[0.3, 0.02])
    delta2 = np.asarray(model.hyperparameters.discrepancy_covariance())
    assert np.all(np.diag(delta2) > 0)
    qs, vs, as_ = (rng.uniform(-1, 1, 2) for _ in range(3))
    np.testing.assert_allclose(model.compile().torque_variance(qs, vs, as_),
                               np.asarray(model.torque_variance(qs, vs, as_)), rtol=1e-9, atol=1e-12)


def test_single_state_fast_paths_equal_the_batched_paths(two_link_lgp):
    """The one-check fast paths of a Drake callback (a single finite state) give the batched path's
    values, and bad single states still get the error naming the argument."""
    ev = two_link_lgp.compile()
    rng = np.random.default_rng(4)
    q, v, a = (rng.uniform(-1.5, 1.5, (6, 2)) for _ in range(3))
    batched = ev.torque_variance(q, v, a)
    for i in range(6):
        np.testing.assert_allclose(ev.torque_variance(q[i], v[i], a[i]), batched[i], atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="vdot: expected finite"):
        ev.torque_variance(q[0], v[0], np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="e: expected finite"):
        ev.projector_terms(q[0], v[0], a[0], np.array([0.0, np.inf]), v[1])
    with pytest.raises(ValueError, match=r"edot: expected shape \(2,\)"):
        ev.projector_terms(q[0], v[0], a[0], q[1], np.zeros(3))


def test_compiled_multibody_projector_terms_equal_the_separate_calls():
    """A compiled MultibodyModel gives the projector law's six terms in one call (positions set
    twice): the values of the protocol's separate calls, on its joint-damping shortcut and on the
    general force-element path."""
    rng = np.random.default_rng(5)
    fast = MultibodyModel(make_two_link_plant(damping=(0.5, 1.5))).compile()
    general = MultibodyModel(make_two_link_plant(damping=(0.5, 1.5))).compile()
    general._simple = False  # CalcForceElementsContribution, as for a plant with springs
    for model in (fast, general):
        for _ in range(5):
            q, v, w, e, de = (rng.uniform(-1.5, 1.5, 2) for _ in range(5))
            got = model.projector_terms(q, v, w, e, de)
            want = (model.mass_matrix(q), 0.25 * (model.bias_term(q, v + w) - model.bias_term(q, v - w)),
                    model.gravity(q), model.gravity(e), model.dissipation(q, v), model.dissipation(q, de))
            for a, b in zip(got, want):
                np.testing.assert_allclose(a, b, atol=1e-12, rtol=0)
            np.testing.assert_allclose(got[4], [0.5, 1.5] * v, atol=1e-12, rtol=0)
