"""Physics-structured learners (JAX/NumPy; never imports pydrake).

* :class:`LagrangianGP` — the Lagrangian Gaussian process of seed 001 (:mod:`.lgp`), its
  closed-form matrix kernels (:mod:`.lgp_kernels`), the uniform error bound (:mod:`.error_bound`)
  and a compiled NumPy evaluator for Drake callbacks (:mod:`.lgp_compiled`).
"""

from drake_pigp.models.lgp import LagrangianGP

__all__ = ["LagrangianGP"]
