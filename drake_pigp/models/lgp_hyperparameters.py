"""Hyperparameters of the Lagrangian GP as one :class:`~drake_pigp.gp.base.Module` tree, and the
data-driven heuristics that give a fit its initial point.

Seed 001 ("L-GP Modeling Framework", "L-GP: Dissipative Extension"). The tree::

    LagrangianGPHyperparameters
    ├── kinetic:     KineticEnergyKernel    factor (REAL), lengthscale     Σ_T = (L∘L)(L∘L)ᵀ, SE in q
    │                | PerEntryKineticEnergyKernel  lengthscale (N(N+1)/2, N): one SE per entry of M
    ├── potential:   PotentialEnergyKernel  variance, lengthscale          σ_G² k_SE(q, q'; ℓ_G)
    ├── elastic:     ElasticEnergyKernel    factor (REAL), lengthscale     (optional) Σ_U, SE in q
    │                | PerEntryElasticEnergyKernel  (the per-entry form of S)
    ├── dissipation: ViscousDissipation | ViscousCoulombDissipation | RayleighDissipation
    │                | BlackBoxDissipation                                 (optional)
    └── noise_tau, noise_acc, m0, discrepancy,                             (each optional)
        discrepancy_low_speed, discrepancy_velocity                        (optional, together)

Its :meth:`~drake_pigp.gp.base.Module.vector_names` (``kinetic.factor[0]``, ``kinetic.lengthscale[1]``,
``potential.variance``, ``dissipation.variance[0]``, ``noise_tau`` ...) are the names that
``fixed`` and ``bounds`` globs of the shared trainer
(:func:`drake_pigp.gp.regression.train_hyperparameters`) refer to; positive leaves are optimised
in log space, the factors ``L`` as they are.

A leaf that is not in the model is absent, not zero: ``noise_acc`` without a prior (``σ_α² m0² I``
would duplicate ``σ_τ² I``) or when it is fixed at 0, ``noise_tau`` fixed at 0, ``m0`` with a prior
(the prior's ``M0(q)`` takes its place). A zero entry of a squared-entry factor ``L`` is
*structural*: ``∂Σ/∂L_ik = 0`` there, so the likelihood's gradient vanishes and training keeps it
(:func:`structural_zeros` tells the restarts to keep it too) — e.g. a diagonal ``Σ_T`` stays diagonal.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from drake_pigp.gp.base import POSITIVE, REAL, Module, check_positive, check_real

__all__ = [
    "LagrangianGPHyperparameters",
    "KineticEnergyKernel", "PotentialEnergyKernel", "ElasticEnergyKernel",
    "PerEntryKineticEnergyKernel", "PerEntryElasticEnergyKernel", "entry_weights",
    "ViscousDissipation", "ViscousCoulombDissipation", "RayleighDissipation", "BlackBoxDissipation",
    "DISSIPATION_MODELS", "KERNEL_FORMS",
    "squared_entry_psd", "factor_from_psd", "factor_bounds", "structural_zeros",
    "initial_inertia_scale", "initial_kinetic_scale", "initial_lengthscales", "residual_scale",
    "initial_dissipation_scale", "coupled_scale_matrix", "initial_hyperparameters",
]


# ---------------------------------------------------------------------------------------------
# matrices from lower-triangular factors
# ---------------------------------------------------------------------------------------------
def _tril_from_vec(vec, N):
    return jnp.zeros((N, N)).at[jnp.tril_indices(N)].set(vec)


def squared_entry_psd(factor, num_dof, *, square_entries=True):
    """``Σ = (L∘L)(L∘L)ᵀ`` from the entries of the lower-triangular ``L`` (row-major ``tril``).

    ``square_entries=True`` (seed 001): PSD with non-negative entries, the energy kernels' scales;
    ``False``: ``LLᵀ`` (the black-box dissipation kernel). Symmetrised, so that it stays exactly
    symmetric after the matrix product.
    """
    L = _tril_from_vec(factor, num_dof)
    if square_entries:
        L = L * L
    S = L @ L.T
    return 0.5 * (S + S.T)


def factor_from_psd(Sigma, *, square_entries=True):
    """Entries of ``L`` with ``(L∘L)(L∘L)ᵀ = Σ`` (``square_entries``) or ``LLᵀ = Σ``, for a ``Σ``
    whose Cholesky factor is entrywise non-negative (``square_entries``) or any PD ``Σ``."""
    Sigma = np.asarray(Sigma, dtype=float)
    C = np.linalg.cholesky(Sigma)
    C = np.sqrt(np.abs(C)) if square_entries else C
    return C[np.tril_indices(Sigma.shape[0])]


def factor_bounds(sigma_diagonal_max, num_dof):
    """Box ``|L_ik| ≤ (hi_i / (i + 1))^(1/4)`` on a squared-entry factor: it gives
    ``Σ_ii = Σ_k L_ik⁴ ≤ (i + 1) b_i⁴ = hi_i`` (sufficient, slightly conservative).

    ``sigma_diagonal_max``: ``hi``, a scalar or (N,). Returns ``(lo, hi)`` arrays over the factor's
    entries, for ``bounds={"kinetic.factor": factor_bounds(hi, N)}`` (likewise ``elastic.factor``,
    ``dissipation.factor`` of the Rayleigh model).
    """
    h = np.broadcast_to(np.asarray(sigma_diagonal_max, dtype=float), (num_dof,))
    if not np.all(np.isfinite(h) & (h > 0)):
        raise ValueError(f"sigma_diagonal_max: expected a finite value > 0 (scalar or ({num_dof},)), "
                         f"found {sigma_diagonal_max!r}")
    rows = np.tril_indices(num_dof)[0]
    b = (h[rows] / (rows + 1.0)) ** 0.25
    return -b, b


def _factor_arg(factor, owner):
    factor = check_real(factor, "factor", owner)
    m = factor.shape[0] if factor.ndim == 1 else -1
    N = int(round((np.sqrt(8 * m + 1) - 1) / 2)) if m > 0 else 0
    if factor.ndim != 1 or N * (N + 1) // 2 != m:
        raise ValueError(f"{owner}: factor must hold the N(N+1)/2 lower-triangular entries of L, "
                         f"found shape {tuple(factor.shape)}")
    return factor, N


# ---------------------------------------------------------------------------------------------
# energy kernels
# ---------------------------------------------------------------------------------------------
class _MatrixSEKernel(Module):
    """A symmetric matrix GP ``Σ ∘ k_SE(q, q'; ℓ)`` with ``Σ = (L∘L)(L∘L)ᵀ`` (squared-entry factor).

    Args:
      factor: the ``N(N+1)/2`` entries of ``L`` (``np.tril_indices`` order); see :meth:`from_sigma`.
      lengthscale: ``ℓ`` (N,), the ARD SE lengthscales.
    """

    _hyper = ("factor", "lengthscale")
    _transforms = {"factor": REAL, "lengthscale": POSITIVE}
    square_entries = True
    per_entry = False  # one SE shared by all entries (the per-entry form: _PerEntryMatrixSEKernel)

    def __init__(self, factor, lengthscale):
        factor, N = _factor_arg(factor, type(self).__name__)
        lengthscale = check_positive(lengthscale, "lengthscale", type(self).__name__)
        if lengthscale.shape != (N,):
            raise ValueError(f"{type(self).__name__}: lengthscale must have shape ({N},), "
                             f"found {tuple(lengthscale.shape)}")
        self._set(factor=factor, lengthscale=lengthscale)

    @classmethod
    def from_sigma(cls, sigma, lengthscale):
        """The kernel with scale matrix ``sigma`` (its squared-entry factor, :func:`factor_from_psd`)."""
        return cls(factor_from_psd(sigma, square_entries=cls.square_entries), lengthscale)

    @property
    def num_dof(self) -> int:
        return self.lengthscale.shape[0]

    @property
    def sigma(self):
        """``Σ`` (N, N)."""
        return squared_entry_psd(self.factor, self.num_dof, square_entries=self.square_entries)

    @property
    def weights(self):
        """``w = 1/ℓ²`` (N,): ``k_SE = exp(-1/2 Σ_k w_k (q_k - q'_k)²)``."""
        return 1.0 / (self.lengthscale * self.lengthscale)


class KineticEnergyKernel(_MatrixSEKernel):
    """Kinetic energy ``T = 1/2 q̇ᵀ M(q) q̇``: ``M`` the symmetric matrix GP ``Σ_T ∘ k_SE(q, q')``
    (seed: ``k_T = 1/4 (q̇∘q̇')ᵀ Θ (q̇∘q̇')``, ``Θ = k_SE Σ_T``, ``Σ_T = (L∘L)(L∘L)ᵀ``)."""


class ElasticEnergyKernel(_MatrixSEKernel):
    """Elastic energy ``U = 1/2 qᵀ S(q) q``: ``S`` the symmetric matrix GP ``Σ_U ∘ k_SE(q, q')``
    (seed: ``k_U = 1/4 (q∘q')ᵀ Θ_U (q∘q')``)."""


def entry_weights(lengthscale, num_dof):
    """``W[b, c, m] = 1/ℓ_{bc,m}²`` (N, N, N), symmetric in ``(b, c)``, from per-entry lengthscales
    ``ℓ`` (N(N+1)/2, N) in ``np.tril_indices(N)`` order of the entries ``(b, c)``, ``b ≥ c``."""
    rows, cols = np.tril_indices(num_dof)
    w = 1.0 / (lengthscale * lengthscale)
    W = jnp.zeros((num_dof, num_dof, num_dof)).at[rows, cols].set(w)
    return W.at[cols, rows].set(w)


class _PerEntryMatrixSEKernel(_MatrixSEKernel):
    """The seed's per-entry form of a symmetric matrix GP ``H(q)`` (seed 001, "L-GP Modeling
    Framework": ``h_knm(q) ~ GP(η_knm, θ_knm)``): every entry ``H_bc`` (``b ≥ c``; ``H_cb ≡ H_bc``)
    is an independent GP with its *own* SE kernel,
    ``θ_bc(q, q') = Σ_bc exp(-1/2 Σ_m w_bc,m (q_m - q'_m)²)``, ``w_bc = 1/ℓ_bc²``.

    The variances ``Σ = RᵀR``, ``R = (L∘L)ᵀ`` (the Cholesky-decomposed scale, as in the shared
    form) so that ``Θ(q, q) = Σ`` is PSD with non-negative entries and each ``θ_bc`` a valid SE
    kernel; the matrix kernel of the energy is ``Θ(q, q') = Σ ∘ [k_SE(q, q'; ℓ_bc)]_bc``. With all
    ``ℓ_bc`` equal it is exactly the shared form (:class:`KineticEnergyKernel`).

    Args:
      factor: the ``N(N+1)/2`` entries of ``L`` (``np.tril_indices`` order), as the shared form.
      lengthscale: ``ℓ`` (N(N+1)/2, N): row ``p`` holds the ARD lengthscales of the entry
        ``np.tril_indices(N)[p]``; or (N,), repeated for every entry (the shared form's point).
    """

    per_entry = True

    def __init__(self, factor, lengthscale):
        factor, N = _factor_arg(factor, type(self).__name__)
        lengthscale = check_positive(lengthscale, "lengthscale", type(self).__name__)
        m = N * (N + 1) // 2
        if lengthscale.shape == (N,):
            lengthscale = jnp.broadcast_to(lengthscale, (m, N))
        if lengthscale.shape != (m, N):
            raise ValueError(f"{type(self).__name__}: lengthscale must have shape ({m}, {N}) (one row per "
                             f"entry of the lower triangle) or ({N},), found {tuple(lengthscale.shape)}")
        self._set(factor=factor, lengthscale=jnp.asarray(lengthscale))

    @classmethod
    def from_shared(cls, kernel):
        """The per-entry kernel equal to a shared-form ``kernel`` (every entry its lengthscales)."""
        return cls(kernel.factor, kernel.lengthscale)

    @property
    def num_dof(self) -> int:
        return self.lengthscale.shape[1]

    @property
    def weights(self):
        """``W[b, c, m] = 1/ℓ_bc,m²`` (N, N, N), symmetric in ``(b, c)`` (:func:`entry_weights`)."""
        return entry_weights(self.lengthscale, self.num_dof)


class PerEntryKineticEnergyKernel(_PerEntryMatrixSEKernel, KineticEnergyKernel):
    """Kinetic energy ``T = 1/2 q̇ᵀ M(q) q̇`` with the per-entry matrix kernel: each ``M_bc`` its own
    SE lengthscales (:class:`_PerEntryMatrixSEKernel`)."""


class PerEntryElasticEnergyKernel(_PerEntryMatrixSEKernel, ElasticEnergyKernel):
    """Elastic energy ``U = 1/2 qᵀ S(q) q`` with the per-entry matrix kernel: each ``S_bc`` its own
    SE lengthscales (:class:`_PerEntryMatrixSEKernel`)."""


class PotentialEnergyKernel(Module):
    """Potential energy ``G(q) ~ GP(m_G, σ_G² k_SE(q, q'; ℓ_G))``.

    Args:
      variance: ``σ_G²`` (scalar).
      lengthscale: ``ℓ_G`` (N,).
    """

    _hyper = ("variance", "lengthscale")

    def __init__(self, variance, lengthscale):
        self._set(variance=check_positive(variance, "variance", "PotentialEnergyKernel"),
                  lengthscale=check_positive(lengthscale, "lengthscale", "PotentialEnergyKernel"))
        if self.variance.ndim != 0 or self.lengthscale.ndim != 1:
            raise ValueError(f"PotentialEnergyKernel: expected a scalar variance and an (N,) lengthscale, found "
                             f"shapes {tuple(self.variance.shape)}, {tuple(self.lengthscale.shape)}")

    @property
    def weights(self):
        """``w_G = 1/ℓ_G²`` (N,)."""
        return 1.0 / (self.lengthscale * self.lengthscale)


# ---------------------------------------------------------------------------------------------
# dissipation models (seed "L-GP: Dissipative Extension"); the kernels are in lgp_kernels
# ---------------------------------------------------------------------------------------------
class ViscousDissipation(Module):
    """``τ_f = D_v q̇``, ``D_v = diag(d)``, ``d ~ N(d_0, diag(variance))``."""

    kind = "viscous"
    _hyper = ("variance",)

    def __init__(self, variance):
        self._set(variance=check_positive(variance, "variance", "ViscousDissipation"))


class ViscousCoulombDissipation(Module):
    """``τ_f = D_v q̇ + D_c φ(q̇)``: viscous plus Coulomb friction, ``φ = sign`` or, with a fixed
    ``coulomb_width`` ε > 0 (rad/s, static: a shape, not learned), the smooth ``φ = tanh(q̇ / ε)``.

    Args:
      viscous_variance, coulomb_variance: the prior variances of ``diag D_v``, ``diag D_c`` (N,).
      coulomb_width: ``None`` (sign) or ε > 0.
    """

    kind = "viscous_coulomb"
    _hyper = ("viscous_variance", "coulomb_variance")
    _static = ("coulomb_width",)

    def __init__(self, viscous_variance, coulomb_variance, coulomb_width=None):
        if coulomb_width is not None:
            if not (np.isscalar(coulomb_width) and np.isfinite(coulomb_width) and coulomb_width > 0):
                raise ValueError(f"coulomb_width: expected a positive finite velocity (rad/s), found "
                                 f"{coulomb_width!r}")
            coulomb_width = float(coulomb_width)
        self._set(viscous_variance=check_positive(viscous_variance, "viscous_variance", "ViscousCoulombDissipation"),
                  coulomb_variance=check_positive(coulomb_variance, "coulomb_variance", "ViscousCoulombDissipation"),
                  coulomb_width=coulomb_width)

    def coulomb_feature(self, v):
        """``φ(q̇)``: ``tanh(q̇ / ε)`` with a ``coulomb_width``, else ``sign(q̇)`` (JAX)."""
        return jnp.sign(v) if self.coulomb_width is None else jnp.tanh(v / self.coulomb_width)


class RayleighDissipation(_MatrixSEKernel):
    """``R = 1/2 q̇ᵀ D(q) q̇``, ``τ_f = D(q) q̇``: ``D`` a symmetric matrix GP like ``M`` (``Σ_D``, ``ℓ_D``)."""

    kind = "rayleigh"


class BlackBoxDissipation(_MatrixSEKernel):
    """``τ_f`` a GP with kernel ``B ∘ (q̇ q̇'ᵀ) k_SE(q̇, q̇'; ℓ_F)``, ``B = LLᵀ`` (plain factor), so
    ``τ_f(q̇ = 0) = 0``."""

    kind = "black_box"
    square_entries = False


#: The forms of the energies' matrix kernels: one shared SE, or the seed's per-entry SEs.
KERNEL_FORMS = ("shared", "per_entry")

DISSIPATION_MODELS = {m.kind: m for m in (ViscousDissipation, ViscousCoulombDissipation, RayleighDissipation,
                                          BlackBoxDissipation)}


# ---------------------------------------------------------------------------------------------
# the tree
# ---------------------------------------------------------------------------------------------
class LagrangianGPHyperparameters(Module):
    """Every hyperparameter of a Lagrangian GP (module docstring).

    Args:
      kinetic: :class:`KineticEnergyKernel`.
      potential: :class:`PotentialEnergyKernel`.
      elastic: ``None`` or :class:`ElasticEnergyKernel`.
      dissipation: ``None`` or one of :data:`DISSIPATION_MODELS`' classes.
      noise_tau: ``σ_τ`` [N·m] of the torque noise ``σ_τ² I``; ``None`` (or 0): none.
      noise_acc: ``σ_α`` [rad/s²] of the acceleration noise ``σ_α² M0 M0ᵀ``; ``None`` (or 0): none.
      m0: the scale of the prior mass matrix ``M0 = m0 I`` of a model without a prior; ``None`` with one.
      discrepancy: ``δ`` [N·m] (N,) of a per-joint model-discrepancy term ``δ(x) ~ N(0, diag δ²)``,
        independent between samples, that is part of the *torque* (what the model class lacks, e.g.
        a friction law it cannot represent), not of the measurement: it enters the training Gram
        like ``σ_τ² I`` (:meth:`noise_blocks`) and, unlike the noise, the predictive covariance of
        the torque (:meth:`discrepancy_covariance`). Its likelihood is that of a per-joint noise, so
        learn it with ``noise_tau`` fixed at the sensor's specification, or choose it on validation
        data (:func:`.lgp_fit.select_discrepancy_by_validation`). ``None``: none.
      discrepancy_low_speed, discrepancy_velocity: ``δ_s`` [N·m] and ``v_δ`` [rad/s] (N,) each, of a
        state-dependent discrepancy concentrated at low joint speed (:meth:`discrepancy_variance`)::

            δ_j(q̇_j)² = δ_j² + δ_s,j² exp(-q̇_j² / (2 v_δ,j²))

        The friction misfit of a viscous-Coulomb model is largest where a joint reverses: the
        Stribeck peak and the pre-sliding regime of a drive sit at ``|q̇_j|`` below a few 0.1 rad/s
        (Olsson et al. 1998, "Friction models and friction compensation"), and a constant ``δ`` is
        then too large at speed and too small near reversals (:mod:`benchmarks.calibration`).
        Independent between samples like ``δ``. Both or neither; they need ``discrepancy``.
        ``None``: the constant ``δ``.
    """

    def __init__(self, kinetic, potential, *, elastic=None, dissipation=None, noise_tau=None, noise_acc=None,
                 m0=None, discrepancy=None, discrepancy_low_speed=None, discrepancy_velocity=None):
        if not isinstance(kinetic, KineticEnergyKernel):
            raise TypeError(f"kinetic: expected a KineticEnergyKernel, found {type(kinetic).__name__}")
        if not isinstance(potential, PotentialEnergyKernel):
            raise TypeError(f"potential: expected a PotentialEnergyKernel, found {type(potential).__name__}")
        if elastic is not None and not isinstance(elastic, ElasticEnergyKernel):
            raise TypeError(f"elastic: expected None or an ElasticEnergyKernel, found {type(elastic).__name__}")
        if dissipation is not None and type(dissipation) not in DISSIPATION_MODELS.values():
            raise TypeError(f"dissipation: expected None or one of {[c.__name__ for c in DISSIPATION_MODELS.values()]}, "
                            f"found {type(dissipation).__name__}")
        children = ("kinetic", "potential") + (("elastic",) if elastic is not None else ()) + (
            ("dissipation",) if dissipation is not None else ())
        values = {"kinetic": kinetic, "potential": potential, "elastic": elastic, "dissipation": dissipation}
        hyper = []
        for name, value in (("noise_tau", noise_tau), ("noise_acc", noise_acc), ("m0", m0)):
            if value is not None:
                value = check_positive(value, name, "LagrangianGPHyperparameters", allow_zero=name != "m0")
                if name != "m0" and float(value) == 0.0:
                    value = None  # a zero noise is no noise term (log 0 has no unconstrained value)
            values[name] = value
            if value is not None:
                hyper.append(name)
        if discrepancy is not None:
            discrepancy = check_positive(discrepancy, "discrepancy", "LagrangianGPHyperparameters")
            if discrepancy.shape != (kinetic.num_dof,):
                raise ValueError(f"discrepancy: expected shape ({kinetic.num_dof},) (one std per joint), found "
                                 f"{tuple(discrepancy.shape)}")
            hyper.append("discrepancy")
        values["discrepancy"] = discrepancy
        if (discrepancy_low_speed is None) != (discrepancy_velocity is None):
            raise ValueError("discrepancy_low_speed, discrepancy_velocity: expected both or neither, found "
                             f"{discrepancy_low_speed!r} and {discrepancy_velocity!r}")
        if discrepancy_low_speed is not None and discrepancy is None:
            raise ValueError("discrepancy_low_speed: expected a model with a constant discrepancy too, "
                             "found discrepancy=None")
        for name, value in (("discrepancy_low_speed", discrepancy_low_speed),
                            ("discrepancy_velocity", discrepancy_velocity)):
            if value is not None:
                value = check_positive(value, name, "LagrangianGPHyperparameters")
                if value.shape != (kinetic.num_dof,):
                    raise ValueError(f"{name}: expected shape ({kinetic.num_dof},) (one per joint), found "
                                     f"{tuple(value.shape)}")
                hyper.append(name)
            values[name] = value
        self._set(**values)
        self._set(_instance_leaves=(children, tuple(hyper)))

    @property
    def num_dof(self) -> int:
        return self.kinetic.num_dof

    @property
    def dissipation_kind(self):
        """``None`` or the dissipation's ``kind`` (``"viscous"``, ``"viscous_coulomb"``, ...)."""
        return None if self.dissipation is None else self.dissipation.kind

    def noise_blocks(self, M0, v=None):
        """Per-sample noise ``σ_τ² I + σ_α² M0 M0ᵀ + diag δ(q̇)²`` (n, N, N) for the prior masses ``M0``
        (n, N, N) at samples with velocities ``v`` (n, N); ``v`` is needed with a state-dependent
        discrepancy only (:meth:`discrepancy_variance`)."""
        N = M0.shape[-1]
        if self.noise_tau is None:
            out = jnp.zeros(M0.shape)
        else:
            out = jnp.broadcast_to(self.noise_tau ** 2 * jnp.eye(N), M0.shape)
        if self.noise_acc is not None:
            out = out + self.noise_acc ** 2 * jnp.einsum("nij,nkj->nik", M0, M0)
        if self.discrepancy is not None:
            out = out + self.discrepancy_covariance(v)
        return out

    @property
    def state_dependent_discrepancy(self) -> bool:
        """Whether the discrepancy depends on the joint velocities (``discrepancy_low_speed``)."""
        return self.discrepancy_low_speed is not None

    def discrepancy_variance(self, v=None):
        """``δ_j(q̇_j)²`` [N²·m²] (..., N): ``δ_j² + δ_s,j² exp(-q̇_j² / (2 v_δ,j²))``, the second term
        with ``discrepancy_low_speed`` only (``v`` (..., N) is then required); zeros without a
        discrepancy. JAX, traceable."""
        N = self.num_dof
        if self.discrepancy is None:
            return jnp.zeros(N) if v is None else jnp.zeros(jnp.shape(v))
        d2 = self.discrepancy ** 2
        if self.discrepancy_low_speed is None:
            return d2 if v is None else jnp.broadcast_to(d2, jnp.shape(v))
        if v is None:
            raise ValueError("v: the model's discrepancy depends on the joint velocities "
                             "(discrepancy_low_speed); expected (..., N) velocities, found None")
        if tuple(jnp.shape(v))[-1:] != (N,):
            raise ValueError(f"v: expected (..., {N}) velocities, found shape {tuple(jnp.shape(v))}")
        return d2 + self.discrepancy_low_speed ** 2 * jnp.exp(-0.5 * (v / self.discrepancy_velocity) ** 2)

    def discrepancy_covariance(self, v=None):
        """``diag δ(q̇)²`` (N, N), or (..., N, N) at velocities ``v`` (..., N), of the model-discrepancy
        term: what the predictive covariance of the torque adds to the posterior of the Lagrangian
        part (zeros without one; :meth:`discrepancy_variance`)."""
        d2 = self.discrepancy_variance(v)
        return d2[..., :, None] * jnp.eye(self.num_dof)

    def replace(self, **changes):
        """A copy with some parts replaced, e.g. ``hp.replace(kinetic=KineticEnergyKernel.from_sigma(S, ell))``
        or ``hp.replace(noise_acc=None)``; built by the constructor, so adding or removing an optional
        part changes the tree (and its ``vector_names``)."""
        parts = {k: getattr(self, k) for k in ("kinetic", "potential", "elastic", "dissipation", "noise_tau",
                                                "noise_acc", "m0", "discrepancy", "discrepancy_low_speed",
                                                "discrepancy_velocity")}
        unknown = set(changes) - set(parts)
        if unknown:
            raise AttributeError(f"LagrangianGPHyperparameters has no part {sorted(unknown)}; expected some of {list(parts)}")
        parts.update(changes)
        return LagrangianGPHyperparameters(parts.pop("kinetic"), parts.pop("potential"), **parts)

    def __getattr__(self, name):  # optional leaves/children read as None when absent
        if name in ("elastic", "dissipation", "noise_tau", "noise_acc", "m0", "discrepancy", "discrepancy_low_speed",
                    "discrepancy_velocity"):
            return None
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")


def structural_zeros(hyperparameters) -> np.ndarray:
    """Mask over ``hyperparameters.to_vector()``: True at the zero entries of squared-entry factors
    (``Σ = (L∘L)(L∘L)ᵀ``: zero gradient, kept by training; restarts must not perturb them)."""
    mask = []
    for name, _, shape in hyperparameters.parameter_specs():
        owner = hyperparameters
        for part in name.split(".")[:-1]:
            owner = getattr(owner, part)
        leaf = np.asarray(getattr(owner, name.split(".")[-1])).ravel()
        squared = name.endswith(".factor") and getattr(owner, "square_entries", False)
        mask.append(leaf == 0.0 if squared else np.zeros(leaf.size, dtype=bool))
    return np.concatenate(mask) if mask else np.zeros(0, dtype=bool)


# ---------------------------------------------------------------------------------------------
# data-driven initial values (each heuristic a named function)
# ---------------------------------------------------------------------------------------------
def initial_inertia_scale(tau, vdot):
    """``m0`` of ``M0 = m0 I`` without a prior: the median over joints of ``|Σ_i τ_ia q̈_ia / Σ_i q̈_ia²|``
    (the least-squares inertia of each joint alone), clipped to ``[1e-2, 1e3]``; 1 if ``q̈ ≈ 0``."""
    num = np.sum(tau * vdot, axis=0)
    den = np.sum(vdot * vdot, axis=0) + 1e-12
    return float(np.clip(np.median(np.abs(num / den)), 1e-2, 1e3)) if np.any(den > 1e-9) else 1.0


def initial_kinetic_scale(M0):
    """Scale of ``Σ_T``'s entries: half the mean diagonal of the prior's ``M0(q_i)`` (n, N, N) — the
    GP corrects the prior's inertia by a fraction of it."""
    return 0.5 * float(np.mean(np.abs(np.diagonal(M0, axis1=1, axis2=2))))


def initial_lengthscales(q):
    """SE lengthscales ``1.5 std(q)`` per joint, the std clipped to ``[0.3, 3]`` rad."""
    return 1.5 * np.clip(np.std(q, axis=0), 0.3, 3.0)


def residual_scale(residual):
    """``std`` of the torque residual ``τ - m_τ`` (plus 1e-6): the scale of what the GP must explain."""
    return float(np.std(residual)) + 1e-6


def initial_dissipation_scale(res_std, v):
    """Scale of a damping coefficient: ``res_std / (2 mean std(q̇))`` (std(q̇) at least 1e-3)."""
    v_std = np.clip(np.std(v, axis=0), 1e-3, None)
    return 0.5 * res_std / float(np.mean(v_std))


def coupled_scale_matrix(scale, num_dof):
    """``scale² (I + 11ᵀ) / 2``: variances ``scale²``, correlation 1/2 between joints (a full factor)."""
    return scale ** 2 * (0.5 * np.eye(num_dof) + 0.5 * np.ones((num_dof, num_dof)))


def initial_hyperparameters(q, v, vdot, residual, *, M0=None, dissipation=None, elastic=False, coulomb_width=None,
                            torque_noise=None, accel_noise=None, kernel_form="shared", discrepancy=None):
    """The data-driven initial point of a fit.

    Args:
      q, v, vdot: (n, N) samples.
      residual: ``τ - m_τ`` (n, N), the torque minus the prior's mean (``τ`` itself without a prior).
      M0: the prior's mass matrices at the samples (n, N, N), or ``None`` for a model without a prior
        (then ``m0`` is learned, initialised by :func:`initial_inertia_scale`, and ``residual`` is
        taken as ``τ - m0 q̈``).
      dissipation: one of ``None, "viscous", "viscous_coulomb", "rayleigh", "black_box"``.
      elastic: include the elastic energy kernel.
      coulomb_width: the fixed ε of a ``"viscous_coulomb"`` model's ``tanh(q̇/ε)`` (None: sign).
      torque_noise, accel_noise: fixed values of ``σ_τ``, ``σ_α`` (None: an initial value to learn).
      kernel_form: ``"shared"`` (one SE per energy, scaled by a constant PSD matrix) or
        ``"per_entry"`` (the seed's per-entry SE kernels of ``M`` and ``S``,
        :class:`PerEntryKineticEnergyKernel`, started at the shared form's point).
      discrepancy: ``None`` (no model-discrepancy term) or the initial ``δ`` [N·m] of the per-joint
        discrepancy (scalar or (N,); ``"auto"``: :func:`initial_discrepancy`).

    Every value comes from one of the named heuristics of this module.
    """
    q, v, vdot, residual = (np.asarray(x, dtype=float) for x in (q, v, vdot, residual))
    N = q.shape[1]
    if kernel_form not in KERNEL_FORMS:
        raise ValueError(f"kernel_form: expected one of {KERNEL_FORMS}, found {kernel_form!r}")
    if dissipation not in (None, *DISSIPATION_MODELS):
        raise ValueError(f"dissipation: expected one of {(None, *DISSIPATION_MODELS)}, found {dissipation!r}")
    if coulomb_width is not None and dissipation != "viscous_coulomb":
        raise ValueError(f"coulomb_width: only for dissipation='viscous_coulomb', found dissipation={dissipation!r}")
    if M0 is None:
        m0 = initial_inertia_scale(residual, vdot)
        residual = residual - m0 * vdot
        scale_M = m0
    else:
        m0, scale_M = None, initial_kinetic_scale(M0)
    res_std = residual_scale(residual)
    lengths = initial_lengthscales(q)
    d_scale = initial_dissipation_scale(res_std, v)
    kinetic = KineticEnergyKernel.from_sigma(coupled_scale_matrix(scale_M, N), lengths)
    potential = PotentialEnergyKernel(4.0 * res_std ** 2, lengths)
    elastic_kernel = None
    if elastic:
        elastic_kernel = ElasticEnergyKernel.from_sigma(
            coupled_scale_matrix(res_std / float(np.mean(np.clip(np.std(q, axis=0), 0.3, 3.0))), N), lengths)
    diss = None
    if dissipation == "viscous":
        diss = ViscousDissipation(np.full(N, d_scale ** 2))
    elif dissipation == "viscous_coulomb":
        diss = ViscousCoulombDissipation(np.full(N, d_scale ** 2), np.full(N, (0.2 * res_std) ** 2), coulomb_width)
    elif dissipation == "rayleigh":
        diss = RayleighDissipation.from_sigma(coupled_scale_matrix(d_scale, N), lengths)
    elif dissipation == "black_box":
        diss = BlackBoxDissipation.from_sigma(d_scale ** 2 * np.eye(N), 2.0 * np.clip(np.std(v, axis=0), 1e-3, None))
    if kernel_form == "per_entry":
        kinetic = PerEntryKineticEnergyKernel.from_shared(kinetic)
        if elastic_kernel is not None:
            elastic_kernel = PerEntryElasticEnergyKernel.from_shared(elastic_kernel)
    noise_tau = 0.1 * res_std if torque_noise is None else torque_noise
    noise_acc = (0.01 if M0 is not None else None) if accel_noise is None else accel_noise
    if isinstance(discrepancy, str):
        if discrepancy != "auto":
            raise ValueError(f"discrepancy: expected None, 'auto' or a std in N·m, found {discrepancy!r}")
        discrepancy = initial_discrepancy(residual)
    if discrepancy is not None:
        discrepancy = np.broadcast_to(np.asarray(discrepancy, dtype=float), (N,)).copy()
    return LagrangianGPHyperparameters(kinetic, potential, elastic=elastic_kernel, dissipation=diss,
                                       noise_tau=noise_tau, noise_acc=noise_acc, m0=m0, discrepancy=discrepancy)


def initial_discrepancy(residual):
    """Initial ``δ`` (N,) of the model-discrepancy term: ``0.1 std`` of each joint's torque residual
    (like ``σ_τ``'s initial value, per joint; at least 1e-6)."""
    return 0.1 * np.std(np.asarray(residual, dtype=float), axis=0) + 1e-6
