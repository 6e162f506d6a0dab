"""Rotation-angle errors: one definition for the controller, its tasks, the peers and the testbed.

Between two orientations R and R_goal (3, 3):

    full:       angle = ||log(R_goal R^T)||              (rotation vector of the world-frame
                                                          rotation taking R to R_goal) [rad]
    axis only:  angle = atan2(||a x a_goal||, a . a_goal)  a = R e_z, a_goal = R_goal e_z [rad]

Both keep their digits near 0, unlike the arccos forms (arccos((tr(R_goal^T R) - 1) / 2),
arccos(a . a_goal)): the arccos of a number within eps of 1 is sqrt(2 eps) ~ 2e-8, so a
1e-8 rad error reads as 0 or 2e-8.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

Vec = NDArray[np.float64]


def rotation_angle(R: Vec, R_goal: Vec) -> float:
    """||log(R_goal R^T)|| [rad], in [0, pi]."""
    return float(np.linalg.norm(pin.log3(R_goal @ R.T)))


def axis_angle(a: Vec, a_goal: Vec) -> float:
    """atan2(||a x a_goal||, a . a_goal) [rad] between two unit vectors, in [0, pi]."""
    c = np.cross(a, a_goal)
    return math.atan2(math.sqrt(float(c @ c)), float(a @ a_goal))


def orientation_angle(R: Vec, R_goal: Vec, axis_only: bool = False) -> float:
    """Angle [rad] from R to R_goal: `rotation_angle`, or `axis_angle` of their z axes
    (the optical axes, for camera frames) when `axis_only` (roll about the axis is free)."""
    if axis_only:
        return axis_angle(R[:, 2], R_goal[:, 2])
    return rotation_angle(R, R_goal)
