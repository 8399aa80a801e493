"""Ground-truth ``MultibodyPlant`` s and the ``MultibodyModel`` adapter (the model protocol).

* :func:`make_two_link_plant` -- the seed's unit two-link (uniform rods, damping).
* :func:`make_iiwa14_plant` -- a 7-DoF KUKA iiwa 14 from published inertial parameters.
* :class:`MultibodyModel` -- ``mass_matrix`` / ``bias_term`` / ``gravity`` / ``dissipation`` /
  ``coriolis_matrix`` / ``inverse_dynamics`` / ``forward_dynamics`` of any such plant (exact or
  with wrong parameters), and ``compile()`` for Drake callbacks.
* :func:`make_soft_chain_plant`, :class:`PiecewiseConstantCurvature` -- the 100-link soft arm and
  its piecewise-constant-curvature reduction.
"""

from .adapter import MultibodyModel
from .iiwa import make_iiwa14_plant
from .soft_chain import PiecewiseConstantCurvature, make_soft_chain_plant
from .two_link import make_two_link_plant, two_link_closed_form

__all__ = ["MultibodyModel", "PiecewiseConstantCurvature", "make_iiwa14_plant",
           "make_soft_chain_plant", "make_two_link_plant", "two_link_closed_form"]
