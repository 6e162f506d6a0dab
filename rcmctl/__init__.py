"""rcmctl: laparoscope control under the trocar's remote-center-of-motion (RCM) constraint.

The control core never imports torch or OpenCV; perception lives in the separate
`perception` package and talks to the core through pixel targets.
"""

from rcmctl.control.controller import (
    Command,
    ControllerConfig,
    Diagnostics,
    LaparoscopeController,
    References,
    Target,
)
from rcmctl.errors import RcmctlError
from rcmctl.kinematics.camera import Intrinsics, backproject, project
from rcmctl.kinematics.rcm import KinematicState, LambdaAt, RcmKinematics
from rcmctl.kinematics.robot import BUNDLED, Robot, load_robot
from rcmctl.kinematics.tool import Laparoscope
from rcmctl.problem import Problem

__version__ = "0.1.0"

__all__ = [
    "BUNDLED",
    "Command",
    "ControllerConfig",
    "Diagnostics",
    "Intrinsics",
    "KinematicState",
    "LambdaAt",
    "Laparoscope",
    "LaparoscopeController",
    "Problem",
    "RcmKinematics",
    "RcmctlError",
    "References",
    "Robot",
    "Target",
    "__version__",
    "backproject",
    "load_robot",
    "project",
]
