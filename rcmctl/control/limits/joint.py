"""Joint position limits as velocity dampers."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.limits.base import Limit, LimitKind, LimitRows
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidValue
from rcmctl.kinematics.robot import Robot

Vec = NDArray[np.float64]


class JointPositionLimit(Limit):
    """Velocity damper on the joint position limits (continuous joints have none).

    Rows: v_i <= gain (q_max,i - margin - q_i) / dt and -v_i <= gain (q_i - q_min,i - margin)
    / dt for every joint with finite limits.
    """

    name = "joint_position"
    kind = LimitKind.BOX

    def __init__(self, robot: Robot, dt: float, margin: float = 0.0, gain: float = 0.5):
        self.dt = _validate.in_range("dt", dt, 0.0, 1.0)
        self.gain = _validate.in_range("joint position gain", gain, 0.0, 1.0)
        self.margin = _validate.scalar("joint_margin", margin)
        if self.margin < 0:  # a negative margin would move the bounds outward, past the URDF's
            raise InvalidValue(
                f"joint_margin must be >= 0 [rad] (kept inside the URDF position limits), "
                f"got {self.margin}"
            )
        finite = np.flatnonzero(~robot.continuous)
        span = robot.upper[finite] - robot.lower[finite]
        if np.any(2 * self.margin >= span):
            raise InvalidValue(
                f"joint_margin {self.margin} leaves no room in the joint ranges {span.tolist()}"
            )
        self.v_idx = finite
        model = robot.model
        q_of_v = np.empty(robot.nv, dtype=int)
        for j in range(1, model.njoints):
            q_of_v[model.joints[j].idx_v] = model.joints[j].idx_q
        self.q_idx = q_of_v[finite]
        self.upper = robot.upper[finite] - self.margin
        self.lower = robot.lower[finite] + self.margin
        m = finite.size
        # rows as h = k (bound - sign q): upper bounds with +1, lower bounds with -1
        self._bound = np.concatenate([self.upper, -self.lower])
        self._sign = np.concatenate([np.ones(m), -np.ones(m)])
        self._q_rows = np.concatenate([self.q_idx, self.q_idx]).astype(np.int64)
        self._G = np.zeros((2 * m, robot.nv + 1))
        self._G[np.arange(m), finite] = 1.0
        self._G[m + np.arange(m), finite] = -1.0
        self._G.flags.writeable = False  # constant: copied into the stacked rows once
        names = [robot.joint_names[i] for i in finite]
        self.labels = tuple(f"{self.name}:{n}:upper" for n in names) + tuple(
            f"{self.name}:{n}:lower" for n in names
        )

    def rows(self, state: ControlState) -> LimitRows:
        h = np.empty(self._bound.shape[0])
        kernel.joint_damper_h(
            state.q, self._bound, self._sign, self._q_rows, self.gain / self.dt, h, 0
        )
        return LimitRows(self._G, h, self.labels)
