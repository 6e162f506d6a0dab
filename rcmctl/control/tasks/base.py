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

from abc import ABC, abstractmethod
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control import _checks, kernel
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidShape, InvalidValue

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
        """v = K e + v_ff, scaled down to ||v|| <= max_speed when a saturation is set
        (`kernel.task_velocity`)."""
        return self._velocity_of(np.ascontiguousarray(self.error(state), dtype=float))

    def _velocity_of(self, e: Vec) -> Vec:
        """`velocity` from the error e (a contiguous float vector)."""
        ff = self.feedforward
        v = np.empty(e.shape[0])
        kernel.task_velocity(
            e,
            float(self.gain),
            e if ff is None else np.ascontiguousarray(ff, dtype=float),
            ff is not None,
            0.0 if self.max_speed is None else float(self.max_speed),
            v,
        )
        return v


def checked_rows(task: Task, state: ControlState) -> tuple[Vec, Vec]:
    """(J, v) of an extra task at the state (unweighted), its output checked
    (`rcmctl.control._checks`): `jacobian(state)` a numpy array (k, nv + 1) and `error(state)`
    one (k,) of real numbers (`feedforward` None or such an array; lists of numbers are
    taken as arrays), else `InvalidValue` / `InvalidShape` naming the task; a non-finite
    error or feedforward, or a J or v whose squares overflow, raise `NonFiniteRows` naming
    it. A task that overrides `velocity`
    is checked on the v it returns instead of its error. The messages are built only on
    failure (the tick's cost is a few numpy reductions)."""
    n = state.n
    J = _checks.as_array(task.jacobian(state))
    if not _checks.real_ok(J, 2) or J.shape[1] != n:
        name = f"task {task.name!r}: jacobian(state)"
        _checks.real_array(name, J, ("k", n))
        raise InvalidShape(name, (J.shape[0], n), J.shape)
    k = J.shape[0]
    if not _checks.squares_ok(J):
        _checks.squares_finite(f"task {task.name!r}: jacobian(state)", J)
    if type(task).velocity is Task.velocity:  # v from the checked error
        e = _checks.as_array(task.error(state))
        if not _checks.real_ok(e, 1) or e.shape[0] != k:
            name = f"task {task.name!r}: error(state)"
            _checks.real_array(name, e, (k,))
            raise InvalidShape(f"{name} (one entry per row of jacobian(state), {J.shape})",
                               (k,), e.shape)  # fmt: skip
        ff = _checks.as_array(task.feedforward)
        if ff is not None and (not _checks.real_ok(ff, 1) or ff.shape[0] != k):
            name = f"task {task.name!r}: feedforward"
            _checks.real_array(name, ff, (k,))
            raise InvalidShape(name, (k,), ff.shape)
        v = task._velocity_of(np.ascontiguousarray(e, dtype=float))
        if not _checks.squares_ok(v):  # which input: the error, the feedforward, or K e
            _checks.finite(f"task {task.name!r}: error(state)", e)
            if ff is not None:
                _checks.finite(f"task {task.name!r}: feedforward", ff)
            _checks.squares_finite(f"task {task.name!r}: velocity (K error + feedforward)", v)
    else:
        v = _checks.as_array(task.velocity(state))
        if not _checks.real_ok(v, 1) or v.shape[0] != k:
            name = f"task {task.name!r}: velocity(state)"
            _checks.real_array(name, v, (k,))
            raise InvalidShape(name, (k,), v.shape)
        if not _checks.squares_ok(v):
            _checks.squares_finite(f"task {task.name!r}: velocity(state)", v)
    return J, v


class KernelTask(Task):
    """A built-in task whose rows come from the control kernel (`kernel.task_rows`):
    subclasses say which task (`code`) and fill its parameters (`_params`)."""

    code = -1

    @abstractmethod
    def _params(self, state: ControlState) -> tuple:
        """(P, R_ref, q_ref, v_ff, ff) for `kernel.task_rows`."""

    def kernel_rows(self, state: ControlState) -> tuple[Vec, Vec, Vec]:
        """(J, e, v) of the task at the state, unweighted."""
        P, R_ref, q_ref, v_ff, ff = self._params(state)
        m = kernel.TASK_ROWS[self.code]
        if m < 0:
            m = state.nv
        J = np.empty((m, state.n))
        e = np.empty(max(m, 3))
        v = np.empty(m)
        model = state.model
        kernel.task_rows(
            self.code, state.kb, model.JT, state.q, state.lam, P, R_ref,
            state.q if q_ref is None else q_ref,
            model.zeros_nv if v_ff is None else v_ff,
            _ZERO3 if ff is None else ff,
            J, v, 0, 1.0, e,
        )  # fmt: skip
        return J, e[:m], v

    def error(self, state: ControlState) -> Vec:
        return self.kernel_rows(state)[1]

    def jacobian(self, state: ControlState) -> Vec:
        return self.kernel_rows(state)[0]

    def velocity(self, state: ControlState) -> Vec:
        return self.kernel_rows(state)[2]


_ZERO3 = np.zeros(3)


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
