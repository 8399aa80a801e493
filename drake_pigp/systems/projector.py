"""Projector-based ("natural") PD+ tracking and its uncertainty-adaptive gain.

Source: Evangelisti, Della Santina & Hirche 2024, "Exponentially stable projector-based control of
Lagrangian systems with Gaussian processes" (arXiv), as implemented in the authors' public
two-link code (``gevangelisti/lgp_prjctr_ctrl``: ``two_link/tl_main.m`` ``tau_sc_param``,
``two_link/functions/tau_lgp_nat_pdp.m``, ``tau_lgp_var_nat_pdp.m``; read, not copied).

**Projector-based PD+** (``ProjectorPDController``). With ``e = q - q_d``, ``edot = v - v_d``, the
model's gravity ``g^(q)`` and dissipation ``d^(q, v)`` (``tau^_f``, the torque the joints lose)::

    tau = M^(q) vdot_d + C^(q, v) v_d
          + Pi(e, g^(q)) g^(q) - g^(e) - K_p e
          + Pi(edot, d^(q, v)) d^(q, v) - d^(q, edot) - K_d edot,

    Pi(x, f) = I - H(x^T f) x x^T / (eps + ||x||^2),   eps = 1e-3,

``H`` the Heaviside step with ``H(0) = 1/2`` (the source's ``heaviside_man``). Where ``x^T f <= 0``
the model's force ``f`` is compensated in full, as in PD+; where ``x^T f > 0`` the plant's own
force ``-f`` pushes the error back towards zero along ``x``, and the law leaves that component
(up to ``eps``) in place and compensates only the rest. ``-g^(e)`` and ``-d^(q, edot)`` give
the error dynamics the arm's own gravity and damping shape as functions of the error ("structure
preserving"): with an exact model, ``M eddot + C edot + g(e) + d(edot) + K_p e + K_d edot`` plus
the projected parts, which vanish at ``e = 0`` (continuously: the projected term is
``H(x^T f) x (x^T f) / (eps + ||x||^2)``, zero on the switching surface), so ``[e, edot] = 0`` is an
exponentially stable solution. ``C^(q, v) v_d`` as in :class:`AugmentedPDController`
(polarization of the bias term, or ``control_terms`` of a compiled L-GP).

*Readings taken where the source leaves a choice:* the dissipation compensated is the model's at
the *measured* velocity, ``d^(q, v)`` (the source's ``hatD(dq) dq``), not at ``v_d`` as the
augmented PD law's default; the error's damping ``d^(q, edot)`` is evaluated at the measured
configuration ``q`` (the source's damping depends on velocity only; for a viscous or
joint-damping model both readings coincide); ``g^(e)`` is the model's gravity at the
configuration ``q = e`` (as in the source). A model without ``dissipation`` (or
``use_dissipation=False``) drops both damping terms.

**Uncertainty-adaptive gain** (``adaptive_gain=VarianceAdaptiveGain()``). On top of ``K_p`` and
``K_d`` the law subtracts ``K(Sigma) e`` and ``K(Sigma) edot`` with the gain (the source's
``K_vfb``)::

    K(Sigma) = (K_1^-1 + (K_3 (K_2 + Sigma) K_3)^-1)^-1 = K_1 - K_1 (K_3 (K_2 + Sigma) K_3 + K_1)^-1 K_1,

``Sigma`` the model's torque covariance at the current state, ``K_1 = 100 I``, ``K_2 = 0.02 I``
and ``K_3 = (K_2 (1/k_0 - 1/K_1))^(-1/2)`` so that ``K(0) = k_0 I = I`` and ``K -> K_1`` as
``Sigma -> oo``. ``Sigma = model.torque_variance(q, v, vdot)`` when the model has it (a compiled
L-GP, NumPy), else ``model.inverse_dynamics(q, v, vdot)[1]`` (zeros for a parametric model: the
gain is then ``k_0 I``). The acceleration at which ``Sigma`` is evaluated
(``variance_at``): ``"desired"`` (default) ``vdot = vdot_d`` -- one covariance per evaluation;
``"predicted"`` the source's two passes: ``Sigma`` at ``vdot = 0``, the law's torque with that
gain (the source leaves ``-K_p e`` and the damping terms out of this first torque; we keep the
whole law), the model's forward dynamics under it, and ``Sigma`` again at that acceleration.

*When the gain is computed* (``gain_update_period``): None (default) evaluates ``K(Sigma)`` in
every evaluation of the law, as the source (a static law, one covariance per evaluation); a
period ``T`` in s samples it every ``T`` and holds it (a discrete-state group ``"adaptive_gain"``,
``vec(K)``, written by a periodic event from the inputs, ``K(0) = k_0 I`` before the first one;
an update whose inputs are non-finite is skipped), so the covariance costs one evaluation per
``T`` instead of one per integrator stage. The torque is then
``tau = law(inputs) - K_held (e + edot)``, the first part held by the non-finite-input policy
as before, ``e`` and ``edot`` from the same (live or held) inputs. The ``"gain"`` output port
(N*N, ``vec(K)``, row-major) reads the gain in use.

*Compiled path.* A model whose evaluator offers ``fused_projector_law(kp, kd, eps, damping)`` (a
compiled L-GP with the closed-form two-link prior, numba) gives ``[law without the gain; e + edot]``
in one compiled call that also checks finiteness; the torque port then calls it with the held gain
straight into the output, and ``fused_adaptive_gain`` gives the sampled gain's update in one call.
The values are the generic path's to round-off (tests/test_projector_fused.py); on a non-finite
input or result the torque comes from the policy's held law as before.

Ports as :class:`AugmentedPDController`: inputs ``"state"`` ``[q; v]``, ``"desired_state"``
``[q_d; v_d]``, ``"desired_acceleration"`` ``vdot_d``; outputs ``"tau"`` (direct feedthrough from
all three: a static law) and ``"status"`` ``[nonfinite, count]``. Non-finite inputs follow the
package's policy (:mod:`drake_pigp.systems._protocol`): the torque is the law at the last finite
inputs, held in the Context.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from ._protocol import ModelTerms, NonFinitePolicy, all_finite, gain_matrix, resolve_model

__all__ = ["ProjectorPDController", "VarianceAdaptiveGain", "projected_compensation"]

EPSILON = 1e-3


def projected_compensation(x, force, epsilon=EPSILON):
    """``(I - H(x^T f) x x^T / (eps + ||x||^2)) f``: the part of ``f`` the projector law compensates.

    ``H`` is the Heaviside step with ``H(0) = 1/2``. ``x`` (N,) the error (``e`` or ``edot``),
    ``force`` (N,) the model's force along it (gravity or dissipation). Where ``x^T f <= 0`` the
    projected part ``H(x^T f) (x^T f) x / (eps + ||x||^2)`` is zero (at ``x^T f = 0`` because
    ``x^T f`` is), so ``f`` comes back unchanged (a float copy); a NaN in ``x^T f`` propagates.
    """
    x, force = np.asarray(x), np.asarray(force)
    s = x @ force
    if s > 0.0:
        return force - (s / (epsilon + x @ x)) * x
    if s <= 0.0:
        return np.array(force, dtype=float)
    return force - (0.5 * s / (epsilon + x @ x)) * x  # s is NaN: propagate it


class VarianceAdaptiveGain:
    """``K(Sigma) = (K_1^-1 + (K_3 (K_2 + Sigma) K_3)^-1)^-1`` (module docstring), NumPy.

    Args:
      k1: the gain's limit as ``Sigma -> oo`` (scalar or (N, N); default 100).
      k2: the covariance offset ``K_2`` (default 0.02).
      k0: the gain at ``Sigma = 0`` (scalar, default 1); sets ``K_3 = (K_2 (1/k0 - 1/K_1))^(-1/2)``.
      num_dof: N.
    """

    def __init__(self, num_dof, k1=100.0, k2=0.02, k0=1.0):
        n = int(num_dof)
        self.num_dof = n
        self.k1 = gain_matrix(k1, n, "k1")
        self.k2 = gain_matrix(k2, n, "k2")
        k0 = float(k0)
        k1_min = float(np.linalg.eigvalsh(self.k1).min())
        if not 0.0 < k0 < k1_min:
            raise ValueError(f"k0: expected 0 < k0 < the smallest eigenvalue of k1 ({k1_min}), found {k0}")
        self.k0 = k0
        # K_3 = (K_2 (1/k0 I - K_1^-1))^(-1/2), for diagonal (commuting) K_1, K_2; general: via eig.
        m = self.k2 @ (np.eye(n) / k0 - np.linalg.inv(self.k1))
        w, U = np.linalg.eig(m)
        if np.any(np.abs(w.imag) > 1e-12) or np.any(w.real <= 0):
            raise ValueError("k1, k2: expected K_2 (1/k0 - K_1^-1) with positive real eigenvalues")
        self.k3 = np.real(U @ np.diag(w.real ** -0.5) @ np.linalg.inv(U))

    def gain(self, cov):
        """``K(Sigma)`` (N, N) for the torque covariance ``cov`` (N, N): :meth:`apply` to ``x = I``
        (one solve with ``K_1`` as right-hand side)."""
        k1, k3 = self.k1, self.k3
        a = k3 @ (self.k2 + np.asarray(cov)) @ k3 + k1
        return k1 - k1 @ np.linalg.solve(a, k1)

    def apply(self, cov, x):
        """``K(Sigma) x`` as ``K_1 x - K_1 (K_3 (K_2 + Sigma) K_3 + K_1)^-1 K_1 x`` (one solve)."""
        k1, k3 = self.k1, self.k3
        a = k3 @ (self.k2 + np.asarray(cov)) @ k3 + k1
        return k1 @ x - k1 @ np.linalg.solve(a, k1 @ x)


class ProjectorPDController(LeafSystem):
    """Projector-based PD+ tracking law, optionally with the variance-adaptive gain (module docstring).

    Args:
      model: a model with ``mass_matrix``, ``bias_term``, ``gravity`` (optionally ``dissipation``,
        ``torque_variance``, ``compile``), e.g. ``LagrangianGP`` or ``MultibodyModel``.
      kp, kd: gains, scalars, (N,) diagonals or (N, N) matrices (kept as (N, N) ``kp``, ``kd``).
      epsilon: the projector's regularisation ``eps`` (default 1e-3).
      use_dissipation: use ``model.dissipation`` when the model has it (default True).
      adaptive_gain: None (projector PD+) or a :class:`VarianceAdaptiveGain` (or True for the
        default one) added to ``K_p`` and ``K_d``.
      variance_at: ``"desired"`` or ``"predicted"``: the acceleration of the covariance.
      gain_update_period: None (the gain evaluated with the law) or the sample-and-hold period (s).

    Context: the last finite inputs and ``nonfinite_count`` (the non-finite-input policy); with
    ``gain_update_period``, ``"adaptive_gain"`` (``vec(K)``, written by the periodic update).
    """

    def __init__(self, model, kp, kd, *, epsilon=EPSILON, use_dissipation=True, adaptive_gain=None,
                 variance_at="desired", gain_update_period=None):
        super().__init__()
        self._evaluator, n = resolve_model(model)
        self.model = model
        self._n = n
        self.kp = gain_matrix(kp, n, "kp")
        self.kd = gain_matrix(kd, n, "kd")
        epsilon = float(epsilon)
        if not (np.isfinite(epsilon) and epsilon > 0):
            raise ValueError(f"epsilon: expected a finite number > 0, found {epsilon}")
        self.epsilon = epsilon
        if adaptive_gain is True:
            adaptive_gain = VarianceAdaptiveGain(n)
        if adaptive_gain is not None and not isinstance(adaptive_gain, VarianceAdaptiveGain):
            raise TypeError(f"adaptive_gain: expected None, True or a VarianceAdaptiveGain, "
                            f"found {type(adaptive_gain).__name__}")
        if adaptive_gain is not None and adaptive_gain.num_dof != n:
            raise ValueError(f"adaptive_gain: expected num_dof {n}, found {adaptive_gain.num_dof}")
        self.adaptive_gain = adaptive_gain
        if variance_at not in ("desired", "predicted"):
            raise ValueError(f"variance_at: expected 'desired' or 'predicted', found {variance_at!r}")
        self.variance_at = variance_at
        self.use_dissipation = bool(use_dissipation)
        self._dissipation = getattr(self._evaluator, "dissipation", None) if use_dissipation else None
        self._model_terms = ModelTerms(self._evaluator)  # (M, C(q, v) v_d, g), cheapest path
        # a compiled L-GP gives all of the law's model terms in one pass (same values)
        self._projector_terms = getattr(self._evaluator, "projector_terms", None)
        # a compiled L-GP with a closed-form prior gives [law without the gain; e + edot] in one
        # compiled call (None on a non-finite input or result; same values as the path below)
        fuse = getattr(self._evaluator, "fused_projector_law", None)
        self._fused = fuse(self.kp, self.kd, self.epsilon, self._dissipation is not None) if callable(fuse) \
            else None
        self._covariance = None
        self._fused_gain = None
        if adaptive_gain is not None:
            ev = self._evaluator
            if callable(getattr(ev, "torque_variance", None)):
                self._covariance = ev.torque_variance
            elif callable(getattr(ev, "inverse_dynamics", None)):
                self._covariance = lambda q, v, a: ev.inverse_dynamics(q, v, a)[1]
            else:
                raise TypeError(f"adaptive_gain: {type(model).__name__} has neither torque_variance "
                                "nor inverse_dynamics (the torque covariance)")
            if variance_at == "predicted" and not callable(getattr(ev, "forward_dynamics", None)):
                raise TypeError(f"variance_at='predicted': {type(model).__name__} has no forward_dynamics")
            # a compiled L-GP gives K(Sigma(q, v, vdot_d)) in one compiled call (the sampled gain's update)
            fuse = getattr(ev, "fused_adaptive_gain", None)
            if variance_at == "desired" and callable(fuse):
                self._fused_gain = fuse(adaptive_gain.k1, adaptive_gain.k2, adaptive_gain.k3)

        if gain_update_period is not None:
            gain_update_period = float(gain_update_period)
            if adaptive_gain is None:
                raise ValueError("gain_update_period: only with an adaptive_gain")
            if not (np.isfinite(gain_update_period) and gain_update_period > 0):
                raise ValueError(f"gain_update_period: expected a period > 0 s, found {gain_update_period}")
        self.gain_update_period = gain_update_period

        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._desired_port = self.DeclareVectorInputPort("desired_state", 2 * n)
        self._accel_port = self.DeclareVectorInputPort("desired_acceleration", n)
        self._policy = NonFinitePolicy(self, [self._state_port, self._desired_port, self._accel_port])
        self._gain_index = None
        if gain_update_period is None:
            self._tau = self._policy.hold_law("tau", n, self.control_law)
            self.DeclareVectorOutputPort("tau", n, self._calc_tau, prerequisites_of_calc=self._tau.tickets)
            if adaptive_gain is not None:
                self.DeclareVectorOutputPort("gain", n * n, self._calc_gain,
                                             prerequisites_of_calc=self._policy.input_tickets())
        else:  # [law without the gain; e + edot] held by the policy; K_held from the Context
            self._gain_index = self.DeclareDiscreteState(adaptive_gain.gain(np.zeros((n, n))).reshape(-1))
            self.DeclarePeriodicDiscreteUpdateEvent(gain_update_period, 0.0, self._update_gain)
            if self._fused is not None:  # the fused law reports non-finite inputs and results itself
                self._tau = self._policy.hold_law("tau", 2 * n, self._fused, checks_finite=True)
            else:
                self._tau = self._policy.hold_law("tau", 2 * n, self._law_and_error)
            self.DeclareVectorOutputPort("tau", n, self._calc_tau, prerequisites_of_calc=(
                self._tau.tickets | {self.discrete_state_ticket(self._gain_index)}))
            self.DeclareStateOutputPort("gain", self._gain_index)  # vec(K_held): no callback
        self._policy.declare_status_port()
        # the fused law computes the torque itself where the law is static in the inputs and the held
        # gain (the held law and its cache still answer the status port and non-finite inputs)
        self._direct = None
        if self._fused is not None and (adaptive_gain is None or gain_update_period is not None):
            self._direct = self._fused.with_gain
            self._zero_gain = np.zeros(n * n)

    @property
    def num_dof(self):
        return self._n

    def nonfinite_count(self, context):
        """The steps with a non-finite input (or model torque) so far in this system's ``context``."""
        return self._policy.count(context)

    def _model_terms_at(self, q, v, v_d, e, de):
        """``(M^(q), C^(q, v) v_d, g^(q), g^(e), d^(q, v), d^(q, edot))`` by the cheapest path the model
        offers (a compiled L-GP's ``projector_terms``: one pass); the last two None without dissipation."""
        if self._projector_terms is not None:
            M, c_v_d, g, g_e, d, d_e = self._projector_terms(q, v, v_d, e, de)
        else:
            M, c_v_d, g = self._model_terms(q, v, v_d)
            g_e = self._evaluator.gravity(e)
            d = d_e = None
            if self._dissipation is not None:
                d, d_e = self._dissipation(q, v), self._dissipation(q, de)
        if self._dissipation is None:
            d = d_e = None
        return M, c_v_d, g, g_e, d, d_e

    def feedback_terms(self, x, x_d, vdot_d):
        """The law's pieces as a dict: ``feedforward`` (``M^ vdot_d + C^ v_d``), ``gravity``
        (``Pi g^(q) - g^(e)``), ``damping`` (``Pi d^(q, v) - d^(q, edot)``, zeros without a
        dissipation), ``pd`` (``-K_p e - K_d edot``) and the model's ``M`` (for the predicted
        acceleration)."""
        n, eps = self._n, self.epsilon
        q, v = x[:n], x[n:]
        q_d, v_d = x_d[:n], x_d[n:]
        e, de = q - q_d, v - v_d
        M, c_v_d, g, g_e, d, d_e = self._model_terms_at(q, v, v_d, e, de)
        terms = {"M": M, "feedforward": M @ vdot_d + c_v_d,
                 "gravity": projected_compensation(e, g, eps) - g_e,
                 "pd": -self.kp @ e - self.kd @ de, "g": g}
        if d is not None:
            terms["damping"] = projected_compensation(de, d, eps) - d_e
            terms["d"] = d
        else:
            terms["damping"] = np.zeros(n)
            terms["d"] = np.zeros(n)
        return terms

    def _static_law(self, x, x_d, vdot_d):
        """``(tau_static, e + edot)``: the law without the adaptive gain (:meth:`feedback_terms`
        summed in the same order, without building the dict) and the error the gain multiplies."""
        n, eps = self._n, self.epsilon
        if self._fused is not None:
            value = self._fused(*(np.ascontiguousarray(a, dtype=float) for a in (x, x_d, vdot_d)))
            if value is not None:
                return value[:n], value[n:]
        q, v = x[:n], x[n:]
        e, de = q - x_d[:n], v - x_d[n:]
        M, c_v_d, g, g_e, d, d_e = self._model_terms_at(q, v, x_d[n:], e, de)
        tau = (M @ vdot_d + c_v_d) + (projected_compensation(e, g, eps) - g_e)
        if d is not None:
            tau = tau + (projected_compensation(de, d, eps) - d_e)
        return tau + (-self.kp @ e - self.kd @ de), e + de

    def torque_covariance(self, x, x_d, vdot_d, terms=None):
        """``Sigma``: the model's torque covariance at the state and the chosen acceleration
        (``terms``: :meth:`feedback_terms` at these inputs, when already computed)."""
        n = self._n
        q, v = x[:n], x[n:]
        if self.variance_at == "desired":
            return self._covariance(q, v, vdot_d)
        if terms is None:
            tau_static, err = self._static_law(x, x_d, vdot_d)
        else:
            tau_static = terms["feedforward"] + terms["gravity"] + terms["damping"] + terms["pd"]
            err = (q - x_d[:n]) + (v - x_d[n:])
        cov0 = self._covariance(q, v, np.zeros(n))
        tau0 = tau_static - self.adaptive_gain.apply(cov0, err)
        vdot = self._evaluator.forward_dynamics(q, v, tau0)
        return self._covariance(q, v, vdot)

    def adaptive_gain_now(self, x, x_d, vdot_d, terms=None):
        """``K(Sigma)`` (N, N) at these inputs (``None`` without an adaptive gain)."""
        if self.adaptive_gain is None:
            return None
        return self.adaptive_gain.gain(self.torque_covariance(x, x_d, vdot_d, terms))

    def control_law(self, x, x_d, vdot_d, gain=None):
        """The torque ``tau`` (N,) for state ``x``, desired state ``x_d`` and acceleration ``vdot_d``.

        ``gain``: the adaptive gain ``K`` to use ((N, N) or a scalar; e.g. the held one a
        ``gain_update_period`` system used, read on its ``"gain"`` port); None: ``K(Sigma)`` now.
        """
        tau, err = self._static_law(x, x_d, vdot_d)
        if self.adaptive_gain is None:
            return tau
        if gain is not None:
            return tau - (np.asarray(gain) @ err if np.ndim(gain) else float(gain) * err)
        return tau - self.adaptive_gain.apply(self.torque_covariance(x, x_d, vdot_d), err)

    def _update_gain(self, context, discrete_state):
        inputs = [p.Eval(context) for p in self._policy.inputs_ports]
        if self._fused_gain is not None:  # K(Sigma) in one call; False: a non-finite input or gain
            gain = np.empty(self._n * self._n)
            if not self._fused_gain(*inputs, gain):
                return EventStatus.DidNothing()
            discrete_state.get_mutable_vector(self._gain_index).SetFromVector(gain)
            return EventStatus.Succeeded()
        if not all_finite(*inputs):  # the non-finite-input policy: the gain holds
            return EventStatus.DidNothing()
        gain = self.adaptive_gain_now(*inputs)
        if not all_finite(gain):
            return EventStatus.DidNothing()
        discrete_state.get_mutable_vector(self._gain_index).SetFromVector(gain.reshape(-1))
        return EventStatus.Succeeded()

    def _law_and_error(self, x, x_d, vdot_d):
        """``[law without the gain; e + edot]`` (2N), what a sample-and-hold system holds."""
        return np.concatenate(self._static_law(x, x_d, vdot_d))

    def _calc_tau(self, context, output):
        if self._direct is not None:  # the fused law with the held gain (or none), straight into the output
            gain = self._zero_gain if self._gain_index is None else \
                context.get_discrete_state(self._gain_index).get_value()
            if self._direct(*(p.Eval(context) for p in self._policy.inputs_ports), gain,
                            output.get_mutable_value()):
                return
            # a non-finite input or result: the policy's held law, as the generic path
        value = self._tau.value(context)
        if self._gain_index is None:
            output.SetFromVector(value)
            return
        n = self._n  # value = [law without the gain; e + edot] at the same (live or held) inputs
        held_gain = context.get_discrete_state(self._gain_index).value().reshape(n, n)
        output.SetFromVector(value[:n] - held_gain @ value[n:])

    def _calc_gain(self, context, output):
        gain = self.adaptive_gain_now(*self._policy.inputs(context))  # live, or the held inputs
        if not all_finite(gain):
            gain = self.adaptive_gain.gain(np.zeros((self._n, self._n)))
        output.SetFromVector(gain.reshape(-1))
