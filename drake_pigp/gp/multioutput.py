"""Multi-output GPs: matrix-valued kernels, independent outputs, exact regression.

A vector-valued GP ``f: R^d -> R^p`` has a matrix-valued covariance
``K(ξ, ξ') = Cov[f(ξ), f(ξ')] ∈ R^{p x p}``. :class:`MatrixKernel` is the interface
physics-structured kernels implement (the Lagrangian GP's kernel on torques, a
port-Hamiltonian kernel): ``__call__(x, x2) -> (p, p)`` and a ``gram`` returning the
``(n p, m p)`` block matrix. **Ordering is point-major**: row ``i p + a`` is output ``a`` at
point ``i``, so block ``(i, j)`` is ``K(X[i], X2[j])`` and ``Y.reshape(-1)`` of an (n, p)
target array matches it.

Provided kernels: :class:`IndependentOutputs` (one scalar kernel per output, block-diagonal)
and :class:`Coregionalization` (the intrinsic coregionalisation model
``K(ξ, ξ') = k(ξ, ξ') B``, ``B = W Wᵀ + diag(κ)``; Álvarez, Rosasco & Lawrence 2012).
:class:`MultiOutputGP` conditions, predicts, evaluates the log marginal likelihood (the same
custom-JVP likelihood as the scalar GP) and trains hyperparameters.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from drake_pigp.gp import linalg
from drake_pigp.gp.base import REAL, Module, as_inputs, check_positive, check_real, is_tracer
from drake_pigp.gp.kernels import Kernel
from drake_pigp.gp.likelihood import gaussian_log_likelihood

jax.config.update("jax_enable_x64", True)

__all__ = ["MatrixKernel", "IndependentOutputs", "Coregionalization", "MultiOutputGP", "MultiOutputPosterior"]


class MatrixKernel(Module):
    """Base class of matrix-valued kernels ``K: R^d x R^d -> R^{p x p}``.

    Subclasses set :attr:`num_outputs` and implement :meth:`evaluate` (one pair of (d,)
    points -> (p, p)); they may override :meth:`_gram` with a faster block assembly and
    :meth:`_check_dim` to validate the input dimension.
    """

    @property
    def num_outputs(self) -> int:
        raise NotImplementedError

    def evaluate(self, x, x2):
        raise NotImplementedError

    def _check_dim(self, d: int) -> None:
        """Raise ``ValueError`` if the kernel cannot take inputs of dimension ``d``."""

    def __call__(self, x, x2):
        """``K(x, x2)``, shape (p, p), for two points of shape (d,) (or scalars when d = 1)."""
        x = jnp.atleast_1d(jnp.asarray(x, dtype=jnp.float64))
        x2 = jnp.atleast_1d(jnp.asarray(x2, dtype=jnp.float64))
        if x.ndim != 1 or x.shape != x2.shape:
            raise ValueError(f"x, x2: expected two points of the same shape (d,), found {x.shape} and {x2.shape}")
        self._check_dim(x.shape[0])
        return self.evaluate(x, x2)

    def gram(self, X, X2=None):
        """Block Gram matrix, shape (n p, m p), point-major (block (i, j) = ``K(X[i], X2[j])``)."""
        X = as_inputs(X, "X")
        X2 = X if X2 is None else as_inputs(X2, "X2", dim=X.shape[1])
        self._check_dim(X.shape[1])
        return self._gram(X, X2)

    def diag_blocks(self, X):
        """``K(X[i], X[i])`` for every point, shape (n, p, p)."""
        X = as_inputs(X, "X")
        self._check_dim(X.shape[1])
        return self._diag_blocks(X)

    def _gram(self, X, X2):
        blocks = jax.vmap(lambda x: jax.vmap(lambda x2: self.evaluate(x, x2))(X2))(X)  # (n, m, p, p)
        n, m, p, _ = blocks.shape
        return jnp.transpose(blocks, (0, 2, 1, 3)).reshape(n * p, m * p)

    def _diag_blocks(self, X):
        return jax.vmap(lambda x: self.evaluate(x, x))(X)


class IndependentOutputs(MatrixKernel):
    """``K(ξ, ξ') = diag(k_1(ξ, ξ'), ..., k_p(ξ, ξ'))``: p independent scalar GPs.

    Hyperparameters are named ``k0.*``, ``k1.*``, ... (one scalar kernel per output).
    """

    def __init__(self, kernels: Sequence[Kernel]):
        kernels = tuple(kernels)
        if len(kernels) == 0:
            raise ValueError("IndependentOutputs: kernels must hold at least one Kernel, found none")
        for i, k in enumerate(kernels):
            if not isinstance(k, Kernel):
                raise TypeError(f"IndependentOutputs: kernels[{i}] must be a Kernel, found {type(k).__name__}")
        names = tuple(f"k{i}" for i in range(len(kernels)))
        self._set(**dict(zip(names, kernels)), _instance_leaves=(names, ()))

    @property
    def kernels(self) -> tuple[Kernel, ...]:
        return tuple(getattr(self, name) for name in self._leaf_names()[0])

    @property
    def num_outputs(self) -> int:
        return len(self._leaf_names()[0])

    def _check_dim(self, d):
        for k in self.kernels:
            k._check_dim(d)

    def evaluate(self, x, x2):
        return jnp.diag(jnp.stack([k.evaluate(x, x2) for k in self.kernels]))

    def _gram(self, X, X2):
        G = jnp.stack([k._gram(X, X2) for k in self.kernels])  # (p, n, m)
        p, n, m = G.shape
        eye = jnp.eye(p)
        return jnp.einsum("anm,ab->namb", G, eye).reshape(n * p, m * p)

    def _diag_blocks(self, X):
        return jax.vmap(jnp.diag)(jnp.stack([k._diag(X) for k in self.kernels], axis=1))


class Coregionalization(MatrixKernel):
    """Intrinsic coregionalisation: ``K(ξ, ξ') = k(ξ, ξ') B``, ``B = W Wᵀ + diag(κ)`` (PSD).

    Args:
      kernel: scalar kernel ``k``.
      mixing: ``W``, real (p, r) (hyperparameter ``mixing``).
      diagonal: ``κ``, positive (p,) (hyperparameter ``diagonal``).
    """

    _children = ("kernel",)
    _hyper = ("mixing", "diagonal")
    _transforms = {"mixing": REAL}

    def __init__(self, kernel: Kernel, mixing, diagonal):
        if not isinstance(kernel, Kernel):
            raise TypeError(f"Coregionalization: kernel must be a Kernel, found {type(kernel).__name__}")
        W = check_real(mixing, "mixing", "Coregionalization")
        kappa = check_positive(diagonal, "diagonal", "Coregionalization")
        if W.ndim != 2:
            raise ValueError(f"Coregionalization: mixing must have shape (p, r), found {tuple(W.shape)}")
        if kappa.shape != (W.shape[0],):
            raise ValueError(f"Coregionalization: diagonal must have shape ({W.shape[0]},) to match mixing, "
                             f"found {tuple(kappa.shape)}")
        self._set(kernel=kernel, mixing=W, diagonal=kappa)

    @property
    def num_outputs(self) -> int:
        return int(jnp.shape(self.diagonal)[0])

    @property
    def coregionalization_matrix(self):
        """``B = W Wᵀ + diag(κ)``."""
        return self.mixing @ self.mixing.T + jnp.diag(self.diagonal)

    def _check_dim(self, d):
        self.kernel._check_dim(d)

    def evaluate(self, x, x2):
        return self.kernel.evaluate(x, x2) * self.coregionalization_matrix

    def _gram(self, X, X2):
        G = self.kernel._gram(X, X2)
        B = self.coregionalization_matrix
        n, m = G.shape
        p = B.shape[0]
        return jnp.einsum("nm,ab->namb", G, B).reshape(n * p, m * p)

    def _diag_blocks(self, X):
        return self.kernel._diag(X)[:, None, None] * self.coregionalization_matrix


class MultiOutputGP(Module):
    """GP prior ``f ~ GP(m, K)`` with a matrix kernel, targets ``Y`` (n, p), noise per output.

    Args:
      kernel: a :class:`MatrixKernel` with ``p`` outputs.
      mean: ``None`` (zero) or a callable ``m(x) -> (p,)`` on one (d,) point (static).
      noise: noise standard deviation, positive scalar or (p,) (hyperparameter ``noise``).
    """

    _children = ("kernel",)
    _hyper = ("noise",)
    _static = ("mean_fn",)

    def __init__(self, kernel: MatrixKernel, mean=None, noise=0.1):
        if not isinstance(kernel, MatrixKernel):
            raise TypeError(f"MultiOutputGP: kernel must be a MatrixKernel, found {type(kernel).__name__}")
        if mean is not None and not callable(mean):
            raise TypeError(f"MultiOutputGP: mean must be None or a callable x -> (p,), found {type(mean).__name__}")
        noise = check_positive(noise, "noise", "MultiOutputGP")
        p = kernel.num_outputs
        if noise.shape not in ((), (p,)):
            raise ValueError(f"MultiOutputGP: noise must be a scalar or shape ({p},), found {tuple(noise.shape)}")
        self._set(kernel=kernel, noise=noise, mean_fn=mean)

    @property
    def num_outputs(self) -> int:
        return self.kernel.num_outputs

    def _mean(self, X):
        p = self.num_outputs
        if self.mean_fn is None:
            return jnp.zeros((X.shape[0], p))
        M = jax.vmap(lambda x: jnp.reshape(jnp.asarray(self.mean_fn(x), dtype=jnp.float64), (-1,)))(X)
        if M.shape != (X.shape[0], p):
            raise ValueError(f"mean: expected m(x) of shape ({p},), found {M.shape[1:]}")
        return M

    def _inputs(self, X, Y=None):
        X = as_inputs(X, "X")
        self.kernel._check_dim(X.shape[1])
        if Y is None:
            return X
        p = self.num_outputs
        Y = jnp.asarray(Y).astype(jnp.float64)
        if Y.shape != (X.shape[0], p):
            raise ValueError(f"Y: expected shape ({X.shape[0]}, {p}) (points x outputs), found {tuple(Y.shape)}")
        if not is_tracer(Y) and not bool(jnp.all(jnp.isfinite(Y))):
            raise ValueError("Y: expected finite values, found NaN or inf")
        return X, Y

    def noisy_gram(self, X):
        """``K = gram(X, X) + diag(noise²)`` (n p, n p), point-major."""
        X = self._inputs(X)
        n, p = X.shape[0], self.num_outputs
        noise_var = jnp.tile(jnp.broadcast_to(self.noise**2, (p,)), n)
        return self.kernel._gram(X, X) + jnp.diag(noise_var)

    def log_marginal_likelihood(self, X, Y):
        """``log N(vec(Y) | vec(m(X)), K)`` (point-major ``vec``); float for concrete inputs."""
        X, Y = self._inputs(X, Y)
        r = (Y - self._mean(X)).reshape(-1)
        K = self.noisy_gram(X)
        if any(is_tracer(leaf) for leaf in jax.tree_util.tree_leaves((K, r))):
            return gaussian_log_likelihood(K, r)
        L = linalg.cholesky(K, name="K(X, X) + noise² I")
        alpha = linalg.cho_solve(L, r)
        return float(-0.5 * r @ alpha - 0.5 * linalg.logdet_from_cholesky(L) - 0.5 * r.shape[0] * np.log(2 * np.pi))

    def condition(self, X, Y) -> "MultiOutputPosterior":
        """Posterior given targets ``Y`` (n, p) at inputs ``X`` (n, d) or (n,)."""
        X, Y = self._inputs(X, Y)
        K = self.noisy_gram(X)
        L = linalg.cholesky(K, name="K(X, X) + noise² I")
        alpha = linalg.cho_solve(L, (Y - self._mean(X)).reshape(-1))
        return MultiOutputPosterior(self, X, Y, L, alpha)

    def fit(self, X, Y, **kwargs):
        """Maximise the log marginal likelihood; keywords as :meth:`GaussianProcess.fit`."""
        from drake_pigp.gp.regression import fit_hyperparameters

        X, Y = self._inputs(X, Y)
        return fit_hyperparameters(self, X, Y, **kwargs)


class MultiOutputPosterior:
    """A :class:`MultiOutputGP` conditioned on data; a JAX pytree."""

    def __init__(self, gp, X, Y, L, alpha):
        self.gp, self.X, self.Y, self.L, self.alpha = gp, X, Y, L, alpha

    def predict(self, Xs, *, full_cov: bool = False):
        """Mean (m, p) and variances (m, p) of the latent ``f``; ``full_cov=True`` gives the
        (m p, m p) point-major covariance instead of the variances."""
        Xs = as_inputs(Xs, "Xs", dim=self.X.shape[1])
        k = self.gp.kernel
        p = self.gp.num_outputs
        Ks = k._gram(Xs, self.X)  # (m p, n p)
        mean = self.gp._mean(Xs) + (Ks @ self.alpha).reshape(-1, p)
        V = jax.scipy.linalg.solve_triangular(self.L, Ks.T, lower=True)
        if full_cov:
            return mean, k._gram(Xs, Xs) - V.T @ V
        prior = jnp.diagonal(k._diag_blocks(Xs), axis1=1, axis2=2)  # (m, p)
        return mean, prior - jnp.sum(V * V, axis=0).reshape(-1, p)


jax.tree_util.register_pytree_node(
    MultiOutputPosterior,
    lambda post: ((post.gp, post.X, post.Y, post.L, post.alpha), None),
    lambda aux, leaves: MultiOutputPosterior(*leaves),
)
