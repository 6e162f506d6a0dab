"""Joint and insertion velocity limits (box rows)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control.limits.base import Limit, LimitKind, LimitRows
from rcmctl.control.state import ControlState
from rcmctl.kinematics.robot import Robot

Vec = NDArray[np.float64]


class VelocityLimit(Limit):
    """|v_i| <= scale v_max,i (URDF velocity limits) and |lambda_dot| <= lambda_rate [1/s]."""

    name = "velocity"
    kind = LimitKind.VELOCITY

    def __init__(self, robot: Robot, scale: float = 0.5, lambda_rate: float = 0.3):
        self.scale = _validate.in_range("velocity scale", scale, 0.0, 1.0)
        self.lambda_rate = _validate.in_range("lambda_rate", lambda_rate, 0.0, np.inf)
        n = robot.nv + 1
        vmax = np.append(self.scale * robot.velocity_limit, self.lambda_rate)
        self.vmax = vmax
        self._G = np.vstack([np.eye(n), -np.eye(n)])
        self._h = np.concatenate([vmax, vmax])
        self._G.flags.writeable = self._h.flags.writeable = False  # constant rows
        names = [*robot.joint_names, "lambda"]
        self.labels = tuple(f"{self.name}:{n}:upper" for n in names) + tuple(
            f"{self.name}:{n}:lower" for n in names
        )

    def rows(self, state: ControlState) -> LimitRows:
        return LimitRows(self._G, self._h, self.labels)
