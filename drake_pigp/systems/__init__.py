"""Drake ``LeafSystem`` s wrapping learned (or parametric) models: the only package importing
``pydrake.systems``.

* :class:`LagrangianGPDynamics` -- a model's forward dynamics as a continuous plant (float and
  AutoDiffXd, so ``Linearize``/LQR/``DirectCollocation`` work on it, built with
  ``hold_nonfinite_input=False``).

Every system keeps its memory in its Context and follows one non-finite-input policy, stated in
:mod:`drake_pigp.systems._protocol`.
* :class:`AugmentedPDController` -- the seed's augmented PD tracking law.
* :class:`ProjectorPDController` -- projector-based PD+ (Evangelisti, Della Santina & Hirche
  2024), optionally with the variance-adaptive gain :class:`VarianceAdaptiveGain`.
* :class:`MomentumObserver` -- generalized-momentum observer, static or Σ-adaptive gain.
* :class:`ModelPredictiveController` -- MPC built once, updated in place (QP / RTI / NLP).
* :class:`GPReferenceGenerator` -- GP reference and its flat-output derivatives over a horizon.
"""

from .controllers import AugmentedPDController
from .dynamics import LagrangianGPDynamics, LagrangianGPDynamics_
from .mpc import ModelPredictiveController
from .observers import MomentumObserver
from .projector import ProjectorPDController, VarianceAdaptiveGain
from .reference import GPReferenceGenerator

__all__ = ["AugmentedPDController", "GPReferenceGenerator", "LagrangianGPDynamics",
           "LagrangianGPDynamics_", "ModelPredictiveController", "MomentumObserver",
           "ProjectorPDController", "VarianceAdaptiveGain"]
