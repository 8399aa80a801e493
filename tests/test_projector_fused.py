"""The fused projector law of a compiled L-GP with the closed-form two-link prior
(``CompiledLagrangianGP.fused_projector_law``, ``fused_adaptive_gain``; the numba kernels
``_lgp_numba.projector_law``, ``projector_law_gain``, ``adaptive_gain``) against the generic path:
``ProjectorPDController`` over the NumPy evaluator (``use_numba=False``: ``projector_terms`` + the
law's NumPy arithmetic) and ``VarianceAdaptiveGain.gain`` of its NumPy torque covariance. The same
numbers to round-off at random states, at ``e = 0`` / ``edot = 0`` and where ``x^T f = 0``
(``H(0) = 1/2``), and the non-finite-input policy unchanged."""

import numpy as np
import pytest

from drake_pigp.models import _lgp_numba
from drake_pigp.models.lgp_compiled import CompiledLagrangianGP
from drake_pigp.models.lgp_hyperparameters import (
    KineticEnergyKernel, LagrangianGPHyperparameters, PotentialEnergyKernel, ViscousDissipation,
)
from drake_pigp.models.lgp_posterior import LagrangianGPPosterior
from drake_pigp.models.two_link import TwoLinkModel
from drake_pigp.systems import ProjectorPDController
from drake_pigp.systems.projector import projected_compensation

pytestmark = pytest.mark.skipif(not _lgp_numba.available(), reason="numba is not importable")

RTOL = 1e-12  # relative to the largest entry: only the summation order differs
KP, KD = np.array([[10.0, 1.0], [0.5, 8.0]]), np.array([[9.0, -0.5], [0.0, 11.0]])


def _posterior(seed=0, n=12):
    """A random posterior (weights, anchor, Cholesky factor) with the study's structure: shared SE
    kinetic kernel, viscous dissipation, the two-link prior, an equilibrium anchor."""
    rng = np.random.default_rng(seed)
    N = 2
    hp = LagrangianGPHyperparameters(
        KineticEnergyKernel(np.tril(rng.uniform(0.2, 1.0, (N, N)))[np.tril_indices(N)], rng.uniform(0.5, 2.0, N)),
        PotentialEnergyKernel(1.5, rng.uniform(0.5, 2.0, N)), dissipation=ViscousDissipation(rng.uniform(0.1, 1.0, N)),
        noise_tau=0.1, noise_acc=0.01)
    q, v, a, tau, alpha = (rng.uniform(-1.5, 1.5, (n, N)) for _ in range(5))
    n_e = 1 + N
    L = np.tril(rng.uniform(-0.3, 0.3, (n * N + n_e,) * 2), -1) + np.diag(rng.uniform(4.0, 8.0, n * N + n_e))
    prior = TwoLinkModel(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5))
    return LagrangianGPPosterior(hyperparameters=hp, q=q, v=v, vdot=a, tau=tau, alpha=alpha,
                                 anchor=rng.uniform(-0.5, 0.5, N), alpha_anchor=rng.standard_normal(n_e),
                                 equilibrium=True, cholesky=L, prior=prior)


@pytest.fixture(scope="module")
def evaluators():
    post = _posterior()
    reference, fast = (CompiledLagrangianGP(post, use_numba=flag) for flag in (False, True))
    assert reference.fused_projector_law(KP, KD, 1e-3) is None  # NumPy: the generic path
    return reference, fast


def _close(got, want):
    np.testing.assert_allclose(got, want, rtol=0, atol=RTOL * max(np.abs(want).max(), 1.0))


def _generic_static_law(reference, x, x_d, a, use_dissipation=True):
    ctrl = ProjectorPDController(reference, KP, KD, use_dissipation=use_dissipation)
    assert ctrl._fused is None
    tau, err = ctrl._static_law(x, x_d, a)
    return np.r_[tau, err]


def _states(rng, count):
    for _ in range(count):
        yield rng.uniform(-1.5, 1.5, 4), rng.uniform(-1.5, 1.5, 4), rng.uniform(-2.0, 2.0, 2)


@pytest.mark.parametrize("use_dissipation", [True, False])
def test_fused_law_equals_the_generic_path(evaluators, use_dissipation):
    reference, fast = evaluators
    law = fast.fused_projector_law(KP, KD, 1e-3, use_dissipation)
    rng = np.random.default_rng(3)
    projected = 0
    for x, x_d, a in _states(rng, 40):
        want = _generic_static_law(reference, x, x_d, a, use_dissipation)
        _close(law(x, x_d, a), want)
        gain = rng.uniform(0.5, 3.0, 4)
        out = np.empty(2)
        assert law.with_gain(x, x_d, a, gain, out)
        _close(out, want[:2] - gain.reshape(2, 2) @ want[2:])
        e = x[:2] - x_d[:2]
        projected += float(e @ reference.gravity(x[:2]) > 0)
    assert 5 < projected < 35  # both branches of the projector taken


def test_fused_law_on_the_switching_surface(evaluators):
    reference, fast = evaluators
    law = fast.fused_projector_law(KP, KD, 1e-3)
    x = np.array([0.5, -0.25, 0.75, 1.5])
    for x_d in (np.r_[x[:2], 0.25, 0.5], np.r_[0.25, 0.5, x[2:]], x.copy()):  # e = 0, edot = 0, both
        _close(law(x, x_d, np.array([0.3, -0.6])), _generic_static_law(reference, x, x_d, np.array([0.3, -0.6])))
    # x^T f = 0 exactly (H(0) = 1/2: nothing projected), and both sides of it
    for xx, f in ((np.array([1.0, 1.0]), np.array([1.0, -1.0])), (np.array([0.5, 0.0]), np.array([0.0, 3.0])),
                  (np.array([0.5, 0.25]), np.array([2.0, -1.0])), (np.array([0.5, 0.25]), np.array([2.0, 1.0])),
                  (np.array([0.5, 0.25]), np.array([-2.0, 1.0]))):
        np.testing.assert_array_equal(_lgp_numba._projected(xx, f, 1e-3), projected_compensation(xx, f))


def test_fused_law_reports_non_finite_inputs(evaluators):
    _, fast = evaluators
    law = fast.fused_projector_law(KP, KD, 1e-3)
    good = np.array([0.3, -0.2, 0.5, 1.1]), np.array([0.1, 0.4, -0.3, 0.2]), np.array([0.7, -1.2])
    for k, bad_value in ((0, np.nan), (1, np.inf), (2, -np.inf)):
        args = [a.copy() for a in good]
        args[k][-1] = bad_value
        assert law(*args) is None
        assert not law.with_gain(*args, np.eye(2).reshape(-1), np.empty(2))
    big = [a.copy() for a in good]
    big[2][:] = 1e308  # finite inputs, an overflowing torque: reported as well
    assert law(*big) is None


def test_fused_adaptive_gain_equals_the_numpy_gain(evaluators):
    reference, fast = evaluators
    ctrl = ProjectorPDController(reference, KP, KD, adaptive_gain=True)
    assert ctrl._fused_gain is None
    gain_of = ctrl.adaptive_gain
    fused = fast.fused_adaptive_gain(gain_of.k1, gain_of.k2, gain_of.k3)
    rng = np.random.default_rng(4)
    out = np.empty(4)
    spread = []
    for x, x_d, a in _states(rng, 10):
        want = gain_of.gain(reference.torque_variance(x[:2], x[2:], a))
        assert fused(x, x_d, a, out)
        _close(out.reshape(2, 2), want)
        spread.append(want[0, 0])
    assert np.ptp(spread) > 1e-3  # the covariance moves the gain: a real comparison
    x[0] = np.nan
    assert not fused(x, x_d, a, out)


@pytest.mark.parametrize("period", [None, 0.01])
def test_controller_ports_and_policy_unchanged(evaluators, period):
    reference, fast = evaluators
    adaptive = True if period else None
    generic = ProjectorPDController(reference, KP, KD, adaptive_gain=adaptive, gain_update_period=period)
    fused = ProjectorPDController(fast, KP, KD, adaptive_gain=adaptive, gain_update_period=period)
    assert fused._direct is not None and generic._direct is None
    x, x_d, a = np.array([0.3, -0.2, 0.5, 1.1]), np.array([0.1, 0.4, -0.3, 0.2]), np.array([0.7, -1.2])
    contexts = []
    for ctrl in (generic, fused):
        ctx = ctrl.CreateDefaultContext()
        for port, value in (("state", x), ("desired_state", x_d), ("desired_acceleration", a)):
            ctrl.GetInputPort(port).FixValue(ctx, value)
        if period:  # a sampled gain other than K(0): the periodic update at these inputs
            state = ctrl.AllocateDiscreteVariables()
            state.SetFrom(ctx.get_discrete_state())
            ctrl._update_gain(ctx, state)
            ctx.SetDiscreteState(state)
        ctrl.ExecuteForcedEvents(ctx)  # latch the finite inputs
        contexts.append(ctx)
    taus = [ctrl.GetOutputPort("tau").Eval(ctx) for ctrl, ctx in zip((generic, fused), contexts)]
    _close(taus[1], taus[0])
    if period:
        _close(fused.GetOutputPort("gain").Eval(contexts[1]), generic.GetOutputPort("gain").Eval(contexts[0]))
        assert abs(fused.GetOutputPort("gain").Eval(contexts[1])[0] - 1.0) > 1e-3
    for ctrl, ctx, tau in zip((generic, fused), contexts, taus):
        good = tau.copy()
        ctrl.GetInputPort("state").FixValue(ctx, np.r_[np.nan, x[1:]])
        np.testing.assert_array_equal(ctrl.GetOutputPort("tau").Eval(ctx), good)  # held: the last finite output
        np.testing.assert_array_equal(ctrl.GetOutputPort("status").Eval(ctx), [1.0, 0.0])
        ctrl.ExecuteForcedEvents(ctx)
        assert ctrl.nonfinite_count(ctx) == 1


def test_two_link_model_alone_fuses_the_same_law():
    # the closed-form two-link on its own (no GP: the same kernel with no training points) against the
    # generic law over Drake's MultibodyPlant of the same arm
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    params = dict(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5))
    law = TwoLinkModel(**params).fused_projector_law(KP, KD, 1e-3)
    drake = ProjectorPDController(MultibodyModel(make_two_link_plant(**params)), KP, KD)
    assert drake._fused is None
    rng = np.random.default_rng(5)
    for x, x_d, a in _states(rng, 20):
        tau, err = drake._static_law(x, x_d, a)
        _close(law(x, x_d, a), np.r_[tau, err])
    fused = ProjectorPDController(TwoLinkModel(**params), KP, KD)
    assert fused._direct is not None
    _close(fused.control_law(x, x_d, a), drake.control_law(x, x_d, a))


def test_small_solve_equals_lapack():
    # the adaptive gain kernel's own elimination (partial pivoting) against LAPACK's gesv
    rng = np.random.default_rng(6)
    for N in (1, 2, 3, 5):
        A, B = rng.standard_normal((N, N)) + 0.1 * np.eye(N), rng.standard_normal((N, N))
        want = np.linalg.solve(A, B)
        np.testing.assert_allclose(_lgp_numba._solve_small(A, B), want, rtol=0,
                                   atol=1e-12 * np.abs(want).max() * np.linalg.cond(A))
    A = np.array([[0.0, 1.0], [1.0, 0.0]])  # needs the row swap
    np.testing.assert_array_equal(_lgp_numba._solve_small(A, np.eye(2)), A)
