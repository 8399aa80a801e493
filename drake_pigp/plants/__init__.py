"""Ground-truth ``MultibodyPlant`` s and the ``MultibodyModel`` adapter (the model protocol).

* :func:`make_two_link_plant` -- the seed's unit two-link (uniform rods, damping).
* :func:`make_iiwa14_plant` -- a 7-DoF KUKA iiwa 14 from published inertial parameters.
* :class:`MultibodyModel` -- ``mass_matrix`` / ``bias_term`` / ``gravity`` / ``dissipation`` /
  ``coriolis_matrix`` / ``inverse_dynamics`` / ``forward_dynamics`` of any such plant (exact or
  with wrong parameters), and ``compile()`` for Drake callbacks.
  :func:`set_rotor_inertia` puts reflected rotor inertias into a plant context.
* :class:`StribeckCoulombFriction`, :class:`ModelWithFriction` -- a drive's friction law and a
  model with it added (:mod:`.friction`).
* :func:`simulate_robot_log`, :class:`RobotLog` -- long 1 kHz joint logs of the arm with drive
  friction, encoder positions and Savitzky-Golay derivatives (:mod:`.robot_log`).
* :func:`make_soft_chain_plant`, :class:`PiecewiseConstantCurvature` -- the 100-link soft arm and
  its piecewise-constant-curvature reduction (its reduced models: :mod:`.soft_chain`).
* :func:`make_spring_chain_plant`, :func:`spring_chain_port_hamiltonian` -- a mass–spring–damper chain
  on prismatic joints and its port-Hamiltonian form (:mod:`.spring_chain`).
"""

from .adapter import MultibodyModel, joint_damping, set_rotor_inertia
from .friction import ModelWithFriction, StribeckCoulombFriction
from .iiwa import make_iiwa14_plant
from .robot_log import RobotLog, SavitzkyGolay, Sensors, cached_robot_log, log_excitation, simulate_robot_log
from .soft_chain import PiecewiseConstantCurvature, make_soft_chain_plant
from .spring_chain import make_spring_chain_plant, spring_chain_port_hamiltonian
from .two_link import make_two_link_plant, two_link_closed_form

__all__ = ["ModelWithFriction", "MultibodyModel", "joint_damping", "PiecewiseConstantCurvature", "RobotLog", "SavitzkyGolay",
           "Sensors", "StribeckCoulombFriction", "cached_robot_log", "log_excitation", "simulate_robot_log",
           "make_iiwa14_plant", "make_soft_chain_plant", "make_spring_chain_plant", "make_two_link_plant",
           "set_rotor_inertia", "spring_chain_port_hamiltonian", "two_link_closed_form"]
