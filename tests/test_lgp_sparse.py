"""Sparse Lagrangian GP (issue 16): the exact posterior at Z = X, the seed's guarantees, the bound.

Ground truth: the exact :class:`LagrangianGP` with the same hyperparameters (its posterior and log
marginal likelihood), Drake's MultibodyPlant two-link for the data, JAX autodiff for ``dM̂/dt``.
The models are conditioned with the data-driven initial hyperparameters (no training: the
guarantees hold for any hyperparameters, and training is what the slow test checks), N = 2,
n = 30, M = 10 unless said otherwise, so each test runs in seconds.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from drake_pigp.models import LagrangianGP, SparseLagrangianGP
from drake_pigp.models import lgp as lgp_mod
from drake_pigp.models import lgp_fit
from drake_pigp.models import lgp_sparse
from drake_pigp.models.lgp_posterior import prior_mass_matrices, prior_torque_mean, virtual_observations

jax.config.update("jax_enable_x64", True)

plants = pytest.importorskip("drake_pigp.plants")
from _doubles import inverse_dynamics_samples  # noqa: E402

N_SAMPLES, M_INDUCING = 30, 10

@pytest.fixture(scope="module")
def truth():
    return plants.MultibodyModel(plants.make_two_link_plant(damping=(0.0, 0.0)))

@pytest.fixture(scope="module")
def data(truth):
    return inverse_dynamics_samples(truth, N_SAMPLES, np.random.default_rng(0), noise=0.01)

@pytest.fixture(scope="module")
def hp(data):
    return LagrangianGP.initial_hyperparameters(*data)

@pytest.fixture(scope="module")
def sparse(hp, data):
    return SparseLagrangianGP.condition(hp, *data, num_inducing=M_INDUCING, seed=0)

@pytest.fixture(scope="module")
def dissipative():
    """A prior off by ±50 %, viscous dissipation, a damped truth."""
    true = plants.MultibodyModel(plants.make_two_link_plant(damping=(1.0, 1.0)))
    prior = plants.MultibodyModel(plants.make_two_link_plant(masses=(1.5, 0.5), lengths=(0.5, 1.5),
                                                             damping=(1.5, 0.5)))
    d = inverse_dynamics_samples(true, N_SAMPLES, np.random.default_rng(1), noise=0.05)
    h = LagrangianGP.initial_hyperparameters(*d, prior=prior, dissipation="viscous")
    return SparseLagrangianGP.condition(h, *d, prior=prior, num_inducing=M_INDUCING, seed=0)

def _states(rng, b=6, box=1.0):
    return tuple(rng.uniform(-box, box, (b, 2)) for _ in range(3))

# --- Z = X: the exact posterior ------------------------------------------------------------------
def test_inducing_at_every_sample_reproduces_the_exact_posterior(hp, data):
    data = tuple(x[:M_INDUCING] for x in data)  # M_INDUCING samples: the queries' shapes of the other tests
    exact = LagrangianGP.condition(hp, *data)
    full = SparseLagrangianGP.condition(hp, *data, inducing=np.arange(M_INDUCING), batch_size=4)
    q, v, a = _states(np.random.default_rng(4))
    te, ce = exact.inverse_dynamics(q, v, a)
    ts, cs = full.inverse_dynamics(q, v, a)
    # K_fu K_uu⁻¹ K_uf = K_ff at Z = X: the same posterior in exact arithmetic. The mean differs by
    # round-off of the SGPR solves (measured ~1e-12 relative); the covariance goes through the
    # effective pseudo-noise Λ = L A⁻¹ Lᵀ, equal to Σ_n up to cond(K_uu)-amplified round-off
    # (measured ~3e-9 relative), so 1e-6 relative of the largest entry is a safe margin.
    assert np.max(np.abs(ts - te)) <= 1e-9 * np.max(np.abs(te))
    assert np.max(np.abs(cs - ce)) <= 1e-6 * np.max(np.abs(ce))
    np.testing.assert_allclose(full.mass_matrix(q), exact.mass_matrix(q), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(full.potential_energy(q), exact.potential_energy(q), rtol=1e-9, atol=1e-12)
    # the pseudo-targets τ̃ at Z = X are the observed torques (Λ = Σ_n)
    assert np.max(np.abs(full.posterior.tau - data[3])) <= 1e-6 * np.max(np.abs(data[3]))
    assert full.num_samples == full.num_inducing == M_INDUCING

# --- the seed's guarantees (tolerances of tests/test_lgp.py) -------------------------------------
@settings(max_examples=20, deadline=None)
@given(alpha=st.floats(-5, 5), seed=st.integers(0, 10_000))
def test_kinetic_energy_is_quadratic_in_velocity(sparse, alpha, seed):
    rng = np.random.default_rng(seed)
    q, v = rng.uniform(-2, 2, (2, 2))
    T1 = sparse.kinetic_energy(q, v)
    T2 = sparse.kinetic_energy(q, alpha * v)
    assert abs(T2 - alpha ** 2 * T1) <= 1e-12 * max(1.0, abs(T2))

@pytest.mark.parametrize("which", ["sparse", "dissipative"])
def test_equilibrium_at_origin(which, request):
    model = request.getfixturevalue(which)
    assert abs(model.potential_energy(np.zeros(2))) < 1e-10
    assert np.max(np.abs(model.gravity(np.zeros(2)))) < 1e-10
    assert np.max(np.abs(model.compile().gravity(np.zeros(2)))) < 1e-10

@pytest.mark.parametrize("which", ["sparse", "dissipative"])
def test_mass_matrix_symmetric_and_christoffel_skew(which, request):
    model = request.getfixturevalue(which)
    rng = np.random.default_rng(5)
    worst = 0.0
    for q, v in rng.uniform(-1.5, 1.5, (20, 2, 2)):
        M = model.mass_matrix(q)
        assert np.array_equal(M, M.T)
        _, Mdot = jax.jvp(lambda x: lgp_mod._mass_gp(model.hyperparameters, model._tr, x), (jnp.asarray(q),),
                          (jnp.asarray(v),))
        Mdot = np.asarray(Mdot)
        if model.prior is not None:
            Mdot = Mdot + model.prior.mass_matrix_derivative(q, v)
        S = Mdot - 2 * model.coriolis_matrix(q, v)
        worst = max(worst, np.max(np.abs(S + S.T)))
    print(f"max |S + Sᵀ| of S = dM̂/dt - 2Ĉ ({which}): {worst:.2e}")
    assert worst < 1e-9

def test_energy_conservation_and_passivity(sparse):
    fast = sparse.compile()

    def rhs(t, x):
        return np.concatenate([x[2:], fast.forward_dynamics(x[:2], x[2:], np.zeros(2))])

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

    p, tr, m0 = sparse.hyperparameters, sparse._tr, float(sparse.hyperparameters.m0)

    def E(q, v):
        M = m0 * jnp.eye(2) + lgp_mod._mass_gp(p, tr, q)
        return 0.5 * v @ M @ v + lgp_mod._potential_gp(p, tr, q, True)

    rng = np.random.default_rng(7)
    for q, v, tau in rng.uniform(-1, 1, (10, 3, 2)):
        qdd = sparse.forward_dynamics(q, v, tau)
        _, dE = jax.jvp(E, (jnp.asarray(q), jnp.asarray(v)), (jnp.asarray(v), jnp.asarray(qdd)))
        assert abs(float(dE) - v @ tau) < 1e-9 * max(1.0, abs(v @ tau))

# --- the compiled evaluator and persistence -------------------------------------------------------
@pytest.mark.parametrize("which", ["sparse", "dissipative"])
def test_compiled_matches_the_jax_model(which, request):
    model = request.getfixturevalue(which)
    fast = model.compile()
    q, v, a = _states(np.random.default_rng(8))
    for name, args in (("mass_matrix", (q,)), ("gravity", (q,)), ("potential_energy", (q,)),
                       ("bias_term", (q, v)), ("kinetic_energy", (q, v)), ("coriolis_matrix", (q, v)),
                       ("torque_variance", (q, v, a)), ("forward_dynamics", (q, v, a))):
        ref = np.asarray(getattr(model, name)(*args))
        np.testing.assert_allclose(getattr(fast, name)(*args), ref, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(ref).max()),
                                   err_msg=name)
    np.testing.assert_allclose(fast.inverse_dynamics(q, v, a)[0], model.inverse_dynamics(q, v, a)[0], rtol=1e-10,
                               atol=1e-10)
    assert fast.posterior.num_samples == model.num_inducing  # its cost is set by M, not n

def test_save_load_round_trip(tmp_path, sparse, dissipative):
    sparse.save(tmp_path / "s.npz")
    back = SparseLagrangianGP.load(tmp_path / "s.npz")
    q, v, a = _states(np.random.default_rng(2), b=5)
    assert np.array_equal(back.inverse_dynamics(q, v, a)[0], sparse.inverse_dynamics(q, v, a)[0])
    np.testing.assert_allclose(back.torque_variance(q, v, a), sparse.torque_variance(q, v, a), atol=1e-14)
    for name in ("q", "v", "vdot", "tau", "alpha", "anchor", "alpha_anchor", "cholesky"):
        assert np.array_equal(getattr(back.posterior, name), getattr(sparse.posterior, name)), name
    assert back.info == sparse.info and back.num_samples == N_SAMPLES and back.num_inducing == M_INDUCING
    assert repr(back) == repr(sparse)

    dissipative.save(tmp_path / "d.npz")
    with pytest.raises(ValueError, match="prior"):
        SparseLagrangianGP.load(tmp_path / "d.npz")
    back = SparseLagrangianGP.load(tmp_path / "d.npz", prior=dissipative.prior)
    assert np.array_equal(back.gravity(q), dissipative.gravity(q))

    (tmp_path / "junk.npz").write_bytes(b"\x00garbage")
    with pytest.raises(ValueError, match="corrupt"):
        SparseLagrangianGP.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "exact.npz", header=np.array('{"format": "drake_pigp.LagrangianGP", "version": 2}'))
    with pytest.raises(ValueError, match="not a SparseLagrangianGP"):  # an exact model's file is another format
        SparseLagrangianGP.load(tmp_path / "exact.npz")
    raw = dict(np.load(tmp_path / "s.npz"))
    del raw["alpha"]
    np.savez(tmp_path / "trunc.npz", **raw)
    with pytest.raises(ValueError, match="alpha"):
        SparseLagrangianGP.load(tmp_path / "trunc.npz")
    raw = dict(np.load(tmp_path / "s.npz"))
    raw["cholesky"] = raw["cholesky"][:-1]
    np.savez(tmp_path / "bad.npz", **raw)
    with pytest.raises(ValueError, match="cholesky"):
        SparseLagrangianGP.load(tmp_path / "bad.npz")

def test_bad_arguments_name_the_argument(hp, data):
    q, v, a, tau = data
    with pytest.raises(ValueError, match="num_inducing"):
        SparseLagrangianGP.fit(q, v, a, tau, num_inducing=N_SAMPLES + 1)
    with pytest.raises(ValueError, match="num_inducing"):
        SparseLagrangianGP.condition(hp, q, v, a, tau, num_inducing=0)
    with pytest.raises(TypeError, match="num_inducing"):
        SparseLagrangianGP.condition(hp, q, v, a, tau, num_inducing=2.5)
    with pytest.raises(ValueError, match="batch_size"):
        SparseLagrangianGP.condition(hp, q, v, a, tau, batch_size=0)
    with pytest.raises(ValueError, match="inducing"):
        SparseLagrangianGP.condition(hp, q, v, a, tau, inducing=np.array([0, 0, 3]))
    with pytest.raises(ValueError, match="inducing"):
        SparseLagrangianGP.condition(hp, q, v, a, tau, inducing=np.array([1, N_SAMPLES]))
    with pytest.raises(TypeError, match="hyperparameters"):
        SparseLagrangianGP.condition({"Sigma_T": 1.0}, q, v, a, tau)
    with pytest.raises(ValueError, match="dissipation"):
        SparseLagrangianGP.fit(q, v, a, tau, dissipation="sticky")
    with pytest.raises(ValueError, match="tau"):
        SparseLagrangianGP.fit(q, v, a, tau[:, :1])
    with pytest.raises(TypeError, match="prior"):
        SparseLagrangianGP.fit(q, v, a, tau, prior=object())

# --- the collapsed bound -------------------------------------------------------------------------
def _exact_log_marginal_likelihood(hp, q, v, a, tau):
    N = q.shape[1]
    arrays = (q, v, a, tau, prior_torque_mean(None, q, v, a, None), np.asarray(prior_mass_matrices(None, q, 1.0)),
              np.zeros(N), virtual_observations(None, np.zeros(N), True))
    return -float(lgp_fit.negative_log_marginal_likelihood(hp, tuple(jnp.asarray(x) for x in arrays)))

_bound = jax.jit(lgp_sparse.collapsed_bound)  # one compilation per (M, chunk); the tests share two

def test_chunked_bound_equals_unchunked(hp, data):
    inducing = lgp_sparse.inducing_states(*data[:3], M_INDUCING, np.random.default_rng(0))
    whole = lgp_sparse.sparse_data(hp, *data, inducing, chunk=N_SAMPLES)
    chunks = lgp_sparse.sparse_data(hp, *data, inducing, chunk=7)  # 5 chunks, the last padded by 5
    assert chunks["chunks"][0].shape == (5, 7, 2)
    b1, b2 = float(_bound(hp, whole)), float(_bound(hp, chunks))
    # the same sums in another order: round-off of terms ~1e4 (rᵀΣ⁻¹r, |c|²) cancelling to the bound
    assert abs(b1 - b2) <= 1e-10 * max(1.0, abs(b1)), (b1, b2)

def test_bound_is_below_the_exact_likelihood_and_equal_at_z_equal_x(hp, data):
    exact = _exact_log_marginal_likelihood(hp, *data)
    at_x = float(_bound(hp, lgp_sparse.sparse_data(hp, *data, np.arange(N_SAMPLES), chunk=N_SAMPLES, jitter=0.0)))
    # at Z = X, Q_ff = K_ff and the trace term vanishes: equal up to round-off of the two factorisations
    assert abs(at_x - exact) <= 1e-8 * max(1.0, abs(exact)), (at_x, exact)
    for seed in (0, 1, 2):  # Titsias: the bound is below the evidence for any inducing states
        inducing = lgp_sparse.inducing_states(*data[:3], M_INDUCING, np.random.default_rng(seed))
        bound = float(_bound(hp, lgp_sparse.sparse_data(hp, *data, inducing, chunk=7)))
        assert bound <= exact, (seed, bound, exact)

# --- systems take it ------------------------------------------------------------------------------
def test_systems_accept_the_sparse_model(sparse):
    from drake_pigp.systems import AugmentedPDController, LagrangianGPDynamics, MomentumObserver

    sys = LagrangianGPDynamics(sparse)
    ctx = sys.CreateDefaultContext()
    x0, u0 = np.r_[0.3, -0.4, 0.5, 0.2], np.r_[1.0, -0.5]
    ctx.SetContinuousState(x0)
    sys.GetInputPort("tau").FixValue(ctx, u0)
    np.testing.assert_allclose(sys.EvalTimeDerivatives(ctx).CopyToVector()[2:],
                               sparse.forward_dynamics(x0[:2], x0[2:], u0), rtol=1e-10, atol=1e-10)
    x, x_d, a = np.r_[0.3, -0.2, 0.5, 1.1], np.r_[0.1, 0.4, -0.3, 0.2], np.r_[0.7, -1.2]
    ctrl = AugmentedPDController(sparse, 10.0, 10.0)
    # the augmented PD law at zero tracking error is the model's inverse dynamics at the desired state
    np.testing.assert_allclose(ctrl.control_law(x_d, x_d, a), sparse.inverse_dynamics(x_d[:2], x_d[2:], a)[0],
                               rtol=1e-9, atol=1e-9)
    obs = MomentumObserver(sparse, 5.0, adaptive=True, reference_std=0.1)
    K = obs.gain_matrix(x, np.r_[1.0, 0.5])
    vdot = sparse.forward_dynamics(x[:2], x[2:], np.r_[1.0, 0.5])
    sigma = sparse.torque_variance(x[:2], x[2:], vdot)
    np.testing.assert_allclose(K, 5.0 * np.linalg.inv(np.eye(2) + sigma / 0.01), rtol=1e-10)

# --- fitting ---------------------------------------------------------------------------------------
def test_fit_with_given_hyperparameters_conditions_on_every_sample(hp, data):
    model = SparseLagrangianGP.fit(*data, num_inducing=M_INDUCING, hyperparameters=hp, seed=0)
    assert model.info["selection"] == "given" and model.num_samples == N_SAMPLES
    # the same seed picks the same inducing states as condition(): the same model
    ref = SparseLagrangianGP.condition(hp, *data, num_inducing=M_INDUCING, seed=0)
    assert np.array_equal(model.posterior.q, ref.posterior.q)
    assert np.array_equal(model.posterior.alpha, ref.posterior.alpha)

@pytest.mark.slow
def test_fit_trains_the_bound_and_predicts_held_out_torques(truth):
    rng = np.random.default_rng(3)
    train = inverse_dynamics_samples(truth, 200, rng, noise=0.01)
    test = inverse_dynamics_samples(truth, 200, rng)
    model = SparseLagrangianGP.fit(*train, num_inducing=40, max_fit_samples=120, maxiter=60, seed=0)
    # the same seed, the same inducing states: the bound on all samples rose from the initial point
    start = SparseLagrangianGP.fit(*train, num_inducing=40, seed=0,
                                   hyperparameters=LagrangianGP.initial_hyperparameters(*train))
    assert np.array_equal(start.posterior.q, model.posterior.q)
    assert model.info["bound"] > start.info["bound"]
    rms = float(np.sqrt(np.mean((model.inverse_dynamics(*test[:3])[0] - test[3]) ** 2)))
    scale = float(np.sqrt(np.mean(test[3] ** 2)))
    print(f"sparse L-GP (n = 200, M = 40) held-out torque RMS {rms:.4f} of {scale:.2f}")
    assert rms < 0.01 * scale  # measured ~5e-4 of the torque scale

# --- N = 7 ------------------------------------------------------------------------------------------
@pytest.mark.slow  # 7 s of JAX compilation; benchmarks.lgp_scale runs the sparse model at N = 7
def test_seven_dof_smoke():
    arm = plants.MultibodyModel(plants.make_iiwa14_plant(friction=False))
    q, v, a, tau = inverse_dynamics_samples(arm, 40, np.random.default_rng(6), noise=0.01)
    h = LagrangianGP.initial_hyperparameters(q, v, a, tau)
    model = SparseLagrangianGP.condition(h, q, v, a, tau, num_inducing=12, seed=0)
    assert model.num_dof == 7 and model.num_inducing == 12 and model.num_samples == 40
    fast = model.compile()  # NumPy: the guarantees and the mean checked without compiling the JAX queries at N = 7
    tau_hat, cov = fast.inverse_dynamics(q[:3], v[:3], a[:3])
    assert tau_hat.shape == (3, 7) and cov.shape == (3, 7, 7)
    assert abs(fast.potential_energy(np.zeros(7))) < 1e-10 and np.max(np.abs(fast.gravity(np.zeros(7)))) < 1e-10
    np.testing.assert_allclose(tau_hat, model.torque_mean_direct(q[:3], v[:3], a[:3]), rtol=1e-10, atol=1e-10)
