"""Orientation task: the camera frame (or only its optical axis) toward a reference."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import KernelTask

Vec = NDArray[np.float64]


class OrientationTask(KernelTask):
    """Camera orientation toward R_des.

    Full (3 rows): e = log(R_des R_cam^T) (world-frame rotation vector), and with
    R_cam_dot = [omega]x R_cam, e_dot = -Jlog(R_des R_cam^T) omega, so
    J = Jlog(R_des R_cam^T) [J_omega, 0] (Jlog: pinocchio's right Jacobian inverse of log3).

    Axis only (2 rows; roll about the optical axis left free): with a the optical axis
    and a_des = R_des e_z, e = T^T (a x a_des), T = R_des[:, :2]; e_dot = -J xi_dot with
    J = -T^T [a_des]x [a]x [J_omega, 0]. The rows come from the control kernel
    (`kernel.task_rows`: pinocchio's log3 / Jlog3 formulas, their Taylor and near-pi
    branches included).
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

    @property
    def code(self) -> int:  # type: ignore[override]
        return kernel.T_AXIS if self.axis_only else kernel.T_ORIENT

    def set_target(self, R_des: ArrayLike, validate: bool = True) -> None:
        """Set R_des; `validate=False` skips the checks (for a caller that built R_des itself)."""
        self.R_des = _validate.rotation_matrix("R_des", R_des) if validate else np.asarray(R_des)

    @property
    def n_rows(self) -> int:
        """Number of rows of the task: 2 (axis only) or 3."""
        return 2 if self.axis_only else 3

    def _params(self, state: ControlState) -> tuple:
        P = np.zeros(kernel.N_PARAMS)
        P[kernel.PR_KAXIS if self.axis_only else kernel.PR_KORI] = self.gain
        P[kernel.PR_MAXW] = 0.0 if self.max_speed is None else self.max_speed
        ff = self.feedforward
        if ff is not None:
            P[kernel.PR_ORI_FF] = 1.0
            ff = np.ascontiguousarray(ff, dtype=float)
            if ff.shape[0] < 3:
                ff = np.concatenate([ff, np.zeros(3 - ff.shape[0])])
        R = np.ascontiguousarray(self.R_des, dtype=float)
        return P, R, None, None, ff

    def angle(self, state: ControlState) -> float:
        """Angle [rad] from the camera orientation to R_des (`orientation_angle`: the
        optical axes' angle if axis_only)."""
        R = np.ascontiguousarray(self.R_des, dtype=float)
        return float(kernel.orientation_error(state.kb, R, self.axis_only))
