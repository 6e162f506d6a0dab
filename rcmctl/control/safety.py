"""The safety monitor: when a tick must not move the robot, and the command it sends then.

Rules (checked in this order on every `step`):

1. a non-finite q or lambda latches a stop that holds the last finite input (there is
   none before the first finite input: `NonFiniteInput` is raised instead);
2. while a stop is latched, every tick holds the measured state;
3. an RCM error ||p_trocar - p_rcm(q, lambda)|| above `rcm_stop` latches a stop: the
   shaft has left the trocar further than the hierarchy may correct on its own;
4. a non-finite velocity from the solver latches a stop.

A latch is cleared by `reset()` (or `clear_latch()`, e.g. when a new mode is commanded).
The stop command holds the state: q_next = q, qdot = 0, lam_next = lam, lam_dot = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control.command import Command, Diagnostics
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidValue, NonFiniteInput
from rcmctl.kinematics.rcm import RcmKinematics, rcm_error_norm

Vec = NDArray[np.float64]

NON_FINITE_INPUT = "non-finite input (q or lam)"
NON_FINITE_VELOCITY = "solver returned a non-finite velocity"


@dataclass(frozen=True)
class Stop:
    """A tick the monitor refuses: hold (q, lam) and say why."""

    q: Vec  # (nq,) the configuration to hold
    lam: float
    reason: str
    rcm_error: float  # [m] at the held state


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
    """

    def __init__(self, kinematics: RcmKinematics, p_trocar: ArrayLike, rcm_stop: float):
        if not (np.isfinite(rcm_stop) and rcm_stop > 0):
            raise InvalidValue(f"rcm_stop must be > 0 [m], got {rcm_stop}")
        self.kinematics = kinematics
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)
        self.rcm_stop = float(rcm_stop)
        self.reset()

    def reset(self) -> None:
        """Clear the latch and forget the last finite input."""
        self.latched: str | None = None
        self._q_last: Vec | None = None
        self._lam_last: float | None = None
        self.rcm_error = 0.0  # [m] RCM error of the last finite input

    def clear_latch(self) -> None:
        """Clear a latched stop (the last finite input is kept)."""
        self.latched = None

    def check_input(self, q: ArrayLike, lam: float) -> ControlState | Stop:
        """The tick's `ControlState`, or the `Stop` rules 1-3 call for.

        Raises `InvalidShape` for a q of the wrong shape, `NonFiniteInput` for a
        non-finite input before any finite one was seen.
        """
        try:
            state = ControlState(self.kinematics, q, lam)  # validates shape and finiteness
        except NonFiniteInput:
            if self._q_last is None or self._lam_last is None:
                raise
            self.latched = NON_FINITE_INPUT
            return Stop(self._q_last, self._lam_last, self.latched, self.rcm_error)
        self._q_last, self._lam_last = state.q.copy(), lam
        rcm_error = rcm_error_norm(self.p_trocar, state.p_rcm)
        self.rcm_error = rcm_error
        if self.latched is not None:
            return Stop(state.q, lam, self.latched, rcm_error)
        if rcm_error > self.rcm_stop:
            self.latched = (
                f"RCM error {rcm_error * 1e3:.3f} mm > rcm_stop {self.rcm_stop * 1e3:.3f} mm"
            )
            return Stop(state.q, lam, self.latched, rcm_error)
        return state

    def check_velocity(self, state: ControlState, xi_dot: Vec) -> Stop | None:
        """A `Stop` (rule 4) if xi_dot has a non-finite entry, else None."""
        if math.isfinite(xi_dot.sum()):
            return None
        self.latched = NON_FINITE_VELOCITY
        return Stop(state.q, state.lam, self.latched, self.rcm_error)
