"""Streaming jerk-limited smoothing of setpoints with Ruckig (online trajectory generation).

Each control tick the smoother receives the latest target position *and* target velocity
(streamed: a moving target is followed without stopping at every setpoint, the known
stop-and-go of zero-velocity streaming) and returns the next state of a trajectory that
respects the velocity, acceleration and jerk limits. Its own output is fed back as the
next current state (`OutputParameter.pass_to_input`), so the profile is continuous
whatever the measured state does.

Coordinates are not time-synchronised (each follows its own target). At rest on an
unchanged target the smoother returns its state without calling Ruckig, so a settled
reference costs nothing.

Fallback: if Ruckig rejects the input or fails (`RuckigError`, a `Result.Error*`), the
step is a rate-limited move toward the target, |p_next - p| <= v_max dt, with zero
acceleration, and `fallback` is flagged; Ruckig restarts from that state next tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import ruckig
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import InvalidValue

Vec = NDArray[np.float64]
_RUCKIG_OK = (ruckig.Result.Working, ruckig.Result.Finished)


def _limits(name: str, value: ArrayLike, dofs: int) -> Vec:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (dofs,)).copy()
    arr = _validate.vector(name, arr, dofs)
    if np.any(arr <= 0):
        raise InvalidValue(f"{name} must be > 0 for every DoF, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class SmoothedState:
    """One output sample of the smoother."""

    position: Vec
    velocity: Vec
    acceleration: Vec
    fallback: bool  # True when the rate-limited fallback produced this sample
    result: str  # Ruckig's result name ("Working", "Finished") or the error


class RuckigSmoother:
    """Streaming Ruckig on `dofs` coordinates (joint positions / lambda / rotation vector).

    Args:
        dofs: number of coordinates.
        dt: control period [s].
        max_velocity, max_acceleration, max_jerk: per DoF (scalars broadcast).
    """

    def __init__(
        self,
        dofs: int,
        dt: float,
        max_velocity: ArrayLike,
        max_acceleration: ArrayLike,
        max_jerk: ArrayLike,
    ):
        if int(dofs) != dofs or dofs < 1:
            raise InvalidValue(f"dofs must be a positive integer, got {dofs}")
        self.dofs = int(dofs)
        self.dt = _validate.scalar("dt", dt)
        if self.dt <= 0:
            raise InvalidValue(f"dt must be > 0 [s], got {self.dt}")
        self.max_velocity = _limits("max_velocity", max_velocity, self.dofs)
        self.max_acceleration = _limits("max_acceleration", max_acceleration, self.dofs)
        self.max_jerk = _limits("max_jerk", max_jerk, self.dofs)
        self._v_target_max = 0.99 * self.max_velocity
        self._otg = ruckig.Ruckig(self.dofs, self.dt)
        self._inp = ruckig.InputParameter(self.dofs)
        self._out = ruckig.OutputParameter(self.dofs)
        self._inp.max_velocity = self.max_velocity.tolist()
        self._inp.max_acceleration = self.max_acceleration.tolist()
        self._inp.max_jerk = self.max_jerk.tolist()
        self._inp.target_acceleration = [0.0] * self.dofs
        self._inp.synchronization = ruckig.Synchronization.No  # independent coordinates
        self._position = np.zeros(self.dofs)
        self._velocity = np.zeros(self.dofs)
        self._acceleration = np.zeros(self.dofs)
        self._last_target: Vec | None = None
        self._finished = False
        self.initialized = False

    def reset(
        self,
        position: ArrayLike,
        velocity: ArrayLike | None = None,
        acceleration: ArrayLike | None = None,
    ) -> None:
        """Start from a state (velocity and acceleration default to zero)."""
        self._position = _validate.vector("position", position, self.dofs)
        self._velocity = (
            np.zeros(self.dofs)
            if velocity is None
            else _validate.vector("velocity", velocity, self.dofs)
        )
        self._acceleration = (
            np.zeros(self.dofs)
            if acceleration is None
            else _validate.vector("acceleration", acceleration, self.dofs)
        )
        self._otg.reset()
        self._finished = False
        self.initialized = True

    @property
    def state(self) -> SmoothedState:
        return SmoothedState(
            self._position.copy(), self._velocity.copy(), self._acceleration.copy(), False, "state"
        )

    def step(
        self,
        target_position: ArrayLike,
        target_velocity: ArrayLike | None = None,
        validate: bool = True,
    ) -> SmoothedState:
        """Advance one period toward the streamed target; returns the new state.

        The target velocity is clipped to 99 % of max_velocity (Ruckig rejects more).
        `validate=False` skips the shape and finiteness checks of the targets, for a
        caller that built them itself as finite float arrays of `dofs` entries (the
        controller's per-tick path).
        """
        if not self.initialized:
            raise InvalidValue("RuckigSmoother.step before reset(position)")
        if validate:
            p_t = _validate.vector("target_position", target_position, self.dofs)
            v_t = (
                np.zeros(self.dofs)
                if target_velocity is None
                else _validate.vector("target_velocity", target_velocity, self.dofs)
            )
        else:
            p_t = np.asarray(target_position, dtype=float)
            v_t = (
                np.zeros(self.dofs)
                if target_velocity is None
                else np.asarray(target_velocity, dtype=float)
            )
        v_t = np.minimum(np.maximum(v_t, -self._v_target_max), self._v_target_max)
        if self._finished and not v_t.any() and np.array_equal(p_t, self._last_target):
            # at rest on an unchanged target: the next sample is the same (no Ruckig call)
            return SmoothedState(
                self._position.copy(),
                self._velocity.copy(),
                self._acceleration.copy(),
                False,
                "Finished",
            )
        self._last_target = p_t
        inp = self._inp
        inp.current_position = self._position.tolist()
        inp.current_velocity = self._velocity.tolist()
        inp.current_acceleration = self._acceleration.tolist()
        inp.target_position = p_t.tolist()
        inp.target_velocity = v_t.tolist()
        try:
            result = self._otg.update(inp, self._out)
            ok = result in _RUCKIG_OK
            name = result.name
        except ruckig.RuckigError as exc:
            ok, name = False, f"RuckigError: {exc}".strip()
        if ok:
            p = np.array(self._out.new_position)
            v = np.array(self._out.new_velocity)
            a = np.array(self._out.new_acceleration)
            ok = math.isfinite(p.sum() + v.sum() + a.sum())
        if not ok:
            step = np.clip(
                p_t - self._position, -self.max_velocity * self.dt, self.max_velocity * self.dt
            )
            p = self._position + step
            v = step / self.dt
            a = np.zeros(self.dofs)
        self._position, self._velocity, self._acceleration = p, v, a
        self._finished = ok and name == "Finished" and not v_t.any()
        # p, v, a are fresh arrays, replaced (never modified) by the next step: no copies
        return SmoothedState(p, v, a, not ok, name)
