"""drake_pigp: learned, physics-informed model blocks for Drake.

Layers (imports only point downwards, see ``../shared/DESIGN.md``):

* :mod:`drake_pigp.gp` -- GP core (JAX, float64, no Drake).
* :mod:`drake_pigp.models` -- physics-structured learners such as the Lagrangian GP (no Drake).
* :mod:`drake_pigp.plants` -- ground-truth ``MultibodyPlant`` s and the ``MultibodyModel`` adapter.
* :mod:`drake_pigp.systems` -- Drake ``LeafSystem`` s wrapping trained models.
"""

__version__ = "0.1.0"
