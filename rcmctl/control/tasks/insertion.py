"""Insertion task: lambda toward its reference."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import KernelTask

Vec = NDArray[np.float64]


class InsertionTask(KernelTask):
    """Insertion: e = lambda_target - lambda (1,), J = [0 ... 0, 1] (1, nv + 1) (paper e_s)."""

    name = "insertion"
    code = kernel.T_INSERT

    def __init__(self, lambda_target: float, gain: float = 5.0):
        super().__init__(gain)
        self.lambda_target = _validate.scalar("lambda_target", lambda_target)
        self._J = np.zeros((1, 0))

    def set_target(self, lambda_target: float, validate: bool = True) -> None:
        self.lambda_target = (
            _validate.scalar("lambda_target", lambda_target) if validate else float(lambda_target)
        )

    def _params(self, state: ControlState) -> tuple:
        P = np.zeros(kernel.N_PARAMS)
        P[kernel.PR_KINS] = self.gain
        P[kernel.PR_INS_MAX] = 0.0 if self.max_speed is None else self.max_speed
        P[kernel.PR_LREF] = self.lambda_target
        if self.feedforward is not None:
            P[kernel.PR_LFF] = float(np.asarray(self.feedforward).reshape(-1)[0])
        return P, _EYE3, None, None, None

    def jacobian(self, state: ControlState) -> Vec:
        if self._J.shape[1] != state.n:  # constant: built once (read-only, like all rows)
            self._J = self.kernel_rows(state)[0]
            self._J.flags.writeable = False
        return self._J


_EYE3 = np.eye(3)
