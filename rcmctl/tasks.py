"""Tasks on xi = [q; lambda] (pink style): one small class per task.

Every task has a value f(xi) and a target; it exposes

    error(state)    e = target - f(xi)            (m,)
    jacobian(state) J = d f / d xi_dot            (m, nv + 1)   so that  e_dot = -J xi_dot
    velocity(state) v = K e  (norm-saturated)     (m,)

and a hierarchy imposes J xi_dot = v (paper Sec. IV-C: v = K e), so that e_dot = -K e.
Tasks never see the solver; solvers see only (J, v) (`stack`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import InvalidShape, InvalidValue
from rcmctl.rcm import skew
from rcmctl.state import ControlState

Vec = NDArray[np.float64]


def _positive(name: str, value: float) -> float:
    value = _validate.scalar(name, value)
    if value <= 0:
        raise InvalidValue(f"{name} must be > 0, got {value}")
    return value


def rotation_matrix(name: str, R: ArrayLike) -> Vec:
    """Validate a rotation matrix (3, 3): finite, orthonormal, det +1. Returns a copy."""
    M = np.array(R, dtype=float, copy=True)
    if M.shape != (3, 3):
        raise InvalidShape(name, (3, 3), M.shape)
    if not np.all(np.isfinite(M)):
        raise InvalidValue(f"{name} must be finite, got {M.tolist()}")
    if np.linalg.norm(M.T @ M - np.eye(3)) > 1e-6 or np.linalg.det(M) < 0:
        raise InvalidValue(f"{name} must be a rotation matrix (R^T R = I, det R = 1), got {M}")
    return M


class Task(ABC):
    """Base class: gain K [1/s], an optional feedforward v_ff (m,) and saturation of ||v||.

    velocity(state) = sat(K e + v_ff, max_speed); v_ff is the reference's own rate (e.g.
    from a Ruckig-shaped reference), None for a constant target. `weight` w scales the
    task's rows when it shares a level with other tasks (`stack`): it does not change a
    solution that meets the level exactly, and decides the trade-off when the limits
    make the level infeasible (the RCM task is weighted up so that the orientation
    yields first).
    """

    name = "task"

    def __init__(self, gain: float, max_speed: float | None = None, weight: float = 1.0):
        self.gain = _positive(f"{self.name} gain", gain)
        self.max_speed = None if max_speed is None else _positive("max_speed", max_speed)
        self.weight = _positive(f"{self.name} weight", weight)
        self.feedforward: Vec | None = None

    @abstractmethod
    def error(self, state: ControlState) -> Vec: ...

    @abstractmethod
    def jacobian(self, state: ControlState) -> Vec: ...

    def velocity(self, state: ControlState) -> Vec:
        """v = K e + v_ff, scaled down to ||v|| <= max_speed when a saturation is set."""
        v = self.gain * self.error(state)
        if self.feedforward is not None:
            v = v + self.feedforward
        if self.max_speed is not None:
            norm = math.sqrt(float(v @ v))
            if norm > self.max_speed:
                v *= self.max_speed / norm
        return v


class RcmTask(Task):
    """RCM: e = p_trocar - p_rcm(q, lambda) (3,), J = J_rcm (3, nv + 1) (paper Sec. IV-A).

    p_rcm = p_ee + lambda (p_cam - p_ee); J_rcm = [(1 - lambda) J_p_ee + lambda J_p_cam,
    p_cam - p_ee].
    """

    name = "rcm"

    def __init__(self, p_trocar: ArrayLike, gain: float = 100.0, weight: float = 1.0):
        super().__init__(gain, weight=weight)
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)

    def error(self, state: ControlState) -> Vec:
        return self.p_trocar - state.p_rcm

    def jacobian(self, state: ControlState) -> Vec:
        return state.J_rcm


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
        self.R_des = rotation_matrix("R_des", R_des)
        self._cache: tuple | None = None

    def set_target(self, R_des: ArrayLike, validate: bool = True) -> None:
        """Set R_des; `validate=False` skips the checks (for a caller that built R_des itself)."""
        self.R_des = rotation_matrix("R_des", R_des) if validate else np.asarray(R_des)
        self._cache = None

    @property
    def rows(self) -> int:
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
        """Rotation angle [rad] from the camera orientation to R_des (axis angle if axis_only)."""
        R = state.kinematics.R_cam_world
        if self.axis_only:
            c = float(np.clip(R[:, 2] @ self.R_des[:, 2], -1.0, 1.0))
            return float(np.arccos(c))
        return float(np.linalg.norm(self._log(state)[1]))


class InsertionTask(Task):
    """Insertion: e = lambda_target - lambda (1,), J = [0 ... 0, 1] (1, nv + 1) (paper e_s)."""

    name = "insertion"

    def __init__(self, lambda_target: float, gain: float = 5.0):
        super().__init__(gain)
        self.lambda_target = _validate.scalar("lambda_target", lambda_target)
        self._J = np.zeros((1, 0))

    def set_target(self, lambda_target: float, validate: bool = True) -> None:
        self.lambda_target = (
            _validate.scalar("lambda_target", lambda_target) if validate else float(lambda_target)
        )

    def error(self, state: ControlState) -> Vec:
        return np.array([self.lambda_target - state.lam])

    def jacobian(self, state: ControlState) -> Vec:
        if self._J.shape[1] != state.n:  # constant: built once (read-only, like all rows)
            self._J = np.zeros((1, state.n))
            self._J[0, -1] = 1.0
            self._J.flags.writeable = False
        return self._J


class PostureTask(Task):
    """Posture toward a reference q_ref (e.g. q*): e = q_ref (-) q (nv,), J = [I, 0].

    (-) is pinocchio.difference, so continuous joints take the short way round; the
    derivative of q_ref (-) q with respect to v is exactly -I for revolute, prismatic and
    continuous joints.
    """

    name = "posture"

    def __init__(self, robot_model: pin.Model, q_ref: ArrayLike, gain: float = 2.0):
        super().__init__(gain)
        self.model = robot_model
        self.q_ref = _validate.vector("q_ref", q_ref, robot_model.nq)
        self._J = np.zeros((0, 0))

    def set_target(self, q_ref: ArrayLike, validate: bool = True) -> None:
        self.q_ref = _validate.vector("q_ref", q_ref, self.model.nq) if validate else q_ref

    def error(self, state: ControlState) -> Vec:
        return np.asarray(pin.difference(self.model, state.q, self.q_ref))

    def jacobian(self, state: ControlState) -> Vec:
        if self._J.shape != (state.nv, state.n):  # constant: built once (read-only)
            self._J = np.zeros((state.nv, state.n))
            self._J[:, : state.nv] = np.eye(state.nv)
            self._J.flags.writeable = False
        return self._J


Level = Sequence[Task]


def stack(level: Level, state: ControlState) -> tuple[Vec, Vec]:
    """(J, v) of one priority level: the tasks' rows stacked, each scaled by its weight.

    J (m, nv + 1), v (m,); a single task is returned unweighted (a weight only matters
    relative to the other tasks of its level).
    """
    if len(level) == 0:
        raise InvalidValue("a priority level needs at least one task, got an empty level")
    if len(level) == 1:
        return level[0].jacobian(state), level[0].velocity(state)
    Js = [t.jacobian(state) for t in level]
    vs = [t.velocity(state) for t in level]
    m = sum(J.shape[0] for J in Js)
    J_out, v_out = np.empty((m, state.n)), np.empty(m)
    i = 0
    for t, J, v in zip(level, Js, vs, strict=True):
        k = J.shape[0]
        np.multiply(J, t.weight, out=J_out[i : i + k])
        np.multiply(v, t.weight, out=v_out[i : i + k])
        i += k
    return J_out, v_out
