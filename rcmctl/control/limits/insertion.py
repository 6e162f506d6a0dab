"""Insertion range lambda in [lambda_min, lambda_max] as a velocity damper."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.limits.base import Limit, LimitKind, LimitRows
from rcmctl.control.state import ControlState

Vec = NDArray[np.float64]


class InsertionLimit(Limit):
    """lambda in [lambda_min, lambda_max] by a velocity damper (deeper = smaller lambda)."""

    name = "insertion"
    kind = LimitKind.BOX

    def __init__(self, lambda_min: float, lambda_max: float, nv: int, dt: float, gain: float = 0.5):
        lo, hi = _validate.interval("lambda_min", lambda_min, "lambda_max", lambda_max)
        self.lambda_min, self.lambda_max = lo, hi
        self.dt = _validate.in_range("dt", dt, 0.0, 1.0)
        self.gain = _validate.in_range("insertion gain", gain, 0.0, 1.0)
        self._G = np.zeros((2, nv + 1))
        self._G[0, -1], self._G[1, -1] = 1.0, -1.0
        self._G.flags.writeable = False  # constant: copied into the stacked rows once
        self.labels = (f"{self.name}:lambda_max", f"{self.name}:lambda_min")

    def rows(self, state: ControlState) -> LimitRows:
        h = np.empty(2)
        kernel.insertion_h(state.lam, self.lambda_min, self.lambda_max, self.gain / self.dt, h, 0)
        return LimitRows(self._G, h, self.labels)
