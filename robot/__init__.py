"""sloshplan.robot: serial-arm kinematics (URDF via pinocchio), tool transform, upright-tray IK.

Knows nothing of sloshing and never imports the stages.
"""

from sloshplan.robot.dh import COMAU_SMARTSIX, DHChain, dh_fk
from sloshplan.robot.model import IKResult, Robot, load_robot, rot_z

__all__ = ["COMAU_SMARTSIX", "DHChain", "IKResult", "Robot", "dh_fk", "load_robot", "rot_z"]
