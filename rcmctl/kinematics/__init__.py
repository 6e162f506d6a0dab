"""Kinematics layer: robot (URDF), laparoscope, virtual-axis RCM, camera, obstacles, the
rotation-angle errors (`rotation`) and the numerical-rank tolerances (`tolerances`).

`symbolic` (CasADi expressions for the optimisation layers) is imported on its own:
`from rcmctl.kinematics.symbolic import SymbolicKinematics`.
"""

from rcmctl.kinematics.camera import Intrinsics, backproject, project
from rcmctl.kinematics.obstacles import SHAPE_SIZES, Obstacle
from rcmctl.kinematics.rcm import KinematicState, LambdaAt, RcmKinematics
from rcmctl.kinematics.robot import BUNDLED, Robot, load_robot
from rcmctl.kinematics.tool import Laparoscope

__all__ = [
    "BUNDLED",
    "SHAPE_SIZES",
    "Intrinsics",
    "KinematicState",
    "LambdaAt",
    "Laparoscope",
    "Obstacle",
    "RcmKinematics",
    "Robot",
    "backproject",
    "load_robot",
    "project",
]
