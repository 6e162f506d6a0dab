"""Per-tick control state on xi = [q; lambda]: kinematics computed once, read by every task.

Like pink's / mink's `Configuration`: the state owns the (validated, copied) inputs and
one forward-kinematics pass (the scope frames' poses and Jacobians, computed by the
control kernel, `rcmctl.control.kernel.fk`, into the state's buffer `kb`); tasks, limits
and solvers only read from it, so a tick costs one forward-kinematics pass whatever the
number of tasks. `kinematics` views the buffer as a `KinematicState`; pinocchio's own
data (joint placements and Jacobians of the whole robot: `frame_pose`,
`frame_jacobian`, the collision rows) is computed only when something asks for it.
"""

from __future__ import annotations

import itertools
import math
import weakref

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.errors import FrameNotFound
from rcmctl.kinematics.rcm import KinematicState, RcmKinematics
from rcmctl.kinematics.robot import find_frame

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
        model = kernel_model(kin)
        self.model = model
        # the scope frames' poses and Jacobians (layout: `kernel.kin_size`)
        self.kb: Vec = np.empty(model.kb_size)
        if (
            q.__class__ is np.ndarray
            and q.dtype is _F64  # type: ignore[union-attr]
            and q.shape == model.q_shape  # type: ignore[union-attr]
            and not model.continuous
        ):
            self.q: Vec = q.copy()  # type: ignore[union-attr]
            if not kernel.fk(self.q, model.JT, model.FR, self.kb):  # False: non-finite q
                self.q = kin.robot.check_q(q)  # raises NonFiniteInput naming the entry
        else:
            self.q = kin.robot.check_q(q)  # validates (shape, finite, unit pairs) and copies
            kernel.fk(self.q, model.JT, model.FR, self.kb)
        if lam.__class__ is float and math.isfinite(lam):  # type: ignore[arg-type]
            self.lam: float = lam  # type: ignore[assignment]
        else:
            self.lam = _validate.scalar("lam", lam)
        self.nv = model.nv
        self._kinematics: KinematicState | None = None
        self._J_rcm: Vec | None = None
        self._p_rcm: Vec | None = None
        self._frames: dict[str | int, tuple[pin.SE3, Vec | None]] = {}
        self._token = next(_TOKENS)  # which state the frame-query data holds

    @property
    def kinematics(self) -> KinematicState:
        """The scope's `KinematicState` at q (p_ee, p_cam, R_cam_world, J_p_ee, J_p_cam,
        J_omega, ...): read-only views of the kernel's buffer."""
        if self._kinematics is None:
            self._kinematics = _kinematic_view(self.kin, self.q, self.kb)
        return self._kinematics

    def pinocchio_data(self) -> pin.Data:
        """A pinocchio data of the robot (the frame queries' own, not `robot.data`) with
        forward kinematics and joint Jacobians at this state's q (computed at the first
        call, and again when another state used it since): for code that reads joint
        placements and Jacobians of the whole robot (the collision rows)."""
        return self._frame_data()

    @property
    def n(self) -> int:
        """Number of velocity variables, nv + 1."""
        return self.nv + 1

    @property
    def p_rcm(self) -> Vec:
        """p_rcm = p_ee + lambda (p_cam - p_ee) (3,) [m], cached for the tick."""
        if self._p_rcm is None:
            kb = self.kb
            p_ee = kb[kernel.P_EE : kernel.P_EE + 3]
            self._p_rcm = p_ee + self.lam * (kb[kernel.P_CAM : kernel.P_CAM + 3] - p_ee)
        return self._p_rcm

    @property
    def J_rcm(self) -> Vec:
        """J_rcm (3, nv + 1) = [(1 - lambda) J_p_ee + lambda J_p_cam, p_cam - p_ee] (the RCM
        task's rows, `kernel.task_rows`), cached for the tick."""
        if self._J_rcm is None:
            J = np.empty((3, self.n))
            e = np.empty(3)
            v = np.empty(3)
            m = self.model
            kernel.task_rows(
                kernel.T_RCM, self.kb, m.JT, self.q, self.lam, m.zeros_params, _EYE3,
                self.q, m.zeros_nv, _ZERO3, J, v, 0, 1.0, e,
            )  # fmt: skip
            J.flags.writeable = False
            self._J_rcm = J
        return self._J_rcm

    def _frame_data(self) -> pin.Data:
        """The pinocchio data of the frame queries, with this state's kinematics in it.

        A `pin.Data` of its own per `RcmKinematics` (not the robot's, which other code
        overwrites): forward kinematics and joint Jacobians are computed into it at this
        state's q at the first frame query, and again only if another state used it since.
        """
        data = _FRAME_DATA.get(self.kin)
        if data is None:
            data = _FRAME_DATA[self.kin] = self.kin.robot.model.createData()
        return _pin_data(self, self.kin.robot.model, data, _FRAME_OWNER)

    def _frame_id(self, frame: str | int) -> int:
        model = self.kin.robot.model
        if isinstance(frame, str):
            fid = find_frame(model, frame)
            if fid is not None:
                return fid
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


class KernelModel:
    """The kernel's view of an `RcmKinematics`: the packed joint table and scope frames
    (`kernel.pack_robot`) and the sizes of its buffers; one per `RcmKinematics`."""

    def __init__(self, kin: RcmKinematics):
        robot = kin.robot
        self.JT, self.FR = kernel.pack_robot(robot.model, kin.frame_base, kin.frame_camera)
        self.nv = robot.nv
        self.q_shape = (robot.nq,)
        self.continuous = bool(robot.continuous.any())  # q has (cos, sin) pairs to check
        self.kb_size = kernel.kin_size(robot.nv)
        self.zeros_params = np.zeros(kernel.N_PARAMS)
        self.zeros_nv = np.zeros(robot.nv)


def kernel_model(kin: RcmKinematics) -> KernelModel:
    """The `KernelModel` of `kin` (built once, then cached)."""
    m = _MODELS.get(kin)
    if m is None:
        m = _MODELS[kin] = KernelModel(kin)
    return m


def _kinematic_view(kin: RcmKinematics, q: Vec, kb: Vec) -> KinematicState:
    """A `KinematicState` whose arrays are read-only views of the kernel buffer kb."""
    nv = kin.nv
    ks = KinematicState.__new__(KinematicState)
    kb = kb.view()
    kb.flags.writeable = False
    o = kernel.J_START
    ks.q = q
    ks.p_ee = kb[kernel.P_EE : kernel.P_EE + 3]
    ks.p_cam = kb[kernel.P_CAM : kernel.P_CAM + 3]
    ks.R_base_world = kb[kernel.R_BASE : kernel.R_BASE + 9].reshape(3, 3)
    ks.R_cam_world = kb[kernel.R_CAM : kernel.R_CAM + 9].reshape(3, 3)
    ks.J_p_ee = kb[o : o + 3 * nv].reshape(3, nv)
    ks.J_p_cam = kb[o + 3 * nv : o + 6 * nv].reshape(3, nv)
    ks.J_omega = kb[o + 6 * nv : o + 9 * nv].reshape(3, nv)
    ks.length = kin.scope.length
    return ks


def _pin_data(state: ControlState, model: pin.Model, data: pin.Data, owners: dict) -> pin.Data:
    """`data` with pinocchio's joint placements and Jacobians at state.q (recomputed only
    when another state used it last)."""
    key = id(data)
    if owners.get(key) != state._token:
        pin.computeJointJacobians(model, data, state.q)
        owners[key] = state._token
    return data


_F64 = np.dtype(np.float64)
_EYE3 = np.eye(3)
_ZERO3 = np.zeros(3)
_MODELS: weakref.WeakKeyDictionary[RcmKinematics, KernelModel] = weakref.WeakKeyDictionary()
_FRAME_DATA: weakref.WeakKeyDictionary[RcmKinematics, pin.Data] = weakref.WeakKeyDictionary()
_FRAME_OWNER: dict[int, int] = {}  # id(frame data) -> token of the state it holds
_TOKENS = itertools.count()
