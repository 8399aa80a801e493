"""``LagrangianGP.fit(bounds=...)``: box bounds on constrained hyperparameters (helper H).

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

    q, v, a, tau = _pendulum()
    hi_T, len_lo = 0.04, 1.0
    model = LagrangianGP.fit(q, v, a, tau, dissipation="viscous", torque_noise=0.01, restarts=1, maxiter=30,
                             bounds={"Sigma_T": (None, hi_T), "len_G": (len_lo, 5.0)})
    p = model.hyperparameters
    # diag Σ_T ≤ hi by construction of the box on L (|L| ≤ (hi/1)^(1/4) for N = 1); 1e-12 is round-off
    assert float(np.asarray(p["Sigma_T"])[0, 0]) <= hi_T * (1 + 1e-12)
    len_G = 1.0 / np.sqrt(np.asarray(p["w_G"]))
    assert np.all(len_G >= len_lo * (1 - 1e-9)) and np.all(len_G <= 5.0 * (1 + 1e-9))
    # still a working model: the bounded fit explains the training torques to well under their spread
    rms = np.sqrt(np.mean((model.inverse_dynamics(q, v, a)[0] - tau) ** 2))
    assert rms < 0.1 * np.std(tau)


def test_bounds_reject_bad_input_naming_the_key():
    from drake_pigp.models import LagrangianGP

    q, v, a, tau = _pendulum(4)
    with pytest.raises(ValueError, match="unknown key 'len_X'"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"len_X": (1.0, 2.0)})
    with pytest.raises(ValueError, match="len_T"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"len_T": (2.0, 1.0)})
    with pytest.raises(ValueError, match="Sigma_T"):
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"Sigma_T": (0.1, 1.0)})
    with pytest.raises(ValueError, match="var_viscous"):  # not learned without viscous dissipation
        LagrangianGP.fit(q, v, a, tau, restarts=1, maxiter=1, bounds={"var_viscous": (None, 1.0)})
