"""Drake ``LeafSystem`` s wrapping learned (or parametric) models: the only package importing
``pydrake.systems``.

* :class:`LagrangianGPDynamics` -- a model's forward dynamics as a continuous plant (float and
  AutoDiffXd, so ``Linearize``/LQR/``DirectCollocation`` work on it, built with
  ``hold_nonfinite_input=False``).

Every system keeps its memory in its Context and follows one non-finite-input policy, stated in
:mod:`drake_pigp.systems._protocol`.
* :class:`AugmentedPDController` -- the seed's augmented PD tracking law;
  :func:`add_inverse_dynamics_actuation` -- Drake's inverse dynamics with the discrete plant's implicit damping.
* :class:`ProjectorPDController` -- projector-based PD+ (Evangelisti, Della Santina & Hirche
  2024), optionally with the variance-adaptive gain :class:`VarianceAdaptiveGain`.
* :class:`MomentumObserver` -- generalized-momentum observer, static or Σ-adaptive gain.
* :class:`PortHamiltonianGPDynamics` -- a learned port-Hamiltonian GP as a continuous plant (``"u"`` in,
  ``"state"``, ``"y"``, ``"hamiltonian"`` out; float and AutoDiffXd).
* :class:`ModelPredictiveController` -- a :mod:`drake_pigp.control` OCP and solver strategy as a
  periodic discrete-update system (status layout :class:`MpcStatus`).
* :class:`GPReferenceGenerator` -- GP reference and its flat-output derivatives over a horizon;
  :func:`sample_hold` -- sampled measurements for its ``"measurement"`` port.
* :class:`EnergyShapingController` -- energy-shaping swing-up on a model's own energies, latching
  to the LQR of :func:`upright_lqr`.
* :class:`PincDynamics` -- a PINC as a discrete-time block (period ``T_s``, ``"u"`` in, ``"state"``
  out); :func:`plant_flow` -- a ``MultibodyPlant``'s flow over a held input (the PINC's data).
* :class:`JointFriction` -- a friction law (:mod:`drake_pigp.plants.friction`) as a joint torque.

Helpers: :class:`MemoizingEvaluator` and :class:`FrozenVariance` wrap a model for replays
(:func:`replay_observers`, :func:`contact_free_residual_covariance`).
"""

from .controllers import AugmentedPDController, add_inverse_dynamics_actuation
from .dynamics import LagrangianGPDynamics, LagrangianGPDynamics_
from .energy import EnergyShapingController, upright_lqr
from .evaluators import FrozenVariance, MemoizingEvaluator
from .friction import JointFriction
from .mpc import ModelPredictiveController, MpcStatus
from .observers import MomentumObserver
from .pinc import PincDynamics, plant_flow
from .port_hamiltonian import PortHamiltonianGPDynamics, PortHamiltonianGPDynamics_
from .projector import ProjectorPDController, VarianceAdaptiveGain
from .reference import GPReferenceGenerator, sample_hold
from .replay import contact_free_residual_covariance, replay_observers

__all__ = ["AugmentedPDController", "add_inverse_dynamics_actuation", "EnergyShapingController", "FrozenVariance", "GPReferenceGenerator",
           "JointFriction", "LagrangianGPDynamics", "LagrangianGPDynamics_", "MemoizingEvaluator",
           "ModelPredictiveController", "MomentumObserver", "MpcStatus", "PincDynamics", "PortHamiltonianGPDynamics",
           "PortHamiltonianGPDynamics_", "ProjectorPDController", "sample_hold", "VarianceAdaptiveGain",
           "contact_free_residual_covariance", "plant_flow", "replay_observers", "upright_lqr"]
