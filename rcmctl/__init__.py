"""rcmctl: laparoscope control under the trocar's remote-center-of-motion (RCM) constraint.

Layers (dependencies point down): `cli` -> `bench`, `sim` -> `peers` -> `problem` (the
composition root) -> `control` and `initconf` -> `kinematics`. See docs/architecture.md.

The control core never imports torch or OpenCV; perception lives in the separate
`perception` package and talks to the core through pixel targets. The public names below
are loaded on first use, so `import rcmctl` (and `rcmctl --help`) loads none of pinocchio,
casadi, proxsuite, coal, ruckig, mujoco or placo.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rcmctl._lazy import lazy_attributes
from rcmctl.errors import RcmctlError

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY = {
    "BUNDLED": "rcmctl.kinematics.robot",
    "Robot": "rcmctl.kinematics.robot",
    "load_robot": "rcmctl.kinematics.robot",
    "Laparoscope": "rcmctl.kinematics.tool",
    "KinematicState": "rcmctl.kinematics.rcm",
    "LambdaAt": "rcmctl.kinematics.rcm",
    "RcmKinematics": "rcmctl.kinematics.rcm",
    "Intrinsics": "rcmctl.kinematics.camera",
    "backproject": "rcmctl.kinematics.camera",
    "project": "rcmctl.kinematics.camera",
    "Command": "rcmctl.control.controller",
    "ControllerConfig": "rcmctl.control.controller",
    "Diagnostics": "rcmctl.control.controller",
    "LaparoscopeController": "rcmctl.control.controller",
    "References": "rcmctl.control.controller",
    "Target": "rcmctl.control.controller",
    "Problem": "rcmctl.problem",
}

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


__getattr__, __dir__ = lazy_attributes("rcmctl", _LAZY, globals())


if TYPE_CHECKING:
    from rcmctl.control.controller import (
        Command,
        ControllerConfig,
        Diagnostics,
        LaparoscopeController,
        References,
        Target,
    )
    from rcmctl.kinematics.camera import Intrinsics, backproject, project
    from rcmctl.kinematics.rcm import KinematicState, LambdaAt, RcmKinematics
    from rcmctl.kinematics.robot import BUNDLED, Robot, load_robot
    from rcmctl.kinematics.tool import Laparoscope
    from rcmctl.problem import Problem
