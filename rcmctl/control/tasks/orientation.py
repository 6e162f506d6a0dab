"""Orientation task: the camera frame (or only its optical axis) toward a reference."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import Task
from rcmctl.kinematics.rcm import skew
from rcmctl.kinematics.rotation import orientation_angle

Vec = NDArray[np.float64]


class OrientationTask(Task):
    """Camera orientation toward R_des.

    Full (3 rows): e = log(R_des R_cam^T) (world-frame rotation vector), and with
    R_cam_dot = [omega]x R_cam, e_dot = -Jlog(R_des R_cam^T) omega, so
    J = Jlog(R_des R_cam^T) [J_omega, 0] (Jlog: pinocchio's right Jacobian inverse of log3).

    Axis only (2 rows; roll about the optical axis left free): with a the optical axis
    and a_des = R_des e_z, e = T^T (a x a_des), T = R_des[:, :2]; e_dot = -J xi_dot with
    J = -T^T [a_des]x [a]x [J_omega, 0].
    """

    name = "orientation"

    def __init__(
        self,
        R_des: ArrayLike,
        gain: float = 5.0,
        axis_only: bool = False,
        max_speed: float | None = 1.0,
    ):
        super().__init__(gain, max_speed)
        self.axis_only = bool(axis_only)
        self.R_des = _validate.rotation_matrix("R_des", R_des)
        self._cache: tuple | None = None

    def set_target(self, R_des: ArrayLike, validate: bool = True) -> None:
        """Set R_des; `validate=False` skips the checks (for a caller that built R_des itself)."""
        self.R_des = _validate.rotation_matrix("R_des", R_des) if validate else np.asarray(R_des)
        self._cache = None

    @property
    def n_rows(self) -> int:
        """Number of rows of the task: 2 (axis only) or 3."""
        return 2 if self.axis_only else 3

    def _log(self, state: ControlState) -> tuple[Vec, Vec]:
        """(E, log E) with E = R_des R_cam^T, computed once per (state, R_des)."""
        if self._cache is None or self._cache[0] is not state:
            E = self.R_des @ state.kinematics.R_cam_world.T
            self._cache = (state, E, np.asarray(pin.log3(E)))
        return self._cache[1], self._cache[2]

    def error(self, state: ControlState) -> Vec:
        R = state.kinematics.R_cam_world
        if self.axis_only:
            a, a_des = R[:, 2], self.R_des[:, 2]
            return self.R_des[:, :2].T @ np.cross(a, a_des)
        return self._log(state)[1].copy()

    def jacobian(self, state: ControlState) -> Vec:
        R = state.kinematics.R_cam_world
        if self.axis_only:
            a, a_des = R[:, 2], self.R_des[:, 2]
            M = -self.R_des[:, :2].T @ skew(a_des) @ skew(a)
        else:
            M = np.asarray(pin.Jlog3(self._log(state)[0]))
        J = np.empty((M.shape[0], state.n))  # M [J_omega, 0]
        J[:, :-1] = M @ state.kinematics.J_omega
        J[:, -1] = 0.0
        return J

    def angle(self, state: ControlState) -> float:
        """Angle [rad] from the camera orientation to R_des (`orientation_angle`: the
        optical axes' angle if axis_only)."""
        return orientation_angle(state.kinematics.R_cam_world, self.R_des, self.axis_only)
