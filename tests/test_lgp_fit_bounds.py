"""``LagrangianGP.fit(bounds=...)``: box bounds on hyperparameters, by globs over ``vector_names()``.

Kept apart from tests/test_lgp.py (another helper's file) so the two can be edited concurrently.
"""

import numpy as np
import pytest


def _pendulum(n=12, seed=0):
    """1-DoF pendulum, closed form: ``τ = m l² q̈ + m g l sin q + d q̇`` (m = 1, l = 1, g = 9.81, d = 0.5)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.5, 1.5, (n, 1))
    v = rng.uniform(-2.0, 2.0, (n, 1))
    a = rng.uniform(-3.0, 3.0, (n, 1))
    tau = a + 9.81 * np.sin(q) + 0.5 * v
    return q, v, a, tau


def test_bounds_hold_at_the_fitted_hyperparameters():
    from drake_pigp.models import LagrangianGP

    from drake_pigp.models.lgp_hyperparameters import factor_bounds

    q, v, a, tau = _pendulum()
    hi_T, len_lo = 0.04, 1.0
    kw = dict(dissipation="viscous", torque_noise=0.01, restarts=1, maxiter=30)
    model = LagrangianGP.fit(q, v, a, tau, **kw, bounds={"kinetic.factor": factor_bounds(hi_T, 1),
                                                         "potential.lengthscale": (len_lo, 5.0)})
    p = model.hyperparameters
    # diag Σ_T ≤ hi by construction of the box on L (|L| ≤ (hi/1)^(1/4) for N = 1); 1e-12 is round-off
    assert float(np.asarray(p.kinetic.sigma)[0, 0]) <= hi_T * (1 + 1e-12)
    len_G = np.asarray(p.potential.lengthscale)
    assert np.all(len_G >= len_lo * (1 - 1e-9)) and np.all(len_G <= 5.0 * (1 + 1e-9))
    # still a working model: the bounded fit explains the training torques to well under their spread
    rms = np.sqrt(np.mean((model.inverse_dynamics(q, v, a)[0] - tau) ** 2))
    assert rms < 0.1 * np.std(tau)
    # the format-1 names (still used by diagrams) are translated to the same box: the same model
    legacy = LagrangianGP.fit(q, v, a, tau, **kw, bounds={"Sigma_T": (None, hi_T), "len_G": (len_lo, 5.0)})
    assert np.array_equal(legacy.hyperparameters.to_vector(), p.to_vector())


def test_bounds_reject_bad_input_naming_the_key():
    from drake_pigp.models import LagrangianGP

    from drake_pigp.models.lgp_hyperparameters import factor_bounds

    q, v, a, tau = _pendulum(4)
    with pytest.raises(ValueError, match="'kinetic.len' matches no free hyperparameter"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"kinetic.len": (1.0, 2.0)})
    with pytest.raises(ValueError, match="kinetic.lengthscale"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"kinetic.lengthscale": (2.0, 1.0)})
    with pytest.raises(ValueError, match="potential.variance is positive"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"potential.variance": (0.0, 1.0)})
    with pytest.raises(ValueError, match="sigma_diagonal_max"):
        factor_bounds(-1.0, 1)
    with pytest.raises(ValueError, match="dissipation.variance"):  # not learned without viscous dissipation
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"dissipation.variance": (None, 1.0)})
    with pytest.raises(ValueError, match="noise_tau"):  # a fixed parameter cannot be bounded
        LagrangianGP.fit(q, v, a, tau, torque_noise=0.1, restarts=1, maxiter=1, bounds={"noise_tau": (None, 1.0)})
    # the format-1 names: an unknown one is an unknown glob, a Σ bound takes only an upper side
    with pytest.raises(ValueError, match="len_X"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"len_X": (1.0, 2.0)})
    with pytest.raises(ValueError, match="Sigma_T"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"Sigma_T": (0.1, 1.0)})


class _ConstantInertiaPrior:
    """Prior ``M0 = diag(1, 0.5)``, no gravity: the truth below has a coupled constant ``M`` (so ``C = 0``)."""

    num_dof = 2

    def mass_matrix(self, q):
        return np.diag([1.0, 0.5])

    def bias_term(self, q, v):
        return np.zeros(2)

    def gravity(self, q):
        return np.zeros(2)

    def coriolis_matrix(self, q, v):
        return np.zeros((2, 2))


def _two_dof(n=15, seed=0):
    """``τ = M q̈ + g(q)``, ``M = [[1.3, 0.1], [0.1, 0.6]]`` constant, ``g = (3 sin q1, sin q2)``."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.0, 1.0, (n, 2))
    v = rng.uniform(-1.5, 1.5, (n, 2))
    a = rng.uniform(-3.0, 3.0, (n, 2))
    M = np.array([[1.3, 0.1], [0.1, 0.6]])
    tau = a @ M.T + np.c_[3.0 * np.sin(q[:, 0]), np.sin(q[:, 1])]
    return q, v, a, tau


@pytest.mark.parametrize("restarts", [1, 3])
def test_a_diagonal_initial_sigma_T_stays_diagonal_through_restarts(restarts):
    """A zero of the squared-entry factor of Σ_T is structural: the fit, restarts included, keeps it.

    Before restarts respected it, restarts 2.. were perturbed off the diagonal and searched a coupled
    kinetic GP, so ``restarts > 1`` silently changed the model class of a diagonal ``initial``.
    """
    from drake_pigp.models import LagrangianGP

    from drake_pigp.models.lgp_hyperparameters import KineticEnergyKernel

    q, v, a, tau = _two_dof()
    prior = _ConstantInertiaPrior()
    hp0 = LagrangianGP.initial_hyperparameters(q, v, a, tau, prior, torque_noise=0.01, accel_noise=0.0)
    hp0 = hp0.replace(kinetic=KineticEnergyKernel.from_sigma(np.diag([0.1, 0.05]), hp0.kinetic.lengthscale))
    model = LagrangianGP.fit(q, v, a, tau, prior=prior, restarts=restarts, maxiter=25, seed=1, initial=hp0,
                             fixed=("noise_tau",))
    # the same fit through fit's format-1 dict (diagrams still pass one)
    legacy = LagrangianGP.fit(q, v, a, tau, prior=prior, torque_noise=0.01, accel_noise=0.0, restarts=restarts,
                              maxiter=25, seed=1, initial={"Sigma_T": np.diag([0.1, 0.05])})
    assert np.array_equal(legacy.hyperparameters.to_vector(), model.hyperparameters.to_vector())
    S = np.asarray(model.hyperparameters.kinetic.sigma)
    assert S[0, 1] == 0.0 and S[1, 0] == 0.0  # exactly: a zero entry has an identically zero gradient
    assert np.all(np.diag(S) > 0.0)
    assert len(model.info["restart_nlml"]) == restarts
    if restarts > 1:  # the restarts were really perturbed (they end at different likelihoods)
        assert len(set(np.round(model.info["restart_nlml"], 6))) > 1
    # the GP's correction of the inertia is diagonal at any configuration, on and off the data
    for x in (q[0], np.array([0.7, -0.4]), np.array([2.0, 2.0])):
        assert model.mass_matrix(x)[0, 1] - prior.mass_matrix(x)[0, 1] == 0.0
    # still a working model: the training torques are explained to well under their spread
    rms = np.sqrt(np.mean((model.inverse_dynamics(q, v, a)[0] - tau) ** 2))
    assert rms < 0.1 * np.std(tau)


def test_restarts_still_perturb_a_full_initial_sigma_T():
    """The default (full) Σ_T keeps its coupled entries free: the best restart has ``Σ_12 ≠ 0``."""
    from drake_pigp.models import LagrangianGP

    q, v, a, tau = _two_dof()
    model = LagrangianGP.fit(q, v, a, tau, prior=_ConstantInertiaPrior(), torque_noise=0.01, accel_noise=0.0,
                             restarts=2, maxiter=25, seed=1)
    assert np.asarray(model.hyperparameters.kinetic.sigma)[0, 1] != 0.0
