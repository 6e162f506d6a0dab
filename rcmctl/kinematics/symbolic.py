"""CasADi SX kinematics built by walking the pinocchio model.

PyPI's `pin` wheels have no `pinocchio.casadi`, so the forward kinematics are
rebuilt symbolically here from `model.jointPlacements`, the joint types and
the frame placements:

    oMi[j] = oMi[parent(j)] * jointPlacements[j] * M_joint(q_j)
    oMf    = oMi[frame.parentJoint] * frame.placement

Supported joints: revolute (axis-aligned and unaligned), prismatic (aligned
and unaligned), continuous (q_j = (cos, sin)) and fixed (already folded into
placements by pinocchio). Jacobians are returned in the tangent space (nv
columns), like pinocchio's: d f / d v = d f / d q * dq/dv, with dq/dv = 1 for
1-DoF joints and (-sin, cos) for continuous joints.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from rcmctl.errors import UrdfError
from rcmctl.kinematics.rcm import RcmKinematics
from rcmctl.kinematics.robot import _CONTINUOUS, _PRISMATIC, _REVOLUTE


def _rotation_axis_cs(axis: np.ndarray, c: ca.SX, s: ca.SX) -> ca.SX:
    """Rodrigues' rotation about unit `axis` with cos c and sin s."""
    K = ca.SX(
        np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    )
    return ca.SX.eye(3) + s * K + (1.0 - c) * (K @ K)


@dataclass
class _Pose:
    R: ca.SX  # 3 x 3
    p: ca.SX  # 3 x 1

    def compose(self, other: _Pose) -> _Pose:
        return _Pose(self.R @ other.R, self.p + self.R @ other.p)

    @staticmethod
    def constant(M: pin.SE3) -> _Pose:
        return _Pose(ca.SX(M.rotation), ca.SX(M.translation))


def _joint_axis(jm: pin.JointModel, nq: int) -> tuple[np.ndarray, np.ndarray]:
    """(angular, linear) parts of the joint's constant motion subspace S (6 x 1)."""
    jdata = jm.createData()
    q = np.zeros(nq)
    if jm.nq == 2:
        q[jm.idx_q] = 1.0  # (cos, sin) = (1, 0)
    jm.calc(jdata, q)
    S = np.asarray(jdata.S, dtype=float).reshape(6)
    return S[3:], S[:3]


def _joint_motion(jm: pin.JointModel, q: ca.SX, nq: int) -> _Pose:
    """Placement M_joint(q_j) of the joint's child frame relative to its parent frame."""
    kind = jm.shortname()
    iq = jm.idx_q
    angular, linear = _joint_axis(jm, nq)
    if kind in _CONTINUOUS:
        return _Pose(_rotation_axis_cs(angular, q[iq], q[iq + 1]), ca.SX.zeros(3, 1))
    if kind in _REVOLUTE:
        return _Pose(_rotation_axis_cs(angular, ca.cos(q[iq]), ca.sin(q[iq])), ca.SX.zeros(3, 1))
    if kind in _PRISMATIC:
        return _Pose(ca.SX.eye(3), ca.SX(linear) * q[iq])
    raise UrdfError(f"symbolic kinematics: unsupported joint type {kind}")


def frame_poses(model: pin.Model, q: ca.SX, frame_ids: list[int]) -> list[_Pose]:
    """World poses of the given frames as SX expressions of q (nq,)."""
    oMi: list[_Pose] = [_Pose(ca.SX.eye(3), ca.SX.zeros(3, 1))]
    for j in range(1, model.njoints):
        parent = oMi[model.parents[j]]
        placed = parent.compose(_Pose.constant(model.jointPlacements[j]))
        oMi.append(placed.compose(_joint_motion(model.joints[j], q, model.nq)))
    out = []
    for fid in frame_ids:
        frame = model.frames[fid]
        out.append(oMi[frame.parentJoint].compose(_Pose.constant(frame.placement)))
    return out


def tangent_map(model: pin.Model, q: ca.SX) -> ca.SX:
    """dq/dv (nq x nv): identity for 1-DoF joints, (-sin, cos) columns for continuous ones."""
    T = ca.SX.zeros(model.nq, model.nv)
    for j in range(1, model.njoints):
        jm = model.joints[j]
        if jm.nq == 2:
            T[jm.idx_q, jm.idx_v] = -q[jm.idx_q + 1]
            T[jm.idx_q + 1, jm.idx_v] = q[jm.idx_q]
        else:
            T[jm.idx_q, jm.idx_v] = 1.0
    return T


def configuration_from_angles(model: pin.Model, theta: ca.SX) -> ca.SX:
    """q (nq,) from one angle per velocity coordinate (nv,): the smooth chart IPOPT uses."""
    parts = []
    for j in range(1, model.njoints):
        jm = model.joints[j]
        if jm.nq == 2:
            parts += [ca.cos(theta[jm.idx_v]), ca.sin(theta[jm.idx_v])]
        else:
            parts.append(theta[jm.idx_v])
    # joints are stored in increasing idx_q order along model.joints
    return ca.vertcat(*parts)


class SymbolicKinematics:
    """casadi.Function objects for the scope's kinematics.

    All functions take q (nq,) in pinocchio's convention; those with lambda take it
    as a second scalar argument. Jacobians have nv (+1 for lambda) columns.

    Attributes (casadi.Function):
        p_ee(q) -> (3,1), p_cam(q) -> (3,1), R_cam(q) -> (3,3), u(q) -> (3,1),
        J_u(q) -> (3, nv), p_rcm(q, lam) -> (3,1), J_rcm(q, lam) -> (3, nv+1).
    """

    def __init__(self, kin: RcmKinematics):
        model = kin.robot.model
        self.nq, self.nv = int(model.nq), int(model.nv)
        q = ca.SX.sym("q", self.nq)
        lam = ca.SX.sym("lam")
        base, cam = frame_poses(model, q, [kin.frame_base, kin.frame_camera])
        p_ee, p_cam = base.p, cam.p
        u = base.R[:, 2]
        T = tangent_map(model, q)
        p_rcm = p_ee + lam * (p_cam - p_ee)
        J_rcm = ca.horzcat(ca.jacobian(p_rcm, q) @ T, ca.jacobian(p_rcm, lam))
        J_u = ca.jacobian(u, q) @ T
        self.q_sym, self.lam_sym = q, lam
        self.expr = {"p_ee": p_ee, "p_cam": p_cam, "R_cam": cam.R, "u": u, "J_u": J_u}
        self.p_ee = ca.Function("p_ee", [q], [p_ee], ["q"], ["p_ee"])
        self.p_cam = ca.Function("p_cam", [q], [p_cam], ["q"], ["p_cam"])
        self.R_cam = ca.Function("R_cam", [q], [cam.R], ["q"], ["R_cam"])
        self.u = ca.Function("u", [q], [u], ["q"], ["u"])
        self.J_u = ca.Function("J_u", [q], [J_u], ["q"], ["J_u"])
        self.p_rcm = ca.Function("p_rcm", [q, lam], [p_rcm], ["q", "lam"], ["p_rcm"])
        self.J_rcm = ca.Function("J_rcm", [q, lam], [J_rcm], ["q", "lam"], ["J_rcm"])
        self._model = model

    def configuration_from_angles(self, theta: ca.SX) -> ca.SX:
        """q (nq,) as SX from joint angles (nv,) (see `configuration_from_angles`)."""
        return configuration_from_angles(self._model, theta)
