"""Lagrangian GP: the seed's guarantees, each a measured figure, plus I/O and input checks.

Ground truth: Drake's MultibodyPlant two-link (helper C's ``make_two_link_plant`` through
``MultibodyModel``). Two small fitted models are shared by the tests (module fixtures):

* ``conservative``: prior=None, dissipation=None, undamped two-link data;
* ``dissipative``: a MultibodyModel prior whose parameters are off by ±50 %, viscous dissipation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from drake_pigp.models import LagrangianGP
from drake_pigp.models import lgp as lgp_mod
from drake_pigp.models.error_bound import beta, uniform_error_bound
from drake_pigp.models import lgp_fit
from drake_pigp.models import lgp_hyperparameters as hyp
from drake_pigp.models.lgp_kernels import autodiff_torque_gram, torque_gram

jax.config.update("jax_enable_x64", True)

plants = pytest.importorskip("drake_pigp.plants")
from _doubles import inverse_dynamics_samples  # noqa: E402

@pytest.fixture(scope="module")
def truth():
    return plants.MultibodyModel(plants.make_two_link_plant(damping=(0.0, 0.0)))

@pytest.fixture(scope="module")
def conservative(truth):
    rng = np.random.default_rng(0)
    data = inverse_dynamics_samples(truth, 30, rng, noise=0.01)
    return LagrangianGP.fit(*data, seed=0, restarts=1, maxiter=80), data

@pytest.fixture(scope="module")
def dissipative():
    true = plants.MultibodyModel(plants.make_two_link_plant(damping=(1.0, 1.0)))
    prior = plants.MultibodyModel(plants.make_two_link_plant(masses=(1.5, 0.5), lengths=(0.5, 1.5),
                                                             damping=(1.5, 0.5)))
    rng = np.random.default_rng(1)
    data = inverse_dynamics_samples(true, 30, rng, noise=0.05)
    return LagrangianGP.fit(*data, prior=prior, dissipation="viscous", seed=0, restarts=1, maxiter=80), true

# --- kernel: closed form = autodiff ---------------------------------------------------------------
@pytest.mark.parametrize("dissipation,elastic", [(None, False), (None, True), ("viscous_coulomb", False),
                                                 ("rayleigh", False), ("black_box", True)])
def test_closed_form_gram_equals_autodiff(dissipation, elastic):
    rng = np.random.default_rng(3)
    N = 3
    X1 = [rng.standard_normal((4, N)) for _ in range(3)]
    X2 = [rng.standard_normal((5, N)) for _ in range(3)]
    L = np.tril(rng.uniform(0.2, 1.0, (N, N)))
    S = (L * L) @ (L * L).T
    ell = lambda: 1.0 / np.sqrt(rng.uniform(0.3, 2, N))  # noqa: E731  (weights w = 1/ℓ² in [0.3, 2])
    kinetic, potential = hyp.KineticEnergyKernel.from_sigma(S, ell()), hyp.PotentialEnergyKernel(1.7, ell())
    models = {None: None, "rayleigh": hyp.RayleighDissipation.from_sigma(0.3 * S, ell()),
              "viscous_coulomb": hyp.ViscousCoulombDissipation(rng.uniform(0.5, 1, N), rng.uniform(0.5, 1, N)),
              "black_box": hyp.BlackBoxDissipation.from_sigma(S, ell())}
    p = hyp.LagrangianGPHyperparameters(
        kinetic, potential, dissipation=models[dissipation],
        elastic=hyp.ElasticEnergyKernel.from_sigma(0.5 * S, ell()) if elastic else None)
    K = np.asarray(torque_gram(p, X1, X2))
    Ka = np.asarray(autodiff_torque_gram(p, X1, X2, chunk=8))
    # entries are O(1-10); both are exact formulas evaluated in float64
    assert np.max(np.abs(K - Ka)) < 1e-10
    Kself = np.asarray(torque_gram(p, X1, X1))
    assert np.max(np.abs(Kself - Kself.T)) < 1e-12
    assert np.linalg.eigvalsh(Kself).min() > -1e-10

# --- the seed's guarantees -----------------------------------------------------------------------
@settings(max_examples=20, deadline=None)
@given(alpha=st.floats(-5, 5), seed=st.integers(0, 10_000))
def test_kinetic_energy_is_quadratic_in_velocity(conservative, alpha, seed):
    model, _ = conservative
    rng = np.random.default_rng(seed)
    q, v = rng.uniform(-2, 2, (2, 2))
    T1 = model.kinetic_energy(q, v)
    T2 = model.kinetic_energy(q, alpha * v)
    assert abs(T2 - alpha ** 2 * T1) <= 1e-12 * max(1.0, abs(T2))

@pytest.mark.parametrize("which", ["conservative", "dissipative"])
def test_equilibrium_at_origin(which, request):
    model = request.getfixturevalue(which)[0]
    assert abs(model.potential_energy(np.zeros(2))) < 1e-10
    assert np.max(np.abs(model.gravity(np.zeros(2)))) < 1e-10
    assert np.max(np.abs(model.compile().gravity(np.zeros(2)))) < 1e-10

@pytest.mark.parametrize("which", ["conservative", "dissipative"])
def test_mass_matrix_symmetric_and_christoffel_skew(which, request):
    model = request.getfixturevalue(which)[0]
    rng = np.random.default_rng(5)
    worst = 0.0
    for q, v in rng.uniform(-1.5, 1.5, (20, 2, 2)):
        M = model.mass_matrix(q)
        assert np.array_equal(M, M.T)
        # dM̂/dt: the GP part by a JVP of the closed-form posterior mean; the prior part by C0 + C0ᵀ
        _, Mdot = jax.jvp(lambda x: lgp_mod._mass_gp(model.hyperparameters, model._tr, x), (jnp.asarray(q),), (jnp.asarray(v),))
        Mdot = np.asarray(Mdot)
        if model.prior is not None:
            Mdot = Mdot + model.prior.mass_matrix_derivative(q, v)
        C = model.coriolis_matrix(q, v)
        S = Mdot - 2 * C
        worst = max(worst, np.max(np.abs(S + S.T)))
        np.testing.assert_allclose(C @ v, model.bias_term(q, v), atol=1e-12)
    print(f"max |S + Sᵀ| of S = dM̂/dt - 2Ĉ ({which}): {worst:.2e}")
    assert worst < 1e-9

def test_energy_conservation_and_passivity(conservative):
    model, _ = conservative
    fast = model.compile()

    def rhs(t, x):
        q, v = x[:2], x[2:]
        return np.concatenate([v, fast.forward_dynamics(q, v, np.zeros(2))])

    def energy(x):
        return fast.kinetic_energy(x[:2], x[2:]) + fast.potential_energy(x[:2])

    x0 = np.array([0.6, -0.4, 0.5, 0.3])
    E0 = energy(x0)
    drifts = []
    for rtol in (1e-5, 1e-9):
        sol = solve_ivp(rhs, (0.0, 3.0), x0, rtol=rtol, atol=rtol * 1e-2, method="RK45")
        drifts.append(max(abs(energy(x) - E0) for x in sol.y.T) / abs(E0))
    print(f"relative energy drift over 3 s: rtol 1e-5 -> {drifts[0]:.2e}, rtol 1e-9 -> {drifts[1]:.2e}")
    # conservative learned dynamics: the drift is integrator error, so it falls with the tolerance
    assert drifts[1] < 1e-6 and drifts[1] < 1e-2 * drifts[0], drifts

    # dÊ/dt = q̇ᵀτ along the learned dynamics driven by τ, Ê from the JAX posterior means
    p, tr = model.hyperparameters, model._tr
    m0 = float(model.hyperparameters.m0)

    def E(q, v):
        M = m0 * jnp.eye(2) + lgp_mod._mass_gp(p, tr, q)
        return 0.5 * v @ M @ v + lgp_mod._potential_gp(p, tr, q, True)

    rng = np.random.default_rng(7)
    for q, v, tau in rng.uniform(-1, 1, (10, 3, 2)):
        qdd = model.forward_dynamics(q, v, tau)
        _, dE = jax.jvp(E, (jnp.asarray(q), jnp.asarray(v)), (jnp.asarray(v), jnp.asarray(qdd)))
        assert abs(float(dE) - v @ tau) < 1e-9 * max(1.0, abs(v @ tau))

def test_mass_matrix_positive_definite_on_dense_grid(conservative, dissipative):
    """Fraction of grid points with M̂ ≻ 0 (seed: PD with high probability, not by construction)."""
    g = np.linspace(-np.pi, np.pi, 41)
    Q = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    inside = np.all(np.abs(Q) <= 1.0, axis=1)
    for model in (conservative[0], dissipative[0]):
        eig = np.linalg.eigvalsh(model.mass_matrix(Q))[:, 0]
        frac_all = np.mean(eig > 0)
        frac_in = np.mean(eig[inside] > 0)
        print(f"M̂ ≻ 0 on {frac_all:.4f} of [-π, π]², {frac_in:.4f} of the training box")
        # Inside the training box the posterior is data-driven and M is well identified: all PD.
        # Outside, the posterior reverts to the prior M0 (m0 I or the nominal plant): also PD, so a
        # defended level is 1.0 too; we allow 1 % for the transition region.
        assert frac_in == 1.0
        assert frac_all >= 0.99

def test_compiled_matches_model(dissipative, request):
    model, _ = dissipative
    fast = model.compile()
    rng = np.random.default_rng(11)
    q, v, a = rng.uniform(-1, 1, (3, 6, 2))
    for name, args in [("mass_matrix", (q,)), ("bias_term", (q, v)), ("gravity", (q,)),
                       ("dissipation", (q, v)), ("coriolis_matrix", (q, v)),
                       ("forward_dynamics", (q, v, a)), ("potential_energy", (q,))]:
        A, B = getattr(model, name)(*args), getattr(fast, name)(*args)
        np.testing.assert_allclose(B, A, rtol=1e-9, atol=1e-9, err_msg=name)
    for m in (model, request.getfixturevalue("conservative")[0]):  # with and without a prior
        M, Cv, g = m.compile().dynamics_terms(q[0], v[0])  # the fused Drake hot path
        np.testing.assert_allclose(M, m.mass_matrix(q[0]), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(Cv, m.bias_term(q[0], v[0]), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(g, m.gravity(q[0]), rtol=1e-10, atol=1e-9)
    # the torque mean of the parts equals m_τ + k_τ(x*, X) α straight from the kernel
    np.testing.assert_allclose(model.inverse_dynamics(q, v, a)[0], model.torque_mean_direct(q, v, a), atol=1e-8)
    # batched = looped single states
    np.testing.assert_allclose(model.mass_matrix(q)[2], model.mass_matrix(q[2]), atol=1e-14)

@pytest.mark.parametrize("dissipation,elastic,with_prior", [(None, False, False), ("viscous", False, True),
                                                            ("viscous_coulomb", False, True), ("rayleigh", False, False),
                                                            ("black_box", True, False)])
def test_every_compiled_quantity_matches_the_jax_model(truth, dissipation, elastic, with_prior):
    """One NumPy path per quantity of :class:`CompiledLagrangianGP`, each against the JAX model
    (closed forms vs ``jax.jacfwd``; round-off only), for every dissipation model and the elastic
    energy. A few optimiser steps suffice: the posterior's algebra is under test, not the fit."""
    rng = np.random.default_rng(31)
    prior = plants.MultibodyModel(plants.make_two_link_plant(masses=(1.5, 0.5), damping=(0.5, 0.5))) \
        if with_prior else None
    extra = {"coulomb_width": 0.1} if dissipation == "viscous_coulomb" else {}
    model = LagrangianGP.fit(*inverse_dynamics_samples(truth, 10, rng, noise=0.05), prior=prior, dissipation=dissipation,
                             elastic=elastic, restarts=1, maxiter=3, **extra)
    fast = model.compile()
    assert fast.posterior is model.posterior
    q, v, a = rng.uniform(-1.2, 1.2, (3, 4, 2))
    pairs = [("mass_matrix", (q,)), ("bias_term", (q, v)), ("gravity", (q,)), ("dissipation", (q, v)),
             ("coriolis_matrix", (q, v)), ("potential_energy", (q,)), ("kinetic_energy", (q, v)),
             ("forward_dynamics", (q, v, a)), ("torque_variance", (q, v, a)), ("torque_prior_variance", (q, v, a))]
    for name, args in pairs:
        A, B = getattr(model, name)(*args), getattr(fast, name)(*args)
        np.testing.assert_allclose(B, A, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(A))), err_msg=name)
    tau, cov = model.inverse_dynamics(q, v, a)
    np.testing.assert_allclose(fast.torque_mean(q, v, a), tau, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(tau))))
    np.testing.assert_allclose(fast.inverse_dynamics(q, v, a)[1], cov, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(cov))))
    M, Cv, g = fast.dynamics_terms(q[0], v[0])
    for A, B in ((M, model.mass_matrix(q[0])), (Cv, model.bias_term(q[0], v[0])), (g, model.gravity(q[0]))):
        np.testing.assert_allclose(A, B, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(B))))
    M, Cw, g = fast.control_terms(q[0], v[0], a[0])
    np.testing.assert_allclose(Cw, model.coriolis_matrix(q[0], v[0]) @ a[0], rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(Cw))))

def test_training_inputs_are_copies_of_the_posterior_samples(conservative):
    model, (q, v, a, _) = conservative
    tq, tv, ta = model.training_inputs()
    assert np.array_equal(tq, q) and np.array_equal(tv, v) and np.array_equal(ta, a)
    tq[0, 0] += 1.0  # a copy: the model is untouched
    assert np.array_equal(model.training_inputs()[0], q)
    with pytest.raises(ValueError):  # the posterior's arrays are read-only
        model.posterior.q[0, 0] = 0.0

def test_compiled_control_terms_match_model(conservative, dissipative):
    """``control_terms(q, v, w) = (M̂, Ĉ(q, v) w, ĝ)``: one fused pass (bilinear Christoffel form)
    against the JAX model's ``coriolis_matrix(q, v) @ w`` (∂M̃ by ``jax.jacfwd``). Round-off only:
    1e-9 relative to each quantity's size is far above the ~1e-14 measured."""
    rng = np.random.default_rng(21)
    for model in (conservative[0], dissipative[0]):
        fast = model.compile()
        for q, v, w in rng.uniform(-1.5, 1.5, (8, 3, 2)):
            M, Cw, g = fast.control_terms(q, v, w)
            C = model.coriolis_matrix(q, v)
            for A, B in ((M, model.mass_matrix(q)), (Cw, C @ w), (g, model.gravity(q))):
                np.testing.assert_allclose(A, B, rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(B))))
            assert np.array_equal(M, M.T)  # bitwise symmetric
            # Ĉ(q, v) v is the bias term (w = v), and the fused dynamics_terms agree
            np.testing.assert_allclose(fast.control_terms(q, v, v)[1], fast.dynamics_terms(q, v)[1],
                                       rtol=1e-12, atol=1e-12)
        qb, vb, wb = rng.uniform(-1, 1, (3, 4, 2))
        Mb, Cb, gb = fast.control_terms(qb, vb, wb)  # batched = looped
        np.testing.assert_allclose(Cb[1], fast.control_terms(qb[1], vb[1], wb[1])[1], atol=1e-14)
        with pytest.raises(ValueError, match="w"):
            fast.control_terms(q, v, np.r_[np.nan, 0.0])

def test_compiled_torque_variance_matches_model(conservative, dissipative, truth):
    """NumPy ``k** - k*ᵀ (K + Σ_n)⁻¹ k*`` (ported kernel, BLAS trsm on the cached Cholesky factor)
    against the JAX model's ``torque_variance``. Both form the same difference of O(prior-variance)
    terms, so the error is round-off times that scale: 1e-9 relative to the largest entry (measured
    ~3e-13 here, ~4e-11 at N = 7, n = 500)."""
    rng = np.random.default_rng(22)
    # the Coulomb branch too (a few optimiser steps: only the kernel's algebra is under test)
    coulomb = LagrangianGP.fit(*inverse_dynamics_samples(truth, 15, rng, noise=0.05), dissipation="viscous_coulomb", seed=0,
                               restarts=1, maxiter=3)
    for model in (conservative[0], dissipative[0], coulomb):
        fast = model.compile()
        q, v, a = rng.uniform(-1.5, 1.5, (3, 6, 2))
        ref = model.torque_variance(q, v, a)
        got = fast.torque_variance(q, v, a)  # batched -> looped single states
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)))
        one = fast.torque_variance(q[0], v[0], a[0])
        np.testing.assert_allclose(one, ref[0], rtol=0, atol=1e-9 * np.max(np.abs(ref[0])))
        assert np.array_equal(one, one.T) and np.all(np.linalg.eigvalsh(one) > -1e-12)
        with pytest.raises(ValueError, match="vdot"):
            fast.torque_variance(q[0], v[0], np.ones(3))

def test_accuracy_against_drake_ground_truth(dissipative):
    model, true = dissipative
    rng = np.random.default_rng(12)
    q, v, a, tau = inverse_dynamics_samples(true, 40, rng)
    mean, cov = model.inverse_dynamics(q, v, a)
    rms = np.sqrt(np.mean((mean - tau) ** 2))
    prior_rms = np.sqrt(np.mean((np.stack([model.prior.inverse_dynamics(*x)[0] for x in zip(q, v, a)]) - tau) ** 2))
    print(f"two-link 30 samples: L-GP torque RMS {rms:.4f} vs ±50 % prior {prior_rms:.4f} N·m")
    assert rms < 0.1 * prior_rms
    # uncertainty is calibrated to the order of magnitude: RMS within a factor 3 of the predicted std
    std = np.sqrt(np.mean(np.diagonal(cov, axis1=1, axis2=2)))
    assert std / 3 < rms < 3 * std, (rms, std)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-10)

# --- error bound -------------------------------------------------------------------------------
def test_beta_matches_its_definition():
    import scipy.stats

    for N, M, delta in [(1, 1, 0.05), (2, 100, 0.05), (7, 1000, 0.01)]:
        b = beta(delta, N, M)
        # union bound: M Pr{χ²_N > β²} = δ
        assert abs(M * scipy.stats.chi2.sf(b ** 2, N) - delta) < 1e-10
    with pytest.raises(ValueError, match="delta"):
        beta(1.5, 2, 10)
    # on a grid point (d = 0) the bound is β sqrt(λ_max); off it the Lipschitz and s(d) terms add
    cov = np.diag([0.04, 0.01])
    assert abs(uniform_error_bound(cov, 0.05, 100) - beta(0.05, 2, 100) * 0.2) < 1e-14
    assert abs(uniform_error_bound(cov, 0.05, 100, d=0.1, s_d=0.0, lipschitz_f=2.0, lipschitz_mu=1.0)
               - (beta(0.05, 2, 100) * 0.2 + 0.3)) < 1e-14
    with pytest.raises(ValueError, match="cov"):
        uniform_error_bound(np.zeros(3), 0.05, 10)

def test_error_bound_coverage_on_prior_samples():
    """Draw torque functions from the L-GP prior, condition on noisy samples, check the bound."""
    rng = np.random.default_rng(21)
    N, n, m, draws, delta = 2, 12, 40, 200, 0.05
    L = np.array([[1.0, 0.0], [0.7, 0.6]])
    p = hyp.LagrangianGPHyperparameters(hyp.KineticEnergyKernel(L[np.tril_indices(N)], np.ones(N)),
                                        hyp.PotentialEnergyKernel(4.0, np.full(N, 1.0 / np.sqrt(0.8))),
                                        noise_tau=0.05, m0=1.0)
    Xtr = [rng.uniform(-1, 1, (n, N)) for _ in range(3)]
    Xte = [rng.uniform(-1, 1, (m, N)) for _ in range(3)]
    X = [np.vstack([a, b]) for a, b in zip(Xtr, Xte)]
    K = np.asarray(torque_gram(p, X, X))
    # the model's joint Gram includes the virtual observations V(0) = 0, ∇V(0) = 0
    from drake_pigp.models.lgp_kernels import anchor_cross, anchor_gram

    Kx = np.asarray(anchor_cross(p.potential, X[0], np.zeros(N), True))
    Ke = np.asarray(anchor_gram(p.potential, True))
    # condition the function draw on V(0)=0, ∇V(0)=0 (the model's assumption)
    Kc = K - Kx @ np.linalg.solve(Ke, Kx.T)
    Lc = np.linalg.cholesky(Kc + 1e-10 * np.eye(len(Kc)))
    covered, pointwise = 0, []
    for d in range(draws):
        f = (Lc @ rng.standard_normal(len(Kc))).reshape(n + m, N) + X[2]  # + m0 q̈ prior mean
        y = f[:n] + 0.05 * rng.standard_normal((n, N))
        model = LagrangianGP.condition(p, Xtr[0], Xtr[1], Xtr[2], y)
        if d == 0:
            bound = model.torque_error_bound(*Xte, delta=delta)  # covariance does not depend on y
        err = np.linalg.norm(model.compile().torque_mean(*Xte) - f[n:], axis=1)
        covered += bool(np.all(err <= bound))
        pointwise.append(np.mean(err <= bound))
    coverage = covered / draws
    print(f"uniform coverage at δ = {delta}: {coverage:.3f} (pointwise {np.mean(pointwise):.4f})")
    assert coverage >= 1 - delta

# --- persistence ---------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path, conservative, dissipative):
    model, _ = conservative
    model.save(tmp_path / "m.npz")
    back = LagrangianGP.load(tmp_path / "m.npz")
    rng = np.random.default_rng(2)
    q, v, a = rng.uniform(-1, 1, (3, 5, 2))
    assert np.array_equal(back.inverse_dynamics(q, v, a)[0], model.inverse_dynamics(q, v, a)[0])
    assert np.array_equal(back.mass_matrix(q), model.mass_matrix(q))
    np.testing.assert_allclose(back.torque_variance(q, v, a), model.torque_variance(q, v, a), atol=1e-14)
    # the stored object is the posterior: every array and hyperparameter comes back bit for bit
    assert back.hyperparameters.vector_names() == model.hyperparameters.vector_names()
    for x, y in zip(jax.tree_util.tree_leaves(back.hyperparameters), jax.tree_util.tree_leaves(model.hyperparameters)):
        assert np.array_equal(np.asarray(x), np.asarray(y))
    for name in ("q", "v", "vdot", "tau", "alpha", "anchor", "alpha_anchor", "cholesky"):
        assert np.array_equal(getattr(back.posterior, name), getattr(model.posterior, name)), name
    assert back.equilibrium == model.equilibrium and back.info == model.info
    assert np.array_equal(back.compile().torque_variance(q, v, a), model.compile().torque_variance(q, v, a))

    dmodel, _ = dissipative
    dmodel.save(tmp_path / "d.npz")
    with pytest.raises(ValueError, match="prior"):
        LagrangianGP.load(tmp_path / "d.npz")
    back = LagrangianGP.load(tmp_path / "d.npz", prior=dmodel.prior)
    assert np.array_equal(back.gravity(q), dmodel.gravity(q))

    (tmp_path / "junk.npz").write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match="corrupt"):
        LagrangianGP.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "foreign.npz", header=np.array('{"format": "other"}'))
    with pytest.raises(ValueError, match="not a LagrangianGP"):
        LagrangianGP.load(tmp_path / "foreign.npz")
    raw = dict(np.load(tmp_path / "m.npz"))
    del raw["alpha"]
    np.savez(tmp_path / "trunc.npz", **raw)
    with pytest.raises(ValueError, match="alpha"):
        LagrangianGP.load(tmp_path / "trunc.npz")
    # a file of format version 1 (a dict of constrained hyperparameters) is refused by name
    import json

    header = json.loads(str(raw["header"]))
    header["version"] = 1
    raw["header"] = np.array(json.dumps(header))
    np.savez(tmp_path / "v1.npz", **raw)
    with pytest.raises(ValueError, match="format version 1"):
        LagrangianGP.load(tmp_path / "v1.npz")
    # a corrupt array (a factor of the wrong shape) is a clear error too
    raw = dict(np.load(tmp_path / "m.npz"))
    raw["cholesky"] = raw["cholesky"][:-1]
    np.savez(tmp_path / "bad.npz", **raw)
    with pytest.raises(ValueError, match="cholesky"):
        LagrangianGP.load(tmp_path / "bad.npz")

# --- bad input -------------------------------------------------------------------------------------
def test_bad_input_names_the_argument(conservative):
    model, (q, v, a, tau) = conservative
    bad = q.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="q: expected finite"):
        LagrangianGP.fit(bad, v, a, tau)
    with pytest.raises(ValueError, match="tau"):
        LagrangianGP.fit(q, v, a, tau[:, :1])
    with pytest.raises(ValueError, match="vdot"):
        LagrangianGP.fit(q, v, a[:-1], tau)
    with pytest.raises(ValueError, match="at least 2 samples"):
        LagrangianGP.fit(q[:1], v[:1], a[:1], tau[:1])
    with pytest.raises(ValueError, match="dissipation"):
        LagrangianGP.fit(q, v, a, tau, dissipation="sticky")
    with pytest.raises(TypeError, match="prior"):
        LagrangianGP.fit(q, v, a, tau, prior=object())
    with pytest.raises(ValueError, match=r"q: expected shape \(2,\)"):
        model.mass_matrix(np.zeros(3))
    with pytest.raises(ValueError, match="v: expected finite"):
        model.bias_term(np.zeros(2), np.array([np.inf, 0.0]))
    with pytest.raises(ValueError, match="vdot"):
        model.inverse_dynamics(np.zeros((4, 2)), np.zeros((4, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="q"):
        model.compile().mass_matrix(np.zeros(7))

def test_inverse_dynamics_jacobian_matches_finite_differences(dissipative):
    model, _ = dissipative
    rng = np.random.default_rng(8)
    q, v, a = rng.uniform(-1, 1, (3, 2))
    Jq, Jv = model.inverse_dynamics_jacobian(q, v, a)
    h = 1e-6
    for J, which in ((Jq, 0), (Jv, 1)):
        fd = np.empty((2, 2))
        for j in range(2):
            e = np.zeros(2)
            e[j] = h
            args_p, args_m = [q, v, a], [q, v, a]
            args_p[which] = args_p[which] + e
            args_m[which] = args_m[which] - e
            fd[:, j] = (model.inverse_dynamics(*args_p)[0] - model.inverse_dynamics(*args_m)[0]) / (2 * h)
        # central differences of a smooth function: error O(h²) + round-off O(eps/h) ≈ 1e-8
        np.testing.assert_allclose(J, fd, atol=1e-6)

def test_fit_from_dataset_and_validation_selection(conservative):
    from drake_pigp.data import Dataset

    _, (q, v, a, tau) = conservative
    ds = Dataset(q[:20], v[:20], a[:20], tau[:20])
    assert LagrangianGP.fit(ds, seed=1, restarts=1, maxiter=2).num_samples == 20
    # the steps under fit: initial point, training (every restart), conditioning, then a selection
    # of the caller's choosing -- here the validation torque RMS instead of the likelihood
    train = ds.arrays()
    hp0 = LagrangianGP.initial_hyperparameters(*train)
    runs = lgp_fit.train(hp0, *train, restarts=2, seed=1, maxiter=15)
    assert len(runs) == 2 and all(np.isfinite(r.nlml) for r in runs)
    models = [LagrangianGP.condition(r.hyperparameters, *train) for r in runs]
    model, rms_sel = lgp_fit.select_by_validation(models, (q[20:], v[20:], a[20:], tau[20:]))
    rms = [np.sqrt(np.mean((m.inverse_dynamics(q[20:], v[20:], a[20:])[0] - tau[20:]) ** 2)) for m in models]
    assert abs(rms_sel - min(rms)) < 1e-12 and model is models[int(np.argmin(rms))]
    assert model.num_samples == 20
    # fit is those steps with the likelihood's choice
    fitted = LagrangianGP.fit(ds, seed=1, restarts=2, maxiter=15)
    assert fitted.info["restart_nlml"] == [r.nlml for r in runs]
    best = runs[int(np.argmin([r.nlml for r in runs]))]
    assert np.array_equal(fitted.hyperparameters.to_vector(), best.hyperparameters.to_vector())

def test_elastic_energy(truth):
    """Two-link plus joint springs τ_s = K q: U = 1/2 qᵀ S(q) q is learned and stays a quadratic form."""
    K = np.diag([6.0, 3.0])
    rng = np.random.default_rng(4)
    q, v, a, tau = inverse_dynamics_samples(truth, 30, rng)
    tau = tau + q @ K.T + 0.01 * rng.standard_normal(tau.shape)
    model = LagrangianGP.fit(q, v, a, tau, elastic=True, seed=0, restarts=1, maxiter=80)
    assert model.elastic
    x = rng.uniform(-1, 1, (5, 2))
    S = model.stiffness_matrix(x)
    assert np.array_equal(S, np.swapaxes(S, 1, 2))
    assert abs(model.potential_energy(np.zeros(2))) < 1e-10
    assert np.max(np.abs(model.gravity(np.zeros(2)))) < 1e-10
    fast = model.compile()
    np.testing.assert_allclose(fast.gravity(x), model.gravity(x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.potential_energy(x), model.potential_energy(x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.dynamics_terms(x[0], x[1])[2], model.gravity(x[0]), rtol=1e-9, atol=1e-9)
    # ĝ = ∇V̂ with the elastic part, against central differences of V̂. G and U are both potentials,
    # so their split is not identified and the likelihood may pick large cancelling terms; h = 1e-3
    # keeps round-off (eps·|terms|/h) and truncation (h²·|∂³V̂|) both below 1e-4.
    h = 1e-3
    fd = np.array([(model.potential_energy(x[0] + h * e) - model.potential_energy(x[0] - h * e)) / (2 * h)
                   for e in np.eye(2)])
    np.testing.assert_allclose(model.gravity(x[0]), fd, atol=1e-4)
    # accuracy on held-out states: the spring torque is captured
    qt, vt, at, tt = inverse_dynamics_samples(truth, 40, rng)
    tt = tt + qt @ K.T
    rms = np.sqrt(np.mean((model.inverse_dynamics(qt, vt, at)[0] - tt) ** 2))
    print(f"two-link + springs, 30 samples: torque RMS {rms:.4f} N·m (torque std {tt.std():.2f})")
    # measured 0.05-0.09 N·m (vs 0.019 without the elastic term on the same data: G and U are both
    # potentials, so the split is unidentified and the likelihood drifts to large cancelling
    # variances); we assert 2 % of the torque's std, a level the prior alone (m0 q̈) is far above
    assert rms < 0.02 * tt.std()
    with pytest.raises(ValueError, match="anchor"):
        LagrangianGP.fit(q, v, a, tau, elastic=True, anchor=np.ones(2))


def test_gp_energy_functions_give_the_benchmark_structure_residuals_at_rounding(conservative):
    """``gp_energy_functions`` are the model's own ``M̂`` and ``V̂`` (JAX-traceable), and the benchmark's
    autodiff checks of the vector field (``benchmarks.lgp_scale.structure_residuals``) read rounding on
    this model: ``dM̂/dt - 2Ĉ`` skew, ``dÊ/dt = 0`` along the unforced model, compiled-vs-JAX ``V̂``."""
    from benchmarks import lgp_scale

    model = conservative[0]
    mass_matrix, potential_energy = model.gp_energy_functions()
    rng = np.random.default_rng(11)
    q, v = rng.uniform(-1, 1, (2, 5, 2))
    for qi in q:
        np.testing.assert_allclose(np.asarray(mass_matrix(jnp.asarray(qi))), model.mass_matrix(qi), rtol=1e-12, atol=1e-12)
        assert float(potential_energy(jnp.asarray(qi))) == pytest.approx(float(model.potential_energy(qi)), rel=1e-10)
    out = lgp_scale.structure_residuals(model, q, v, "m")
    assert out["m_skew_err"] < 1e-9 and out["m_power_residual"] < 1e-9 and out["m_V_evaluation_err"] < 1e-10, out
