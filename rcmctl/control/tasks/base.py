"""Tasks on xi = [q; lambda] (pink style): one small class per task.

Every task has a value f(xi) and a target; it exposes

    error(state)    e = target - f(xi)            (m,)
    jacobian(state) J = d f / d xi_dot            (m, nv + 1)   so that  e_dot = -J xi_dot
    velocity(state) v = K e  (norm-saturated)     (m,)

and a hierarchy imposes J xi_dot = v (paper Sec. IV-C: v = K e), so that e_dot = -K e.
Tasks never see the solver; solvers see only (J, v) (`stack`).

This is the public protocol: a user task subclasses `Task`, implements `error` and
`jacobian` (reading the tick's `ControlState`: q, lam, the scope's kinematics, and any
robot frame through `frame_pose` / `frame_jacobian`) and joins a controller through
`LaparoscopeController(extra_tasks=[(task, level, modes)])` (docs/embedding.md). Its gain
K must satisfy K dt <= 1 at the controller's dt.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidValue

Vec = NDArray[np.float64]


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
        self.gain = _validate.positive(f"{self.name} gain", gain)
        self.max_speed = None if max_speed is None else _validate.positive("max_speed", max_speed)
        self.weight = _validate.positive(f"{self.name} weight", weight)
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
