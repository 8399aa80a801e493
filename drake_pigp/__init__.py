"""drake_pigp: learned, physics-informed model blocks for Drake.

Layers (imports only point downwards, see ``ARCHITECTURE.md``):

* :mod:`drake_pigp.gp` -- GP core (JAX, float64, no Drake).
* :mod:`drake_pigp.models` -- physics-structured learners such as the Lagrangian GP (no Drake).
* :mod:`drake_pigp.plants` -- ground-truth ``MultibodyPlant`` s and the ``MultibodyModel`` adapter.
* :mod:`drake_pigp.data`, :mod:`drake_pigp.metrics` -- validated samples, error statistics (NumPy).
* :mod:`drake_pigp.control` -- optimal-control problems and their solver strategies
  (``pydrake.solvers``, never ``pydrake.systems``).
* :mod:`drake_pigp.systems` -- Drake ``LeafSystem`` s wrapping trained models.
* :mod:`drake_pigp.studies` -- seeded, resumable studies over any ``concurrent.futures`` executor.
"""

__version__ = "0.1.0"
