"""Posture task: q toward a posture reference (on the tangent space)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import KernelTask

Vec = NDArray[np.float64]


class PostureTask(KernelTask):
    """Posture toward a reference q_ref (e.g. q*): e = q_ref (-) q (nv,), J = [I, 0].

    (-) is pinocchio.difference, so continuous joints take the short way round; the
    derivative of q_ref (-) q with respect to v is exactly -I for revolute, prismatic and
    continuous joints.
    """

    name = "posture"
    code = kernel.T_POSTURE

    def __init__(self, robot_model: pin.Model, q_ref: ArrayLike, gain: float = 2.0):
        super().__init__(gain)
        self.model = robot_model
        self.q_ref = _validate.vector("q_ref", q_ref, robot_model.nq)
        self._J = np.zeros((0, 0))

    def set_target(self, q_ref: ArrayLike, validate: bool = True) -> None:
        self.q_ref = _validate.vector("q_ref", q_ref, self.model.nq) if validate else q_ref

    def _params(self, state: ControlState) -> tuple:
        P = np.zeros(kernel.N_PARAMS)
        P[kernel.PR_KPOST] = self.gain
        P[kernel.PR_POST_MAX] = 0.0 if self.max_speed is None else self.max_speed
        ff = self.feedforward
        if ff is not None:
            P[kernel.PR_POST_FF] = 1.0
            ff = np.ascontiguousarray(ff, dtype=float)
        return P, _EYE3, np.ascontiguousarray(self.q_ref, dtype=float), ff, None

    def jacobian(self, state: ControlState) -> Vec:
        if self._J.shape != (state.nv, state.n):  # constant: built once (read-only)
            self._J = self.kernel_rows(state)[0]
            self._J.flags.writeable = False
        return self._J


_EYE3 = np.eye(3)
