"""The models the studies compare, in one registry: name → ``fit(q, v, vdot, tau, seed, **options)``.

Every entry is trained on exactly the samples it is given and returns a :class:`Predictor`:

* ``lgp``: :meth:`drake_pigp.models.LagrangianGP.fit` without a prior and without dissipation
  (the conservative L-GP), hyperparameters by the log marginal likelihood, conditioned on all
  samples. Mean torque of batches by :class:`BatchedLagrangianGPMean` (the posterior means in
  closed form, jit-compiled over whole batches of states; the same figures as the compiled NumPy
  evaluator's per-state ``torque_mean``, tested), of fewer than ``LGP_BATCHED_FROM`` states (a
  controller's query) by that compiled evaluator; covariance ``Cov τ`` by the JAX model's batched
  ``torque_variance``.
* ``gp``: :class:`drake_pigp.models.BlackBoxGP`, the black-box GP ``(q, v, vdot) → τ_j``, one
  independent squared-exponential ARD GP per joint, hyperparameters (lengthscales, variance,
  noise) by the log marginal likelihood. Its covariance is diagonal (independent outputs). Mean
  torque of fewer than ``LGP_BATCHED_FROM`` states (a controller's query) by its mean-only NumPy
  evaluator (:meth:`~drake_pigp.models.BlackBoxGP.compile`, like the L-GP's), of larger batches
  by the JAX posterior means.
* ``delan``, ``ensemble``, ``mlp``: :class:`drake_pigp.models.DeepLagrangianNetwork` (structured
  DeLaN), :class:`~drake_pigp.models.DelanEnsemble` (5 members) and
  :class:`~drake_pigp.models.MLPInverseDynamics` (protocol: ``Model.fit(q, v, vdot, tau, seed=,
  **options)`` → ``trained.inverse_dynamics(q, v, vdot) → (τ (b, N), cov (b, N, N))``, cov zeros
  for DeLaN and the MLP). Imported when first used; :class:`ModelUnavailable` when equinox or
  optax is missing.
* ``sparse`` (in :data:`SCALE_MODELS`, not in :data:`MODELS`: only the efficiency study runs it):
  :class:`drake_pigp.models.SparseLagrangianGP` with the ``lgp`` entry's structure (no prior, no
  dissipation) and :data:`SPARSE_OPTIONS` (``benchmarks.lgp_scale``'s ``M = 256`` inducing states,
  at most ``n``), the same mean and covariance paths as ``lgp`` (it is a ``LagrangianGP`` whose
  posterior lives on the inducing states).

No setting here is tuned on a test grid: the GP hyperparameters come from the training data's
marginal likelihood, the optimiser budgets below are fixed for every data set.

    from benchmarks._models import fit_model
    predictor = fit_model("lgp", q, v, vdot, tau, seed=0)
    tau_hat = predictor.torque(q_test, v_test, vdot_test)
"""

from __future__ import annotations

import numpy as np

__all__ = ["BatchedLagrangianGPMean", "MODELS", "ModelUnavailable", "Predictor", "SCALE_MODELS", "available",
           "fit_model"]

#: Fixed optimiser budgets (the same for every data set and data size). The L-GP's likelihood is
#: multimodal on the seed's q̇ = q̈ = 1 data; on the tuning data set (seed 100, never reported),
#: 8 restarts reached a better optimum than 2 or 4 at D = 200 (judged by the likelihood only).
LGP_OPTIONS = {"restarts": 8, "maxiter": 500, "max_fit_samples": 300}
GP_OPTIONS = {"restarts": 4, "maxiter": 500}
#: ``benchmarks.lgp_scale.SPARSE_OPTIONS`` without its friction (``num_inducing`` is capped at ``n``).
SPARSE_OPTIONS = {"restarts": 1, "num_inducing": 256, "equilibrium": True}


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


class BatchedLagrangianGPMean:
    """The posterior-mean torque of a prior-free, shared-kernel L-GP at many states at once (JAX).

    The study scores 10⁶-point grids; the compiled NumPy evaluator runs one state at a time and the
    JAX model vmaps per-state matrix products, both far slower there. This writes the same means
    as matrix products over a whole batch ``b`` of states. With ``d_bi = q_b − q_i``,
    ``u_bi = W_T d_bi``, ``k_bi = exp(−½ d_biᵀ u_bi)``, ``s_bi = q̇_i·u_bi``, ``t_bi = α_i·u_bi``
    (module docstring of :mod:`drake_pigp.models.lgp`; seed 001, "Lagrangian GP"):

    * ``M̂(q_b) = m0 I + Σ ∘ Σ_i k_bi [sym(α_i q̈_iᵀ) + s_bi sym(α_i q̇_iᵀ) − ½ t_bi q̇_i q̇_iᵀ]``: three
      ``(b, n) @ (n, N²)`` products;
    * ``Ĉ q̇ = Ṁ q̇ − ½ ∇_q (q̇ᵀ M̂ q̇)`` (the Christoffel form), ``Ṁ`` by one ``jax.jvp`` along
      ``q̇_b`` and the gradient by ``jax.grad`` of the batch sum (each state's terms depend on its
      own ``q_b`` only);
    * ``ĝ = ∇V̂``, ``V̂(q_b) = σ_G² [Σ_i k^G_bi (u^G_bi·α_i) + k^G_b,e (α_e,0 + u^G_b,e·α_e,1:)]`` (the
      anchor's virtual observations; the gradient term only with ``equilibrium``), by ``jax.grad``;
    * ``τ̂ = M̂ q̈ + Ĉ q̇ + ĝ`` (+ ``σ_v² q̇ ∘ Σ_i q̇_i ∘ α_i`` for viscous dissipation).

    Args:
      model: a :class:`drake_pigp.models.LagrangianGP` without a prior, with the shared kernel
        form, no elastic energy and no or viscous dissipation (what ``lgp`` fits); others are
        refused with a ``ValueError`` naming what is unsupported.
      chunk: states per jit-compiled call; a short last chunk is padded, so each model compiles
        once. Default: about ``PAIRS_PER_CALL`` state–sample pairs (``(chunk, n, N)`` arrays that stay
        in cache: on this project's machine smaller chunks ran faster for larger ``n``).
    """

    PAIRS_PER_CALL = 50_000

    def __init__(self, model, chunk=None):
        import jax
        import jax.numpy as jnp

        hp = model.hyperparameters
        unsupported = [name for name, bad in (("a prior", model.prior is not None),
                                              ("per-entry kernels", hp.kinetic.per_entry),
                                              ("an elastic energy", hp.elastic is not None),
                                              (f"dissipation {model.dissipation_kind!r}",
                                               model.dissipation_kind not in (None, "viscous")))
                       if bad]
        if unsupported:
            raise ValueError(f"model: expected a prior-free shared-kernel L-GP, found one with {', '.join(unsupported)}")
        post = model.posterior
        if chunk is None:
            chunk = min(max(self.PAIRS_PER_CALL // post.num_samples, 128), 2_000)
        if int(chunk) < 1:
            raise ValueError(f"chunk: expected a positive number of states, found {chunk}")
        self.model, self.chunk = model, int(chunk)
        self.num_dof = N = model.num_dof
        Q, V, A, Al = (jnp.asarray(x) for x in (post.q, post.v, post.vdot, post.alpha))
        outer = lambda x, y: (x[:, :, None] * y[:, None, :]).reshape(-1, N * N)  # noqa: E731
        sym = lambda x, y: 0.5 * (outer(x, y) + outer(y, x))  # noqa: E731
        Af, Bf, Gf = sym(Al, A), sym(Al, V), outer(V, V)
        Sigma, wT = jnp.asarray(hp.kinetic.sigma), jnp.asarray(hp.kinetic.weights)
        varG, wG = jnp.asarray(hp.potential.variance), jnp.asarray(hp.potential.weights)
        anchor, ae = jnp.asarray(post.anchor), jnp.asarray(post.alpha_anchor)
        m0 = 0.0 if hp.m0 is None else float(hp.m0)
        viscous = (jnp.asarray(hp.dissipation.variance) * jnp.sum(V * Al, axis=0)
                   if model.dissipation_kind == "viscous" else jnp.zeros(N))
        with_gradient = bool(model.equilibrium)

        def mass_gp(q):  # (b, N, N)
            d = q[:, None, :] - Q[None]
            u = d * wT
            k = jnp.exp(-0.5 * jnp.sum(d * u, axis=-1))
            s, t = jnp.einsum("bik,ik->bi", u, V), jnp.einsum("bik,ik->bi", u, Al)
            return Sigma * (k @ Af + (k * s) @ Bf - 0.5 * (k * t) @ Gf).reshape(-1, N, N)

        def potential_gp(q):  # (b,)
            d = q[:, None, :] - Q[None]
            u = d * wG
            k = jnp.exp(-0.5 * jnp.sum(d * u, axis=-1))
            value = jnp.sum(k * jnp.einsum("bik,ik->bi", u, Al), axis=1)
            de = q - anchor
            ue = de * wG
            ke = jnp.exp(-0.5 * jnp.sum(de * ue, axis=-1))
            value = value + ke * ae[0]
            if with_gradient:
                value = value + ke * (ue @ ae[1:])
            return varG * value

        def torque(q, v, a):
            M, Mdot = jax.jvp(mass_gp, (q,), (v,))
            grad_e = jax.grad(lambda x: jnp.einsum("bi,bij,bj->", v, mass_gp(x), v))(q)
            g = jax.grad(lambda x: jnp.sum(potential_gp(x)))(q)
            return (jnp.einsum("bij,bj->bi", M, a) + m0 * a + jnp.einsum("bij,bj->bi", Mdot, v) - 0.5 * grad_e
                    + g + viscous * v)

        self._torque = jax.jit(torque)

    def torque(self, q, v, vdot):
        """``τ̂`` (b, N) at the states ``(q, q̇, q̈)`` (b, N) each, ``chunk`` states per call."""
        import jax.numpy as jnp

        arrays = [np.asarray(x, dtype=float) for x in (q, v, vdot)]
        for label, x in zip(("q", "v", "vdot"), arrays):
            if x.ndim != 2 or x.shape != arrays[0].shape or x.shape[1] != self.num_dof:
                raise ValueError(f"{label}: expected a (b, {self.num_dof}) array of the shape of q, found {x.shape}")
        b = arrays[0].shape[0]
        out = np.empty((b, self.num_dof))
        for start in range(0, b, self.chunk):
            rows = [x[start:start + self.chunk] for x in arrays]
            m = rows[0].shape[0]
            if m < self.chunk:  # pad a short last chunk with zeros: one compiled shape per model
                rows = [np.concatenate([x, np.zeros((self.chunk - m, self.num_dof))]) for x in rows]
            out[start:start + m] = np.asarray(self._torque(*(jnp.asarray(x) for x in rows)))[:m]
        return out

    def torque_and_cov(self, q, v, vdot):
        """``(τ̂, Cov τ)``: the batched mean and the JAX model's ``torque_variance`` (b, N, N)."""
        return self.torque(q, v, vdot), np.asarray(self.model.torque_variance(q, v, vdot))


#: below this many states the L-GP's mean goes through the compiled NumPy evaluator (its deploy
#: path: no padded chunk), from this many on through :class:`BatchedLagrangianGPMean`.
LGP_BATCHED_FROM = 32


def _is_small(q):
    """A controller's query: one state or fewer than ``LGP_BATCHED_FROM``."""
    return np.ndim(q) == 1 or np.shape(q)[0] < LGP_BATCHED_FROM


def _lgp_predictor(name, model):
    """A trained (exact or sparse) L-GP: its compiled evaluator for small queries, batched means otherwise."""
    compiled, batched = model.compile(), BatchedLagrangianGPMean(model)

    def torque(q, v, vdot):
        return compiled.torque_mean(q, v, vdot) if _is_small(q) else batched.torque(q, v, vdot)

    return Predictor(name, model, model.num_dof, torque, batched.torque_and_cov, has_covariance=True)


def _fit_lgp(q, v, vdot, tau, seed, **options):
    from drake_pigp.models import LagrangianGP

    model = LagrangianGP.fit(q, v, vdot, tau, prior=None, dissipation=None, seed=seed, **{**LGP_OPTIONS, **options})
    return _lgp_predictor("lgp", model)


def _fit_sparse(q, v, vdot, tau, seed, **options):
    from drake_pigp.models import SparseLagrangianGP

    options = {**SPARSE_OPTIONS, **options}
    options["num_inducing"] = min(int(options["num_inducing"]), q.shape[0])
    model = SparseLagrangianGP.fit(q, v, vdot, tau, prior=None, dissipation=None, seed=seed, **options)
    return _lgp_predictor("sparse", model)


def _fit_gp(q, v, vdot, tau, seed, **options):
    from drake_pigp.models import BlackBoxGP

    model = BlackBoxGP.fit(q, v, vdot, tau, seed=seed, **{**GP_OPTIONS, **options})
    compiled = model.compile()

    def torque(q, v, vdot):
        return compiled.torque_mean(q, v, vdot) if _is_small(q) else model.inverse_dynamics(q, v, vdot)[0]

    return Predictor("gp", model, q.shape[1], torque, model.inverse_dynamics, has_covariance=True)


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
#: name → fit function of the models that scale to large ``n``, run by the efficiency study only
#: (kept out of :data:`MODELS`, the generalisation study's default list).
SCALE_MODELS = {"sparse": _fit_sparse}
_REGISTRY = {**MODELS, **SCALE_MODELS}
#: display names for tables and plots.
LABELS = {"lgp": "L-GP", "sparse": "sparse L-GP", "delan": "DeLaN", "ensemble": "DeLaN ensemble", "mlp": "MLP",
          "gp": "black-box GP"}
_CLASSES = {"delan": "DeepLagrangianNetwork", "ensemble": "DelanEnsemble", "mlp": "MLPInverseDynamics",
            "sparse": "SparseLagrangianGP"}


def available(name) -> bool:
    """Whether ``name``'s implementation imports here (``lgp`` and ``gp`` always do)."""
    if name not in _REGISTRY:
        raise ValueError(f"name: expected one of {list(_REGISTRY)}, found {name!r}")
    if name in ("lgp", "gp"):
        return True
    try:
        _model_class(_CLASSES[name])
    except (ModelUnavailable, AttributeError):
        return False
    return True


def fit_model(name, q, v, vdot, tau, seed, **options) -> Predictor:
    """Train registry model ``name`` (of :data:`MODELS` or :data:`SCALE_MODELS`) on ``(q, v, vdot, tau)``
    (n, N) each; ``ModelUnavailable`` if absent."""
    if name not in _REGISTRY:
        raise ValueError(f"name: expected one of {list(_REGISTRY)}, found {name!r}")
    arrays = [np.asarray(x, dtype=float) for x in (q, v, vdot, tau)]
    shape = arrays[0].shape
    for label, x in zip(("q", "v", "vdot", "tau"), arrays):
        if x.ndim != 2 or x.shape != shape:
            raise ValueError(f"{label}: expected an (n, N) array of the shape of q {shape}, found {x.shape}")
    return _REGISTRY[name](*arrays, seed=seed, **options)
