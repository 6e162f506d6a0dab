"""Virtual-axis RCM kinematics (paper Sec. IV-A), numeric through pinocchio.

The RCM point is a point of the shaft parametrised by the virtual insertion
coordinate lambda:

    p_rcm(q, lambda) = p_ee(q) + lambda (p_cam(q) - p_ee(q))
    J_rcm = [(1 - lambda) J_p_ee + lambda J_p_cam,  p_cam - p_ee]     (3 x (nv + 1))

with p_ee the shaft base (lambda = 0) and p_cam the optical centre (lambda = 1).
The insertion depth below the trocar is (1 - lambda) L: deeper = smaller lambda.
The shaft axis is u = (p_cam - p_ee) / L, with J_u = -[u]x J_omega (3 x nv),
J_omega the world-aligned angular Jacobian of the shaft.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.kinematics.robot import Robot
from rcmctl.kinematics.tool import Laparoscope

Vec = NDArray[np.float64]
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def skew(v: Vec) -> Vec:
    """[v]x such that [v]x w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rcm_error_norm(p_trocar: Vec, p_rcm: Vec) -> float:
    """||p_trocar - p_rcm|| [m]: the RCM error (what the RCM task drives to zero and the
    safety monitor bounds), for (3,) arrays the caller has validated."""
    e = p_trocar - p_rcm
    return math.sqrt(float(e @ e))


@dataclass(frozen=True)
class LambdaAt:
    """The shaft point closest to a point (e.g. the trocar)."""

    lam: float  # lambda of the closest point on the (infinite) shaft line
    distance: float  # [m] distance from the point to the shaft line
    insertion_depth: float  # [m] (1 - lam) L: shaft length beyond the point


class KinematicState:
    """Forward kinematics and Jacobians of the scope at one configuration.

    Computed once at construction; every property reads from it. Arrays returned
    are owned by the state (do not modify them).
    """

    def __init__(self, kin: RcmKinematics, q: Vec):
        self.q = q
        model, data = kin.robot.model, kin.robot.data
        pin.computeJointJacobians(model, data, q)  # includes forward kinematics
        pin.updateFramePlacement(model, data, kin.frame_base)
        pin.updateFramePlacement(model, data, kin.frame_camera)
        oMb = data.oMf[kin.frame_base]
        oMc = data.oMf[kin.frame_camera]
        self.R_base_world: Vec = oMb.rotation.copy()  # shaft-base axes in world
        self.p_ee: Vec = oMb.translation.copy()
        self.R_cam_world: Vec = oMc.rotation.copy()  # camera axes in world
        self.p_cam: Vec = oMc.translation.copy()
        J_base = pin.getFrameJacobian(model, data, kin.frame_base, _LWA)
        J_cam = pin.getFrameJacobian(model, data, kin.frame_camera, _LWA)
        self.J_p_ee: Vec = J_base[:3]  # (3, nv)
        self.J_p_cam: Vec = J_cam[:3]  # (3, nv)
        self.J_omega: Vec = J_base[3:]  # (3, nv); the whole scope is one rigid body
        self.length = kin.scope.length

    @property
    def u(self) -> Vec:
        """Shaft axis (unit), from p_ee toward p_cam, in world."""
        return self.R_base_world[:, 2]

    @property
    def J_u(self) -> Vec:
        """du/dq (3, nv): u' = omega x u = -[u]x J_omega q'."""
        return -skew(self.u) @ self.J_omega

    @property
    def optical_axis(self) -> Vec:
        """Optical axis (camera z) in world; equals u for a forward-viewing scope."""
        return self.R_cam_world[:, 2]

    @property
    def T_cam_world(self) -> pin.SE3:
        """Pose of the camera frame in world: p_world = T_cam_world * p_camera."""
        return pin.SE3(self.R_cam_world, self.p_cam)

    def p_rcm(self, lam: float) -> Vec:
        return self.p_ee + lam * (self.p_cam - self.p_ee)

    def jacobian(self, lam: float) -> Vec:
        """J_rcm (3, nv + 1) = [(1 - lam) J_p_ee + lam J_p_cam, p_cam - p_ee]."""
        J = np.empty((3, self.J_p_ee.shape[1] + 1))
        J[:, :-1] = (1.0 - lam) * self.J_p_ee + lam * self.J_p_cam
        J[:, -1] = self.p_cam - self.p_ee
        return J

    def lambda_at(self, point: Vec) -> LambdaAt:
        d = self.p_cam - self.p_ee
        lam = float(np.dot(point - self.p_ee, d) / np.dot(d, d))
        dist = float(np.linalg.norm(self.p_ee + lam * d - point))
        return LambdaAt(lam, dist, (1.0 - lam) * self.length)


class RcmKinematics:
    """RCM kinematics of a laparoscope on a robot.

    Attaching the scope adds the frames `scope_base`, `scope_tip`, `scope_camera`
    to `robot.model`.

    All methods validate their inputs (shape, finiteness) and raise typed errors
    from `rcmctl.errors`. For several quantities at one configuration, call
    `state(q)` once and read its properties.
    """

    def __init__(self, robot: Robot, scope: Laparoscope):
        self.robot = robot
        self.scope = scope
        self.frame_base, self.frame_tip, self.frame_camera = scope.attach(robot)

    @property
    def nv(self) -> int:
        return self.robot.nv

    def state(self, q: ArrayLike) -> KinematicState:
        """Validate q and compute the scope's kinematics there."""
        return KinematicState(self, self.robot.check_q(q))

    def p_rcm(self, q: ArrayLike, lam: float) -> Vec:
        """p_rcm(q, lam) = p_ee + lam (p_cam - p_ee) [m], world frame."""
        return self.state(q).p_rcm(_validate.scalar("lam", lam))

    def jacobian(self, q: ArrayLike, lam: float) -> Vec:
        """J_rcm(q, lam) (3, nv + 1): d p_rcm / d [v; lambda_dot]."""
        return self.state(q).jacobian(_validate.scalar("lam", lam))

    def rcm_error(self, q: ArrayLike, lam: float, p_trocar: ArrayLike) -> Vec:
        """p_trocar - p_rcm(q, lam) (3,) [m]; the RCM task drives it to zero."""
        p_t = _validate.vector("p_trocar", p_trocar, 3)
        return p_t - self.p_rcm(q, lam)

    def rcm_error_norm(self, q: ArrayLike, lam: float, p_trocar: ArrayLike) -> float:
        """||p_trocar - p_rcm(q, lam)|| [m] (`rcm_error_norm`), inputs validated."""
        p_t = _validate.vector("p_trocar", p_trocar, 3)
        return rcm_error_norm(p_t, self.p_rcm(q, lam))

    def lambda_at(self, q: ArrayLike, p_trocar: ArrayLike) -> LambdaAt:
        """lambda of the shaft point closest to p_trocar, its distance and insertion depth."""
        return self.state(q).lambda_at(_validate.vector("p_trocar", p_trocar, 3))

    def insertion_depth(self, lam: float) -> float:
        """(1 - lam) L [m]: shaft length below the RCM point."""
        return (1.0 - _validate.scalar("lam", lam)) * self.scope.length

    def axis(self, q: ArrayLike) -> Vec:
        """Shaft axis u(q) (3,), unit, world frame."""
        return self.state(q).u.copy()

    def axis_jacobian(self, q: ArrayLike) -> Vec:
        """J_u(q) (3, nv)."""
        return self.state(q).J_u

    def camera_pose(self, q: ArrayLike) -> pin.SE3:
        """T_cam_world: camera frame (OpenCV) in world."""
        return self.state(q).T_cam_world

    def p_ee(self, q: ArrayLike) -> Vec:
        return self.state(q).p_ee

    def p_cam(self, q: ArrayLike) -> Vec:
        return self.state(q).p_cam
