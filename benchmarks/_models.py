"""The models the studies compare, in one registry: name → ``fit(q, v, vdot, tau, seed, **options)``.

Every entry is trained on exactly the samples it is given and returns a :class:`Predictor`:

* ``lgp``: :meth:`drake_pigp.models.LagrangianGP.fit` without a prior and without dissipation
  (the conservative L-GP), hyperparameters by the log marginal likelihood, conditioned on all
  samples. Mean torque by the compiled NumPy evaluator (``compile().torque_mean``), covariance
  ``Cov τ`` by ``inverse_dynamics``.
* ``gp``: :class:`drake_pigp.models.BlackBoxGP`, the black-box GP ``(q, v, vdot) → τ_j``, one
  independent squared-exponential ARD GP per joint, hyperparameters (lengthscales, variance,
  noise) by the log marginal likelihood. Its covariance is diagonal (independent outputs).
* ``delan``, ``ensemble``, ``mlp``: :class:`drake_pigp.models.DeepLagrangianNetwork` (structured
  DeLaN), :class:`~drake_pigp.models.DelanEnsemble` (5 members) and
  :class:`~drake_pigp.models.MLPInverseDynamics` (protocol: ``Model.fit(q, v, vdot, tau, seed=,
  **options)`` → ``trained.inverse_dynamics(q, v, vdot) → (τ (b, N), cov (b, N, N))``, cov zeros
  for DeLaN and the MLP). Imported when first used; :class:`ModelUnavailable` when equinox or
  optax is missing.

No setting here is tuned on a test grid: the GP hyperparameters come from the training data's
marginal likelihood, the optimiser budgets below are fixed for every data set.

    from benchmarks._models import fit_model
    predictor = fit_model("lgp", q, v, vdot, tau, seed=0)
    tau_hat = predictor.torque(q_test, v_test, vdot_test)
"""

from __future__ import annotations

import numpy as np

__all__ = ["MODELS", "ModelUnavailable", "Predictor", "available", "fit_model"]

#: Fixed optimiser budgets (the same for every data set and data size). The L-GP's likelihood is
#: multimodal on the seed's q̇ = q̈ = 1 data; on the tuning data set (seed 100, never reported),
#: 8 restarts reached a better optimum than 2 or 4 at D = 200 (judged by the likelihood only).
LGP_OPTIONS = {"restarts": 8, "maxiter": 500, "max_fit_samples": 300}
GP_OPTIONS = {"restarts": 4, "maxiter": 500}


class ModelUnavailable(RuntimeError):
    """A registered model whose implementation cannot be imported here (message says which)."""


class Predictor:
    """A trained model as the studies use it.

    Attributes:
        name: the registry name.
        model: the trained object itself (an ``LagrangianGP``, a list of GP posteriors, ...).
        has_covariance: whether :meth:`torque_and_cov` returns a real covariance.
        num_dof: ``N``.
    """

    def __init__(self, name, model, num_dof, torque, torque_and_cov, has_covariance):
        self.name = name
        self.model = model
        self.num_dof = int(num_dof)
        self._torque = torque
        self._torque_and_cov = torque_and_cov
        self.has_covariance = bool(has_covariance)

    def torque(self, q, v, vdot):
        """Mean torque ``τ̂`` (b, N) at a batch of states."""
        return np.asarray(self._torque(q, v, vdot), dtype=float)

    def torque_and_cov(self, q, v, vdot):
        """``(τ̂ (b, N), Cov τ (b, N, N))``: zeros for a model without uncertainty."""
        tau, cov = self._torque_and_cov(q, v, vdot)
        return np.asarray(tau, dtype=float), np.asarray(cov, dtype=float)


def _fit_lgp(q, v, vdot, tau, seed, **options):
    from drake_pigp.models import LagrangianGP

    model = LagrangianGP.fit(q, v, vdot, tau, prior=None, dissipation=None, seed=seed, **{**LGP_OPTIONS, **options})
    compiled = model.compile()
    return Predictor("lgp", model, q.shape[1], compiled.torque_mean, model.inverse_dynamics, has_covariance=True)


def _fit_gp(q, v, vdot, tau, seed, **options):
    from drake_pigp.models import BlackBoxGP

    model = BlackBoxGP.fit(q, v, vdot, tau, seed=seed, **{**GP_OPTIONS, **options})
    return Predictor("gp", model, q.shape[1], lambda *x: model.inverse_dynamics(*x)[0], model.inverse_dynamics,
                     has_covariance=True)


def _model_class(name):
    import drake_pigp.models as models

    try:
        return getattr(models, name)
    except ImportError as error:  # equinox or optax missing
        raise ModelUnavailable(f"{name}: cannot be imported here ({error})") from None


def _protocol_fit(registry_name, class_name, has_covariance):
    """An entry for a model of the ``Model.fit(q, v, vdot, tau, seed=, **options)`` protocol."""

    def fit(q, v, vdot, tau, seed, **options):
        trained = _model_class(class_name).fit(q, v, vdot, tau, seed=seed, **{"progress": False, **options})
        return Predictor(registry_name, trained, q.shape[1], lambda *x: trained.inverse_dynamics(*x)[0],
                         trained.inverse_dynamics, has_covariance=has_covariance)

    fit.__name__ = f"_fit_{registry_name}"
    return fit


#: name → fit function. The order is the order of tables and plot legends.
MODELS = {
    "lgp": _fit_lgp,
    "delan": _protocol_fit("delan", "DeepLagrangianNetwork", has_covariance=False),
    "ensemble": _protocol_fit("ensemble", "DelanEnsemble", has_covariance=True),
    "mlp": _protocol_fit("mlp", "MLPInverseDynamics", has_covariance=False),
    "gp": _fit_gp,
}
#: display names for tables and plots.
LABELS = {"lgp": "L-GP", "delan": "DeLaN", "ensemble": "DeLaN ensemble", "mlp": "MLP", "gp": "black-box GP"}


def available(name) -> bool:
    """Whether ``name``'s implementation imports here (``lgp`` and ``gp`` always do)."""
    if name not in MODELS:
        raise ValueError(f"name: expected one of {list(MODELS)}, found {name!r}")
    if name in ("lgp", "gp"):
        return True
    try:
        _model_class({"delan": "DeepLagrangianNetwork", "ensemble": "DelanEnsemble",
                      "mlp": "MLPInverseDynamics"}[name])
    except ModelUnavailable:
        return False
    return True


def fit_model(name, q, v, vdot, tau, seed, **options) -> Predictor:
    """Train registry model ``name`` on ``(q, v, vdot, tau)`` (n, N) each; ``ModelUnavailable`` if absent."""
    if name not in MODELS:
        raise ValueError(f"name: expected one of {list(MODELS)}, found {name!r}")
    arrays = [np.asarray(x, dtype=float) for x in (q, v, vdot, tau)]
    shape = arrays[0].shape
    for label, x in zip(("q", "v", "vdot", "tau"), arrays):
        if x.ndim != 2 or x.shape != shape:
            raise ValueError(f"{label}: expected an (n, N) array of the shape of q {shape}, found {x.shape}")
    return MODELS[name](*arrays, seed=seed, **options)
