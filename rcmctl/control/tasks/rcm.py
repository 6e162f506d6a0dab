"""RCM task: keep the shaft's point p_rcm(q, lambda) on the trocar."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import Task

Vec = NDArray[np.float64]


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
