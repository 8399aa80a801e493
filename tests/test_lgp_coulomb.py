"""``LagrangianGP.fit(coulomb_width=ε)``: the smooth Coulomb feature ``tanh(q̇/ε)``."""

import numpy as np
import pytest

EPS = 0.05  # rad/s


def _pendulum_with_drive_friction(n=40, seed=0, noise=0.01):
    """1-DoF pendulum (m = l = 1) with viscous 0.3 q̇ and smooth Coulomb 1.2 tanh(q̇/ε) friction;
    half the velocities inside |q̇| < 3ε, where tanh and sign differ."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.5, 1.5, (n, 1))
    v = np.concatenate([rng.uniform(-3 * EPS, 3 * EPS, (n // 2, 1)), rng.uniform(-2.0, 2.0, (n - n // 2, 1))])
    a = rng.uniform(-3.0, 3.0, (n, 1))
    tau = a + 9.81 * np.sin(q) + 0.3 * v + 1.2 * np.tanh(v / EPS) + noise * rng.standard_normal((n, 1))
    return q, v, a, tau


def _truth_friction(v):
    return 0.3 * v + 1.2 * np.tanh(v / EPS)


def test_coulomb_kernel_is_the_tanh_feature_covariance():
    """The dissipation part of the torque kernel: δ_aa' (s_v q̇_a q̇'_a + s_c φ(q̇_a) φ(q̇'_a))."""
    import jax.numpy as jnp

    from drake_pigp.models.lgp_hyperparameters import ViscousCoulombDissipation
    from drake_pigp.models.lgp_kernels import dissipation_torque_gram

    rng = np.random.default_rng(1)
    v1, v2 = rng.normal(size=(3, 2)) * 0.1, rng.normal(size=(4, 2)) * 0.1
    s_v, s_c = np.array([0.5, 2.0]), np.array([1.5, 0.7])
    model = ViscousCoulombDissipation(s_v, s_c, coulomb_width=EPS)
    K = np.asarray(dissipation_torque_gram(model, None, jnp.asarray(v1), None, jnp.asarray(v2)))
    for i in range(3):
        for j in range(4):
            expected = np.diag(s_v * v1[i] * v2[j] + s_c * np.tanh(v1[i] / EPS) * np.tanh(v2[j] / EPS))
            np.testing.assert_allclose(K[i, j], expected, rtol=1e-13, atol=1e-15)
    model = ViscousCoulombDissipation(s_v, s_c)  # without a width: the sign feature
    K = np.asarray(dissipation_torque_gram(model, None, jnp.asarray(v1), None, jnp.asarray(v2)))
    np.testing.assert_allclose(K[0, 0], np.diag(s_v * v1[0] * v2[0] + s_c * np.sign(v1[0] * v2[0])), rtol=1e-13)


@pytest.fixture(scope="module")
def fitted():
    from drake_pigp.models import LagrangianGP

    q, v, a, tau = _pendulum_with_drive_friction()
    kw = dict(dissipation="viscous_coulomb", restarts=1, maxiter=60, seed=0, torque_noise=0.01)
    return (LagrangianGP.fit(q, v, a, tau, coulomb_width=EPS, **kw),
            LagrangianGP.fit(q, v, a, tau, **kw))


def test_smooth_coulomb_learns_the_drive_friction_better_than_sign(fitted):
    smooth, sign = fitted
    assert smooth.hyperparameters.dissipation.coulomb_width == EPS
    assert sign.hyperparameters.dissipation.coulomb_width is None
    assert not any("coulomb_width" in n for n in smooth.hyperparameters.vector_names())  # a shape, not learned
    v = np.linspace(-4 * EPS, 4 * EPS, 41)[:, None]  # the low-velocity band, off the samples
    q = np.zeros_like(v)
    err = {name: np.sqrt(np.mean((m.dissipation(q, v) - _truth_friction(v)) ** 2))
           for name, m in (("smooth", smooth), ("sign", sign))}
    # sign cannot represent the ramp: F_c RMS(sign(v) - tanh(v/ε)) over this band is
    # 1.2 * sqrt(mean_{x in [0, 4]} (1 - tanh x)^2) = 0.28 N m; the smooth feature is the truth's,
    # so its error is that of (D_v, F_c) estimated from 40 samples at 0.01 N m noise (~1e-3)
    assert err["smooth"] < 0.02 and err["sign"] > 0.2, err


def test_compiled_and_saved_models_keep_the_smooth_feature(fitted, tmp_path):
    from drake_pigp.models import LagrangianGP

    smooth, _ = fitted
    fast = smooth.compile()
    rng = np.random.default_rng(3)
    for _ in range(3):
        q, v, a = rng.uniform(-1, 1, 1), rng.uniform(-3 * EPS, 3 * EPS, 1), rng.uniform(-2, 2, 1)
        np.testing.assert_allclose(fast.dissipation(q, v), smooth.dissipation(q, v), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(fast.torque_variance(q, v, a), smooth.torque_variance(q, v, a),
                                   rtol=1e-8, atol=1e-12)
    path = tmp_path / "smooth.npz"
    smooth.save(path)
    loaded = LagrangianGP.load(path)
    assert loaded.hyperparameters.dissipation.coulomb_width == EPS
    v = np.linspace(-0.2, 0.2, 9)[:, None]
    np.testing.assert_array_equal(loaded.dissipation(np.zeros_like(v), v), smooth.dissipation(np.zeros_like(v), v))


def test_coulomb_width_rejects_bad_input():
    from drake_pigp.models import LagrangianGP

    q, v, a, tau = _pendulum_with_drive_friction(6)
    with pytest.raises(ValueError, match="coulomb_width"):
        LagrangianGP.fit(q, v, a, tau, dissipation="viscous", coulomb_width=EPS, restarts=1, maxiter=1)
    with pytest.raises(ValueError, match="coulomb_width"):
        LagrangianGP.fit(q, v, a, tau, dissipation="viscous_coulomb", coulomb_width=-1.0, restarts=1, maxiter=1)
