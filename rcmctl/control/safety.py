"""The safety monitor: when a tick must not move the robot, and the command it sends then.

Inputs that raise and inputs that stop: an argument of the wrong type, shape or range (a q
of the wrong size, a lam that is no number) raises a typed error before anything changes;
a *measurement* that cannot be trusted is a stop. Rules, checked in this order on every
`step`:

1. a non-finite q or lambda latches a stop (there is nothing to hold before the first
   finite input: `NonFiniteInput` is raised instead);
2. a jump latches a stop: a measured q that moved further since the last finite
   measurement than the URDF velocity limits allow, |(q (-) q_last)_i| > jump_factor
   v_max,i dt n (n: ticks since that measurement; the first tick after `reset` is
   exempt), names the joint;
3. while a stop is latched, every tick holds;
4. an RCM error ||p_trocar - p_rcm(q, lambda)|| above `rcm_stop` latches a stop: the
   shaft has left the trocar further than the hierarchy may correct on its own;
5. a non-finite velocity from the solver latches a stop;
6. non-finite rows from an extra task or limit (a NaN or infinity, or entries whose
   squares overflow: `rcmctl.control._checks.NonFiniteRows`) latch a stop whose reason
   names the task or limit (`fault`); the solver never sees them.

What a stop holds (zero velocity, `stop_command`): after a measurement fault (rules 1
and 2) the last commanded configuration (q_next, lam_next of the last command; the last
finite measurement if none was commanded yet), for the measurement may be wrong and must
not become a set point, and it keeps holding it while latched; after a state fault (rules
4 to 6) the measured state, which is trusted (the robot is not pulled anywhere).
A latch is cleared by `reset()` (or `clear_latch()`, e.g. when a new mode is commanded).

A measurement given between ticks (the controller's `track`) passes rules 1, 2 and 4 in
`check_measurement`, which latches the same stops (reason prefixed "track: ") without
counting a tick or replacing the record the next tick's jump is measured against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.command import Command, Diagnostics
from rcmctl.control.state import ControlState, kernel_model
from rcmctl.errors import InvalidValue, NonFiniteInput
from rcmctl.kinematics.rcm import RcmKinematics

Vec = NDArray[np.float64]

NON_FINITE_INPUT = "non-finite input (q or lam)"
NON_FINITE_VELOCITY = "solver returned a non-finite velocity"


@dataclass(frozen=True)
class Stop:
    """A tick the monitor refuses: hold (q, lam) and say why."""

    q: Vec  # (nq,) the configuration to hold
    lam: float
    reason: str
    rcm_error: float  # [m] at the input state (the last finite one)


def stop_command(
    q: Vec,
    lam: float,
    nv: int,
    *,
    mode: str,
    reason: str,
    rcm_error: float,
    step_time: float,
    lambda_target: float,
) -> Command:
    """The zero-velocity command holding (q, lam): q_next = q (copied), qdot = 0 (nv,),
    lam_next = lam, lam_dot = 0, with diagnostics flagged `stopped` and the reason."""
    diag = Diagnostics(
        mode=mode,
        rcm_error=rcm_error,
        orientation_error=0.0,
        active_limits=(),
        residuals=(),
        level_status=(),
        step_time=step_time,
        stopped=True,
        reason=reason,
        lambda_target=lambda_target,
        min_distance=None,
    )
    return Command(q.copy(), np.zeros(nv), float(lam), 0.0, diag)


class SafetyMonitor:
    """Latched stops of the controller (see the module docstring for the rules).

    Args:
        kinematics: the controller's `RcmKinematics` (builds the tick's `ControlState`).
        p_trocar: (3,) trocar position [m].
        rcm_stop: [m] RCM error beyond which the monitor latches a stop (> 0).
        dt: [s] control period: a measurement may move jump_factor v_max dt per tick.
        jump_factor: (> 0) multiple of the URDF velocity limits a measurement may move at.
    """

    def __init__(
        self,
        kinematics: RcmKinematics,
        p_trocar: ArrayLike,
        rcm_stop: float,
        dt: float = 1e-3,
        jump_factor: float = 3.0,
    ):
        if not (np.isfinite(rcm_stop) and rcm_stop > 0):
            raise InvalidValue(f"rcm_stop must be > 0 [m], got {rcm_stop}")
        self.kinematics = kinematics
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)
        self.rcm_stop = float(rcm_stop)
        self.dt = _validate.positive("dt [s]", dt)
        self.jump_factor = _validate.positive("jump_factor", jump_factor)
        robot = kinematics.robot
        self._step_max = self.jump_factor * robot.velocity_limit * self.dt  # (nv,) per tick
        self._JT = kernel_model(kinematics).JT
        self._dq = np.empty(robot.nv)
        self.reset()

    def reset(self) -> None:
        """Clear the latch and forget the last finite input and command."""
        self.latched: str | None = None
        self._held: tuple[Vec, float] | None = None  # what a measurement-fault latch holds
        self._q_last: Vec | None = None  # last finite measurement
        self._lam_last: float | None = None
        self._ticks_since = 1  # ticks since the last finite measurement
        self._q_cmd: Vec | None = None  # last command
        self._lam_cmd: float | None = None
        self.rcm_error = 0.0  # [m] RCM error of the last finite input

    def record(self) -> tuple:
        """The record of the last finite measurement (what rules 1, 2 and 4 compare to and
        report), for `restore`."""
        return (self._q_last, self._lam_last, self._ticks_since, self.rcm_error)

    def restore(self, record: tuple) -> None:
        """Put back a `record` (a tick that raised after `check_input` admitted its input
        leaves the monitor as it was before it)."""
        self._q_last, self._lam_last, self._ticks_since, self.rcm_error = record

    def clear_latch(self) -> None:
        """Clear a latched stop (the last finite input and command are kept)."""
        self.latched = None
        self._held = None

    def commanded(self, q_next: Vec, lam_next: float) -> None:
        """Record the command the tick returned (what a measurement-fault stop holds)."""
        self._q_cmd, self._lam_cmd = q_next.copy(), float(lam_next)  # the caller owns q_next

    def _hold_last(self, reason: str) -> Stop:
        """Latch `reason` holding the last command (the last finite measurement if there
        was none; callers have seen one)."""
        if self._q_cmd is not None and self._lam_cmd is not None:
            self._held = (self._q_cmd.copy(), float(self._lam_cmd))
        else:
            self._held = (self._q_last.copy(), float(self._lam_last))  # type: ignore[union-attr, arg-type]
        self.latched = reason
        return Stop(self._held[0], self._held[1], reason, self.rcm_error)

    def _jump_reason(self, i: int, count: int) -> str:
        """The reason of a jump stop: joint i moved furthest beyond its bound (`kernel.jump`
        wrote |q (-) q_last| into `_dq`), `count` joints in all."""
        robot = self.kinematics.robot
        n = self._ticks_since
        dq = self._dq
        allowed = self._step_max[i] * n
        more = count - 1
        return (
            f"measured q jumped: joint {robot.joint_names[i]!r} moved {dq[i]:.4g} in {n} "
            f"tick(s) of {self.dt:g} s, more than jump_factor {self.jump_factor:g} x its "
            f"velocity limit {robot.velocity_limit[i]:g} /s allows ({allowed:.4g})"
            + (f"; {more} more joint(s) beyond their bound" if more else "")
        )

    def _jump_and_rcm(self, state: ControlState) -> tuple[str | None, float]:
        """(rule 2's reason for a jump of state.q since the last tick's measurement, or
        None; the RCM error at the state). No jump rule before the first tick after a
        reset."""
        if self._q_last is None:
            return None, kernel.rcm_error_norm(state.kb, state.lam, self.p_trocar)
        i, count, rcm_error = kernel.admit(
            self._JT, self._q_last, state.q, self._step_max, self._ticks_since, self._dq,
            state.kb, state.lam, self.p_trocar,
        )  # fmt: skip
        return (self._jump_reason(i, count) if i >= 0 else None), rcm_error

    def check_input(self, q: ArrayLike, lam: float) -> ControlState | Stop:
        """The tick's `ControlState`, or the `Stop` rules 1-4 call for.

        Raises `InvalidShape` / `InvalidValue` for a q of the wrong shape or type (before
        any state changes), `NonFiniteInput` for a non-finite input before any finite one
        was seen.
        """
        try:
            state = ControlState(self.kinematics, q, lam)  # validates shape and finiteness
        except NonFiniteInput:
            if self._q_last is None or self._lam_last is None:
                raise
            self._ticks_since += 1
            if self._held is None or self.latched is None:  # (a state fault gives way)
                return self._hold_last(NON_FINITE_INPUT)
            return Stop(self._held[0], self._held[1], self.latched, self.rcm_error)
        jump, rcm_error = self._jump_and_rcm(state)
        self._q_last, self._lam_last = state.q, state.lam  # the state's own copy of q
        self._ticks_since = 1
        self.rcm_error = rcm_error
        if self.latched is not None:
            if self._held is None and jump is not None:  # never hold a glitched measurement
                return self._hold_last(jump)
            if self._held is not None:  # a measurement fault: keep holding the command
                return Stop(self._held[0], self._held[1], self.latched, rcm_error)
            return Stop(state.q, state.lam, self.latched, rcm_error)
        if jump is not None:
            return self._hold_last(jump)
        if rcm_error > self.rcm_stop:
            self.latched = (
                f"RCM error {rcm_error * 1e3:.3f} mm > rcm_stop {self.rcm_stop * 1e3:.3f} mm"
            )
            return Stop(state.q, state.lam, self.latched, rcm_error)
        return state

    def fault(self, state: ControlState, reason: str) -> Stop:
        """Latch the `Stop` of rule 6 (an extra task or limit gave non-finite rows at the
        admitted state: `reason` names it), holding the measured state."""
        self.latched = reason
        return Stop(state.q, state.lam, reason, self.rcm_error)

    def check_measurement(self, q: ArrayLike, lam: float) -> ControlState | Stop:
        """Rules 1, 2 and 4 for a measurement given between ticks (the controller's
        `track`): its `ControlState`, or the `Stop` latched (reason prefixed "track: "),
        holding what `check_input` would hold. Not a tick: the record of the last tick's
        measurement, which the next tick's jump is measured against, is kept. While a stop
        is latched, an admissible measurement is returned as is (`track` does not clear a
        latch; the ticks keep holding).

        Raises as `check_input` does (`NonFiniteInput` before any finite input)."""
        try:
            state = ControlState(self.kinematics, q, lam)  # validates shape and finiteness
        except NonFiniteInput:
            if self._q_last is None or self._lam_last is None:
                raise
            if self._held is None or self.latched is None:  # (a state fault gives way)
                return self._hold_last(f"track: {NON_FINITE_INPUT}")
            return Stop(self._held[0], self._held[1], self.latched, self.rcm_error)
        jump, rcm_error = self._jump_and_rcm(state)
        if jump is not None:  # never hold a glitched measurement
            if self._held is None or self.latched is None:
                return self._hold_last(f"track: {jump}")
            return Stop(self._held[0], self._held[1], self.latched, rcm_error)
        if rcm_error > self.rcm_stop:
            if self.latched is None:
                self.latched = (
                    f"track: RCM error {rcm_error * 1e3:.3f} mm > rcm_stop "
                    f"{self.rcm_stop * 1e3:.3f} mm"
                )
            return Stop(state.q, state.lam, self.latched, rcm_error)
        return state

    def check_velocity(self, state: ControlState, xi_dot: Vec) -> Stop | None:
        """A `Stop` (rule 5) if xi_dot has a non-finite entry, else None."""
        if math.isfinite(xi_dot.sum()):
            return None
        self.latched = NON_FINITE_VELOCITY
        return Stop(state.q, state.lam, self.latched, self.rcm_error)
