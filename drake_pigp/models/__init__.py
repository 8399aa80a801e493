"""Physics-structured learners (JAX/NumPy; never imports pydrake).

* :class:`LagrangianGP` — the Lagrangian Gaussian process of seed 001 (:mod:`.lgp`): its
  hyperparameter tree and initial heuristics (:mod:`.lgp_hyperparameters`), training by the shared
  GP trainer (:mod:`.lgp_fit`), the posterior object and the joint Gram (:mod:`.lgp_posterior`),
  the closed-form matrix kernels (:mod:`.lgp_kernels`), the uniform error bound
  (:mod:`.error_bound`) and the NumPy evaluator of a posterior for Drake callbacks (:mod:`.lgp_compiled`).
"""

from drake_pigp.models.lgp import LagrangianGP
from drake_pigp.models.lgp_hyperparameters import LagrangianGPHyperparameters
from drake_pigp.models.lgp_posterior import LagrangianGPPosterior

__all__ = ["LagrangianGP", "LagrangianGPHyperparameters", "LagrangianGPPosterior"]
