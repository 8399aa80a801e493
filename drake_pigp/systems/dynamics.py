"""``LagrangianGPDynamics``: a learned Euler-Lagrange model as a continuous-time Drake system.

State ``x = [q; v]`` (second-order structure, ``qdot = v``), input ``"tau"`` (and, with
``external_torque=True``, ``"tau_ext"``), output ``"state"`` (a state output port: no direct
feedthrough) and ``"status"``. The time derivatives are the model's forward dynamics::

    qdot = v,    vdot = M^(q)^{-1} (tau + tau_ext - C^(q, v) v - g^(q) - tau^_f(q, v))

evaluated by ``model.forward_dynamics`` (the compiled NumPy evaluator when the model has
``compile()``).

It is a ``TemplateSystem`` over ``float`` and ``AutoDiffXd`` so that Drake's ``Linearize``,
``LinearQuadraticRegulator`` and ``DirectCollocation`` work on a learned model. For
``AutoDiffXd`` the derivative of ``vdot`` is propagated by the chain rule with the Jacobians
``(dvdot/dq, dvdot/dv, dvdot/dtau)`` of :func:`forward_dynamics_jacobian_fn`: the model's own
``forward_dynamics_jacobian``, or its public ``inverse_dynamics_jacobian`` through the implicit
function theorem, or JAX ``jacfwd`` of a JAX ``forward_dynamics_jax``.

Non-finite inputs follow the package's policy (:mod:`drake_pigp.systems._protocol`): while an input
is non-finite, the derivatives are evaluated at the last finite ``tau`` and ``tau_ext``
(discrete-state groups of the Context, stored at every simulator step, with ``nonfinite_count``)
and ``"status"`` reads ``[1, count]`` (``[0, count]`` when finite). Drake's ``Linearize``,
``LinearQuadraticRegulator`` and ``DirectCollocation`` accept only systems whose state is
continuous: build the block with ``hold_nonfinite_input=False`` for them (no discrete state; a
non-finite input then raises ``ValueError`` and ``status[1]`` stays 0).
"""

from __future__ import annotations

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.systems.framework import ContinuousStateIndex, LeafSystem_
from pydrake.systems.scalar_conversion import TemplateSystem

from ._protocol import NonFinitePolicy, all_finite, resolve_model

__all__ = ["LagrangianGPDynamics", "LagrangianGPDynamics_", "forward_dynamics_jacobian_fn"]


def forward_dynamics_jacobian_fn(model):
    """A function ``(q, v, tau) -> (dvdot/dq, dvdot/dv, dvdot/dtau)`` for ``model``, or None.

    In order of preference:

    1. ``model.forward_dynamics_jacobian`` (e.g. ``MultibodyModel``: Drake AutoDiffXd);
    2. ``model.inverse_dynamics_jacobian(q, v, vdot) -> (dtau/dq, dtau/dv)`` (e.g. the public
       ``LagrangianGP.inverse_dynamics_jacobian``: JAX for the GP part, Drake AutoDiffXd for its
       prior) through the implicit function theorem on ``tau = ID(q, v, vdot)``:
       ``dvdot/dtau = M^{-1}``, ``dvdot/d(q, v) = -M^{-1} dID/d(q, v)`` at ``vdot = FD(q, v, tau)``;
    3. JAX ``jacfwd`` of ``model.forward_dynamics_jax`` (a JAX function), else of
       ``model.forward_dynamics`` when it traces under JAX.
    """
    if callable(getattr(model, "forward_dynamics_jacobian", None)):
        return model.forward_dynamics_jacobian
    id_jac = getattr(model, "inverse_dynamics_jacobian", None)
    if callable(id_jac):
        evaluator = model.compile() if callable(getattr(model, "compile", None)) else model

        def implicit(q, v, tau):
            vdot = np.asarray(evaluator.forward_dynamics(q, v, tau), dtype=float)
            Minv = np.linalg.inv(np.asarray(evaluator.mass_matrix(q), dtype=float))
            dq, dv = id_jac(q, v, vdot)
            return -Minv @ dq, -Minv @ dv, Minv

        return implicit
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    fn = getattr(model, "forward_dynamics_jax", None)
    if not callable(fn):
        fn = model.forward_dynamics
    jac = jax.jit(jax.jacfwd(fn, argnums=(0, 1, 2)))
    n = int(model.num_dof)
    try:  # probe: does the function trace under JAX?
        jac(jnp.zeros(n), jnp.zeros(n), jnp.zeros(n))
    except Exception:  # noqa: BLE001 -- a NumPy-only model: no JAX Jacobian available
        return None

    def jacobian(q, v, tau):
        Jq, Jv, Jt = jac(jnp.asarray(q), jnp.asarray(v), jnp.asarray(tau))
        return np.asarray(Jq), np.asarray(Jv), np.asarray(Jt)

    return jacobian


def _value_and_gradient(x):
    """Values (n,) and gradient (n, nd) of an AutoDiffXd vector."""
    x = np.asarray(x, dtype=object).reshape(-1)
    return ExtractValue(x).reshape(-1), ExtractGradient(x)


def _pad(grad, nd):
    if grad.shape[1] == nd:
        return grad
    if grad.shape[1] == 0:
        return np.zeros((grad.shape[0], nd))
    raise ValueError(f"inconsistent AutoDiffXd derivative sizes: {grad.shape[1]} and {nd}")


@TemplateSystem.define("LagrangianGPDynamics_")
def LagrangianGPDynamics_(T):
    class Impl(LeafSystem_[T]):
        """A learned Lagrangian model (``model`` protocol) as a Drake system; see the module docstring.

        Args:
          model: any object with ``forward_dynamics(q, v, tau)`` and ``num_dof`` (the
            ``LagrangianGP``, a ``MultibodyModel``, ...); compiled with ``model.compile()`` if
            it has one.
          external_torque: declare the extra input ``"tau_ext"`` (added to ``"tau"``).
          hold_nonfinite_input: hold the last finite torque in the Context (default True, the
            package's non-finite-input policy); False declares no discrete state, as Drake's
            ``Linearize``, ``LinearQuadraticRegulator`` and ``DirectCollocation`` require.
        """

        def _construct(self, model, external_torque=False, hold_nonfinite_input=True, converter=None,
                       _shared=None):
            LeafSystem_[T].__init__(self, converter)
            if _shared is None:
                evaluator, n = resolve_model(model, required=("forward_dynamics",))
                _shared = {"model": model, "evaluator": evaluator, "n": n, "jacobian": None,
                           "external_torque": bool(external_torque),
                           "hold_nonfinite_input": bool(hold_nonfinite_input)}
            self._shared = _shared
            self.model = _shared["model"]
            self.external_torque = _shared["external_torque"]
            self.hold_nonfinite_input = _shared["hold_nonfinite_input"]
            self._evaluator = _shared["evaluator"]
            n = self._n = _shared["n"]
            self.DeclareContinuousState(n, n, 0)
            self._tau_port = self.DeclareVectorInputPort("tau", n)
            self._ext_port = (self.DeclareVectorInputPort("tau_ext", n)
                              if self.external_torque else None)
            self.DeclareStateOutputPort("state", ContinuousStateIndex(0))
            inputs = [self._tau_port] + ([self._ext_port] if self._ext_port is not None else [])
            self._policy = None
            if self.hold_nonfinite_input:
                self._policy = NonFinitePolicy(self, inputs)
                self._policy.declare_status_port()
            else:
                self.DeclareVectorOutputPort(
                    "status", 2, self._calc_memoryless_status,
                    prerequisites_of_calc={self.input_port_ticket(p.get_index()) for p in inputs})

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, None, converter=converter, _shared=other._shared)

        @property
        def num_dof(self):
            return self._n

        def nonfinite_count(self, context):
            """The steps with a non-finite input so far in this system's ``context`` (0 without
            the hold)."""
            return 0 if self._policy is None else self._policy.count(context)

        def _total_torque(self, context):
            tau = self._tau_port.Eval(context)
            if self._ext_port is not None:
                tau = tau + self._ext_port.Eval(context)
            return tau

        def _torque(self, context):
            """The total torque the derivatives use: held while non-finite (or raise, memoryless)."""
            if self._policy is not None:
                tau, *tau_ext = self._policy.inputs(context)
                return tau + tau_ext[0] if tau_ext else tau
            tau = self._total_torque(context)
            if not all_finite(tau):
                raise ValueError(f"tau: expected finite values (LagrangianGPDynamics with "
                                 f"hold_nonfinite_input=False), found {_value_and_gradient(tau)[0]}")
            return tau

        def _calc_memoryless_status(self, context, output):
            flag = 0.0 if all_finite(self._total_torque(context)) else 1.0
            output.SetFromVector(np.array([flag, 0.0]) if T == float else
                                 np.array([AutoDiffXd(flag), AutoDiffXd(0.0)]))

        def DoCalcTimeDerivatives(self, context, derivatives):
            n = self._n
            x = context.get_continuous_state_vector().CopyToVector()
            tau = self._torque(context)
            if T == float:
                vdot = self._evaluator.forward_dynamics(x[:n], x[n:], tau)
                derivatives.get_mutable_vector().SetFromVector(np.concatenate([x[n:], vdot]))
                return
            # AutoDiffXd: chain rule through the model's Jacobians.
            x_val, x_grad = _value_and_gradient(x)
            tau_val, tau_grad = _value_and_gradient(tau)
            nd = max(x_grad.shape[1], tau_grad.shape[1])
            x_grad, tau_grad = _pad(x_grad, nd), _pad(tau_grad, nd)
            q, v = x_val[:n], x_val[n:]
            vdot = np.asarray(self._evaluator.forward_dynamics(q, v, tau_val), dtype=float)
            if self._shared["jacobian"] is None:
                jac = forward_dynamics_jacobian_fn(self.model)
                if jac is None:
                    raise TypeError(
                        "LagrangianGPDynamics: AutoDiffXd needs the Jacobian of the forward "
                        f"dynamics; {type(self.model).__name__} has neither "
                        "`forward_dynamics_jacobian` nor a JAX-traceable forward dynamics")
                self._shared["jacobian"] = jac
            Jq, Jv, Jt = self._shared["jacobian"](q, v, tau_val)
            vdot_grad = Jq @ x_grad[:n] + Jv @ x_grad[n:] + Jt @ tau_grad
            value = np.concatenate([v, vdot])
            grad = np.vstack([x_grad[n:], vdot_grad])
            derivatives.get_mutable_vector().SetFromVector(
                InitializeAutoDiff(value, grad).reshape(-1))

    return Impl


LagrangianGPDynamics = LagrangianGPDynamics_[None]
