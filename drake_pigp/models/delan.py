"""Deep Lagrangian Networks (DeLaN; Lutter, Ritter, Peters, ICLR 2019), structured variant, and an ensemble.

The Lagrangian ``𝓛(q, q̇) = ½ q̇ᵀ M(q) q̇ − V(q)`` with two networks on the features
``z = [cos q, sin q]``:

* ``M(q) = L(q) L(q)ᵀ``, ``L`` lower triangular with diagonal ``softplus(l_ii + shift) + ε`` (the
  network's first ``N`` outputs) and the ``N(N−1)/2`` entries below it unconstrained, so ``M`` is
  symmetric positive definite with ``λ_min(M) ≥ ε²``;
* ``V(q)`` a scalar network; ``g(q) = ∇V(q)``.

The Euler–Lagrange equation gives the torque (every derivative by JAX autodiff)::

    τ = M(q) q̈ + Ṁ(q, q̇) q̇ − ½ ∂/∂q (q̇ᵀ M(q) q̇) + g(q),     Ṁ = ∂M/∂q · q̇  (a jvp)

so ``bias_term = C(q, q̇) q̇ = Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q`` in Drake's ``M v̇ + C v = τ_g + τ``
convention with ``g = −τ_g``. Training minimises DeLaN's inverse-model loss
``mean_b Σ_j (τ_j − τ̂_j)² / var(τ_j)`` (torque variance of the training set) with AdamW.

Defaults: the configuration of DeLaN's JAX example ``jax_example_DeLaN.py``
(github.com/milutter/deep_lagrangian_networks; the script that writes the repository's stored
``data/delan_models/delan_structured_char_seed_*.jax`` models): width 64, depth 2 (two hidden layers, the seed's
"reference dimension 2×64"), ``tanh``, ``diagonal_epsilon = 0.1``, ``diagonal_shift = 2.0``, features
``[cos q, sin q]``, minibatch 512 (incomplete batches dropped), ``optax.adamw`` with learning rate
``1e-4`` and weight decay ``1e-5``, 5000 epochs for the character data, and Haiku's default
initialisation (weights ``truncated_normal(−2, 2) / √fan_in``, biases 0). Not taken: the PyTorch
example's softplus, ``ε = 0.01``, Xavier init with gains ``√2``/``0.1`` and
learning rate ``5e-4`` (a different, older configuration). Differences from the reference: float64,
and the forward model solves ``M q̈ = τ − C q̇ − g`` exactly (DeLaN adds ``1e-4 I`` to ``M``).

    from drake_pigp.models.delan import DeepLagrangianNetwork, DelanEnsemble
    model = DeepLagrangianNetwork.fit(q, v, vdot, tau, seed=1)
    tau_hat, cov = model.inverse_dynamics(q, v, vdot)        # cov zeros
    ens = DelanEnsemble.fit(q, v, vdot, tau, seed=1)          # 5 members
    lo, hi = ens.predictive_interval(q, v, vdot)             # 95 %

Never imports pydrake.
"""

from __future__ import annotations

import json
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from drake_pigp._npz import read_npz_with_header
from drake_pigp.models.nn_training import train_adam

jax.config.update("jax_enable_x64", True)

__all__ = ["DeepLagrangianNetwork", "DelanEnsemble", "LagrangianNetworks", "FORMAT", "FORMAT_VERSION",
           "DELAN_DEFAULTS"]

FORMAT = "drake_pigp.DeepLagrangianNetwork"
FORMAT_VERSION = 1

ACTIVATIONS = {"tanh": jnp.tanh, "softplus": jax.nn.softplus, "relu": jax.nn.relu}

#: DeLaN's JAX example (``jax_example_DeLaN.py``, character data set).
DELAN_DEFAULTS = {"width": 64, "depth": 2, "activation": "tanh", "diagonal_epsilon": 0.1, "diagonal_shift": 2.0,
                  "learning_rate": 1e-4, "weight_decay": 1e-5, "minibatch": 512, "epochs": 5000}


# --- networks ---------------------------------------------------------------------------------------
def haiku_init(mlp, key):
    """Re-initialise an ``eqx.nn.MLP`` like Haiku's ``Linear``: W ~ truncated_normal(−2, 2)/√fan_in, b = 0."""
    layers = []
    for layer, k in zip(mlp.layers, jax.random.split(key, len(mlp.layers))):
        fan_in = layer.weight.shape[1]
        w = jax.random.truncated_normal(k, -2.0, 2.0, layer.weight.shape, layer.weight.dtype) / math.sqrt(fan_in)
        layer = eqx.tree_at(lambda lyr: lyr.weight, layer, w)
        if layer.bias is not None:
            layer = eqx.tree_at(lambda lyr: lyr.bias, layer, jnp.zeros_like(layer.bias))
        layers.append(layer)
    return eqx.tree_at(lambda m: m.layers, mlp, tuple(layers))


def make_mlp(in_size, out_size, width, depth, activation, key):
    """A float64 ``eqx.nn.MLP`` with ``depth`` hidden layers of ``width`` units, Haiku-initialised."""
    k_make, k_init = jax.random.split(key)
    mlp = eqx.nn.MLP(in_size, out_size, width_size=width, depth=depth, activation=ACTIVATIONS[activation],
                     key=k_make, dtype=jnp.float64)
    return haiku_init(mlp, k_init)


class LagrangianNetworks(eqx.Module):
    """The two networks of a structured DeLaN and the mechanics they define (one state, unbatched)."""

    mass_net: eqx.nn.MLP
    potential_net: eqx.nn.MLP
    num_dof: int = eqx.field(static=True)
    diagonal_epsilon: float = eqx.field(static=True)
    diagonal_shift: float = eqx.field(static=True)

    @staticmethod
    def create(num_dof, key, *, width=64, depth=2, activation="tanh", diagonal_epsilon=0.1, diagonal_shift=2.0):
        k_m, k_v = jax.random.split(key)
        n_l = num_dof * (num_dof + 1) // 2
        return LagrangianNetworks(
            mass_net=make_mlp(2 * num_dof, n_l, width, depth, activation, k_m),
            potential_net=make_mlp(2 * num_dof, 1, width, depth, activation, k_v),
            num_dof=int(num_dof), diagonal_epsilon=float(diagonal_epsilon), diagonal_shift=float(diagonal_shift))

    @staticmethod
    def features(q):
        return jnp.concatenate([jnp.cos(q), jnp.sin(q)])

    def cholesky_factor(self, q):
        """``L(q)``: lower triangular, ``L_ii = softplus(l_ii + shift) + ε``."""
        N = self.num_dof
        out = self.mass_net(self.features(q))
        diag = jax.nn.softplus(out[:N] + self.diagonal_shift) + self.diagonal_epsilon
        rows, cols = np.tril_indices(N, -1)
        return jnp.diag(diag).at[rows, cols].set(out[N:])

    def mass_matrix(self, q):
        """``M(q) = L(q) L(q)ᵀ``."""
        L = self.cholesky_factor(q)
        return L @ L.T

    def potential_energy(self, q):
        """``V(q)`` [J]."""
        return self.potential_net(self.features(q))[0]

    def kinetic_energy(self, q, v):
        """``T = ½ q̇ᵀ M(q) q̇`` [J]."""
        return 0.5 * v @ self.mass_matrix(q) @ v

    def gravity(self, q):
        """``g(q) = ∂V/∂q``."""
        return jax.grad(self.potential_energy)(q)

    def bias_term(self, q, v):
        """``C(q, q̇) q̇ = Ṁ q̇ − ∂T/∂q``, ``Ṁ = jvp(M, q; q̇)``."""
        M_dot = jax.jvp(self.mass_matrix, (q,), (v,))[1]
        return M_dot @ v - jax.grad(self.kinetic_energy, argnums=0)(q, v)

    def inverse_dynamics(self, q, v, vdot):
        """``τ = M q̈ + C q̇ + g``."""
        return self.mass_matrix(q) @ vdot + self.bias_term(q, v) + self.gravity(q)

    def forward_dynamics(self, q, v, tau):
        """``q̈ = M⁻¹ (τ − C q̇ − g)`` (Cholesky solve with the network's own factor ``L``)."""
        L = self.cholesky_factor(q)
        rhs = tau - self.bias_term(q, v) - self.gravity(q)
        return jax.scipy.linalg.cho_solve((L, True), rhs)

    def energy(self, q, v):
        """Total energy ``H = T + V``."""
        return self.kinetic_energy(q, v) + self.potential_energy(q)


@eqx.filter_jit
def _batched(net, method, *args):
    return jax.vmap(getattr(net, method))(*args)


def torque_loss_weights(tau, torque_scale="per_joint"):
    """``1 / s_j`` of :func:`torque_loss` for training torques ``tau`` (n, N): ``s_j = var(τ_j)``
    (``"per_joint"``, DeLaN's) or ``s_j = mean_k var(τ_k)`` (``"pooled"``); a zero variance counts as 1."""
    if torque_scale not in ("per_joint", "pooled"):
        raise ValueError(f"torque_scale: expected 'per_joint' or 'pooled', found {torque_scale!r}")
    var = np.var(np.asarray(tau, dtype=float), axis=0)
    if torque_scale == "pooled":
        var = np.full_like(var, np.mean(var))
    return 1.0 / np.where(var > 0, var, 1.0)


def torque_loss(net, batch, aux):
    """DeLaN's inverse-model loss ``mean_b Σ_j (τ_j − τ̂_j)² / var(τ_j)``; ``aux = (1 / var(τ),)``."""
    q, v, vdot, tau = batch
    (inv_var,) = aux
    err = tau - jax.vmap(net.inverse_dynamics)(q, v, vdot)
    return jnp.mean(jnp.sum(err**2 * inv_var, axis=-1))


# --- input checks --------------------------------------------------------------------------------------
def check_states(num_dof, **arrays):
    """Float64 (n, N) copies of same-length arrays (a single (N,) state is promoted); ``single`` flag."""
    out, single, n = [], None, None
    for name, x in arrays.items():
        if x is None:
            raise TypeError(f"{name}: expected an (n, {num_dof}) or ({num_dof},) array, found None")
        a = np.asarray(x, dtype=float)
        s = a.ndim == 1
        if s:
            a = a[None]
        if a.ndim != 2 or a.shape[1] != num_dof:
            raise ValueError(f"{name}: expected shape (n, {num_dof}) or ({num_dof},), found {np.shape(x)}")
        if single is None:
            single, n = s, a.shape[0]
        elif a.shape[0] != n or s != single:
            raise ValueError(f"{name}: expected {n} samples like {next(iter(arrays))}, found shape {np.shape(x)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: expected finite values, found {int(np.sum(~np.isfinite(a)))} non-finite entries")
        out.append(a)
    return out, single


def check_training_data(q, v, vdot, tau):
    """Validate (n, N) training arrays (a :class:`drake_pigp.data.Dataset` may be passed as ``q``)."""
    if hasattr(q, "arrays") and v is None and vdot is None and tau is None:
        q, v, vdot, tau = q.arrays()
    if q is None:
        raise TypeError("q: expected an (n, N) array, found None")
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[0] < 1 or q.shape[1] < 1:
        raise ValueError(f"q: expected an (n, N) array of training samples, found shape {q.shape}")
    arrays, _ = check_states(q.shape[1], q=q, v=v, vdot=vdot, tau=tau)
    return arrays


def _unbatch(x, single):
    x = np.asarray(x)
    return x[0] if single else x


# --- the trained model --------------------------------------------------------------------------------
class DeepLagrangianNetwork:
    """A trained structured DeLaN (immutable). Build it with :meth:`fit` or :meth:`load`.

    Every query takes one state ``(N,)`` or a batch ``(n, N)`` and answers in the same form.
    """

    __slots__ = ("_net", "_hyper", "_info")

    def __init__(self, networks: LagrangianNetworks, hyperparameters: dict, info: dict | None = None):
        if not isinstance(networks, LagrangianNetworks):
            raise TypeError(f"networks: expected LagrangianNetworks, found {type(networks).__name__}")
        object.__setattr__(self, "_net", networks)
        object.__setattr__(self, "_hyper", dict(hyperparameters))
        object.__setattr__(self, "_info", dict(info or {}))

    def __setattr__(self, name, value):
        raise AttributeError(f"DeepLagrangianNetwork is immutable (tried to set {name!r})")

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def fit(cls, q, v=None, vdot=None, tau=None, seed=0, *, width=64, depth=2, activation="tanh",
            diagonal_epsilon=0.1, diagonal_shift=2.0, learning_rate=1e-4, weight_decay=1e-5, minibatch=512,
            epochs=5000, validation=None, patience=None, chunk=25, progress=True, torque_scale="per_joint"):
        """Train a DeLaN on ``τ = M q̈ + C q̇ + g`` samples (defaults: DeLaN's JAX example, see the module).

        Args:
          q, v, vdot, tau: (n, N) samples (or a :class:`drake_pigp.data.Dataset` as ``q``).
          seed: seeds the initial weights (``jax.random.PRNGKey(seed)``) and the minibatch order.
          width, depth, activation: both networks (``activation`` in ``tanh, softplus, relu``).
          diagonal_epsilon, diagonal_shift: ``L_ii = softplus(l_ii + shift) + ε``.
          learning_rate, weight_decay, minibatch, epochs: AdamW training.
          validation: optional ``(q, v, vdot, tau)``: return the weights of the lowest validation loss
            (checked every ``chunk`` epochs); with ``patience``, stop early.
          progress: tqdm progress bar.
          torque_scale: the loss's ``var(τ_j)``: ``"per_joint"`` (DeLaN's, each joint's own training
            variance) or ``"pooled"`` (their mean for every joint: the plain torque MSE over a
            constant; for arms whose joints' torques differ by orders of magnitude, where the
            per-joint weights let the smallest joint's error dominate the loss).
        """
        q, v, vdot, tau = check_training_data(q, v, vdot, tau)
        inv_var = jnp.asarray(torque_loss_weights(tau, torque_scale))
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation: expected one of {sorted(ACTIVATIONS)}, found {activation!r}")
        for name, val in (("width", width), ("depth", depth), ("minibatch", minibatch)):
            if int(val) != val or val < 1:
                raise ValueError(f"{name}: expected a positive integer, found {val!r}")
        if not diagonal_epsilon > 0:
            raise ValueError(f"diagonal_epsilon: expected > 0 (M positive definite), found {diagonal_epsilon}")
        N = q.shape[1]
        hyper = {"num_dof": N, "width": int(width), "depth": int(depth), "activation": activation,
                 "diagonal_epsilon": float(diagonal_epsilon), "diagonal_shift": float(diagonal_shift)}
        net = LagrangianNetworks.create(N, jax.random.PRNGKey(int(seed)), **{k: hyper[k] for k in hyper if k != "num_dof"})
        tau_var = np.var(tau, axis=0)
        if validation is not None:
            validation = tuple(check_training_data(*validation))
        t0 = time.perf_counter()
        net, info = train_adam(net, torque_loss, (q, v, vdot, tau), (inv_var,), seed=int(seed),
                               learning_rate=learning_rate, weight_decay=weight_decay, minibatch=minibatch,
                               epochs=epochs, validation=validation, patience=patience, chunk=chunk,
                               progress=progress, desc=f"DeLaN seed {seed}")
        info.update(fit_s=time.perf_counter() - t0, seed=int(seed), num_samples=int(q.shape[0]),
                    learning_rate=float(learning_rate), weight_decay=float(weight_decay),
                    minibatch=int(minibatch), max_epochs=int(epochs), torque_variance=tau_var.tolist(),
                    torque_scale=torque_scale)
        return cls(net, hyper, info)

    # --- read-only attributes -------------------------------------------------------------------
    @property
    def num_dof(self) -> int:
        return self._net.num_dof

    @property
    def networks(self) -> LagrangianNetworks:
        """The equinox module (an immutable pytree; its single-state methods are jit/vmap-able)."""
        return self._net

    @property
    def hyperparameters(self) -> dict:
        return dict(self._hyper)

    @property
    def info(self) -> dict:
        """Training record: epochs, loss history, fit time, seed, ..."""
        return dict(self._info)

    # --- queries ------------------------------------------------------------------------------------
    def _call(self, method, **arrays):
        xs, single = check_states(self.num_dof, **arrays)
        return _unbatch(_batched(self._net, method, *(jnp.asarray(x) for x in xs)), single)

    def mass_matrix(self, q):
        """``M(q) = L Lᵀ`` (N, N) or (n, N, N)."""
        return self._call("mass_matrix", q=q)

    def cholesky_factor(self, q):
        return self._call("cholesky_factor", q=q)

    def gravity(self, q):
        """``g(q) = ∇V(q)``."""
        return self._call("gravity", q=q)

    def potential_energy(self, q):
        return self._call("potential_energy", q=q)

    def kinetic_energy(self, q, v):
        return self._call("kinetic_energy", q=q, v=v)

    def energy(self, q, v):
        return self._call("energy", q=q, v=v)

    def bias_term(self, q, v):
        """``C(q, q̇) q̇``."""
        return self._call("bias_term", q=q, v=v)

    def forward_dynamics(self, q, v, tau):
        """``q̈ = M⁻¹ (τ − C q̇ − g)``."""
        return self._call("forward_dynamics", q=q, v=v, tau=tau)

    def inverse_dynamics(self, q, v, vdot):
        """``(τ̂, cov)``: ``τ̂ = M q̈ + C q̇ + g`` and zeros (a parametric model has no posterior covariance)."""
        tau = self._call("inverse_dynamics", q=q, v=v, vdot=vdot)
        return tau, np.zeros(tau.shape + (self.num_dof,))

    def torque_variance(self, q, v, vdot):
        """Zeros (N, N) per state (the protocol of :class:`~drake_pigp.models.LagrangianGP`)."""
        return self.inverse_dynamics(q, v, vdot)[1]

    # --- persistence ----------------------------------------------------------------------------
    def save(self, path):
        """Write an ``.npz``: a JSON header (format, version, hyperparameters, info) and every weight array."""
        leaves = jax.tree_util.tree_leaves(eqx.filter(self._net, eqx.is_inexact_array))
        header = {"format": FORMAT, "version": FORMAT_VERSION, "hyperparameters": self._hyper, "info": self._info,
                  "leaf_shapes": [list(x.shape) for x in leaves]}
        np.savez(path, header=np.array(json.dumps(header)), **{f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)})

    @classmethod
    def load(cls, path):
        """Load a model written by :meth:`save` (bit-exact weights); a foreign or corrupt file raises ``ValueError``."""
        header, contents = read_npz_with_header(path, FORMAT, FORMAT_VERSION, "DeepLagrangianNetwork")
        try:
            hyper = header["hyperparameters"]
            skeleton = LagrangianNetworks.create(hyper["num_dof"], jax.random.PRNGKey(0),
                                                 **{k: hyper[k] for k in hyper if k != "num_dof"})
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"path: {path} has an unreadable hyperparameter header ({err})") from None
        net = fill_leaves(skeleton, contents, path)
        return cls(net, hyper, header.get("info"))

    def __repr__(self):
        h = self._hyper
        return (f"DeepLagrangianNetwork(num_dof={h['num_dof']}, width={h['width']}, depth={h['depth']}, "
                f"activation={h['activation']!r}, epochs={self._info.get('epochs')}, seed={self._info.get('seed')})")


def fill_leaves(skeleton, contents, path):
    """``skeleton`` with its inexact arrays replaced by ``contents['leaf_i']`` (shapes checked)."""
    params, static = eqx.partition(skeleton, eqx.is_inexact_array)
    leaves, treedef = jax.tree_util.tree_flatten(params)
    new = []
    for i, ref in enumerate(leaves):
        key = f"leaf_{i}"
        if key not in contents:
            raise ValueError(f"path: {path} lacks the array {key!r}; the file is truncated or foreign")
        a = contents[key]
        if a.shape != ref.shape:
            raise ValueError(f"path: {path} array {key!r} has shape {a.shape}, the network needs {ref.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"path: {path} holds non-finite weights in {key!r}")
        new.append(jnp.asarray(a, dtype=ref.dtype))
    if f"leaf_{len(leaves)}" in contents:
        raise ValueError(f"path: {path} holds more arrays than the network has ({len(leaves)})")
    return eqx.combine(jax.tree_util.tree_unflatten(treedef, new), static)


# --- the ensemble ------------------------------------------------------------------------------------
def member_seeds(seed, num_members):
    """Distinct, reproducible member seeds from one ensemble seed (``numpy.random.SeedSequence.spawn``)."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(int(seed)).spawn(int(num_members))]


class DelanEnsemble:
    """``K`` DeLaNs trained from different seeds on the same samples: the uncertainty baseline.

    ``τ̂ = (1/K) Σ_k τ̂_k`` and ``Cov τ = (1/(K−1)) Σ_k (τ̂_k − τ̂)(τ̂_k − τ̂)ᵀ`` (the sample covariance of the
    member predictions); the ``level`` interval is ``τ̂ ± z σ`` with ``z`` the standard normal quantile.
    """

    __slots__ = ("_members",)

    def __init__(self, members):
        members = tuple(members)
        if len(members) < 2 or not all(isinstance(m, DeepLagrangianNetwork) for m in members):
            raise ValueError(f"members: expected at least 2 DeepLagrangianNetwork, found {len(members)} "
                             f"({sorted({type(m).__name__ for m in members})})")
        if len({m.num_dof for m in members}) != 1:
            raise ValueError("members: all members must have the same num_dof")
        object.__setattr__(self, "_members", members)

    def __setattr__(self, name, value):
        raise AttributeError(f"DelanEnsemble is immutable (tried to set {name!r})")

    @classmethod
    def fit(cls, q, v=None, vdot=None, tau=None, seed=0, *, num_members=5, **delan_options):
        """Train ``num_members`` DeLaNs with the seeds :func:`member_seeds` ``(seed, num_members)``."""
        if int(num_members) < 2:
            raise ValueError(f"num_members: expected at least 2, found {num_members}")
        q, v, vdot, tau = check_training_data(q, v, vdot, tau)
        return cls([DeepLagrangianNetwork.fit(q, v, vdot, tau, seed=s, **delan_options)
                    for s in member_seeds(seed, num_members)])

    @property
    def members(self):
        return self._members

    @property
    def num_dof(self):
        return self._members[0].num_dof

    @property
    def fit_s(self):
        return float(sum(m.info.get("fit_s", 0.0) for m in self._members))

    def member_torques(self, q, v, vdot):
        """(K, N) or (K, n, N) member predictions."""
        return np.stack([m.inverse_dynamics(q, v, vdot)[0] for m in self._members])

    def inverse_dynamics(self, q, v, vdot):
        """``(τ̂, Cov τ)``: the member mean and the sample covariance of the member predictions."""
        T = self.member_torques(q, v, vdot)
        mean = T.mean(axis=0)
        d = T - mean
        cov = np.einsum("k...i,k...j->...ij", d, d) / (T.shape[0] - 1)
        return mean, cov

    def torque_variance(self, q, v, vdot):
        return self.inverse_dynamics(q, v, vdot)[1]

    def predictive_interval(self, q, v, vdot, level=0.95):
        """``(lower, upper)`` per joint: ``τ̂ ± z_{(1+level)/2} √diag Cov τ``."""
        from scipy.stats import norm

        if not 0 < level < 1:
            raise ValueError(f"level: expected a probability in (0, 1), found {level}")
        mean, cov = self.inverse_dynamics(q, v, vdot)
        half = norm.ppf(0.5 + level / 2) * np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 0.0))
        return mean - half, mean + half

    def mass_matrix(self, q):
        return np.mean([m.mass_matrix(q) for m in self._members], axis=0)

    def gravity(self, q):
        return np.mean([m.gravity(q) for m in self._members], axis=0)

    def bias_term(self, q, v):
        return np.mean([m.bias_term(q, v) for m in self._members], axis=0)

    def __repr__(self):
        return f"DelanEnsemble(num_members={len(self._members)}, num_dof={self.num_dof})"
