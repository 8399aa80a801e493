"""A model of the project's protocol as the MPC's discrete prediction model.

Seed ``000_c2f4b77adebde257.txt`` is titled "Integrating Physics in Learning for Model Based
Control": the learned model predicts. Any model of the protocol (``LagrangianGP``, its compiled
evaluator, ``MultibodyModel``, ``ModelWithFriction``, ...) gives the forward dynamics

    vdot = a(q, v, tau) = M̂(q)⁻¹ (tau - Ĉ(q, v) v - ĝ(q) - τ̂_f(q, v)),

with state ``x = [q; v]`` and input ``u = tau``; :class:`ModelDynamics` discretises it over the
period ``h`` with a zero-order hold on ``tau``:

* ``"rk4"`` (default): classical Runge-Kutta 4 with ``substeps`` steps of ``h / substeps``;
* ``"semi_implicit"``: semi-implicit (symplectic) Euler per substep,
  ``v⁺ = v + dt a(q, v, tau)``, ``q⁺ = q + dt v⁺`` -- one model evaluation per substep; its
  position is off by ``dt² a / 2`` per substep against the continuous motion (a bias, against
  the acceleration: at a decelerating peak the truth overshoots the prediction);
* ``"taylor2"``: the same one evaluation, the position by the second-order Taylor step,
  ``v⁺ = v + dt a``, ``q⁺ = q + dt v + dt² a / 2`` -- exact while the acceleration is constant over
  the substep (the local position error is ``O(dt³ ȧ)``).

Jacobians for RTI's linearisation are exact (no finite differences), from the model:

* ``forward_dynamics_jacobian(q, v, tau) -> (∂a/∂q, ∂a/∂v, ∂a/∂tau)`` where the model has it
  (``MultibodyModel``: Drake AutoDiffXd);
* else from ``inverse_dynamics_jacobian(q, v, vdot) -> (∂τ/∂q, ∂τ/∂v)`` and ``M̂`` by the implicit
  function theorem: ``τ(q, v, a(q, v, tau)) = tau`` gives
  ``∂a/∂q = -M̂⁻¹ ∂τ/∂q``, ``∂a/∂v = -M̂⁻¹ ∂τ/∂v`` (at ``vdot = a``), ``∂a/∂tau = M̂⁻¹``
  (``LagrangianGP``: ``jax.jacfwd`` of its closed-form posterior means; a compiled evaluator
  without Jacobians takes them from the ``LagrangianGP`` of its posterior);
* a :class:`~drake_pigp.plants.friction.ModelWithFriction` adds the friction law's closed-form
  derivative to ``∂a/∂v``.

The discrete Jacobians chain those through the integrator's stages (the exact derivative of the
discrete map). :meth:`ModelDynamics.torque_covariance` is the model's torque covariance
``Σ_τ(q, v, a(q, v, tau))`` at stage points (zeros for a model without ``torque_variance``):
what the cautious MPC (:mod:`.cautious`) propagates.
"""

from __future__ import annotations

import numpy as np

from .dynamics import NonlinearDynamics

__all__ = ["ModelDynamics", "INTEGRATORS"]

INTEGRATORS = ("rk4", "semi_implicit", "taylor2")


def _friction_derivative(friction, v):
    """``d tau_fc / dv`` (per joint) of ``StribeckCoulombFriction``'s law
    ``(F_c + (F_s - F_c) e^{-(v/v_s)²}) tanh(v/ε)``, in closed form."""
    Fc, Fs, vs, eps = friction.coulomb, friction.stribeck, friction.stribeck_velocity, friction.width
    e = np.exp(-(v / vs) ** 2)
    level = Fc + (Fs - Fc) * e
    th = np.tanh(v / eps)
    return level * (1.0 - th ** 2) / eps + (Fs - Fc) * e * (-2.0 * v / vs ** 2) * th


class _AccelerationJacobian:
    """``(a, ∂a/∂q, ∂a/∂v, ∂a/∂tau)`` of a protocol model at one state (module docstring)."""

    def __init__(self, model, jacobian_model=None):
        from drake_pigp.plants.friction import ModelWithFriction

        self.friction = None
        inner = model
        if isinstance(model, ModelWithFriction):
            self.friction, inner = model.friction, model.model
            if not hasattr(self.friction, "stribeck_velocity"):
                raise TypeError("model: a ModelWithFriction's Jacobian needs a StribeckCoulombFriction, "
                                f"found {type(self.friction).__name__}")
        self.model = inner
        source = inner if jacobian_model is None else jacobian_model
        if not (callable(getattr(source, "forward_dynamics_jacobian", None))
                or callable(getattr(source, "inverse_dynamics_jacobian", None))):
            posterior = getattr(source, "posterior", None)
            if posterior is None:
                raise TypeError(f"model: expected forward_dynamics_jacobian or inverse_dynamics_jacobian "
                                f"(or jacobian_model=...), found neither on {type(source).__name__}")
            from drake_pigp.models import LagrangianGP

            source = LagrangianGP(posterior)  # the compiled evaluator's JAX model
        from drake_pigp.models import LagrangianGP

        self.source = source
        self.forward = callable(getattr(source, "forward_dynamics_jacobian", None))
        self.batched = isinstance(source, LagrangianGP)  # its inverse_dynamics_jacobian takes batches

    def __call__(self, Q, V, T):
        """``(a, ∂a/∂q, ∂a/∂v, ∂a/∂tau)`` at the rows of ``Q, V, T`` (b, N): (b, N) and (b, N, N) each.

        A model's ``forward_dynamics_jacobian`` (Drake AutoDiffXd) is taken one state at a time; an
        ``inverse_dynamics_jacobian`` source gets the whole batch in one call where it is a
        ``LagrangianGP`` (one ``jax.vmap`` ped call), else one state at a time."""
        T_eff = T if self.friction is None else T - np.array([self.friction.torque(v) for v in V])
        a = np.array([self.model.forward_dynamics(q, v, t) for q, v, t in zip(Q, V, T_eff)], dtype=float)
        if self.forward:
            J = [self.source.forward_dynamics_jacobian(q, v, t) for q, v, t in zip(Q, V, T_eff)]
            Aq, Av, Atau = (np.array([j[i] for j in J], dtype=float) for i in range(3))
        else:
            Minv = np.linalg.inv(np.array([self.model.mass_matrix(q) for q in Q], dtype=float))
            if self.batched:
                Jq, Jv = (np.asarray(J, float).reshape(Minv.shape) for J in self.source.inverse_dynamics_jacobian(Q, V, a))
            else:
                J = [self.source.inverse_dynamics_jacobian(q, v, ai) for q, v, ai in zip(Q, V, a)]
                Jq, Jv = (np.array([j[i] for j in J], dtype=float) for i in range(2))
            Aq, Av, Atau = -Minv @ Jq, -Minv @ Jv, Minv
        if self.friction is not None:
            Av = Av - Atau * _friction_derivative(self.friction, V)[:, None, :]
        return a, Aq, Av, Atau


class ModelDynamics(NonlinearDynamics):
    """``x_{k+1} = Φ_h(x_k, tau_k)`` of a protocol model's forward dynamics (module docstring).

    Args:
        model: a model of the protocol with ``num_dof``, ``forward_dynamics(q, v, tau)``,
            ``mass_matrix(q)`` and a Jacobian (module docstring).
        period: ``h`` (s), the MPC's period.
        integrator: ``"rk4"``, ``"semi_implicit"`` or ``"taylor2"`` (module docstring).
        substeps: integrator steps per period (>= 1).
        jacobian_model: where the Jacobians come from (default: ``model``).

    A :class:`~drake_pigp.control.NonlinearDynamics` (``step``, ``linearize`` batched over the
    stages, ``affine = None``): plugs into :class:`~drake_pigp.control.OptimalControlProblem`
    and :class:`~drake_pigp.control.RealTimeIteration` as it stands.
    """

    def __init__(self, model, period, *, integrator="rk4", substeps=1, jacobian_model=None):
        n = getattr(model, "num_dof", None)
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise TypeError(f"model: expected a protocol model with num_dof >= 1, found {type(model).__name__}")
        if not callable(getattr(model, "forward_dynamics", None)):
            raise TypeError(f"model: expected forward_dynamics(q, v, tau), found none on {type(model).__name__}")
        if not (np.isfinite(period) and period > 0):
            raise ValueError(f"period: expected a finite number > 0, found {period}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator: expected one of {INTEGRATORS}, found {integrator!r}")
        if isinstance(substeps, bool) or int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps: expected an integer >= 1, found {substeps!r}")
        self.model, self.period, self.integrator, self.substeps = model, float(period), integrator, int(substeps)
        self.jacobian_model = jacobian_model
        self.num_dof = int(n)
        self._acc = _AccelerationJacobian(model, jacobian_model)
        self._has_covariance = callable(getattr(model, "torque_variance", None))
        super().__init__(self._step_numpy, 2 * self.num_dof, self.num_dof, jacobian=self._jacobian)

    # ------------------------------------------------------------------ continuous time
    def _vector_field(self, x, u):
        n = self.num_dof
        a = np.asarray(self.model.forward_dynamics(x[:n], x[n:], u), dtype=float)
        return np.concatenate([x[n:], a])

    def _vector_field_jacobian(self, X, U):
        """``(f, ∂f/∂x, ∂f/∂u)`` of ``f = [v; a]`` at the rows of ``X (b, nx)``, ``U (b, nu)``."""
        n, b = self.num_dof, len(X)
        a, Aq, Av, Atau = self._acc(X[:, :n], X[:, n:], U)
        Jx = np.zeros((b, 2 * n, 2 * n))
        Jx[:, :n, n:] = np.eye(n)
        Jx[:, n:, :n], Jx[:, n:, n:] = Aq, Av
        Ju = np.zeros((b, 2 * n, n))
        Ju[:, n:] = Atau
        return np.concatenate([X[:, n:], a], axis=1), Jx, Ju

    # ------------------------------------------------------------------ the discrete map
    def _step_numpy(self, x, u):
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        n, dt = self.num_dof, self.period / self.substeps
        for _ in range(self.substeps):
            if self.integrator == "rk4":
                k1 = self._vector_field(x, u)
                k2 = self._vector_field(x + 0.5 * dt * k1, u)
                k3 = self._vector_field(x + 0.5 * dt * k2, u)
                k4 = self._vector_field(x + dt * k3, u)
                x = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            else:
                a = self._vector_field(x, u)[n:]
                v_next = x[n:] + dt * a
                q_next = x[:n] + dt * v_next if self.integrator == "semi_implicit" else \
                    x[:n] + dt * x[n:] + 0.5 * dt * dt * a
                x = np.concatenate([q_next, v_next])
        return x

    def _step_and_jacobian(self, X, U, with_acceleration=False):
        """``(Φ(x, u), ∂Φ/∂x, ∂Φ/∂u)`` at the rows of ``X (b, nx)``, ``U (b, nu)``: the stages'
        Jacobians chained (exact for the discrete map), every row's substep evaluated in one batch.
        ``with_acceleration``: also ``a(q, v, tau)`` (b, N) at the rows (the first substep's)."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        n, nx, dt, b = self.num_dof, 2 * self.num_dof, self.period / self.substeps, len(X)
        I = np.eye(nx)
        Phi_x, Phi_u = np.broadcast_to(I, (b, nx, nx)), np.zeros((b, nx, n))
        acceleration = None
        for _ in range(self.substeps):
            if self.integrator == "rk4":
                # k_j and its derivatives w.r.t. (x, u) at the start of the substep
                k1, J1x, J1u = self._vector_field_jacobian(X, U)
                acceleration = k1[:, n:] if acceleration is None else acceleration
                k2, J2x, J2u = self._vector_field_jacobian(X + 0.5 * dt * k1, U)
                d2x, d2u = J2x @ (I + 0.5 * dt * J1x), J2x @ (0.5 * dt * J1u) + J2u
                k3, J3x, J3u = self._vector_field_jacobian(X + 0.5 * dt * k2, U)
                d3x, d3u = J3x @ (I + 0.5 * dt * d2x), J3x @ (0.5 * dt * d2u) + J3u
                k4, J4x, J4u = self._vector_field_jacobian(X + dt * k3, U)
                d4x, d4u = J4x @ (I + dt * d3x), J4x @ (dt * d3u) + J4u
                X = X + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
                Sx = I + dt / 6.0 * (J1x + 2.0 * d2x + 2.0 * d3x + d4x)
                Su = dt / 6.0 * (J1u + 2.0 * d2u + 2.0 * d3u + d4u)
            else:
                f, Jx, Ju = self._vector_field_jacobian(X, U)
                acceleration = f[:, n:] if acceleration is None else acceleration
                v_next = X[:, n:] + dt * f[:, n:]
                dv_x = I[n:] + dt * Jx[:, n:]
                dv_u = dt * Ju[:, n:]
                if self.integrator == "semi_implicit":  # q⁺ = q + dt v⁺
                    X = np.concatenate([X[:, :n] + dt * v_next, v_next], axis=1)
                    Sx = np.concatenate([I[:n] + dt * dv_x, dv_x], axis=1)
                    Su = np.concatenate([dt * dv_u, dv_u], axis=1)
                else:  # taylor2: q⁺ = q + dt (v + v⁺) / 2
                    X = np.concatenate([X[:, :n] + 0.5 * dt * (X[:, n:] + v_next), v_next], axis=1)
                    Sx = np.concatenate([I[:n] + 0.5 * dt * (I[n:] + dv_x), dv_x], axis=1)
                    Su = np.concatenate([0.5 * dt * dv_u, dv_u], axis=1)
            Phi_x, Phi_u = Sx @ Phi_x, Sx @ Phi_u + Su
        return (X, Phi_x, Phi_u, acceleration) if with_acceleration else (X, Phi_x, Phi_u)

    def _jacobian(self, x, u):
        _, A, B = self._step_and_jacobian(np.atleast_2d(x), np.atleast_2d(u))
        return A[0], B[0]

    def linearize(self, X, U):
        """``(A_i, B_i, Φ(x_i, u_i))`` at the rows of ``X (n, nx)``, ``U (n, nu)``, all stages at once."""
        X1, A, B = self._step_and_jacobian(X, U)
        return A, B, X1

    def linearize_with_torque_covariance(self, X, U):
        """``(A_i, B_i, Φ(x_i, u_i), Σ_τ,i)``: :meth:`linearize` and :meth:`torque_covariance` at the
        same rows, the forward dynamics ``a(q_i, v_i, tau_i)`` evaluated once for both (what the
        cautious RTI needs per iteration)."""
        X, U = np.atleast_2d(np.asarray(X, float)), np.atleast_2d(np.asarray(U, float))
        X1, A, B, a = self._step_and_jacobian(X, U, with_acceleration=True)
        return A, B, X1, self._torque_covariance_at(X, a)

    # ------------------------------------------------------------------ uncertainty
    @property
    def has_covariance(self):
        """Whether the model reports a torque covariance (``torque_variance``)."""
        return self._has_covariance

    def torque_covariance(self, X, U):
        """``Σ_τ`` (n, nu, nu) at the stage points: the model's ``torque_variance(q, v, vdot)``
        with ``vdot = a(q, v, tau)`` at the start of the stage (zeros without one)."""
        X, U = np.atleast_2d(np.asarray(X, float)), np.atleast_2d(np.asarray(U, float))
        n = self.num_dof
        if not self._has_covariance:
            return np.zeros((len(X), n, n))
        a = np.array([self.model.forward_dynamics(qi, vi, ui) for qi, vi, ui in zip(X[:, :n], X[:, n:], U)])
        return self._torque_covariance_at(X, a)

    def _torque_covariance_at(self, X, a):
        """``Σ_τ(q, v, a)`` (b, N, N) at the rows of ``X`` and the accelerations ``a`` (b, N)."""
        n = self.num_dof
        if not self._has_covariance:
            return np.zeros((len(X), n, n))
        return np.asarray(self.model.torque_variance(X[:, :n], X[:, n:], a), dtype=float).reshape(len(X), n, n)

    def __repr__(self):
        return (f"ModelDynamics({type(self.model).__name__}, period={self.period:g}, "
                f"integrator={self.integrator!r}, substeps={self.substeps})")
