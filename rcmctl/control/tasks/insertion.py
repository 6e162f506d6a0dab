"""Insertion task: lambda toward its reference."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control.state import ControlState
from rcmctl.control.tasks.base import Task

Vec = NDArray[np.float64]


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
