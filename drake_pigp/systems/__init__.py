"""Drake ``LeafSystem`` s wrapping learned (or parametric) models: the only package importing
``pydrake.systems``.

* :class:`LagrangianGPDynamics` -- a model's forward dynamics as a continuous plant (float and
  AutoDiffXd, so ``Linearize``/LQR/``DirectCollocation`` work on it).
* :class:`AugmentedPDController` -- the seed's augmented PD tracking law.
* :class:`MomentumObserver` -- generalized-momentum observer, static or Σ-adaptive gain.
* ``ModelPredictiveController`` (``mpc.py``) and ``GPReferenceGenerator`` (``reference.py``)
  when those modules are present.
"""

from .controllers import AugmentedPDController
from .dynamics import LagrangianGPDynamics, LagrangianGPDynamics_
from .observers import MomentumObserver

__all__ = ["AugmentedPDController", "LagrangianGPDynamics", "LagrangianGPDynamics_",
           "MomentumObserver"]

try:
    from .mpc import ModelPredictiveController  # noqa: F401
except ImportError:
    pass
else:
    __all__.append("ModelPredictiveController")

try:
    from .reference import GPReferenceGenerator  # noqa: F401
except ImportError:
    pass
else:
    __all__.append("GPReferenceGenerator")
