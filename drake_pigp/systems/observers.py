"""``MomentumObserver``: generalized-momentum observer of external joint torques (static or Σ-adaptive).

Seed ``001_4e261a0bf7300cac.txt``, "L-GP-based Momentum Observers" (Evangelisti & Hirche,
IEEE T-RO 40, 2024): with the model's momentum ``p = M^(q) v``::

    dp^/dt = tau_m - g^(q) + C^(q, v)^T v - tau^_f(q, v) + r,
    r      = K_O (p - p^),                       p^(0) = p(0),

i.e. ``r = K_O [p - p(0) - ∫ (tau_m + C^T v - g - tau_f + r) dt]``. The continuous state is
``p^`` (N; with the adaptive gain also ``p^_0`` of the static residual, see below). With an exact
model, ``dp/dt = tau_m + tau_ext - g + C^T v - tau_f`` so ``dr/dt = K_O (tau_ext - r)``: a
first-order low pass of the external torque with bandwidth ``K_O``, e.g.
``r(t) = (1 - exp(-K_O t)) tau_ext`` after a step at ``t = 0`` (tested).

**Σ-adaptive gain** (``adaptive=True``). Where the L-GP posterior covariance of the torque
``Σ_τ = model.torque_variance(q, v, vdot^)`` is large, the model error that leaks into ``r``
is large too, so the gain is lowered there::

    K_O(Σ_τ) = K_0 (I + D^-1 Σ_τ D^-1)^-1,   D = diag(σ_ref)

(for ``Σ_τ -> 0`` it is ``K_0``; where the posterior std of joint j is ``σ_ref,j`` its gain is
about halved). ``σ_ref`` (``reference_std``) is a number or (N,) in N m, or ``"auto"`` (default):
per joint, the median *prior* torque std ``sqrt(k_τ,jj)`` of the GP (``torque_prior_variance``,
before any data) over (up to 64 evenly spaced of) the model's training inputs -- the gain is
halved where the posterior is as unsure as the GP was before it saw data, i.e. where the data no
longer inform the model, and it stays near ``K_0`` where they do. (The median *posterior* std at
the training inputs, an earlier choice, is far smaller than the posterior std anywhere off the
training samples, so the gain collapsed there.) The strength of the adaptation is a trade-off,
not a free gain: ``diagrams.momentum_observer --sweep`` measures it. A model without
``torque_variance`` (a parametric ``MultibodyModel``) falls back to the static gain.

*The acceleration at which* ``Σ_τ(q, v, vdot)`` *is evaluated* (``acceleration=``; the slide
leaves it open, and the observer measures no ``vdot``): ``"residual"`` (default) is
``vdot^ = forward_dynamics(q, v, tau_m + r_0)``, where ``r_0 = K_0 (p - p^_0)`` is a static-gain
residual integrated alongside (N more states): it estimates ``tau_ext`` without the adaptive
gain. ``"model"`` is ``forward_dynamics(q, v, tau_m)``: during a contact the controller's
reaction in ``tau_m`` then reads as a phantom acceleration ``~ M^-1 tau_ext`` (large on light
distal links) and ``Σ_τ``, which grows with ``vdot^2`` through ``M^``'s uncertainty, lowers the
gain exactly during contacts. Using the adaptive ``r`` itself would close a loop (a low gain holds
a wrong ``r``, which keeps ``vdot^`` and ``Σ_τ`` high); ``r_0`` does not depend on the adaptive
gain. ``vdot^`` carries the measurement noise of ``tau_m`` and ``r_0`` through ``M^^-1`` (on
light distal links the gain then chatters from one update to the next); with
``acceleration_time_constant=tau`` (s) ``Σ_τ`` is evaluated at the first-order filtered
``a_k = a_{k-1} + (1 - exp(-T / tau)) (vdot^_k - a_{k-1})`` (a discrete state, started at the
first update's ``vdot^``; None, the default: ``vdot^`` itself).

**Contact test** (``residual_covariance=C_0``, with ``adaptive=True``). Lowering the gain where
``Σ_τ`` is high also delays the response to a contact, which pushes the arm to high-``Σ_τ`` states
(large accelerations, off the data). With ``C_0``, the spread of the static residual ``r_0`` on
contact-free motion (calibrated on a contact-free record, N m^2; a diagonal mean square, bias
included, is the robust choice: a full sample covariance of a short, autocorrelated record has
ill-determined small eigenvalues; :func:`drake_pigp.models.observer_calibration.contact_free_second_moment`
computes it and :func:`drake_pigp.systems.replay.contact_free_residual_covariance` calibrates it on a
record), every gain update tests whether ``r_0`` is explained by the
model's uncertainty::

    d^2 = r_0^T (Σ_τ + C_0)^-1 r_0 > chi2_N(contact_confidence)    (default 0.999)

If so (a contact: a residual the GP's posterior and the contact-free spread do not explain), the
gain is ``K_0`` and ``r`` joins ``r_0`` (the offset is set so that ``r = r_0``; from then on both
obey ``dr/dt = K_0 (dp/dt - dp^/dt)`` and stay equal) until ``d^2`` falls below
``chi2_N(release_confidence)`` (default 0.5, the median without contact: a hysteresis, so ``r``
is not left holding a threshold-sized residual after a release); else the Σ-adaptive gain
above, with the continuous offset. With ``contact_gain=K_c`` the gain during a detected contact
is ``K_c`` instead of ``K_0``: ``r`` joins ``r_0`` at the onset and then follows
``dr/dt = K_c (dp/dt - dp^/dt)`` (faster than ``r_0``, which keeps ``K_0`` so that the test's
statistics do not change). This is a Kalman-Bucy reading of the gain: for a random-walk
``tau_ext`` of intensity ``Q`` seen through a residual with noise intensity ``R``, the stationary
gain is ``sqrt(Q / R)``: it falls where ``R`` grows with ``Σ_τ`` (as the law above does, which
falls as ``1 / R`` rather than ``1 / sqrt(R)``), and it is high where ``Q`` is, while a contact
changes ``tau_ext``, and low in free motion. The output ``"contact"`` is the test's verdict (1 or
0). With ``reference_std="residual"`` the adaptive gain's ``σ_ref`` is ``sqrt(diag C_0)``: the
gain is halved where the posterior std reaches the contact-free residual's spread.

*Time-varying gain* (our reading of the slide's ``dr/dt = K_O(Σ_τ)(dp/dt - dp^/dt)``, which has the
unmeasured ``dp/dt``): the adaptive gain is sample-and-hold, updated every
``gain_update_period`` (default 10 ms) from the inputs, and ``r`` carries an offset ``o``::

    r = K_k (p - p^) - o,    at each update  o <- o + (K_{k+1} - K_k)(p - p^),

so between updates ``dr/dt = K_k (dp/dt - dp^/dt)`` and across an update ``r`` is continuous:
exactly the slide's law integrated with a piecewise-constant ``K_O``. (The algebraic form
``r = K_O(t)(p - p^)`` would jump by ``ΔK (p - p^)`` at every gain change.) ``K_k`` and ``o`` are
discrete states, so the outputs have no direct feedthrough from ``"tau"``; with an exact model
``dr/dt = K (tau_ext - r)`` still holds between updates, so a constant ``tau_ext`` is recovered.

**Context.** Continuous state ``[p^; p^_0]`` (``p^_0`` only with the static residual); discrete-state
groups, each one quantity: with the adaptive gain ``"gain"`` ``vec(K_k)`` (N*N), ``"offset"`` ``o``
(N), ``"contact"`` (1), ``"filtered_acceleration"`` ``a_k`` (N) and ``"filter_started"`` (1), all
written by the periodic gain update; and the non-finite-input policy's groups (the last finite
``"state"`` and ``"tau"``, the held estimate, ``nonfinite_count``), written by its per-step event.

Ports: inputs ``"state"`` ``[q; v]`` (2N), ``"tau"`` motor torque (N); outputs
``"tau_ext_estimate"`` ``r`` (N), ``"gain"`` (the N diagonal entries of ``K_O`` in use),
``"status"`` ``[nonfinite, count]`` and, with the contact test, ``"contact"`` (1). Non-finite
inputs follow the package's policy (:mod:`drake_pigp.systems._protocol`): ``"tau_ext_estimate"``
holds its last finite value; the momentum integration runs on the last finite ``"state"`` and
``"tau"`` (held in the Context, like a sample-and-hold of the measurement); the gain update is
skipped. Call :meth:`set_initial_state` to start ``p^(0) = p(0)`` when the arm is not at rest.
"""

from __future__ import annotations

import warnings

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from ._protocol import NonFinitePolicy, all_finite, gain_matrix, resolve_model

__all__ = ["MomentumObserver"]


def _training_inputs(model):
    """``(q, v, vdot)`` training inputs of a learned model, or None (for ``reference_std="auto"``).

    A model may provide ``training_inputs()`` (``LagrangianGP`` does).
    """
    fn = getattr(model, "training_inputs", None)
    return fn() if callable(fn) else None


class MomentumObserver(LeafSystem):
    """Generalized-momentum observer (see the module docstring).

    Args:
      model: model protocol with ``mass_matrix``, ``gravity``, ``coriolis_matrix`` (and
        optionally ``dissipation``, ``torque_variance``, ``compile``).
      gain: ``K_0``, a scalar, (N,) diagonal or (N, N) matrix (1/s); kept as the (N, N) ``gain``.
      adaptive: use the Σ-adaptive gain when the model has ``torque_variance``.
      reference_std: ``σ_ref`` in N m for the adaptive gain: ``"auto"`` (default, the median
        prior torque std over the model's training inputs), ``"residual"``, a positive number or
        (N,) array; kept as the (N,) ``reference_std`` (None without the adaptive gain).
      gain_update_period: the adaptive gain's sample-and-hold period in s (default 0.01).
      acceleration: where ``Σ_τ`` is evaluated: ``"residual"`` (default) or ``"model"`` (module
        docstring).
      residual_covariance: ``C_0`` of the contact test (module docstring): the static residual's
        covariance on contact-free motion, (N, N), (N,) variances or a scalar variance (N m^2);
        None (default): no test.
      contact_confidence: the test's chi-square confidence level in (0, 1) (default 0.999).
      release_confidence: the level below which a detected contact ends (default 0.5, at most
        ``contact_confidence``).
      contact_gain: the gain during a detected contact, as ``gain`` (1/s); None (default): ``K_0``.
      acceleration_time_constant: time constant (s) of the filter of the acceleration at which
        ``Σ_τ`` is evaluated (module docstring); None (default): no filter.
    """

    def __init__(self, model, gain, adaptive=False, *, reference_std="auto", gain_update_period=0.01,
                 acceleration="residual", residual_covariance=None, contact_confidence=0.999,
                 release_confidence=0.5, contact_gain=None, acceleration_time_constant=None):
        super().__init__()
        self._evaluator, n = resolve_model(model, required=("mass_matrix", "gravity",
                                                            "coriolis_matrix"))
        self.model = model
        self._n = n
        self.gain = gain_matrix(gain, n, "gain")
        if not np.all(np.linalg.eigvals(self.gain).real > 0):
            raise ValueError(f"gain: expected a positive definite K_O, found eigenvalues "
                             f"{np.linalg.eigvals(self.gain)}")
        self._variance = getattr(self._evaluator, "torque_variance", None)
        if self._variance is None:
            self._variance = getattr(model, "torque_variance", None)
        if adaptive and self._variance is None:
            warnings.warn(f"MomentumObserver: {type(model).__name__} has no torque_variance; "
                          "adaptive=True falls back to the static gain", stacklevel=2)
        self.adaptive = bool(adaptive) and self._variance is not None
        self.residual_covariance = None
        self.contact_confidence, self.release_confidence = float(contact_confidence), float(release_confidence)
        if residual_covariance is not None:
            if not self.adaptive:
                raise ValueError("residual_covariance: the contact test needs adaptive=True and a model "
                                 "with torque_variance")
            self.residual_covariance = self._covariance(residual_covariance)
            if not 0.0 < contact_confidence < 1.0:
                raise ValueError(f"contact_confidence: expected a level in (0, 1), found {contact_confidence}")
            if not 0.0 < release_confidence <= contact_confidence:
                raise ValueError(f"release_confidence: expected a level in (0, contact_confidence = "
                                 f"{contact_confidence}], found {release_confidence}")
            from scipy.stats import chi2
            self.contact_threshold = float(chi2.ppf(contact_confidence, n))
            self.release_threshold = float(chi2.ppf(release_confidence, n))
        self.contact_gain = self.gain  # the gain while the contact test holds
        if contact_gain is not None:
            if self.residual_covariance is None:
                raise ValueError("contact_gain: the gain during a detected contact needs the contact test "
                                 "(residual_covariance)")
            self.contact_gain = gain_matrix(contact_gain, n, "contact_gain")
            if not np.all(np.linalg.eigvals(self.contact_gain).real > 0):
                raise ValueError(f"contact_gain: expected a positive definite gain, found eigenvalues "
                                 f"{np.linalg.eigvals(self.contact_gain)}")
        self.reference_std = None
        if self.adaptive:
            self.reference_std = self._reference_std(model, reference_std)
            self._inv_ref = 1.0 / self.reference_std
        self._dissipation = getattr(self._evaluator, "dissipation", None)
        if acceleration not in ("residual", "model"):
            raise ValueError(f"acceleration: expected 'residual' or 'model', found {acceleration!r}")
        # the static-gain residual r_0 for the acceleration estimate: states p^_0 after p^
        self._with_r0 = self.adaptive and (acceleration == "residual" or self.residual_covariance is not None)
        self.acceleration = acceleration
        tc = acceleration_time_constant
        if tc is not None and not (np.isfinite(float(tc)) and float(tc) > 0):
            raise ValueError(f"acceleration_time_constant: expected a positive time constant (s) or None, "
                             f"found {tc}")
        self.acceleration_time_constant = None if tc is None else float(tc)
        self.gain_update_period = None

        self.DeclareContinuousState(2 * n if self._with_r0 else n)
        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._tau_port = self.DeclareVectorInputPort("tau", n)
        self._gain_groups = None  # (gain, offset) discrete-state indices, with the adaptive gain
        if self.adaptive:
            period = float(gain_update_period) if gain_update_period is not None else float("nan")
            if not (np.isfinite(period) and period > 0):
                raise ValueError(f"gain_update_period: expected a positive period (s), found {gain_update_period}")
            self.gain_update_period = period
            # smoothing of vdot^ between updates: a <- a + alpha (vdot^ - a), alpha = 1 - exp(-T / tau)
            self._alpha = 1.0 if self.acceleration_time_constant is None else \
                float(1.0 - np.exp(-period / self.acceleration_time_constant))
            self._gain_index = self.DeclareDiscreteState(self.gain.reshape(-1))     # vec(K_k)
            self._offset_index = self.DeclareDiscreteState(np.zeros(n))            # o
            self._contact_index = self.DeclareDiscreteState(np.zeros(1))           # the test's verdict
            self._filtered_index = self.DeclareDiscreteState(np.zeros(n))          # a_k
            self._started_index = self.DeclareDiscreteState(np.zeros(1))           # a_k started
            self._gain_groups = (self._gain_index, self._offset_index)
            self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update_gain)
        gain_tickets = ({self.discrete_state_ticket(i) for i in self._gain_groups}
                        if self._gain_groups else set())

        # the non-finite-input policy: the last finite inputs (for the derivatives) and estimate
        self._policy = NonFinitePolicy(self, [self._state_port, self._tau_port])
        self._estimate = self._policy.hold("tau_ext_estimate", n, self._residual, inputs=[self._state_port],
                                           prerequisites={self.xc_ticket()} | gain_tickets)
        self.DeclareVectorOutputPort("tau_ext_estimate", n, self._calc_estimate,
                                     prerequisites_of_calc=self._estimate.tickets)
        self.DeclareVectorOutputPort("gain", n, self._calc_gain,
                                     prerequisites_of_calc=gain_tickets or {self.nothing_ticket()})
        if self.residual_covariance is not None:
            self.DeclareVectorOutputPort("contact", 1, self._calc_contact,
                                         prerequisites_of_calc={self.discrete_state_ticket(self._contact_index)})
        self._policy.declare_status_port()

    def _covariance(self, value):
        n = self._n
        C = np.asarray(value, dtype=float)
        if C.ndim == 0 or C.shape == (n,):
            C = np.diag(np.broadcast_to(C, (n,)))
        if C.shape != (n, n) or not np.all(np.isfinite(C)) or not np.allclose(C, C.T) \
                or np.linalg.eigvalsh(C).min() <= 0:
            raise ValueError(f"residual_covariance: expected a symmetric positive definite ({n}, {n}) matrix, "
                             f"({n},) variances or a positive scalar (N m^2), found {np.asarray(value)!r}")
        return C

    def _reference_std(self, model, reference_std):
        n = self._n
        if isinstance(reference_std, str) and reference_std == "residual":
            if self.residual_covariance is None:
                raise ValueError("reference_std='residual' needs residual_covariance")
            return np.sqrt(np.diag(self.residual_covariance))
        if isinstance(reference_std, str):  # "auto"
            if reference_std != "auto":
                raise ValueError(f"reference_std: expected 'auto', 'residual', a number or ({n},) N m, "
                                 f"found {reference_std!r}")
            data = _training_inputs(model)
            prior = getattr(self._evaluator, "torque_prior_variance", None) or \
                getattr(model, "torque_prior_variance", None)
            if data is None or prior is None:
                raise ValueError(f"reference_std='auto': {type(model).__name__} exposes no training inputs "
                                 "(training_inputs() or a LagrangianGP) or no torque_prior_variance; "
                                 "pass a number in N m")
            q, v, vdot = (np.asarray(x, dtype=float).reshape(-1, n) for x in data)
            idx = np.unique(np.linspace(0, len(q) - 1, min(64, len(q))).round().astype(int))
            sigma = np.stack([np.asarray(prior(q[i], v[i], vdot[i]), dtype=float).reshape(n, n) for i in idx])
            std = np.median(np.sqrt(np.clip(np.diagonal(sigma, axis1=1, axis2=2), 0.0, None)), axis=0)
            if not np.all(np.isfinite(std) & (std > 0)):
                raise ValueError(f"reference_std='auto': the model's prior torque std at its training inputs is "
                                 f"{std}; pass a positive number in N m")
            return std
        std = np.broadcast_to(np.asarray(reference_std, dtype=float), (n,)).copy() \
            if np.ndim(reference_std) in (0, 1) and np.size(reference_std) in (1, n) else None
        if std is None or not np.all(np.isfinite(std) & (std > 0)):
            raise ValueError(f"reference_std: expected a positive finite std (N m), scalar or ({n},), "
                             f"found {reference_std!r}")
        return std

    @property
    def num_dof(self):
        return self._n

    def nonfinite_count(self, context):
        """The steps with a non-finite input so far in this system's ``context``."""
        return self._policy.count(context)

    def set_initial_state(self, context, x0):
        """Set ``p^(0) = M^(q0) v0`` in this observer's ``context`` (so ``r(0) = 0``)."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (2 * self._n,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0: expected finite shape ({2 * self._n},), found {x0.shape}")
        p0 = self._evaluator.mass_matrix(x0[:self._n]) @ x0[self._n:]
        context.SetContinuousState(np.r_[p0, p0] if self._with_r0 else p0)

    # --- the observer --------------------------------------------------------------------
    def gain_matrix(self, x, tau_m, tau_ext_estimate=None):
        """``K_O`` (N, N) at state ``x`` and motor torque ``tau_m`` (``K_0`` when not adaptive);
        ``Σ_τ`` at ``vdot^ = forward_dynamics(q, v, tau_m + tau_ext_estimate)`` (default 0)."""
        if not self.adaptive:
            return self.gain
        return self._adaptive_gain(self._torque_covariance(x, tau_m, tau_ext_estimate))

    def _acceleration(self, x, tau_m, tau_ext_estimate=None):
        """``vdot^ = forward_dynamics(q, v, tau_m + tau_ext_estimate)``."""
        n = self._n
        tau = tau_m if tau_ext_estimate is None else tau_m + tau_ext_estimate
        return np.asarray(self._evaluator.forward_dynamics(x[:n], x[n:], tau), dtype=float)

    def _torque_covariance(self, x, tau_m, tau_ext_estimate=None, vdot=None):
        """``Σ_τ(q, v, vdot^)`` at ``vdot`` or, if None, at :meth:`_acceleration`."""
        n = self._n
        if vdot is None:
            vdot = self._acceleration(x, tau_m, tau_ext_estimate)
        return np.asarray(self._variance(x[:n], x[n:], vdot), dtype=float).reshape(n, n)

    def _adaptive_gain(self, sigma):
        """``K_0 (I + D^-1 Σ_τ D^-1)^-1``."""
        scaled = self._inv_ref[:, None] * sigma * self._inv_ref[None, :]
        return self.gain @ np.linalg.inv(np.eye(self._n) + scaled)

    def contact_statistic(self, sigma, static_residual):
        """``d^2 = r_0^T (Σ_τ + C_0)^-1 r_0`` of the contact test."""
        return float(static_residual @ np.linalg.solve(sigma + self.residual_covariance, static_residual))

    def _held(self, context):
        """``(K_O, offset)`` in use: ``(K_0, 0)``, or the held adaptive gain and its offset."""
        if not self.adaptive:
            return self.gain, 0.0
        n = self._n
        return (context.get_discrete_state(self._gain_index).get_value().reshape(n, n),
                context.get_discrete_state(self._offset_index).get_value())

    def _momentum_errors(self, context, x):
        """``p - p^`` and, with the static residual, ``p - p^_0`` (else None)."""
        n = self._n
        z = context.get_continuous_state_vector().CopyToVector()
        p = self._evaluator.mass_matrix(x[:n]) @ x[n:]
        return p - z[:n], (p - z[n:] if self._with_r0 else None)

    def _residual(self, context, x):
        K, offset = self._held(context)
        return K @ self._momentum_errors(context, x)[0] - offset

    def _in_contact(self, context):
        """The contact test's last verdict (a discrete state)."""
        return context.get_discrete_state(self._contact_index).get_value()[0] > 0.5

    def _update_gain(self, context, discrete_state):
        x, tau = self._state_port.Eval(context), self._tau_port.Eval(context)
        if not all_finite(x, tau):  # the non-finite-input policy: the gain and its states hold
            return EventStatus.DidNothing()
        K_old, offset = self._held(context)
        error, error0 = self._momentum_errors(context, x)
        r0 = None if error0 is None else self.gain @ error0
        vdot = self._acceleration(x, tau, r0 if self.acceleration == "residual" else None)
        if context.get_discrete_state(self._started_index).get_value()[0] > 0.5 and self._alpha < 1.0:
            a = context.get_discrete_state(self._filtered_index).get_value()  # the filter of vdot^
            vdot = a + self._alpha * (vdot - a)
        sigma = self._torque_covariance(x, tau, vdot=vdot)
        contact = was_contact = False
        if self.residual_covariance is not None:
            was_contact = self._in_contact(context)
            threshold = self.release_threshold if was_contact else self.contact_threshold
            contact = self.contact_statistic(sigma, r0) > threshold
        K_new = self.contact_gain if contact else self._adaptive_gain(sigma)
        if contact and not was_contact:  # onset: r joins the static residual, K (p - p^) - o = r_0
            offset = K_new @ error - r0
        else:  # r = K (p - p^) - o stays continuous: o absorbs the jump (K_new - K_old)(p - p^)
            offset = offset + (K_new - K_old) @ error
        for index, value in ((self._gain_index, K_new.reshape(-1)), (self._offset_index, offset),
                             (self._contact_index, [float(contact)]), (self._filtered_index, vdot),
                             (self._started_index, [1.0])):
            discrete_state.get_mutable_vector(index).SetFromVector(value)
        return EventStatus.Succeeded()

    def _calc_estimate(self, context, output):
        output.SetFromVector(self._estimate.value(context))

    def _calc_contact(self, context, output):
        output.SetFromVector([float(self._in_contact(context))])

    def _calc_gain(self, context, output):
        output.SetFromVector(np.diag(self._held(context)[0]).copy())

    def DoCalcTimeDerivatives(self, context, derivatives):
        n, ev = self._n, self._evaluator
        x, tau = self._policy.inputs(context)
        q, v = x[:n], x[n:]
        K, offset = self._held(context)
        error, error0 = self._momentum_errors(context, x)
        known = tau - ev.gravity(q) + ev.coriolis_matrix(q, v).T @ v
        if self._dissipation is not None:
            known = known - self._dissipation(q, v)
        dp_hat = known + K @ error - offset
        if error0 is not None:  # the static-gain residual r_0 = K_0 (p - p^_0)
            dp_hat = np.r_[dp_hat, known + self.gain @ error0]
        derivatives.get_mutable_vector().SetFromVector(dp_hat)
