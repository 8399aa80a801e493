"""DeLaN, its ensemble and the black-box baselines: structure against closed forms and autodiff,
persistence, bad input, training, and the reduced delan_compare run."""

import json
import pathlib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drake_pigp.models.baselines import BlackBoxGP, MLPInverseDynamics
from drake_pigp.models.delan import DeepLagrangianNetwork, DelanEnsemble, LagrangianNetworks, member_seeds

jax.config.update("jax_enable_x64", True)

DELAN_PATH = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "delan_character.npz"
TINY = {"width": 16, "depth": 2, "minibatch": 32, "progress": False}


def _network(seed=0, N=2, **kw):
    return LagrangianNetworks.create(N, jax.random.PRNGKey(seed), width=16, depth=2, **kw)


def _states(rng, n, N=2, box=1.5):
    return tuple(rng.uniform(-box, box, (n, N)) for _ in range(3))


def _pendulums(n=64, seed=0):
    """Two decoupled pendulums: ``τ_i = I_i q̈_i + k_i sin q_i`` (M = diag(I), V = −Σ k_i cos q_i)."""
    rng = np.random.default_rng(seed)
    q, v, a = _states(rng, n, box=1.0)
    I, k = np.array([0.8, 0.3]), np.array([2.0, 0.7])
    return q, v, a, I * a + k * np.sin(q)


@pytest.fixture(scope="module")
def tiny_model():
    q, v, a, tau = _pendulums()
    return DeepLagrangianNetwork.fit(q, v, a, tau, seed=3, epochs=40, learning_rate=3e-3, **TINY)


# --- structure --------------------------------------------------------------------------------------
def test_mass_matrix_symmetric_positive_definite_with_epsilon_floor():
    net = _network(1, N=3, diagonal_epsilon=0.1)
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (50, 3))
    M = np.asarray(jax.vmap(net.mass_matrix)(jnp.asarray(q)))
    L = np.asarray(jax.vmap(net.cholesky_factor)(jnp.asarray(q)))
    np.testing.assert_array_equal(M, np.swapaxes(M, 1, 2))
    assert np.all(np.triu(L, 1) == 0)
    assert np.all(np.diagonal(L, axis1=1, axis2=2) > 0.1)
    assert np.min(np.linalg.eigvalsh(M)) >= 0.1**2 * (1 - 1e-12)  # λ_min(L Lᵀ) ≥ min σ(L)² ≥ ...
    np.testing.assert_allclose(M, L @ np.swapaxes(L, 1, 2), rtol=1e-14, atol=1e-14)


def test_torque_closed_form_for_constant_mass_and_known_potential():
    """Mass net with zero last-layer weights: ``M`` is the constant ``L Lᵀ`` of its bias, so ``τ = M q̈ + ∇V``;
    ``∇V`` of the tanh potential network is its chain rule written out in NumPy."""
    net = _network(2)
    last = net.mass_net.layers[-1]
    b = np.array([0.3, -0.4, 0.5])  # [l_11, l_22, l_21] before the softplus
    net = eqx.tree_at(lambda n: (n.mass_net.layers[-1].weight, n.mass_net.layers[-1].bias), net,
                      (jnp.zeros_like(last.weight), jnp.asarray(b)))
    sp = lambda x: np.log1p(np.exp(x))  # noqa: E731
    L = np.array([[sp(b[0] + 2.0) + 0.1, 0.0], [b[2], sp(b[1] + 2.0) + 0.1]])
    M = L @ L.T
    W = [np.asarray(layer.weight) for layer in net.potential_net.layers]
    B = [np.asarray(layer.bias) for layer in net.potential_net.layers]

    def grad_V(q):
        z = np.concatenate([np.cos(q), np.sin(q)])
        h1 = np.tanh(W[0] @ z + B[0])
        h2 = np.tanh(W[1] @ h1 + B[1])
        dz = W[0].T @ ((1 - h1**2) * (W[1].T @ ((1 - h2**2) * W[2][0])))
        return -np.sin(q) * dz[:2] + np.cos(q) * dz[2:]

    rng = np.random.default_rng(1)
    q, v, a = _states(rng, 20)
    model = DeepLagrangianNetwork(net, {"num_dof": 2})
    expected = a @ M.T + np.stack([grad_V(x) for x in q])
    np.testing.assert_allclose(model.mass_matrix(q), np.broadcast_to(M, (20, 2, 2)), rtol=1e-13)
    np.testing.assert_allclose(model.bias_term(q, v), 0.0, atol=1e-13)
    np.testing.assert_allclose(model.inverse_dynamics(q, v, a)[0], expected, rtol=1e-11, atol=1e-12)


def test_torque_equals_euler_lagrange_and_christoffel_form():
    """``τ`` against two independent autodiff forms: ``∂²𝓛/∂q̇² q̈ + ∂²𝓛/∂q̇∂q q̇ − ∂𝓛/∂q`` (Hessians of the
    Lagrangian ``T − V``) and ``M q̈ + C q̇ + g`` with ``C`` from the Christoffel symbols of ``jacfwd(M)``."""
    net = _network(4, N=3)
    lag = lambda q, v: net.kinetic_energy(q, v) - net.potential_energy(q)  # noqa: E731

    @jax.jit
    @jax.vmap
    def three_forms(q, v, a):
        H_vv = jax.hessian(lag, argnums=1)(q, v)
        H_vq = jax.jacfwd(jax.grad(lag, argnums=1), argnums=0)(q, v)
        tau_el = H_vv @ a + H_vq @ v - jax.grad(lag, argnums=0)(q, v)
        dM = jax.jacfwd(net.mass_matrix)(q)  # dM[i, j, k] = ∂M_ij / ∂q_k
        # Γ_ijk = ½ (∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i),  C_ij = Σ_k Γ_ijk q̇_k
        christoffel = 0.5 * (dM + jnp.transpose(dM, (0, 2, 1)) - jnp.transpose(dM, (2, 0, 1)))
        C = jnp.einsum("ijk,k->ij", christoffel, v)
        tau_c = net.mass_matrix(q) @ a + C @ v + jax.grad(net.potential_energy)(q)
        return net.inverse_dynamics(q, v, a), tau_el, tau_c

    tau, tau_el, tau_c = three_forms(*(jnp.asarray(x) for x in _states(np.random.default_rng(2), 20, N=3)))
    np.testing.assert_allclose(tau, tau_el, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(tau, tau_c, rtol=1e-11, atol=1e-11)


def test_forward_dynamics_inverts_inverse_dynamics(tiny_model):
    rng = np.random.default_rng(3)
    q, v, a = _states(rng, 30)
    tau = tiny_model.inverse_dynamics(q, v, a)[0]
    np.testing.assert_allclose(tiny_model.forward_dynamics(q, v, tau), a, rtol=1e-10, atol=1e-10)


def test_unforced_forward_dynamics_conserves_energy():
    """RK4 with h = 1 ms over 2 s of the learned model's ``q̈ = f(q, q̇, 0)``: ``H = T + V`` stays constant
    to the integrator's O(h⁴) error (a non-conservative model would drift at O(1))."""
    net = _network(5)
    f = lambda x: jnp.concatenate([x[2:], net.forward_dynamics(x[:2], x[2:], jnp.zeros(2))])  # noqa: E731

    def rk4(x, _):
        h = 1e-3
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x, net.energy(x[:2], x[2:])

    x0 = jnp.array([0.7, -0.4, 1.5, -2.0])
    xT, H = jax.lax.scan(rk4, x0, None, length=2000)
    H0 = float(net.energy(x0[:2], x0[2:]))
    assert float(jnp.max(jnp.abs(H - H0))) < 1e-8 * max(1.0, abs(H0))
    T = [float(net.kinetic_energy(x[:2], x[2:])) for x in (x0, xT)]
    assert abs(T[1] - T[0]) > 1e-2  # energy moved between T and V: the check is not trivial


# --- model object -----------------------------------------------------------------------------------
def test_batched_and_single_state_agree(tiny_model):
    q, v, a = _states(np.random.default_rng(4), 5)
    tau, cov = tiny_model.inverse_dynamics(q, v, a)
    assert tau.shape == (5, 2) and cov.shape == (5, 2, 2) and not np.any(cov)
    t1, c1 = tiny_model.inverse_dynamics(q[2], v[2], a[2])
    assert t1.shape == (2,) and c1.shape == (2, 2)
    np.testing.assert_allclose(t1, tau[2], rtol=1e-13, atol=1e-14)
    assert tiny_model.mass_matrix(q[0]).shape == (2, 2) and tiny_model.gravity(q).shape == (5, 2)
    assert tiny_model.bias_term(q, v).shape == (5, 2) and tiny_model.torque_variance(q, v, a).shape == (5, 2, 2)


def test_model_is_immutable(tiny_model):
    with pytest.raises(AttributeError, match="immutable"):
        tiny_model.foo = 1
    info = tiny_model.info
    info["epochs"] = -1
    assert tiny_model.info["epochs"] == 40


def test_save_load_exact_round_trip(tiny_model, tmp_path):
    path = tmp_path / "delan.npz"
    tiny_model.save(path)
    loaded = DeepLagrangianNetwork.load(path)
    a = jax.tree_util.tree_leaves(eqx.filter(tiny_model.networks, eqx.is_array))
    b = jax.tree_util.tree_leaves(eqx.filter(loaded.networks, eqx.is_array))
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    q, v, vdot = _states(np.random.default_rng(5), 7)
    np.testing.assert_array_equal(loaded.inverse_dynamics(q, v, vdot)[0], tiny_model.inverse_dynamics(q, v, vdot)[0])
    assert loaded.info == tiny_model.info and loaded.hyperparameters == tiny_model.hyperparameters


def test_load_rejects_corrupt_and_foreign_files(tiny_model, tmp_path):
    bad = tmp_path / "garbage.npz"
    bad.write_bytes(b"not an npz file at all")
    with pytest.raises(ValueError, match="corrupt"):
        DeepLagrangianNetwork.load(bad)
    good = tmp_path / "good.npz"
    tiny_model.save(good)
    with np.load(good) as data:
        contents = {k: data[k] for k in data.files}
    header = json.loads(str(contents["header"]))
    for name, change, match in [("version", {"version": 99}, "format version 99"),
                                ("format", {"format": "something.else"}, "not a DeepLagrangianNetwork")]:
        np.savez(tmp_path / f"{name}.npz", **{**contents, "header": np.array(json.dumps({**header, **change}))})
        with pytest.raises(ValueError, match=match):
            DeepLagrangianNetwork.load(tmp_path / f"{name}.npz")
    truncated = {k: x for k, x in contents.items() if k != "leaf_3"}
    np.savez(tmp_path / "truncated.npz", **truncated)
    with pytest.raises(ValueError, match="leaf_3"):
        DeepLagrangianNetwork.load(tmp_path / "truncated.npz")
    np.savez(tmp_path / "shape.npz", **{**contents, "leaf_0": contents["leaf_0"][:-1]})
    with pytest.raises(ValueError, match="shape"):
        DeepLagrangianNetwork.load(tmp_path / "shape.npz")


def test_bad_input_names_the_argument(tiny_model):
    q, v, a, tau = _pendulums(10)
    with pytest.raises(ValueError, match="v: expected shape"):
        DeepLagrangianNetwork.fit(q, v[:, :1], a, tau, epochs=1, progress=False)
    with pytest.raises(ValueError, match="tau: expected 10 samples"):
        DeepLagrangianNetwork.fit(q, v, a, tau[:5], epochs=1, progress=False)
    with pytest.raises(TypeError, match="vdot"):
        DeepLagrangianNetwork.fit(q, v, None, tau, epochs=1, progress=False)
    bad = a.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="vdot: expected finite"):
        DeepLagrangianNetwork.fit(q, v, bad, tau, epochs=1, progress=False)
    with pytest.raises(ValueError, match="activation"):
        DeepLagrangianNetwork.fit(q, v, a, tau, activation="sigmoid", epochs=1, progress=False)
    with pytest.raises(ValueError, match="diagonal_epsilon"):
        DeepLagrangianNetwork.fit(q, v, a, tau, diagonal_epsilon=0.0, epochs=1, progress=False)
    with pytest.raises(ValueError, match="vdot: expected shape"):
        tiny_model.inverse_dynamics(q, v, a[:, :1])
    with pytest.raises(ValueError, match="patience"):
        DeepLagrangianNetwork.fit(q, v, a, tau, patience=3, epochs=1, progress=False)


# --- training -------------------------------------------------------------------------------------
def test_small_fit_reduces_loss_and_recovers_the_pendulums(tiny_model):
    loss = tiny_model.info["train_loss"]
    assert len(loss) == 40 and loss[-1] < 0.1 * loss[0]
    q, v, a, tau = _pendulums(200, seed=9)
    fitted = DeepLagrangianNetwork.fit(*_pendulums(), seed=3, epochs=400, learning_rate=3e-3, **TINY)
    assert fitted.info["train_loss"][-1] < 0.1 * tiny_model.info["train_loss"][-1]
    rel = np.sqrt(np.mean((fitted.inverse_dynamics(q, v, a)[0] - tau) ** 2)) / np.std(tau)
    assert rel < 0.1  # held-out torques of the same box within 10 % of their spread


def test_torque_scale_weights_the_loss_per_joint_or_pooled():
    """``1/s_j`` of the loss: ``s_j = var(τ_j)`` (DeLaN's) or ``mean_j var(τ_j)`` (pooled), and the fit records it."""
    from drake_pigp.models.delan import torque_loss_weights

    tau = np.array([[1.0, 10.0], [3.0, 10.0], [5.0, 40.0]])  # variances 8/3 and 200
    np.testing.assert_allclose(torque_loss_weights(tau), [3 / 8, 1 / 200], rtol=1e-15)
    np.testing.assert_allclose(torque_loss_weights(tau, "pooled"), [1 / (4 / 3 + 100)] * 2, rtol=1e-15)
    np.testing.assert_array_equal(torque_loss_weights(np.ones((4, 2))), [1.0, 1.0])  # zero variance counts as 1
    m = DeepLagrangianNetwork.fit(*_pendulums(), seed=7, epochs=5, torque_scale="pooled", **TINY)  # the shapes of
    assert m.info["torque_scale"] == "pooled"                                     # test_same_seed_same_model's fit
    with pytest.raises(ValueError, match="torque_scale"):
        DeepLagrangianNetwork.fit(*_pendulums(), epochs=1, progress=False, torque_scale="max")


def test_validation_keeps_the_best_epoch_and_stops_early():
    data = _pendulums(64)
    val = _pendulums(32, seed=5)
    m = DeepLagrangianNetwork.fit(*data, seed=0, epochs=2000, learning_rate=3e-3, validation=val, patience=2,
                                  chunk=10, **TINY)
    info = m.info
    assert len(info["validation_loss"]) * 10 == info["epochs"]
    assert info["best_epoch"] == 10 * (1 + int(np.argmin(info["validation_loss"])))
    if info["stopped_early"]:
        assert info["epochs"] < 2000 and info["epochs"] - info["best_epoch"] == 20


def test_same_seed_same_model():
    a = DeepLagrangianNetwork.fit(*_pendulums(), seed=7, epochs=5, **TINY)
    b = DeepLagrangianNetwork.fit(*_pendulums(), seed=7, epochs=5, **TINY)
    c = DeepLagrangianNetwork.fit(*_pendulums(), seed=8, epochs=5, **TINY)
    q = np.zeros((1, 2)) + 0.3
    assert np.array_equal(a.gravity(q), b.gravity(q)) and not np.array_equal(a.gravity(q), c.gravity(q))


# --- ensemble --------------------------------------------------------------------------------------
def test_ensemble_covariance_intervals_and_spread_away_from_data():
    q, v, a, tau = _pendulums(64)
    ens = DelanEnsemble.fit(q, v, a, tau, seed=0, num_members=4, epochs=150, learning_rate=3e-3, **TINY)
    assert len(set(member_seeds(0, 4))) == 4 and len(ens.members) == 4
    rng = np.random.default_rng(6)
    near = _states(rng, 40, box=1.0)
    far = (near[0] + 3.0, near[1], near[2])
    mean, cov = ens.inverse_dynamics(*near)
    T = ens.member_torques(*near)
    np.testing.assert_allclose(mean, T.mean(0), rtol=1e-13)
    np.testing.assert_allclose(cov[5], np.cov(T[:, 5, :].T), rtol=1e-10, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-12)
    lo, hi = ens.predictive_interval(*near)
    assert lo.shape == hi.shape == (40, 2) and np.all(lo < hi)
    np.testing.assert_allclose((hi - lo) / 2, 1.959963984540054 * np.sqrt(np.diagonal(cov, axis1=1, axis2=2)),
                               rtol=1e-12)
    width_near = np.mean(hi - lo)
    lo_f, hi_f = ens.predictive_interval(*far)
    assert np.mean(hi_f - lo_f) > width_near  # members disagree more outside the training box
    truth = np.array([0.8, 0.3]) * near[2] + np.array([2.0, 0.7]) * np.sin(near[0])
    err_near = np.abs(mean - truth)
    assert np.mean(err_near) < np.mean(np.abs(ens.inverse_dynamics(*far)[0]
                                              - (np.array([0.8, 0.3]) * far[2] + np.array([2.0, 0.7]) * np.sin(far[0]))))
    with pytest.raises(ValueError, match="level"):
        ens.predictive_interval(*near, level=1.5)


# --- black-box baselines ------------------------------------------------------------------------
def test_mlp_baseline_protocol_and_training():
    q, v, a, tau = _pendulums(64)
    mlp = MLPInverseDynamics.fit(q, v, a, tau, seed=0, epochs=300, learning_rate=3e-3, width=32, minibatch=32,
                                 progress=False)
    loss = mlp.info["train_loss"]
    assert loss[-1] < 0.05 * loss[0]
    t, c = mlp.inverse_dynamics(q, v, a)
    assert t.shape == (64, 2) and c.shape == (64, 2, 2) and not np.any(c)
    assert np.sqrt(np.mean((t - tau) ** 2)) < 0.1 * np.std(tau)
    assert mlp.inverse_dynamics(q[0], v[0], a[0])[0].shape == (2,)


def test_black_box_gp_interpolates_and_is_uncertain_away_from_data():
    q, v, a, tau = _pendulums(60)
    gp = BlackBoxGP.fit(q, v, a, tau, seed=0, restarts=1, noise=1e-3, maxiter=50)
    t, c = gp.inverse_dynamics(q, v, a)
    assert t.shape == (60, 2) and c.shape == (60, 2, 2)
    np.testing.assert_allclose(t, tau, atol=0.02)
    assert np.all(c[:, 0, 1] == 0) and np.all(np.diagonal(c, axis1=1, axis2=2) >= 0)
    far = gp.torque_variance(q + 4.0, v + 4.0, a + 4.0)
    assert np.all(np.diagonal(far, axis1=1, axis2=2).mean(0) > 10 * np.diagonal(c, axis1=1, axis2=2).mean(0))
    assert gp.info["num_fit_samples"] == 60


def test_compiled_black_box_gp_mean_equals_the_posterior_mean():
    """The mean-only NumPy deploy path (α = K⁻¹y, one kernel row per joint and query) against the JAX
    posterior mean of :meth:`BlackBoxGP.inverse_dynamics`, at one state and a batch, for a zero and a
    constant mean."""
    from drake_pigp.gp import GaussianProcess, SquaredExponential
    from drake_pigp.models.baselines import CompiledBlackBoxGP

    q, v, a, tau = _pendulums(40)
    X = np.hstack([q, v, a])
    posteriors = [GaussianProcess(SquaredExponential(lengthscale=np.linspace(0.5, 2.0, 6) * (1 + j), variance=2.0 + j),
                                  mean=mean, noise=1e-3).condition(X, tau[:, j]) for j, mean in enumerate([None, 0.7])]
    gp = BlackBoxGP(posteriors)
    compiled = gp.compile()
    assert isinstance(compiled, CompiledBlackBoxGP) and compiled.num_samples == 40
    qs, vs, as_ = _states(np.random.default_rng(1), 25, box=1.2)
    expected = gp.inverse_dynamics(qs, vs, as_)[0]
    # k α sums n terms of size up to σ² |α_i|: the two paths' kernel rows differ by rounding, so they
    # agree to a few ulps of σ² Σ|α| (large: the small noise makes K ill-conditioned).
    scale = np.array([float(p.kernel.variance) * np.abs(np.asarray(p.alpha)).sum() for p in posteriors])
    tol = 16 * np.finfo(float).eps * scale
    assert np.all(np.abs(compiled.torque_mean(qs, vs, as_) - expected) <= tol)
    assert np.all(np.abs(compiled.torque_mean(qs[3], vs[3], as_[3]) - expected[3]) <= tol)
    assert np.max(np.abs(expected[:, 1] - 0.7)) > 0.1  # the data, not only the constant mean, are in it
    with pytest.raises(ValueError, match="posteriors"):
        CompiledBlackBoxGP(posteriors[:1])  # one joint's GP on the inputs [q, v, vdot] of two joints


# --- the benchmark ---------------------------------------------------------------------------------
@pytest.mark.skipif(not DELAN_PATH.exists(), reason="needs ../shared/data/delan_character.npz")
def test_delan_compare_quick(tmp_path):
    from benchmarks import delan_compare

    figures = delan_compare.quick(tmp_path, path=DELAN_PATH, baselines=False)
    for suffix in ("", "_noise01", "_noise10"):
        for key in ("delan_char_test_rms", "lgp_char_test_rms"):
            assert np.isfinite(figures[key + suffix]) and figures[key + suffix] > 0
    for key in ("delan_char_fit_s", "lgp_char_fit_s"):
        assert figures[key] > 0
    assert figures["num_train"] == 246 and figures["num_test"] == 454
    assert json.loads((tmp_path / "delan_compare.json").read_text())["lgp_char_test_rms"] == figures["lgp_char_test_rms"]
    assert (tmp_path / "delan_compare.png").stat().st_size > 10_000
    # noise enters the training torques only, so a noisier L-GP is not better than a noise-free one
    assert figures["lgp_char_test_rms_noise10"] > figures["lgp_char_test_rms"]
