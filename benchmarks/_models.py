"""The models the studies compare, in one registry: name → ``fit(q, v, vdot, tau, seed, **options)``.

Every entry is trained on exactly the samples it is given and returns a :class:`Predictor`:

* ``lgp``: :meth:`drake_pigp.models.LagrangianGP.fit` without a prior and without dissipation
  (the conservative L-GP), hyperparameters by the log marginal likelihood, conditioned on all
  samples. Mean torque by the compiled NumPy evaluator (``compile().torque_mean``), covariance
  ``Cov τ`` by ``inverse_dynamics``.
* ``gp``: the black-box GP ``(q, q̇, q̈) → τ_j``, one independent GP with a squared-exponential
  ARD kernel per joint, hyperparameters (lengthscales, variance, noise) by the log marginal
  likelihood. Its covariance is diagonal (independent outputs).
* ``delan``, ``ensemble``, ``mlp``: structured DeLaN, a 5-member DeLaN ensemble and a black-box
  MLP from ``drake_pigp.models.delan`` (protocol: ``Model(**options).fit(q, v, vdot, tau, seed=)``
  → ``trained.inverse_dynamics(q, v, vdot) → (τ (b, N), cov (b, N, N))``, cov zeros for DeLaN and
  the MLP). Imported when first used; :class:`ModelUnavailable` when that module is missing.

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
    import jax

    jax.config.update("jax_enable_x64", True)
    from drake_pigp.gp import GaussianProcess, SquaredExponential

    options = {**GP_OPTIONS, **options}
    X = np.hstack([q, v, vdot])
    posteriors = []
    for j in range(tau.shape[1]):
        y = tau[:, j]
        scale = float(np.std(y)) or 1.0
        prior = GaussianProcess(SquaredExponential(lengthscale=np.ones(X.shape[1]), variance=scale**2),
                                noise=1e-2 * scale)
        posteriors.append(prior.fit(X, y, seed=seed, **options).condition(X, y))

    def torque_and_var(q, v, vdot):
        Xs = np.hstack([q, v, vdot])
        parts = [post.predict(Xs) for post in posteriors]
        return np.stack([np.asarray(m) for m, _ in parts], axis=1), np.stack([np.asarray(s) for _, s in parts], axis=1)

    # one jitted call for every output, the posteriors baked in as constants; compiled once per batch shape
    mean_fn = jax.jit(lambda Xs: jax.numpy.stack([post.mean(Xs) for post in posteriors], axis=1))

    def torque(q, v, vdot):
        return np.asarray(mean_fn(np.hstack([q, v, vdot])))

    def torque_and_cov(q, v, vdot):
        mean, var = torque_and_var(q, v, vdot)
        return mean, var[:, :, None] * np.eye(var.shape[1])  # independent outputs: diagonal covariance

    return Predictor("gp", posteriors, q.shape[1], torque, torque_and_cov, has_covariance=True)


def _delan_class(name):
    try:
        import drake_pigp.models.delan as delan
    except ImportError as error:
        raise ModelUnavailable(f"{name}: drake_pigp.models.delan cannot be imported here ({error})") from None
    try:
        return getattr(delan, name)
    except AttributeError:
        raise ModelUnavailable(f"{name}: drake_pigp.models.delan has no {name}") from None


def _protocol_fit(registry_name, class_name, has_covariance):
    """An entry for a model of the ``Model(**options).fit(q, v, vdot, tau, seed=)`` protocol."""

    def fit(q, v, vdot, tau, seed, **options):
        trained = _delan_class(class_name)(**options).fit(q, v, vdot, tau, seed=seed)
        return Predictor(registry_name, trained, q.shape[1], lambda *x: trained.inverse_dynamics(*x)[0],
                         trained.inverse_dynamics, has_covariance=has_covariance)

    fit.__name__ = f"_fit_{registry_name}"
    return fit


#: name → fit function. The order is the order of tables and plot legends.
MODELS = {
    "lgp": _fit_lgp,
    "delan": _protocol_fit("delan", "DeLaN", has_covariance=False),
    "ensemble": _protocol_fit("ensemble", "DeLaNEnsemble", has_covariance=True),
    "mlp": _protocol_fit("mlp", "BlackBoxMLP", has_covariance=False),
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
        _delan_class({"delan": "DeLaN", "ensemble": "DeLaNEnsemble", "mlp": "BlackBoxMLP"}[name])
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
