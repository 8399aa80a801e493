"""Physics-structured learners (JAX/NumPy; never imports pydrake).

* :class:`LagrangianGP` — the Lagrangian Gaussian process of seed 001 (:mod:`.lgp`): its
  hyperparameter tree and initial heuristics (:mod:`.lgp_hyperparameters`), training by the shared
  GP trainer (:mod:`.lgp_fit`), the posterior object and the joint Gram (:mod:`.lgp_posterior`),
  the closed-form matrix kernels (:mod:`.lgp_kernels`), the uniform error bound
  (:mod:`.error_bound`) and the NumPy evaluator of a posterior for Drake callbacks (:mod:`.lgp_compiled`).
* :class:`PortHamiltonianGP` — the GP port-Hamiltonian system of seed 000 (Beckers et al. 2022,
  :mod:`.phgp`): GP prior on the Hamiltonian, ``J`` skew and ``R ⪰ 0`` by construction.
* :class:`DEConstrainedGP` — a GP constrained by a differential equation at collocation points
  through seed 000's virtual likelihood (Long et al. 2022, :mod:`.degp`), with learnable
  :class:`PhysicalParameters`; :mod:`.allen_cahn` is its reference solver.
* :class:`DeepLagrangianNetwork`, :class:`DelanEnsemble` — structured DeLaN (Lutter et al. 2019)
  and its ensemble (:mod:`.delan`, equinox + optax); :class:`MLPInverseDynamics` and
  :class:`BlackBoxGP` — black-box baselines (:mod:`.baselines`). All follow
  ``fit(q, v, vdot, tau, seed=...)`` and ``inverse_dynamics(q, v, vdot) -> (tau, cov)``. They are
  imported on first use, so ``import drake_pigp.models`` does not load equinox.
* :class:`PhysicsInformedControlNetwork` -- a PINC (Antonelo et al. 2022) of a known model
  :class:`TwoLinkArm` or :class:`VanDerPol` (:mod:`.pinc`); :class:`PhysicsInformedNetwork` -- a
  PINN of an autonomous system such as :class:`DampedPendulum` (:mod:`.pinn`);
  :class:`InputConvexNetwork`, :class:`MonotoneNetwork` -- networks constrained by structure
  (:mod:`.constrained_nn`). Lazily imported as well.
* :class:`TwoLinkModel` -- the seed's planar two-link arm of uniform rods in closed form, with the
  model protocol (:mod:`.two_link`): a parametric model and L-GP prior that costs a few flops per call.
"""

from drake_pigp.models.degp import DEConstrainedGP, PhysicalParameters
from drake_pigp.models.lgp import LagrangianGP
from drake_pigp.models.lgp_hyperparameters import LagrangianGPHyperparameters
from drake_pigp.models.lgp_posterior import LagrangianGPPosterior
from drake_pigp.models.lgp_sparse import SparseLagrangianGP
from drake_pigp.models.two_link import TwoLinkModel
from drake_pigp.models.phgp import PortHamiltonianGP, PortHamiltonianGPPosterior, PortHamiltonianStructure

_LAZY = {"DeepLagrangianNetwork": "delan", "DelanEnsemble": "delan",
         "MLPInverseDynamics": "baselines", "BlackBoxGP": "baselines",
         "PhysicsInformedControlNetwork": "pinc", "TwoLinkArm": "pinc", "VanDerPol": "pinc",
         "PhysicsInformedNetwork": "pinn", "DampedPendulum": "pinn",
         "InputConvexNetwork": "constrained_nn", "MonotoneNetwork": "constrained_nn"}

__all__ = ["BlackBoxGP", "DEConstrainedGP", "DampedPendulum", "DeepLagrangianNetwork", "DelanEnsemble",
           "InputConvexNetwork", "LagrangianGP", "LagrangianGPHyperparameters", "LagrangianGPPosterior",
           "MLPInverseDynamics", "MonotoneNetwork", "PhysicalParameters", "PhysicsInformedControlNetwork",
           "PhysicsInformedNetwork", "PortHamiltonianGP", "PortHamiltonianGPPosterior", "PortHamiltonianStructure",
           "SparseLagrangianGP", "TwoLinkArm", "TwoLinkModel", "VanDerPol"]


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"drake_pigp.models.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'drake_pigp.models' has no attribute {name!r}")
