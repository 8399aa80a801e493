"""``EnergyShapingController``: energy-based swing-up with the model's own energies, then LQR.

Seed ``001_4e261a0bf7300cac.txt``, "L-GP → passivity- & energy-based control laws directly
applicable" and "Learning-based Optimal, Passivity- and Energy-based Control": the L-GP gives
``T̂(q, v) = ½ vᵀ M̂(q) v`` and ``V̂(q)`` themselves, so an energy-based law can use them.

**Swing phase** (fully actuated chain, e.g. the seed's two-link; upright ``q* = (π, 0, ..)``).
The model's total energy is *shaped* by a spring-damper that aligns the distal joints with the
first (``k_s (1 - cos q_j)``, ``d_s``, j ≥ 2: the chain swings like one compound pendulum, whose
homoclinic orbit ends at the upright), and the shaped energy is *pumped* to the upright's value
through the first joint by the speed-gradient law of Fradkov / Åström & Furuta ("Swinging up a
pendulum by energy control", Automatica 2000; Spong's acrobot swing-up, IEEE CSM 1995, has the
same structure: pump through one joint, a PD on the others)::

    Ê_s(q, v) = T̂(q, v) + V̂(q) + k_s Σ_{j≥2} (1 - cos q_j),     Ê* = V̂(q*)
    τ_1 = τ̂_f,1(q, v) - k_E (Ê_s - Ê*) v_1
    τ_j = τ̂_f,j(q, v) - k_s sin q_j - d_s v_j                    (j ≥ 2)

With the exact model (``T̂ = T``, ``V̂ = V``, ``τ̂_f = τ_f``) the power balance
``Ė = vᵀ (τ - τ_f)`` of ``M v̇ + C v + g + τ_f = τ`` gives the closed form

    d/dt (E_s - E*) = -k_E (E_s - E*) v_1² - d_s Σ_{j≥2} v_j²

(with ``d_s = 0``: ``E_s(t) - E* = (E_s(0) - E*) exp(-k_E ∫₀ᵗ v_1² dt)``, monotone; tested on a
simulated trajectory). Below the upright's energy the pump adds what the damper takes. A learned
model reaches its *own* ``Ê*``; the true energy error there is what its ``T̂``, ``V̂`` get wrong.

**Balance phase**: the LQR ``τ = τ₀ - K x̃`` of the model's linearisation at ``(q*, 0)``, with
``x̃ = [wrap(q - q*); v]`` (angles wrapped to (-π, π]) and ``τ₀ = ĝ(q*)`` the model's holding
torque. ``K`` and the cost-to-go ``S`` come from Drake's ``LinearQuadraticRegulator`` on the
model linearised by ``Linearize`` (:func:`upright_lqr`: the model wrapped in ``LagrangianGPDynamics``, whose
``AutoDiffXd`` derivatives are the model's own Jacobians).

**Hybrid switch in the Context**: a discrete-state group ``mode`` (0 swing, 1 balance), written
only by a per-step event, latches to 1 at the start of the first step with ``x̃ᵀ S x̃ < ρ``
(``switch_level``). Two contexts are independent; a rejected integrator step changes nothing.

Ports: input ``"state"`` ``[q; v]`` (2N); outputs ``"tau"`` (N) and ``"status"``
``[nonfinite, count]`` (the package's non-finite-input policy, :mod:`drake_pigp.systems._protocol`:
the last finite torque is held) and ``"mode"`` (1).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from ._protocol import NonFinitePolicy, all_finite, resolve_model

__all__ = ["EnergyShapingController", "upright_lqr", "wrap_angle"]

SWING, BALANCE = 0.0, 1.0


def wrap_angle(a):
    """Angles wrapped to (-π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def upright_lqr(model, Q, R, q_up=None):
    """``(K, S, tau0)``: Drake's LQR of ``model`` linearised at ``(q*, 0)`` with ``τ₀ = ĝ(q*)``.

    The model (any with ``forward_dynamics`` and its Jacobian, e.g. ``LagrangianGP`` or
    ``MultibodyModel``) is wrapped in ``LagrangianGPDynamics(hold_nonfinite_input=False)``;
    ``Linearize`` differentiates it with ``AutoDiffXd``, ``LinearQuadraticRegulator(A, B, Q, R)``
    solves the Riccati equation. ``q_up`` defaults to ``(π, 0, ..)``.
    """
    from pydrake.systems.controllers import LinearQuadraticRegulator
    from pydrake.systems.primitives import Linearize

    from .dynamics import LagrangianGPDynamics

    evaluator, n = resolve_model(model, required=("gravity", "forward_dynamics"))
    q_up = _upright(n) if q_up is None else np.asarray(q_up, dtype=float)
    if q_up.shape != (n,):
        raise ValueError(f"q_up: expected shape ({n},), found {q_up.shape}")
    Q, R = np.asarray(Q, dtype=float), np.asarray(R, dtype=float)
    if Q.shape != (2 * n, 2 * n) or R.shape != (n, n):
        raise ValueError(f"Q, R: expected shapes ({2 * n}, {2 * n}) and ({n}, {n}), found {Q.shape}, {R.shape}")
    tau0 = np.asarray(evaluator.gravity(q_up), dtype=float)
    plant = LagrangianGPDynamics(model, hold_nonfinite_input=False)
    context = plant.CreateDefaultContext()
    context.SetContinuousState(np.concatenate([q_up, np.zeros(n)]))
    plant.get_input_port(0).FixValue(context, tau0)
    linear = Linearize(plant, context, input_port_index=plant.get_input_port(0).get_index(),
                       output_port_index=plant.get_output_port(0).get_index(),
                       equilibrium_check_tolerance=1e-6)
    K, S = LinearQuadraticRegulator(linear.A(), linear.B(), Q, R)
    return K, S, tau0


def _upright(n):
    q = np.zeros(n)
    q[0] = np.pi
    return q


class EnergyShapingController(LeafSystem):
    """Energy-shaping swing-up with a latched switch to the upright LQR (module docstring).

    Args:
      model: a model with ``kinetic_energy``, ``potential_energy``, ``gravity``,
        ``forward_dynamics`` (and optionally ``dissipation``, ``compile``): ``LagrangianGP``,
        ``MultibodyModel``.
      k_energy: ``k_E`` > 0 [1/(J s)], the pumping gain.
      k_align: ``k_s`` >= 0 [N m], the alignment spring of the distal joints.
      d_align: ``d_s`` >= 0 [N m s], the alignment damper of the distal joints.
      Q, R: LQR weights ((2N, 2N), (N, N)); defaults ``diag(10, .., 1, ..)`` and ``I``.
      switch_level: ``ρ`` > 0, switch to the LQR when ``x̃ᵀ S x̃ < ρ``.
      lqr: optional ``(K, S, tau0)`` (e.g. from :func:`upright_lqr`) instead of computing it.
      use_dissipation: add ``model.dissipation`` in the swing phase when the model has it.

    Context: ``mode`` (0 swing, 1 balance; latched by the per-step event), the last finite state
    and ``nonfinite_count`` of the non-finite-input policy.
    """

    def __init__(self, model, k_energy, k_align=0.0, d_align=0.0, *, Q=None, R=None, switch_level=1.0, lqr=None,
                 use_dissipation=True):
        super().__init__()
        self._evaluator, n = resolve_model(
            model, required=("kinetic_energy", "potential_energy", "gravity"))
        self.model, self._n = model, n
        for name, value, positive in (("k_energy", k_energy, True), ("k_align", k_align, False),
                                      ("d_align", d_align, False), ("switch_level", switch_level, True)):
            if not np.isfinite(value) or value < 0 or (positive and value == 0):
                raise ValueError(f"{name}: expected a finite value {'> 0' if positive else '>= 0'}, "
                                 f"found {value}")
        self.k_energy, self.k_align, self.d_align = float(k_energy), float(k_align), float(d_align)
        self.switch_level = float(switch_level)
        self.q_up = _upright(n)
        self.Q = np.diag(np.r_[10.0 * np.ones(n), np.ones(n)]) if Q is None else np.asarray(Q, dtype=float)
        self.R = np.eye(n) if R is None else np.asarray(R, dtype=float)
        self.K, self.S, self.tau0 = upright_lqr(model, self.Q, self.R, self.q_up) if lqr is None else \
            (np.asarray(a, dtype=float) for a in lqr)
        self.upright_energy = float(self._evaluator.potential_energy(self.q_up))
        self.use_dissipation = bool(use_dissipation)
        self._dissipation = getattr(self._evaluator, "dissipation", None) if use_dissipation else None

        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._mode_index = self.DeclareDiscreteState(1)  # 0 swing, 1 balance
        self._policy = NonFinitePolicy(self, [self._state_port])
        self._tau = self._policy.hold("tau", n, self._calc_law,
                                      prerequisites={self.discrete_state_ticket(self._mode_index)})
        self.DeclarePerStepDiscreteUpdateEvent(self._latch_mode)
        self.DeclareForcedDiscreteUpdateEvent(self._latch_mode)
        self.DeclareVectorOutputPort("tau", n, self._calc_tau, prerequisites_of_calc=self._tau.tickets)
        self._policy.declare_status_port()
        self.DeclareVectorOutputPort("mode", 1, self._calc_mode,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._mode_index)})

    @property
    def num_dof(self):
        return self._n

    # --- the law ------------------------------------------------------------------------------
    def upright_error(self, x):
        """``x̃ = [wrap(q - q*); v]``."""
        n = self._n
        return np.concatenate([wrap_angle(x[:n] - self.q_up), x[n:]])

    def shaped_energy(self, x):
        """``Ê_s(q, v) = T̂ + V̂ + k_s Σ_{j≥2} (1 - cos q_j)`` [J]."""
        n, ev = self._n, self._evaluator
        q, v = x[:n], x[n:]
        return (float(ev.kinetic_energy(q, v)) + float(ev.potential_energy(q))
                + self.k_align * float(np.sum(1.0 - np.cos(q[1:]))))

    def swing_law(self, x):
        """``τ = τ̂_f(q, v) + (-k_E (Ê_s - Ê*) v_1, -k_s sin q_j - d_s v_j)``."""
        n = self._n
        q, v = x[:n], x[n:]
        tau = np.empty(n)
        tau[0] = -self.k_energy * (self.shaped_energy(x) - self.upright_energy) * v[0]
        tau[1:] = -self.k_align * np.sin(q[1:]) - self.d_align * v[1:]
        if self._dissipation is not None:
            tau = tau + np.asarray(self._dissipation(q, v), dtype=float)
        return tau

    def balance_law(self, x):
        """``τ = τ₀ - K x̃``."""
        return self.tau0 - self.K @ self.upright_error(x)

    def in_basin(self, x):
        """True when ``x̃ᵀ S x̃ < ρ`` (the switching condition)."""
        e = self.upright_error(x)
        return bool(e @ self.S @ e < self.switch_level)

    def control_law(self, x, mode):
        """The torque in ``mode`` (0 swing, 1 balance) at state ``x``."""
        return self.balance_law(x) if mode >= 0.5 else self.swing_law(x)

    # --- Context ------------------------------------------------------------------------------
    def mode(self, context):
        """The latched mode in ``context``: 0 swing, 1 balance."""
        return float(context.get_discrete_state(self._mode_index).GetAtIndex(0))

    def nonfinite_count(self, context):
        """The steps with a non-finite state input so far in ``context``."""
        return self._policy.count(context)

    def _calc_law(self, context, x):
        return self.control_law(x, self.mode(context))

    def _latch_mode(self, context, discrete_state):
        x = self._state_port.Eval(context)
        if self.mode(context) < 0.5 and all_finite(x) and self.in_basin(x):
            discrete_state.get_mutable_vector(self._mode_index).SetAtIndex(0, BALANCE)
        return EventStatus.Succeeded()

    def _calc_tau(self, context, output):
        output.SetFromVector(self._tau.value(context))

    def _calc_mode(self, context, output):
        output.SetFromVector([self.mode(context)])
