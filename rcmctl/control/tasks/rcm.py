"""RCM task: keep the shaft's point p_rcm(q, lambda) on the trocar."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import KernelTask

Vec = NDArray[np.float64]


class RcmTask(KernelTask):
    """RCM: e = p_trocar - p_rcm(q, lambda) (3,), J = J_rcm (3, nv + 1) (paper Sec. IV-A).

    p_rcm = p_ee + lambda (p_cam - p_ee); J_rcm = [(1 - lambda) J_p_ee + lambda J_p_cam,
    p_cam - p_ee].
    """

    name = "rcm"
    code = kernel.T_RCM

    def __init__(self, p_trocar: ArrayLike, gain: float = 100.0, weight: float = 1.0):
        super().__init__(gain, weight=weight)
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)

    def _params(self, state: ControlState) -> tuple:
        P = np.zeros(kernel.N_PARAMS)
        P[kernel.PR_PT0 : kernel.PR_PT0 + 3] = self.p_trocar
        P[kernel.PR_KRCM] = self.gain
        P[kernel.PR_RCM_MAX] = 0.0 if self.max_speed is None else self.max_speed
        return P, _EYE3, None, None, None


_EYE3 = np.eye(3)
