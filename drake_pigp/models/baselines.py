"""Black-box inverse-dynamics baselines with the models' protocol: ``fit(q, v, vdot, tau, seed=...)`` and
``inverse_dynamics(q, v, vdot) -> (tau, cov)``.

* :class:`MLPInverseDynamics` — an MLP ``(q, q̇, q̈) → τ`` (equinox, trained by AdamW like DeLaN);
  the inputs are standardised with the training mean and std, the loss is DeLaN's
  ``mean_b Σ_j (τ_j − τ̂_j)² / var(τ_j)``. ``cov`` is zeros.
* :class:`BlackBoxGP` — one GP per joint with a squared-exponential ARD kernel on
  ``x = [q, q̇, q̈] ∈ R^{3N}`` (the project's :class:`~drake_pigp.gp.GaussianProcess`), hyperparameters
  by the log marginal likelihood on a seeded subsample, conditioned on all samples; ``cov`` is the
  diagonal of the independent outputs' latent posterior variances (no observation noise, like
  :meth:`~drake_pigp.models.LagrangianGP.torque_variance`). :meth:`BlackBoxGP.compile` gives its
  mean-only deploy path, :class:`CompiledBlackBoxGP` (NumPy, ``alpha = K⁻¹ y`` precomputed, one
  kernel row per joint and query): what :class:`~drake_pigp.models.lgp_compiled.CompiledLagrangianGP`
  is for the L-GP.

Never imports pydrake.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from drake_pigp.models.delan import ACTIVATIONS, check_states, check_training_data, make_mlp, _unbatch
from drake_pigp.models.nn_training import train_adam

jax.config.update("jax_enable_x64", True)

__all__ = ["MLPInverseDynamics", "BlackBoxGP", "CompiledBlackBoxGP"]


class MLPInverseDynamics:
    """A black-box MLP ``τ̂ = σ_τ ∘ f_θ((x − μ_x) / σ_x)``, ``x = [q, q̇, q̈]`` (immutable; build with :meth:`fit`)."""

    __slots__ = ("_net", "_x_mean", "_x_std", "_tau_mean", "_tau_std", "_info", "_num_dof")

    def __init__(self, net, x_mean, x_std, tau_mean, tau_std, info=None):
        object.__setattr__(self, "_net", net)
        object.__setattr__(self, "_x_mean", jnp.asarray(x_mean))
        object.__setattr__(self, "_x_std", jnp.asarray(x_std))
        object.__setattr__(self, "_tau_mean", jnp.asarray(tau_mean))
        object.__setattr__(self, "_tau_std", jnp.asarray(tau_std))
        object.__setattr__(self, "_info", dict(info or {}))
        object.__setattr__(self, "_num_dof", int(np.shape(tau_mean)[0]))

    def __setattr__(self, name, value):
        raise AttributeError(f"MLPInverseDynamics is immutable (tried to set {name!r})")

    @classmethod
    def fit(cls, q, v=None, vdot=None, tau=None, seed=0, *, width=64, depth=2, activation="tanh",
            learning_rate=1e-3, weight_decay=1e-5, minibatch=512, epochs=5000, validation=None, patience=None,
            chunk=25, progress=True):
        """Train the MLP (same architecture and trainer as DeLaN's networks; ``seed`` seeds weights and batches)."""
        q, v, vdot, tau = check_training_data(q, v, vdot, tau)
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation: expected one of {sorted(ACTIVATIONS)}, found {activation!r}")
        N = q.shape[1]
        X = np.hstack([q, v, vdot])
        x_mean, x_std = X.mean(0), np.where(X.std(0) > 0, X.std(0), 1.0)
        t_mean, t_std = tau.mean(0), np.where(tau.std(0) > 0, tau.std(0), 1.0)
        net = make_mlp(3 * N, N, int(width), int(depth), activation, jax.random.PRNGKey(int(seed)))
        Xn, Tn = (X - x_mean) / x_std, (tau - t_mean) / t_std

        val = None
        if validation is not None:
            vq, vv, va, vt = check_training_data(*validation)
            val = ((np.hstack([vq, vv, va]) - x_mean) / x_std, (vt - t_mean) / t_std)
        t0 = time.perf_counter()
        net, info = train_adam(net, _standardised_loss, (Xn, Tn), seed=int(seed), learning_rate=learning_rate,
                               weight_decay=weight_decay, minibatch=minibatch, epochs=epochs, validation=val,
                               patience=patience, chunk=chunk, progress=progress, desc=f"MLP seed {seed}")
        info.update(fit_s=time.perf_counter() - t0, seed=int(seed), num_samples=int(q.shape[0]),
                    width=int(width), depth=int(depth), activation=activation, learning_rate=float(learning_rate),
                    weight_decay=float(weight_decay))
        return cls(net, x_mean, x_std, t_mean, t_std, info)

    @property
    def num_dof(self):
        return self._num_dof

    @property
    def info(self):
        return dict(self._info)

    def inverse_dynamics(self, q, v, vdot):
        """``(τ̂, zeros)``."""
        (q, v, vdot), single = check_states(self.num_dof, q=q, v=v, vdot=vdot)
        tau = np.asarray(_mlp_predict(self._net, self._x_mean, self._x_std, self._tau_mean, self._tau_std,
                                      jnp.asarray(np.hstack([q, v, vdot]))))
        return _unbatch(tau, single), _unbatch(np.zeros(tau.shape + (self.num_dof,)), single)

    def torque_variance(self, q, v, vdot):
        return self.inverse_dynamics(q, v, vdot)[1]

    def __repr__(self):
        return f"MLPInverseDynamics(num_dof={self.num_dof}, epochs={self._info.get('epochs')}, seed={self._info.get('seed')})"


def _standardised_loss(net, batch, aux):
    """``mean_b Σ_j (τ̂_j − τ_j)² / var(τ_j)`` on standardised inputs and torques."""
    x, t = batch
    return jnp.mean(jnp.sum((jax.vmap(net)(x) - t) ** 2, axis=-1))


@eqx.filter_jit
def _mlp_predict(net, x_mean, x_std, tau_mean, tau_std, X):
    return tau_mean + tau_std * jax.vmap(net)((X - x_mean) / x_std)


class BlackBoxGP:
    """Independent SE-ARD GPs, one per joint, on ``x = [q, q̇, q̈]`` (immutable; build with :meth:`fit`)."""

    __slots__ = ("_posteriors", "_num_dof", "_info")

    def __init__(self, posteriors, info=None):
        object.__setattr__(self, "_posteriors", tuple(posteriors))
        object.__setattr__(self, "_num_dof", len(self._posteriors))
        object.__setattr__(self, "_info", dict(info or {}))

    def __setattr__(self, name, value):
        raise AttributeError(f"BlackBoxGP is immutable (tried to set {name!r})")

    @classmethod
    def fit(cls, q, v=None, vdot=None, tau=None, seed=0, *, restarts=3, noise=None, initial_noise=None,
            max_fit_samples=500, maxiter=500):
        """Fit each joint's SE-ARD GP by the log marginal likelihood, then condition on all samples.

        Args:
          q, v, vdot, tau: (n, N) samples (or a :class:`drake_pigp.data.Dataset` as ``q``).
          seed: seeds the hyperparameter subsample; joint ``j`` restarts from seed ``seed + j``.
          restarts: L-BFGS-B runs per joint (the first from unit lengthscales, variance ``var(τ_j)``).
          noise: ``None`` learns each joint's noise std; a number fixes it.
          initial_noise: the learned noise std's initial value (default ``0.1 std(τ_j)``).
          max_fit_samples: hyperparameters on a seeded subsample of at most this many samples.
          maxiter: L-BFGS-B iterations per restart.
        """
        from drake_pigp.gp import GaussianProcess, SquaredExponential

        q, v, vdot, tau = check_training_data(q, v, vdot, tau)
        for name, val in (("noise", noise), ("initial_noise", initial_noise)):
            if val is not None and not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name}: expected None or a finite std > 0, found {val}")
        n, N = q.shape
        X = np.hstack([q, v, vdot])
        rng = np.random.default_rng(seed)
        sub = rng.choice(n, size=min(n, int(max_fit_samples)), replace=False) if n > max_fit_samples else np.arange(n)
        t0 = time.perf_counter()
        posteriors, hypers = [], []
        for j in range(N):
            y = tau[:, j]
            scale = float(np.std(y)) or 1.0
            start = float(noise) if noise is not None else 0.1 * scale if initial_noise is None else float(initial_noise)
            gp = GaussianProcess(SquaredExponential(lengthscale=np.ones(3 * N), variance=scale**2), noise=start)
            gp = gp.fit(X[sub], y[sub], restarts=restarts, seed=seed + j, maxiter=maxiter,
                        fixed=() if noise is None else ("noise",))
            posteriors.append(gp.condition(X, y))
            hypers.append({k: np.asarray(x).tolist() for k, x in gp.parameters().items()})
        info = {"fit_s": time.perf_counter() - t0, "seed": int(seed), "num_samples": int(n),
                "num_fit_samples": int(len(sub)), "hyperparameters": hypers}
        return cls(posteriors, info)

    @property
    def num_dof(self):
        return self._num_dof

    @property
    def info(self):
        return dict(self._info)

    def inverse_dynamics(self, q, v, vdot, chunk=4096):
        """``(τ̂, Cov τ)``: per-joint posterior means and a diagonal (N, N) latent covariance."""
        (q, v, vdot), single = check_states(self.num_dof, q=q, v=v, vdot=vdot)
        X = np.hstack([q, v, vdot])
        mean = np.empty((X.shape[0], self.num_dof))
        var = np.empty_like(mean)
        for s in range(0, X.shape[0], chunk):
            for j, post in enumerate(self._posteriors):
                m, s2 = post.predict(X[s:s + chunk])
                mean[s:s + chunk, j], var[s:s + chunk, j] = np.asarray(m), np.maximum(np.asarray(s2), 0.0)
        cov = np.einsum("bi,ij->bij", var, np.eye(self.num_dof))
        return _unbatch(mean, single), _unbatch(cov, single)

    def torque_variance(self, q, v, vdot):
        return self.inverse_dynamics(q, v, vdot)[1]

    def compile(self):
        """The mean-only NumPy evaluator :class:`CompiledBlackBoxGP` (no JAX, no variances)."""
        return CompiledBlackBoxGP(self._posteriors)

    def __repr__(self):
        return f"BlackBoxGP(num_dof={self.num_dof}, num_samples={self._info.get('num_samples')})"


class CompiledBlackBoxGP:
    """The black-box GP's posterior-mean torque in NumPy: its deploy path, mean only.

    Joint ``j``'s mean at ``x = [q, q̇, q̈]`` is ``τ̂_j(x) = m_j + k_j(x, X) α_j`` with ``α_j = K_j⁻¹ (y_j − m_j)``
    precomputed at conditioning (Rasmussen & Williams 2006, eq. 2.25) and the SE-ARD kernel row
    ``k_j(x, X_i) = σ_j² exp(−½ Σ_k w_jk (x_k − X_ik)²)``, ``w_j = 1/ℓ_j²``: the squared distances of
    every joint are one ``(n, 3N) @ (3N, N)`` product ``(x − X)² W`` (from differences, like
    :class:`~drake_pigp.gp.SquaredExponential`'s Gram: no cancellation), so a query costs ``O(n N²)``
    (one kernel row per joint), with no ``n × n`` work and no variance.

    Args:
      posteriors: one :class:`drake_pigp.gp.regression.Posterior` per joint on the same inputs
        ``X`` (n, 3N), each of a :class:`~drake_pigp.gp.SquaredExponential` kernel with a zero or
        constant mean (what :meth:`BlackBoxGP.fit` builds); others are refused with a ``ValueError``.
    """

    def __init__(self, posteriors):
        from drake_pigp.gp import SquaredExponential
        from drake_pigp.gp.means import ConstantMean, ZeroMean

        posteriors = tuple(posteriors)
        if not posteriors:
            raise ValueError("posteriors: expected one posterior per joint, found none")
        N = len(posteriors)
        X = np.asarray(posteriors[0].X, dtype=float)
        if X.ndim != 2 or X.shape[1] != 3 * N:
            raise ValueError(f"posteriors: expected inputs [q, v, vdot] of shape (n, {3 * N}), found {X.shape}")
        weights, variances, alphas, means = [], [], [], []
        for j, post in enumerate(posteriors):
            kernel, mean = post.kernel, post.gp.mean
            if not isinstance(kernel, SquaredExponential):
                raise ValueError(f"posteriors[{j}]: expected a SquaredExponential kernel, found {type(kernel).__name__}")
            if not isinstance(mean, (ZeroMean, ConstantMean)):
                raise ValueError(f"posteriors[{j}]: expected a zero or constant mean, found {type(mean).__name__}")
            if not np.array_equal(np.asarray(post.X, dtype=float), X):
                raise ValueError(f"posteriors[{j}]: expected the inputs X of posteriors[0], found other inputs")
            ell = np.broadcast_to(np.asarray(kernel.lengthscale, dtype=float), (3 * N,))
            weights.append(1.0 / ell**2)
            variances.append(float(kernel.variance))
            alphas.append(np.asarray(post.alpha, dtype=float))
            means.append(0.0 if isinstance(mean, ZeroMean) else float(mean.constant))
        self.num_dof, self.num_samples = N, X.shape[0]
        self._X = X  # (n, 3N)
        self._weights = np.stack(weights, axis=1)  # (3N, N): column j is w_j
        self._variance = np.asarray(variances)  # (N,)
        self._alpha = np.stack(alphas, axis=1)  # (n, N)
        self._mean = np.asarray(means)  # (N,)

    def _one(self, x):
        """``τ̂`` (N,) at one input ``x = [q, q̇, q̈]`` (3N,)."""
        d = x - self._X  # (n, 3N)
        k = self._variance * np.exp(-0.5 * ((d * d) @ self._weights))  # (n, N): k_j(x, X_i)
        return self._mean + np.einsum("ij,ij->j", k, self._alpha)

    def torque_mean(self, q, v, vdot):
        """``τ̂`` at one state (N,) each, or at a batch (b, N) each, one kernel row per joint and state."""
        (q, v, vdot), single = check_states(self.num_dof, q=q, v=v, vdot=vdot)
        X = np.hstack([q, v, vdot])
        return _unbatch(np.stack([self._one(x) for x in X]), single)

    def __repr__(self):
        return f"CompiledBlackBoxGP(num_dof={self.num_dof}, num_samples={self.num_samples})"
