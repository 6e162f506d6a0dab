"""Rotation-angle errors: one definition for the controller, its tasks, the peers and the testbed.

Between two orientations R and R_goal (3, 3):

    full:       angle = ||log(R_goal R^T)||            (rotation vector of the world-frame
                                                        rotation taking R to R_goal) [rad]
    axis only:  angle = arccos(clip(a . a_goal, -1, 1))  a = R e_z, a_goal = R_goal e_z [rad]

The full angle is read from the rotation vector (pinocchio's log3), never from the trace
(arccos((tr(R_goal^T R) - 1) / 2)): near 0 the arccos of the trace loses half the digits
(an angle of 1e-8 rad reads as 0 or 1.5e-8).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

Vec = NDArray[np.float64]


def rotation_angle(R: Vec, R_goal: Vec) -> float:
    """||log(R_goal R^T)|| [rad], in [0, pi]."""
    return float(np.linalg.norm(pin.log3(R_goal @ R.T)))


def axis_angle(a: Vec, a_goal: Vec) -> float:
    """arccos(clip(a . a_goal, -1, 1)) [rad] between two unit vectors, in [0, pi]."""
    return float(np.arccos(np.clip(a @ a_goal, -1.0, 1.0)))


def orientation_angle(R: Vec, R_goal: Vec, axis_only: bool = False) -> float:
    """Angle [rad] from R to R_goal: `rotation_angle`, or `axis_angle` of their z axes
    (the optical axes, for camera frames) when `axis_only` (roll about the axis is free)."""
    if axis_only:
        return axis_angle(R[:, 2], R_goal[:, 2])
    return rotation_angle(R, R_goal)
