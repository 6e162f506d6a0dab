"""Posture task: q toward a posture reference (on the tangent space)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import Task

Vec = NDArray[np.float64]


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
