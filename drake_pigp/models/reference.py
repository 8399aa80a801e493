"""Flatness maps and constrained hyperparameter learning of GP references (JAX, no Drake).

Seed ``000_c2f4b77adebde257.txt``, "Example: Physics-Informed MPC" (Matschek, Bethge, Findeisen
et al. 2021, constrained Gaussian process learning for model predictive control / reference
generation).

**Flatness.** A system ``ẋ = f(x, u)``, ``y = h(x)`` is differentially flat with flat output
``y`` when maps ``Φ``, ``Ψ`` exist with ::

    x_r = Φ(y_r, ẏ_r, …, y_r^(β−1)),      u_r = Ψ(y_r, ẏ_r, …, y_r^(β)).

A :class:`FlatnessMap` holds user-supplied JAX functions for both; :func:`unicycle_flatness` and
:func:`integrator_chain_flatness` are provided.

**Constrained hyperparameter learning** (the seed's "Constrained hyperparameter optimization")::

    θ* = argmax_θ  log p(γ | χ, θ)
         s.t. ∀τ ∈ [0, t̄]:  m⁺(τ) ∈ 𝒴,
                             Φ(m⁺(τ), ṁ⁺(τ), …, m⁺⁽β⁻¹⁾(τ)) ∈ 𝒳,
                             Ψ(m⁺(τ), ṁ⁺(τ), …, m⁺⁽β⁾(τ)) ∈ 𝒰,
              T_p ≤ t̄                                   (coverage constraint)

with ``m⁺`` the posterior mean of one GP per output, ``(χ, γ)`` the data. The seed writes
``∉ 𝒳``/``∉ 𝒰`` on its first slide and ``∈`` on the second; the paper and the second slide mean
``∈``. With a periodic kernel the posterior mean is ``T_p``-periodic, so constraints that hold on
``[0, t̄] ⊇ [0, T_p]`` hold for all times. :class:`ReferenceLearningProblem` provides the cost
(``−Σ_j log p(γ_j | χ, θ)``) and the stacked constraint vector ``g(θ)`` with its bounds as
JAX functions of the *unconstrained* hyperparameter vector, for any NLP solver; the
Drake ``MathematicalProgram`` solve lives in :mod:`drake_pigp.systems.reference`. The "∀τ" is
imposed on a grid; :meth:`ReferenceLearningProblem.violations` checks any other (denser) grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

__all__ = [
    "FlatnessMap",
    "unicycle_flatness",
    "integrator_chain_flatness",
    "Box",
    "ReferenceLearningProblem",
    "posterior_mean_derivatives",
]


# --------------------------------------------------------------------------------------------
# Flatness maps
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlatnessMap:
    """Flatness maps ``x = Φ(y, …, y^(β−1))`` and ``u = Ψ(y, …, y^(β))`` as JAX functions.

    Attributes:
      order: ``β``, the highest output derivative ``Ψ`` needs.
      num_outputs, num_states, num_inputs: ``n_y``, ``n_x``, ``n_u``.
      state_map: ``D (β, n_y) -> x (n_x,)`` where ``D[k] = y^(k)``.
      input_map: ``D (β+1, n_y) -> u (n_u,)``.
      name: for messages.
    """

    order: int
    num_outputs: int
    num_states: int
    num_inputs: int
    state_map: Callable
    input_map: Callable
    name: str = "flatness map"

    def __post_init__(self):
        for field in ("order", "num_outputs", "num_states", "num_inputs"):
            value = getattr(self, field)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"FlatnessMap: {field} must be a positive integer, found {value!r}")

    def _check(self, derivatives, rows: int, argument: str):
        d = jnp.asarray(derivatives)
        if d.ndim not in (2, 3) or d.shape[-1] != self.num_outputs or d.shape[-2] < rows:
            raise ValueError(
                f"{self.name}: {argument} expected shape (K, {self.num_outputs}) or "
                f"(m, K, {self.num_outputs}) with K >= {rows} derivative orders, found shape {tuple(d.shape)}"
            )
        return d

    def state(self, derivatives):
        """``Φ``: derivatives ``(K ≥ β, n_y)`` -> ``(n_x,)``; a leading batch axis ``(m, K, n_y)`` -> ``(m, n_x)``."""
        d = self._check(derivatives, self.order, "derivatives")
        if d.ndim == 3:
            return jax.vmap(lambda di: self.state_map(di[: self.order]))(d)
        return self.state_map(d[: self.order])

    def input(self, derivatives):
        """``Ψ``: derivatives ``(K ≥ β+1, n_y)`` -> ``(n_u,)``; batched ``(m, K, n_y)`` -> ``(m, n_u)``."""
        d = self._check(derivatives, self.order + 1, "derivatives")
        if d.ndim == 3:
            return jax.vmap(lambda di: self.input_map(di[: self.order + 1]))(d)
        return self.input_map(d[: self.order + 1])


def _unicycle_state(D):
    y, yd = D[0], D[1]
    return jnp.stack([y[0], y[1], jnp.arctan2(yd[0], yd[1])])


def _unicycle_input(D):
    yd, ydd = D[1], D[2]
    speed_sq = yd[0] ** 2 + yd[1] ** 2
    return jnp.stack([jnp.sqrt(speed_sq), (ydd[0] * yd[1] - yd[0] * ydd[1]) / speed_sq])


def unicycle_flatness() -> FlatnessMap:
    """Flatness maps of the unicycle ``ẋ₁ = u₁ sin x₃, ẋ₂ = u₁ cos x₃, ẋ₃ = u₂, y = (x₁, x₂)`` (β = 2)::

        Φ(y, ẏ)    = (y₁, y₂, atan2(ẏ₁, ẏ₂))
        Ψ(y, ẏ, ÿ) = (‖ẏ‖,  (ÿ₁ ẏ₂ − ẏ₁ ÿ₂) / ‖ẏ‖²)

    Reading taken (the seed's slide is inconsistent with its own model): the slide writes the
    heading as ``atan(ẏ₂/ẏ₁) + iπ`` and the turn rate as ``(ÿ₂ẏ₁ − ẏ₂ÿ₁)/‖ẏ‖²``, which belong to the
    ``ẋ₁ = u₁ cos x₃`` convention. With the slide's model (``sin`` for ``x₁``) ``ẏ = u₁ (sin x₃, cos x₃)``,
    so the heading is ``atan2(ẏ₁, ẏ₂)`` (the ``atan2`` fixes the ``iπ`` branch) and its time derivative
    has the opposite sign. The slide's speed ``‖ẏ‖₂²`` is dimensionally a squared speed; the model
    needs ``u₁ = ‖ẏ‖`` (forward driving, ``u₁ ≥ 0``). Both readings are checked against the model by
    autodiff in ``tests/test_reference.py``. ``Ψ`` is singular at ``ẏ = 0`` (the heading is undefined);
    keep ``u₁`` bounded away from zero in 𝒰. The heading is wrapped to ``(−π, π]``; unwrap it along
    a trajectory before tracking it.
    """
    return FlatnessMap(order=2, num_outputs=2, num_states=3, num_inputs=2,
                       state_map=_unicycle_state, input_map=_unicycle_input, name="unicycle flatness")


def integrator_chain_flatness(num_outputs: int, order: int) -> FlatnessMap:
    """Chain of ``β = order`` integrators per output: ``x = (y, ẏ, …, y^(β−1))`` (derivative-major,
    ``n_x = β n_y``) and ``u = y^(β)`` (``n_u = n_y``); the model is ``ẋ = A x + B u`` with ``A`` the
    block shift."""
    if not isinstance(num_outputs, (int, np.integer)) or num_outputs < 1:
        raise ValueError(f"integrator_chain_flatness: num_outputs must be a positive integer, found {num_outputs!r}")
    if not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"integrator_chain_flatness: order must be a positive integer, found {order!r}")
    return FlatnessMap(
        order=int(order), num_outputs=int(num_outputs), num_states=int(order * num_outputs),
        num_inputs=int(num_outputs),
        state_map=lambda D: jnp.reshape(D[:order], (-1,)),
        input_map=lambda D: D[order],
        name=f"integrator chain (order {order})",
    )


# --------------------------------------------------------------------------------------------
# Boxes
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``{z : lower ≤ z ≤ upper}``; ``±inf`` entries mean unbounded."""

    lower: np.ndarray
    upper: np.ndarray

    @staticmethod
    def make(bounds, size: int, argument: str) -> "Box":
        """``None`` (unbounded), a ``Box`` or a ``(lower, upper)`` pair of length-``size`` arrays."""
        if bounds is None:
            return Box(np.full(size, -np.inf), np.full(size, np.inf))
        if isinstance(bounds, Box):
            lower, upper = bounds.lower, bounds.upper
        else:
            try:
                lower, upper = bounds
            except (TypeError, ValueError):
                raise TypeError(f"{argument}: expected None or a (lower, upper) pair, found {bounds!r}") from None
        lower = np.asarray(lower, dtype=np.float64).reshape(-1)
        upper = np.asarray(upper, dtype=np.float64).reshape(-1)
        if lower.shape != (size,) or upper.shape != (size,):
            raise ValueError(
                f"{argument}: expected lower and upper of shape ({size},), found {lower.shape} and {upper.shape}"
            )
        if np.any(np.isnan(lower)) or np.any(np.isnan(upper)):
            raise ValueError(f"{argument}: bounds must not be NaN, found lower={lower}, upper={upper}")
        if np.any(lower > upper):
            raise ValueError(f"{argument}: expected lower <= upper, found lower={lower}, upper={upper}")
        return Box(lower, upper)

    def tightened(self, margin: float) -> "Box":
        """Shrink each component bounded on both sides by ``margin × (upper − lower)`` at each end."""
        width = self.upper - self.lower
        both = np.isfinite(width)
        delta = np.where(both, margin * np.where(both, width, 0.0), 0.0)
        return Box(self.lower + delta, self.upper - delta)

    def violation(self, z):
        """Largest ``max(lower − z, z − upper, 0)`` over the last axis and all points (NumPy)."""
        z = np.asarray(z)
        v = np.maximum(np.maximum(self.lower - z, z - self.upper), 0.0)
        return float(np.max(v)) if v.size else 0.0


# --------------------------------------------------------------------------------------------
# Constrained hyperparameter learning
# --------------------------------------------------------------------------------------------
def posterior_mean_derivatives(gps: Sequence, X, Y, ts, order: int):
    """``D[k, i, j] = d^k m⁺_j/dt^k (ts[i])`` of one GP per output, conditioned on ``(X, Y[:, j])``.

    Returns a ``(order+1, m, n_y)`` array (JAX-traceable in the GPs' hyperparameters and the data).
    """
    cols = [gp.condition(X, Y[:, j]).predict_derivatives(ts, order=order) for j, gp in enumerate(gps)]
    return jnp.stack(cols, axis=-1)


class ReferenceLearningProblem:
    """The constrained hyperparameter learning problem of one GP reference per output.

    Args:
      gps: one :class:`drake_pigp.gp.GaussianProcess` per output (its kernel typically
        ``Periodic``); their hyperparameters are the initial guess.
      times: ``(n,)`` sample times ``χ``.
      outputs: ``(n, n_y)`` noisy output samples ``γ``.
      flatness: the system's :class:`FlatnessMap` (``n_y`` must match).
      grid: ``(m,)`` times ``τ`` at which the constraints are imposed; they should cover
        ``[0, t̄]``.
      y_bounds, x_bounds, u_bounds: 𝒴, 𝒳, 𝒰 as ``(lower, upper)`` (``±inf`` allowed) or None.
      coverage: ``t̄`` of the coverage constraint ``T_p ≤ t̄`` (default ``max(grid)``); it is
        imposed when the kernels have a ``period`` hyperparameter.
      shared_period: tie the outputs' periods to one hyperparameter (one target, one period).
      margin: relative tightening of every two-sided bound during optimisation (see
        :meth:`Box.tightened`) so that the optimum also holds between grid points; violations
        are always measured against the original bounds.
      theta_spread: half-width of the default box on ``θ`` around the initial guess: ``±spread``
        in log space for positive hyperparameters (``spread = 6``: factors of ``e⁶ ≈ 400``) and
        ``±spread·std(γ_j)`` for real ones (constant means). Interior-point solvers do badly with
        unbounded variables, and the periodic kernel has a degenerate direction (``ℓ → ∞`` with
        ``σ²/ℓ²`` fixed tends to a pure first harmonic) that the box stops. The period's box is
        ``[T_p⁰ e^{−spread/6}, t̄]`` below the coverage bound.

    The unconstrained vector ``θ`` is the concatenation of the GPs' ``to_vector()`` entries; with
    ``shared_period`` the period appears once, first. :meth:`theta_names` names the entries.
    """

    def __init__(self, gps, times, outputs, flatness: FlatnessMap, grid, *, y_bounds=None, x_bounds=None,
                 u_bounds=None, coverage=None, shared_period: bool = True, margin: float = 0.0,
                 theta_spread: float = 6.0):
        if not isinstance(flatness, FlatnessMap):
            raise TypeError(f"flatness: expected a FlatnessMap, found {type(flatness).__name__}")
        self.flatness = flatness
        ny = flatness.num_outputs
        gps = list(gps) if isinstance(gps, (list, tuple)) else [gps]
        if len(gps) != ny:
            raise ValueError(f"gps: expected one GaussianProcess per output ({ny}), found {len(gps)}")
        for j, gp in enumerate(gps):
            for attr in ("to_vector", "from_vector", "vector_names", "condition", "log_marginal_likelihood"):
                if not hasattr(gp, attr):
                    raise TypeError(f"gps[{j}]: expected a GaussianProcess (missing .{attr}), found {type(gp).__name__}")
        self.gps = gps
        times = np.asarray(times, dtype=np.float64)
        outputs = np.asarray(outputs, dtype=np.float64)
        if times.ndim != 1 or times.size < 2:
            raise ValueError(f"times: expected shape (n,) with n >= 2, found shape {times.shape}")
        if outputs.ndim == 1 and ny == 1:
            outputs = outputs[:, None]
        if outputs.shape != (times.size, ny):
            raise ValueError(f"outputs: expected shape ({times.size}, {ny}), found shape {outputs.shape}")
        if not (np.all(np.isfinite(times)) and np.all(np.isfinite(outputs))):
            raise ValueError("times/outputs: expected finite values, found NaN or inf")
        grid = np.asarray(grid, dtype=np.float64)
        if grid.ndim != 1 or grid.size < 2 or not np.all(np.isfinite(grid)):
            raise ValueError(f"grid: expected a finite (m,) array with m >= 2, found shape {grid.shape}")
        if not (isinstance(margin, (int, float)) and 0.0 <= margin < 0.5):
            raise ValueError(f"margin: expected a number in [0, 0.5), found {margin!r}")
        self.times, self.outputs, self.grid = times, outputs, grid
        self.margin = float(margin)
        self.y_box = Box.make(y_bounds, ny, "y_bounds")
        self.x_box = Box.make(x_bounds, flatness.num_states, "x_bounds")
        self.u_box = Box.make(u_bounds, flatness.num_inputs, "u_bounds")
        self.coverage = float(np.max(grid) if coverage is None else coverage)
        if not np.isfinite(self.coverage) or self.coverage <= 0:
            raise ValueError(f"coverage: expected a positive t̄, found {coverage!r}")

        # --- the joint unconstrained vector --------------------------------------------------
        self._sizes = [int(np.size(gp.to_vector())) for gp in gps]
        self._period_index = []
        for j, gp in enumerate(gps):
            hits = [i for i, name in enumerate(gp.vector_names()) if name.split(".")[-1] == "period"]
            if len(hits) > 1:
                raise ValueError(f"gps[{j}]: expected at most one period hyperparameter, found {len(hits)}")
            self._period_index.append(hits[0] if hits else None)
        has_period = [p is not None for p in self._period_index]
        if shared_period and not all(has_period):
            raise ValueError("shared_period=True needs a kernel with a period hyperparameter in every GP")
        self.shared_period = bool(shared_period)
        self.has_period = any(has_period)
        self.theta0 = self.pack([gp.to_vector() for gp in gps])

        # --- constraint rows: only components bounded on at least one side --------------------
        m = grid.size
        tight = [b.tightened(self.margin) for b in (self.y_box, self.x_box, self.u_box)]
        lows, highs, rows = [], [], []
        for box in tight:
            bounded = np.isfinite(box.lower) | np.isfinite(box.upper)
            rows.append(np.flatnonzero(np.tile(bounded, m)))   # grid-major: (m, size) flattened
            lows.append(np.tile(box.lower, m)[rows[-1]])
            highs.append(np.tile(box.upper, m)[rows[-1]])
        self._rows = rows
        if self.has_period:
            lows.append(np.zeros(1 if self.shared_period else sum(has_period)))
            highs.append(np.full(len(lows[-1]), self.coverage))
        self.constraint_lower = np.concatenate(lows)
        self.constraint_upper = np.concatenate(highs)

        # --- a box on θ around the initial guess -------------------------------------------------
        if not (isinstance(theta_spread, (int, float)) and theta_spread > 0):
            raise ValueError(f"theta_spread: expected a positive number, found {theta_spread!r}")
        self.theta_spread = float(theta_spread)
        widths = []
        for j, gp in enumerate(gps):
            w = []
            for _, transform, shape in gp.parameter_specs():
                scale = 1.0 if transform == "positive" else max(float(np.std(outputs[:, j])), 1e-3)
                w += [theta_spread * scale] * int(np.prod(shape))
            widths.append(np.asarray(w))
        widths = self.pack(widths)
        self.theta_lower = self.theta0 - widths
        self.theta_upper = self.theta0 + widths
        if self.shared_period:
            self.theta_lower[0] = self.theta0[0] - theta_spread / 6.0
            self.theta_upper[0] = max(np.log(self.coverage), self.theta0[0]) + 1e-12

        self._cost_and_grad = jax.jit(jax.value_and_grad(self.cost))
        self._cons_and_jac = jax.jit(lambda th: (self.constraints(th), jax.jacfwd(self.constraints)(th)))

    # --- parameter vector -------------------------------------------------------------------
    @property
    def num_parameters(self) -> int:
        return int(self.theta0.size)

    def pack(self, vectors) -> np.ndarray:
        """Per-GP unconstrained vectors -> the joint ``θ`` (NumPy)."""
        vectors = [np.asarray(v, dtype=np.float64) for v in vectors]
        if not self.shared_period:
            return np.concatenate(vectors)
        head = [vectors[0][self._period_index[0]]]
        rest = [np.delete(v, p) for v, p in zip(vectors, self._period_index)]
        return np.concatenate([np.asarray(head)] + rest)

    def unpack(self, theta) -> list:
        """Joint ``θ`` -> one GP per output with those hyperparameters (JAX-traceable)."""
        theta = jnp.asarray(theta)
        if theta.shape != self.theta0.shape:
            raise ValueError(f"theta: expected shape {self.theta0.shape}, found shape {tuple(theta.shape)}")
        gps, start = [], 0
        if self.shared_period:
            log_period, start = theta[0], 1
        for gp, size, p in zip(self.gps, self._sizes, self._period_index):
            if self.shared_period:
                own = theta[start:start + size - 1]
                vec = jnp.concatenate([own[:p], log_period[None], own[p:]])
                start += size - 1
            else:
                vec = theta[start:start + size]
                start += size
            gps.append(gp.from_vector(vec))
        return gps

    def theta_names(self) -> list[str]:
        names = []
        if self.shared_period:
            names.append("period")
        for j, (gp, p) in enumerate(zip(self.gps, self._period_index)):
            own = gp.vector_names()
            if self.shared_period:
                own = own[:p] + own[p + 1:]
            names += [f"y{j}.{n}" for n in own]
        return names

    def periods(self, theta):
        """The period hyperparameters (natural units) of ``θ`` (JAX)."""
        out = []
        for gp, p in zip(self.unpack(theta), self._period_index):
            if p is not None:
                out.append(jnp.exp(gp.to_vector()[p]))
            if self.shared_period:
                break
        return jnp.stack(out) if out else jnp.zeros((0,))

    # --- cost and constraints ----------------------------------------------------------------
    def cost(self, theta):
        """``−Σ_j log p(γ_j | χ, θ)`` (JAX scalar)."""
        gps = self.unpack(theta)
        return -sum(gp.log_marginal_likelihood(self.times, self.outputs[:, j]) for j, gp in enumerate(gps))

    def derivatives(self, theta, ts):
        """Posterior-mean derivatives ``(β+1, m, n_y)`` at ``ts`` for hyperparameters ``θ``."""
        return posterior_mean_derivatives(self.unpack(theta), self.times, self.outputs, jnp.asarray(ts),
                                          self.flatness.order)

    def trajectories(self, theta, ts):
        """``(y, x, u)`` of the reference at ``ts``: ``(m, n_y)``, ``(m, n_x)``, ``(m, n_u)``."""
        D = jnp.moveaxis(self.derivatives(theta, ts), 0, 1)          # (m, β+1, n_y)
        return D[:, 0, :], self.flatness.state(D), self.flatness.input(D)

    def constraints(self, theta):
        """Stacked ``g(θ)``: bounded rows of ``m⁺``, ``Φ``, ``Ψ`` on the grid (grid-major), then ``T_p``."""
        parts = [jnp.reshape(z, (-1,))[rows] for z, rows in zip(self.trajectories(theta, self.grid), self._rows)]
        if self.has_period:
            parts.append(self.periods(theta))
        return jnp.concatenate(parts)

    def cost_and_gradient(self, theta):
        """``(cost, ∇cost)`` as NumPy (jitted)."""
        value, grad = self._cost_and_grad(jnp.asarray(theta, dtype=jnp.float64))
        return float(value), np.asarray(grad)

    def constraints_and_jacobian(self, theta):
        """``(g(θ), ∂g/∂θ)`` as NumPy (jitted, forward mode: ``θ`` is short, ``g`` is long)."""
        g, J = self._cons_and_jac(jnp.asarray(theta, dtype=jnp.float64))
        return np.asarray(g), np.asarray(J)

    def violations(self, theta, ts=None) -> dict:
        """Largest violation of 𝒴, 𝒳, 𝒰 (original, untightened bounds) and of the coverage
        constraint at ``ts`` (default: the optimisation grid); 0 means feasible."""
        ts = self.grid if ts is None else np.asarray(ts, dtype=np.float64)
        y, x, u = (np.asarray(z) for z in self.trajectories(theta, ts))
        out = {"y": self.y_box.violation(y), "x": self.x_box.violation(x), "u": self.u_box.violation(u)}
        out["coverage"] = float(np.max(np.maximum(np.asarray(self.periods(theta)) - self.coverage, 0.0),
                                       initial=0.0))
        out["max"] = max(out.values())
        return out

    # --- the unconstrained (plain maximum-likelihood) fit --------------------------------------
    def fit_unconstrained(self, restarts: int = 3, seed: int = 0, spread: float = 0.5):
        """Plain ML: minimise :meth:`cost` ``/ n`` with L-BFGS-B from ``θ₀`` and ``restarts − 1``
        perturbed starts, inside the same box on ``θ`` as the constrained solve (without the
        coverage bound). The period entry is not perturbed: the LML is multimodal in the period;
        pick its start with :meth:`scan_period`. Returns ``(θ, RestartResult)`` (``fun`` is per sample)."""
        from drake_pigp.gp.optimize import minimize_restarts

        rng = np.random.default_rng(seed)
        starts = [self.theta0]
        for _ in range(max(restarts, 1) - 1):
            step = spread * rng.standard_normal(self.theta0.size)
            if self.shared_period:
                step[0] = 0.0
            starts.append(self.theta0 + step)
        lower, upper = self.theta_lower.copy(), self.theta_upper.copy()
        if self.shared_period:  # no coverage constraint in the plain fit
            upper[0] = self.theta0[0] + self.theta_spread / 6.0
        n = self.times.size

        def scaled(theta):
            value, grad = self.cost_and_gradient(theta)
            return value / n, grad / n

        starts = [np.clip(s, lower, upper) for s in starts]
        result = minimize_restarts(scaled, starts, bounds=list(zip(lower, upper)))
        return result.x, result

    def scan_period(self, candidates) -> tuple[float, np.ndarray]:
        """Cost at ``θ₀`` with the shared period replaced by each candidate; returns the best period
        and the costs (a coarse global search before the local optimisers)."""
        if not self.shared_period:
            raise ValueError("scan_period needs shared_period=True")
        candidates = np.asarray(candidates, dtype=np.float64).reshape(-1)
        if candidates.size == 0 or np.any(candidates <= 0) or not np.all(np.isfinite(candidates)):
            raise ValueError(f"candidates: expected positive finite periods, found {candidates}")
        costs = np.array([self.cost_and_gradient(np.concatenate([[np.log(c)], self.theta0[1:]]))[0]
                          for c in candidates])
        costs = np.where(np.isfinite(costs), costs, np.inf)
        return float(candidates[int(np.argmin(costs))]), costs

    def with_theta0(self, theta) -> "ReferenceLearningProblem":
        """The same problem with another initial guess (GPs set to ``θ``)."""
        gps = [jax.tree_util.tree_map(np.asarray, gp) for gp in self.unpack(np.asarray(theta))]
        return ReferenceLearningProblem(gps, self.times, self.outputs, self.flatness, self.grid,
                                        y_bounds=self.y_box, x_bounds=self.x_box, u_bounds=self.u_box,
                                        coverage=self.coverage, shared_period=self.shared_period,
                                        margin=self.margin, theta_spread=self.theta_spread)
