"""The laparoscope: a straight shaft on a robot frame with a camera at its tip.

Geometry (all in the shaft-base frame `scope_base`, which is the mount frame
composed with `mount_offset`):

- the shaft runs along +z from the shaft base p_ee (z = 0) to the optical
  centre p_cam at the tip (z = length);
- the camera frame `scope_camera` sits at the tip, OpenCV convention (z along
  the optical axis, x right, y down). For a forward-viewing scope (angle 0)
  its axes equal the shaft-base axes; an angled scope tilts the optical axis
  by `angle` about the camera x axis, towards -y (image "up"):
  z_cam = (0, -sin(angle), cos(angle)) in shaft-base coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rcmctl.errors import InvalidValue
from rcmctl.kinematics.robot import Robot

FRAME_BASE = "scope_base"  # p_ee: shaft base, where the scope is clamped
FRAME_TIP = "scope_tip"  # p_cam: optical centre, axes parallel to scope_base
FRAME_CAMERA = "scope_camera"  # camera frame at the tip (OpenCV convention)


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class Laparoscope:
    """A rigid laparoscope mounted on a robot frame.

    Attributes:
        mount_frame: robot frame the scope is clamped to (e.g. the flange).
        length: shaft length L from shaft base to optical centre [m].
        angle: viewing angle of the optics [rad]; 0 forward-viewing, ~0.52 for 30 deg.
        mount_offset: pose of the shaft base in the mount frame (shaft along its +z).
    """

    mount_frame: str
    length: float = 0.35  # [m] typical 10 mm laparoscope working length
    angle: float = 0.0  # [rad]
    mount_offset: pin.SE3 = field(default_factory=pin.SE3.Identity)

    def __post_init__(self) -> None:
        if not isinstance(self.mount_frame, str):
            raise InvalidValue(
                f"scope mount_frame: expected a frame name (str) of the robot, got "
                f"{self.mount_frame!r} (a robot loaded from a URDF path has no "
                "default_mount_frame: name its flange frame)"
            )
        if not (np.isfinite(self.length) and self.length > 0):
            raise InvalidValue(f"scope length must be > 0 [m], got {self.length}")
        if not (np.isfinite(self.angle) and abs(self.angle) < np.pi / 2):
            raise InvalidValue(f"scope angle must be in (-pi/2, pi/2) [rad], got {self.angle}")
        if not isinstance(self.mount_offset, pin.SE3):
            raise InvalidValue(
                f"mount_offset must be a pinocchio.SE3, got {type(self.mount_offset).__name__}"
            )

    @classmethod
    def from_xyz_rpy(
        cls,
        mount_frame: str,
        length: float,
        angle_deg: float = 0.0,
        xyz: tuple[float, float, float] = (0.0, 0.0, 0.0),
        rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> Laparoscope:
        """Build from a mount offset given as translation [m] and roll-pitch-yaw [rad]."""
        offset = pin.SE3(pin.rpy.rpyToMatrix(*map(float, rpy)), np.asarray(xyz, dtype=float))
        return cls(mount_frame, float(length), float(np.deg2rad(angle_deg)), offset)

    @property
    def T_tip_base(self) -> pin.SE3:
        """Pose of the tip (optical centre) frame in the shaft-base frame."""
        return pin.SE3(np.eye(3), np.array([0.0, 0.0, self.length]))

    @property
    def T_camera_base(self) -> pin.SE3:
        """Pose of the camera frame (OpenCV) in the shaft-base frame."""
        return pin.SE3(_rot_x(self.angle), np.array([0.0, 0.0, self.length]))

    def attach(self, robot: Robot) -> tuple[int, int, int]:
        """Add scope_base, scope_tip and scope_camera frames to the robot's model.

        Returns the frame ids (base, tip, camera). Raises `FrameNotFound` (listing the
        robot's frames) when the mount frame does not exist.
        """
        base = robot.add_frame(FRAME_BASE, self.mount_frame, self.mount_offset)
        tip = robot.add_frame(FRAME_TIP, self.mount_frame, self.mount_offset * self.T_tip_base)
        cam = robot.add_frame(
            FRAME_CAMERA, self.mount_frame, self.mount_offset * self.T_camera_base
        )
        return base, tip, cam
