"""Per-tick control state on xi = [q; lambda]: kinematics computed once, read by every task.

Like pink's / mink's `Configuration`: the state owns the (validated, copied) inputs and
one `KinematicState` (FK + Jacobians); tasks, limits and solvers only read from it, so a
tick costs one forward-kinematics pass whatever the number of tasks.
"""

from __future__ import annotations

import itertools
import weakref

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import FrameNotFound
from rcmctl.kinematics.rcm import KinematicState, RcmKinematics

Vec = NDArray[np.float64]
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class ControlState:
    """xi = [q; lambda] with its kinematics.

    Attributes:
        kin: the `RcmKinematics` (robot + scope).
        q: (nq,) configuration (a copy of the input).
        lam: virtual insertion coordinate lambda (0 at the shaft base, 1 at the optics).
        kinematics: `KinematicState` at q (p_ee, p_cam, R_cam_world, J_p_ee, J_p_cam, ...).
        nv: tangent dimension of q; xi_dot has nv + 1 entries.
    """

    def __init__(self, kin: RcmKinematics, q: ArrayLike, lam: float):
        self.kin = kin
        self.kinematics: KinematicState = kin.state(q)  # validates and copies q
        self.q: Vec = self.kinematics.q
        self.lam = _validate.scalar("lam", lam)
        self.nv = kin.nv
        self._J_rcm: Vec | None = None
        self._p_rcm: Vec | None = None
        self._frames: dict[str | int, tuple[pin.SE3, Vec | None]] = {}
        self._token = next(_TOKENS)  # which state the frame-query data holds

    @property
    def n(self) -> int:
        """Number of velocity variables, nv + 1."""
        return self.nv + 1

    @property
    def p_rcm(self) -> Vec:
        """p_rcm = p_ee + lambda (p_cam - p_ee) (3,) [m], cached for the tick."""
        if self._p_rcm is None:
            self._p_rcm = self.kinematics.p_rcm(self.lam)
        return self._p_rcm

    @property
    def J_rcm(self) -> Vec:
        """J_rcm (3, nv + 1), cached for the tick."""
        if self._J_rcm is None:
            self._J_rcm = self.kinematics.jacobian(self.lam)
        return self._J_rcm

    def _frame_data(self) -> pin.Data:
        """The pinocchio data of the frame queries, with this state's kinematics in it.

        A `pin.Data` of its own per `RcmKinematics` (not the robot's, which any later state
        overwrites): forward kinematics and joint Jacobians are computed into it at this
        state's q at the first frame query, and again only if another state used it since.
        """
        slot = _FRAME_DATA.get(self.kin)
        if slot is None:
            slot = _FRAME_DATA[self.kin] = _FrameData(self.kin.robot.model.createData())
        if slot.owner != self._token:
            pin.computeJointJacobians(self.kin.robot.model, slot.data, self.q)
            slot.owner = self._token
        return slot.data

    def _frame_id(self, frame: str | int) -> int:
        model = self.kin.robot.model
        if isinstance(frame, str):
            if model.existFrame(frame):
                return int(model.getFrameId(frame))
        elif isinstance(frame, (int, np.integer)) and 0 <= int(frame) < model.nframes:
            return int(frame)
        raise FrameNotFound(str(frame), [f.name for f in model.frames])

    def frame_pose(self, frame: str | int) -> pin.SE3:
        """Pose of a robot frame (name or pinocchio frame id) in the world frame at this
        state's q: p_world = T * p_frame. A copy, cached for the state.

        Any frame of the robot model works (URDF links and joints, the scope's
        `scope_base`, `scope_tip`, `scope_camera`); an unknown name raises
        `FrameNotFound` listing the frames. The first query of a state costs one forward
        kinematics pass with joint Jacobians (a few microseconds).
        """
        entry = self._frames.get(frame)
        if entry is None:
            fid = self._frame_id(frame)
            data = self._frame_data()
            pin.updateFramePlacement(self.kin.robot.model, data, fid)
            entry = (data.oMf[fid].copy(), None)
            self._frames[frame] = entry
        return entry[0]

    def frame_jacobian(self, frame: str | int) -> Vec:
        """Jacobian (6, nv + 1) of a robot frame on xi_dot = [v; lambda_dot]: rows
        [linear; angular] velocity of the frame's origin in world-aligned axes
        (pinocchio's LOCAL_WORLD_ALIGNED), lambda column zero (no robot frame moves with
        lambda). Read-only, cached for the state; see `frame_pose` for the frames."""
        pose = self.frame_pose(frame)
        entry = self._frames[frame]
        if entry[1] is None:
            fid = self._frame_id(frame)
            data = self._frame_data()
            J = np.zeros((6, self.n))
            J[:, : self.nv] = pin.getFrameJacobian(self.kin.robot.model, data, fid, _LWA)
            J.flags.writeable = False
            entry = (pose, J)
            self._frames[frame] = entry
        return entry[1]


class _FrameData:
    """A pinocchio data for frame queries and the token of the state it holds."""

    def __init__(self, data: pin.Data):
        self.data = data
        self.owner = -1


_FRAME_DATA: weakref.WeakKeyDictionary[RcmKinematics, _FrameData] = weakref.WeakKeyDictionary()
_TOKENS = itertools.count()
