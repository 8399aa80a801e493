"""Ground-truth ``MultibodyPlant`` s and the ``MultibodyModel`` adapter (the model protocol)."""

from .adapter import MultibodyModel
from .iiwa import make_iiwa14_plant
from .two_link import make_two_link_plant, two_link_closed_form

__all__ = ["MultibodyModel", "make_iiwa14_plant", "make_two_link_plant", "two_link_closed_form"]
