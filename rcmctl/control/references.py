"""Reference shaping: the per-tick task references, streamed through Ruckig.

Two objects:

- `RuckigSmoother`: streaming jerk-limited smoothing of setpoints (online trajectory
  generation). Each control tick it receives the latest target position *and* target
  velocity (streamed: a moving target is followed without stopping at every setpoint,
  the known stop-and-go of zero-velocity streaming) and returns the next state of a
  trajectory that respects the velocity, acceleration and jerk limits. Its own output
  is fed back as the next current state (`OutputParameter.pass_to_input`, inside Ruckig:
  the state is written from Python only after a reset or a fallback), so the profile is
  continuous whatever the measured state does; Ruckig recomputes its profile only when
  the input changes (a new target, a reset, a fallback) and otherwise samples it.
  Coordinates are not time-synchronised (each follows its own target). At rest on an
  unchanged target it returns its state without calling Ruckig, so a settled reference
  costs nothing.
  Fallback: if Ruckig rejects the input or fails (`RuckigError`, a `Result.Error*`), the
  step is a rate-limited move toward the target, |p_next - p| <= v_max dt, with zero
  acceleration, and `fallback` is flagged; Ruckig restarts from that state next tick.

- `ReferenceGenerator`: the controller's references (`References`: R_ref, lambda_ref,
  q_ref and their feedforward rates) from the camera-rate targets (R_des from the
  alignment, lambda_target from the axial regulation) and the mode's anchor. One
  `RuckigSmoother` shapes s = [x; lambda; r] (nv + 4 coordinates) with

      q_ref = q_anchor (+) x            (pinocchio.integrate; x: tangent offset, (nv,))
      R_ref = exp(r) R_anchor           (r: rotation vector about the anchor orientation)
      omega_ff = exp(r) Jexp(r) r_dot   (world angular velocity of R_ref)

  Targets arrive with a velocity estimated from consecutive camera stamps,
  (target_k - target_{k-1}) / (stamp_k - stamp_{k-1}), so the streamed reference follows a
  moving target without lag. The smoother step of the tick after new targets is
  computed when they arrive (`set_targets`, at camera rate: Ruckig recomputes its profile
  there, not in the 1 kHz tick), on the smoother's spare Ruckig, and taken at that tick;
  anything that changes the smoother before the tick drops it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
import ruckig
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.control.axial import AxialRegulator
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidValue
from rcmctl.kinematics.robot import Robot

Vec = NDArray[np.float64]
_RUCKIG_OK = (ruckig.Result.Working, ruckig.Result.Finished)
# [rad] |r| beyond which the orientation reference is re-anchored: the rotation vector
# wraps at pi, so the anchor moves well before (see `ReferenceGenerator.reanchor_orientation`)
REANCHOR_ANGLE = 2.0
# joints whose configuration space is their tangent space (q (+) v = q + v in
# pinocchio.integrate, the same IEEE additions): a model of these integrates in numpy
_VECTOR_SPACE_JOINTS = frozenset(
    f"JointModel{name}"
    for name in ("RX", "RY", "RZ", "RevoluteUnaligned", "PX", "PY", "PZ", "PrismaticUnaligned")
)


@dataclass(frozen=True)
class SmoothedState:
    """One output sample of the smoother."""

    position: Vec
    velocity: Vec
    acceleration: Vec
    fallback: bool  # True when the rate-limited fallback produced this sample
    result: str  # Ruckig's result name ("Working", "Finished") or the error

    @classmethod
    def _new(cls, position, velocity, acceleration, fallback, result) -> SmoothedState:
        """`SmoothedState(...)` without the frozen `__init__`'s per-field cost (the tick's
        path; the same object, as `rcmctl.control.command`'s `_new`)."""
        out = object.__new__(cls)
        object.__setattr__(
            out,
            "__dict__",
            {
                "position": position, "velocity": velocity, "acceleration": acceleration,
                "fallback": fallback, "result": result,
            },
        )  # fmt: skip
        return out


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
        self.dofs = _validate.integer("dofs", dofs, 1)
        self.dt = _validate.positive("dt [s]", dt)
        self.max_velocity = _validate.positive_vector("max_velocity", max_velocity, self.dofs)
        self.max_acceleration = _validate.positive_vector(
            "max_acceleration", max_acceleration, self.dofs
        )
        self.max_jerk = _validate.positive_vector("max_jerk", max_jerk, self.dofs)
        self._v_target_max = 0.99 * self.max_velocity
        self._v_target_min = -self._v_target_max
        # the live Ruckig (otg, input, output) and a spare one, on which a step is taken
        # ahead of its tick (`_step_on`, `ReferenceGenerator.set_targets`) without
        # touching the live one; `_take` swaps them when that step is taken
        self._otg, self._inp, self._out = self._ruckig()
        self._spare = self._ruckig()
        self._position = np.zeros(self.dofs)
        self._velocity = np.zeros(self.dofs)
        self._acceleration = np.zeros(self.dofs)
        self._last_target: Vec | None = None
        self._last_target_vel: Vec | None = None
        self._finished = False
        # whether Ruckig's input holds the state (_position, _velocity, _acceleration):
        # after a successful update it does (pass_to_input); reset and fallback write it
        self._in_sync = False
        self.initialized = False

    def _ruckig(self) -> tuple:
        """A Ruckig with its input (the limits set) and output."""
        otg = ruckig.Ruckig(self.dofs, self.dt)
        inp = ruckig.InputParameter(self.dofs)
        out = ruckig.OutputParameter(self.dofs)
        inp.max_velocity = self.max_velocity.tolist()
        inp.max_acceleration = self.max_acceleration.tolist()
        inp.max_jerk = self.max_jerk.tolist()
        inp.target_acceleration = [0.0] * self.dofs
        inp.synchronization = ruckig.Synchronization.No  # independent coordinates
        return otg, inp, out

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
        self._in_sync = False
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
        v_t = np.minimum(np.maximum(v_t, self._v_target_min), self._v_target_max)
        return SmoothedState._new(*self._advance(p_t, v_t))

    def clip_target_velocity(self, target_velocity: Vec) -> Vec:
        """The target velocity `step` streams: clipped to 99 % of max_velocity (a new array)."""
        return np.minimum(np.maximum(target_velocity, self._v_target_min), self._v_target_max)

    def _advance(self, p_t: Vec, v_t: Vec) -> tuple[Vec, Vec, Vec, bool, str]:
        """`step` on targets the caller built: p_t, v_t finite float arrays of `dofs`
        entries, v_t already clipped (`clip_target_velocity`), neither modified afterwards
        (p_t is kept to detect an unchanged target). Returns (position, velocity,
        acceleration, fallback, result) of the new state."""
        if not self.initialized:
            raise InvalidValue("RuckigSmoother.step before reset(position)")
        step = self._step_on(False, p_t, v_t)
        self._take(step)
        return step[:5]

    def _next_step(self, p_t: Vec, v_t: Vec) -> tuple:
        """`_advance`'s step on these targets, not yet taken (`_take`): on the live
        Ruckig when it only samples its profile, else on the spare (a new profile, bit for
        bit what the live one would compute). A smoother stepped only through this (the
        `ReferenceGenerator`'s) has a live Ruckig that only ever samples, so `_restore`
        undoes any taken step exactly."""
        if not self.initialized:
            raise InvalidValue("RuckigSmoother.step before reset(position)")
        return self._step_on(not self._samples(p_t, v_t), p_t, v_t)

    def _samples(self, p_t: Vec, v_t: Vec) -> bool:
        """Whether a step on these targets only samples the live Ruckig's profile (the
        state in sync, the same targets as the last step): no profile to recompute. The
        controller's tick passes the very arrays of the last step (compared by identity)."""
        return self._in_sync and (
            (p_t is self._last_target and v_t is self._last_target_vel)
            or (
                np.array_equal(p_t, self._last_target)
                and np.array_equal(v_t, self._last_target_vel)
            )
        )

    def _step_on(self, spare: bool, p_t: Vec, v_t: Vec) -> tuple:
        """The next state on the targets (`_advance`'s arithmetic), changing nothing of
        the smoother but the Ruckig it runs on: the live one, or with `spare` the spare
        one, reset and given the state from Python (what the live one computes when the
        targets changed, bit for bit: a recomputed profile from the same input). Returns
        (position, velocity, acceleration, fallback, result, p_t, v_t, finished, in sync
        after, on the spare, the state changed) for `_take`."""
        if self._finished and not v_t.any() and np.array_equal(p_t, self._last_target):
            # at rest on an unchanged target: the next sample is the same (no Ruckig call)
            return (
                self._position.copy(), self._velocity.copy(), self._acceleration.copy(),
                False, "Finished", p_t, v_t, True, self._in_sync, spare, False,
            )  # fmt: skip
        if spare:
            otg, inp, out = self._spare
            otg.reset()
        else:
            otg, inp, out = self._otg, self._inp, self._out
        if spare or not self._in_sync:  # after a reset or a fallback: the state from Python
            inp.current_position = self._position.tolist()
            inp.current_velocity = self._velocity.tolist()
            inp.current_acceleration = self._acceleration.tolist()
        inp.target_position = p_t.tolist()
        inp.target_velocity = v_t.tolist()
        try:
            result = otg.update(inp, out)
            ok = result in _RUCKIG_OK
            name = result.name
        except ruckig.RuckigError as exc:
            ok, name = False, f"RuckigError: {exc}".strip()
        if ok:
            pva = np.array((out.new_position, out.new_velocity, out.new_acceleration))
            p, v, a = pva[0], pva[1], pva[2]
            s = pva.sum(axis=1)  # each row's sum, as p.sum(), v.sum(), a.sum()
            ok = math.isfinite(s[0] + s[1] + s[2])
        if ok:
            # the next current state is this output: copied inside Ruckig, no round trip
            # through Python lists (the same doubles `tolist()` of p, v, a would give)
            out.pass_to_input(inp)
        else:
            step = np.clip(
                p_t - self._position, -self.max_velocity * self.dt, self.max_velocity * self.dt
            )
            p = self._position + step
            v = step / self.dt
            a = np.zeros(self.dofs)
        finished = ok and name == "Finished" and not v_t.any()
        return p, v, a, not ok, name, p_t, v_t, finished, ok, spare, True

    def _mark(self) -> tuple:
        """The smoother's state before a step, for `_restore`."""
        return (
            self._otg, self._inp, self._out, self._out.time, self._position, self._velocity,
            self._acceleration, self._last_target, self._last_target_vel, self._finished,
            self._in_sync,
        )  # fmt: skip

    def _restore(self, mark: tuple, live_moved: bool) -> None:
        """Back to the state `_mark` returned, before a `_take`n step, bit for bit.

        A step on the spare Ruckig was swapped in: the swap is undone (the live one was
        not touched). A step the live Ruckig took (`live_moved`) only sampled its profile
        one period further (`_next_step`): its clock goes back (the output's time,
        restored exactly) and the profile stays, so a next step on the same targets
        samples the same point again; one on other targets is computed on the spare from
        the state in Python, when it comes through `_next_step` (`_advance` would
        recompute the live profile from the undone step's state)."""
        otg, inp, out, time = mark[0], mark[1], mark[2], mark[3]
        if otg is not self._otg:
            self._spare = (self._otg, self._inp, self._out)
            self._otg, self._inp, self._out = otg, inp, out
        (
            self._position, self._velocity, self._acceleration, self._last_target,
            self._last_target_vel, self._finished, self._in_sync,
        ) = mark[4:]  # fmt: skip
        if live_moved:
            out.time = time

    def _take(self, step: tuple) -> None:
        """Make a `_step_on` result the smoother's state (a step on the spare Ruckig makes
        it the live one)."""
        p, v, a, fallback, _, p_t, v_t, finished, in_sync, spare, changed = step
        if not changed:  # (at rest on an unchanged target)
            return
        if spare and not fallback:
            live = (self._otg, self._inp, self._out)
            self._otg, self._inp, self._out = self._spare
            self._spare = live
        self._last_target, self._last_target_vel = p_t, v_t
        # p, v, a are fresh arrays, replaced (never modified) by the next step: no copies
        self._position, self._velocity, self._acceleration = p, v, a
        self._finished = finished
        self._in_sync = in_sync and (spare or not fallback)


@dataclass(frozen=True)
class References:
    """The per-tick references of the tasks (what a peer solver needs to solve the same tick)."""

    mode: str
    R_ref: Vec  # (3, 3) orientation reference of the camera
    axis_only: bool  # the orientation reference constrains only the optical axis
    lambda_ref: float
    q_ref: Vec  # (nq,) posture reference
    omega_ff: Vec = field(default_factory=lambda: np.zeros(3))  # [rad/s] feedforward
    lambda_dot_ff: float = 0.0
    v_ff: Vec | None = None  # (nv,) posture feedforward

    @classmethod
    def _new(cls, mode, R_ref, axis_only, lambda_ref, q_ref, omega_ff, lambda_dot_ff, v_ff):
        """`References(...)` with every field given, without the frozen `__init__`'s
        per-field cost (`ReferenceGenerator.advance`, every tick)."""
        out = object.__new__(cls)
        object.__setattr__(
            out,
            "__dict__",
            {
                "mode": mode, "R_ref": R_ref, "axis_only": axis_only, "lambda_ref": lambda_ref,
                "q_ref": q_ref, "omega_ff": omega_ff, "lambda_dot_ff": lambda_dot_ff,
                "v_ff": v_ff,
            },
        )  # fmt: skip
        return out


class ReferenceGenerator:
    """The controller's reference-shaping state machine (see the module docstring).

    Lifecycle: `reset()` (or construction) leaves it `pending`; `anchor(state, q_posture)`
    takes the mode's anchor at a measured state; `set_targets` (camera rate) moves the
    targets; `advance(mode)` (every tick) returns the tick's `References`.

    Per mode, `advance` gives

        track       R_ref = exp(r) R_anchor, lambda_ref = shaped lambda_target, q_ref shaped
        initialize  R_ref = R_hold (optical axis only), lambda_ref = lambda_hold, q_ref -> q*
        hold        R_ref = R_hold, lambda_ref = lambda_hold, q_ref -> the anchor q

    with R_hold, lambda_hold the camera orientation and lambda at the anchor.

    Args:
        robot: the controlled robot (its model integrates q_ref; its velocity limits scale
            the posture reference's speed).
        dt: control period [s].
        axial: the axial regulation turning depth errors into lambda_target (owned: reset
            at every anchor).
        joint_speed: posture reference speed, fraction of the URDF velocity limits.
        lambda_speed: [1/s] speed limit of lambda_ref.
        angular_speed: [rad/s] speed limit of each component of r.
        max_acceleration: [rad/s^2], [1/s^2] for lambda.
        max_jerk: [rad/s^3], [1/s^3] for lambda.
        smoothing: False: the references are their targets (no Ruckig, no feedforward).
        track_axis_only: in track, reference only the optical axis (roll left free).
    """

    def __init__(
        self,
        robot: Robot,
        dt: float,
        axial: AxialRegulator,
        *,
        joint_speed: float,
        lambda_speed: float,
        angular_speed: float,
        max_acceleration: float,
        max_jerk: float,
        smoothing: bool = True,
        track_axis_only: bool = False,
    ):
        self.robot = robot
        self.axial = axial
        self.smoothing = bool(smoothing)
        self.track_axis_only = bool(track_axis_only)
        nv = robot.nv
        # one Ruckig on [x (nv): tangent offset from the anchor q; lambda; r (3): rotation
        # vector of the orientation reference about the anchor orientation]
        vmax = np.concatenate(
            [joint_speed * robot.velocity_limit, [lambda_speed], np.full(3, angular_speed)]
        )
        self.smoother = RuckigSmoother(nv + 4, dt, vmax, max_acceleration, max_jerk)
        model = robot.model
        # q_anchor (+) x is q_anchor + x for revolute / prismatic joints (not continuous)
        self._vector_space = model.nq == model.nv and all(
            j.shortname() in _VECTOR_SPACE_JOINTS for j in list(model.joints)[1:]
        )
        # the smoother's targets (p_t, clipped v_t), built once per change of the targets
        # (camera rate) rather than every tick; None: to build at the next advance
        self._targets: tuple[Vec, Vec] | None = None
        # the next tick's smoother step, taken when the targets change (`set_targets`,
        # camera rate: Ruckig recomputes its profile there, not in the tick), and the
        # smoother's state before it (to undo it if something changes before that tick)
        self._next: tuple | None = None
        # the last `advance`'s step and the smoother's state before it (`undo_advance`)
        self._taken: tuple | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the anchor and the targets; the next tick anchors (`pending`)."""
        nv = self.robot.nv
        self.pending = True
        self.R_des = np.eye(3)  # the latest camera-rate orientation target
        self.R_anchor = np.eye(3)
        self.R_hold = np.eye(3)
        self.lambda_hold = 0.0
        self.q_anchor = self.robot.neutral()
        self._x_target = np.zeros(nv + 1)  # [x; lambda] targets
        self._x_target_vel = np.zeros(nv + 1)
        self._lambda_target = 0.0  # = float(self._x_target[-1]), for the tick's diagnostics
        self.r_target = np.zeros(3)
        self._r_target_vel = np.zeros(3)
        self._last_stamp: float | None = None
        self._targets = None
        self._next = None
        self._taken = None

    def _undo_next(self) -> None:
        """Drop the step computed ahead (`set_targets`) before its tick: it ran on the
        smoother's spare Ruckig, so nothing else changed. The last `advance` can no longer
        be undone (`undo_advance`): what it started from changes now."""
        self._next = None
        self._taken = None

    def _step_ahead(self) -> None:
        """Compute the next tick's smoother step now, on the new targets (`set_targets`),
        on the smoother's spare Ruckig; not when that step would only sample the live
        profile (the targets did not change: nothing to recompute)."""
        sm = self.smoother
        if not self.smoothing or not sm.initialized:
            return
        targets = self._targets or self._build_targets()
        if sm._samples(*targets):
            self._next = None
            return
        self._next = sm._step_on(True, *targets)

    @property
    def r_target(self) -> Vec:
        """r_target, the rotation vector (about R_anchor) the orientation reference is
        shaped toward. Assigning it (never modify it in place) takes effect at the next
        `advance`."""
        return self._r_target

    @r_target.setter
    def r_target(self, value: Vec) -> None:
        self._undo_next()
        self._r_target = value
        self._targets = None

    def request_anchor(self) -> None:
        """Anchor again at the next tick's state (a new mode was commanded)."""
        self.pending = True

    @property
    def lambda_target(self) -> float:
        """lambda_target, the insertion target lambda_ref is shaped toward."""
        return self._lambda_target

    def anchor(self, state: ControlState, q_posture: Vec) -> None:
        """Anchor the references at `state` (mode entry), the posture target at q_posture.

        R_hold = R_anchor = R_des = the camera orientation, lambda_hold = lambda_target =
        lambda, r = 0, x_target = q_posture (-) q (pinocchio.difference); the smoother
        restarts at rest on [0; lambda; 0].
        """
        nv = self.robot.nv
        self.pending = False
        self._next = None  # (the smoother restarts below)
        self._taken = None
        self.q_anchor = state.q.copy()
        self.lambda_hold = state.lam
        self.R_hold = state.kinematics.R_cam_world.copy()
        self.R_anchor = self.R_hold.copy()
        self.R_des = self.R_hold.copy()
        self.r_target = np.zeros(3)
        self._r_target_vel = np.zeros(3)
        self._x_target = np.zeros(nv + 1)
        self._x_target[-1] = state.lam
        self._lambda_target = float(state.lam)
        self._x_target_vel = np.zeros(nv + 1)
        self.axial.reset(state.lam)
        self._x_target[:nv] = pin.difference(self.robot.model, self.q_anchor, q_posture)
        self.smoother.reset(np.concatenate([np.zeros(nv), [state.lam], np.zeros(3)]))
        self._build_targets()

    def set_targets(
        self, stamp: float | None, R_des: Vec | None, depth_error: float | None
    ) -> None:
        """Camera-rate update from one valid target frame (inputs already validated).

        stamp [s]: with the previous frame's, gives dt_cam and the target velocities
        (target_k - target_{k-1}) / dt_cam (zero without two increasing stamps).
        R_des: the alignment's orientation (None: the alignment failed, keep the target);
        r_target = log(R_des R_anchor^T), re-anchoring first when |r_target| would exceed
        REANCHOR_ANGLE. depth_error e_d (None: no axial update): lambda_target from the
        axial regulation. The next tick's smoother step is taken here (Ruckig recomputes
        its profile for the new targets at camera rate, not in the 1 kHz tick); anything
        that changes the smoother before that tick undoes it first.
        """
        self._undo_next()
        dt_cam = None
        if stamp is not None and self._last_stamp is not None and stamp > self._last_stamp:
            dt_cam = stamp - self._last_stamp
        self._last_stamp = stamp
        if R_des is not None:
            self.R_des = R_des
            r_new = np.asarray(pin.log3(R_des @ self.R_anchor.T))
            if np.linalg.norm(r_new) > REANCHOR_ANGLE:
                self.reanchor_orientation()
                r_new = np.asarray(pin.log3(R_des @ self.R_anchor.T))
            self._r_target_vel = np.zeros(3) if dt_cam is None else (r_new - self.r_target) / dt_cam
            self.r_target = r_new
        if depth_error is not None:
            lam_prev = self.axial.lambda_target
            lam_t = self.axial.update(depth_error)
            self._x_target[-1] = lam_t
            self._lambda_target = float(lam_t)
            self._x_target_vel[-1] = 0.0 if dt_cam is None else (lam_t - lam_prev) / dt_cam
        self._build_targets()
        self._step_ahead()

    def reanchor_orientation(self) -> None:
        """Move the orientation reference's anchor to the current reference.

        The orientation reference is R_ref = exp(r) R_anchor with r shaped by Ruckig; the
        rotation vector wraps at pi, so before |r| gets there the anchor becomes the
        current R_ref, r restarts at 0 and the previous target is re-expressed about the
        new anchor. Velocity and acceleration of r are kept (exact at r = 0 up to the
        right Jacobian, which is the identity there).
        """
        self._undo_next()
        nv = self.robot.nv
        st = self.smoother.state
        r = st.position[nv + 1 :]
        R_ref = np.asarray(pin.exp3(r)) @ self.R_anchor
        R_prev_target = np.asarray(pin.exp3(self.r_target)) @ self.R_anchor
        self.R_anchor = R_ref
        self.r_target = np.asarray(pin.log3(R_prev_target @ R_ref.T))
        pos = st.position.copy()
        pos[nv + 1 :] = 0.0
        self.smoother.reset(pos, st.velocity, st.acceleration)
        self._build_targets()

    def _build_targets(self) -> tuple[Vec, Vec]:
        """The smoother's targets [x; lambda; r] and their clipped velocities, as fresh
        arrays (the smoother keeps p_t): built where the targets change (camera rate, or an
        anchor), not in the tick."""
        targets = self._targets = (
            np.concatenate([self._x_target, self._r_target]),
            self.smoother.clip_target_velocity(
                np.concatenate([self._x_target_vel, self._r_target_vel])
            ),
        )
        return targets

    def advance(self, mode: str) -> tuple[References, bool]:
        """One tick of shaping: (the references of `mode`, whether Ruckig fell back)."""
        nv = self.robot.nv
        if self.smoothing:
            sm = self.smoother
            mark = sm._mark()  # the state before this step, for `undo_advance`
            from_next = self._next is not None
            if from_next:  # computed when the targets changed (`set_targets`)
                step, self._next = self._next, None
            else:
                # targets built from validated inputs where they changed (or after r_target
                # was assigned: here); a new profile on the spare Ruckig (`_next_step`)
                step = sm._next_step(*(self._targets or self._build_targets()))
            self._taken = (step, mark, from_next)
            sm._take(step)
            p, v, _, fallback, _ = step[:5]
            x, x_dot = p[: nv + 1], v[: nv + 1]
            r, r_dot = p[nv + 1 :], v[nv + 1 :]
        else:
            x, x_dot = self._x_target, np.zeros(nv + 1)
            r, r_dot = self.r_target, np.zeros(3)
            fallback = False
        if self._vector_space:
            q_ref = self.q_anchor + x[:nv]
        else:
            q_ref = np.asarray(pin.integrate(self.robot.model, self.q_anchor, x[:nv]))
        if mode == "track":
            E = np.asarray(pin.exp3(r))
            R_ref = E @ self.R_anchor
            omega_ff = E @ np.asarray(pin.Jexp3(r)) @ r_dot
            axis_only = self.track_axis_only
            lam_ref, lam_ff = float(x[-1]), float(x_dot[-1])
        else:
            R_ref = self.R_hold
            omega_ff = np.zeros(3)
            axis_only = mode == "initialize"
            lam_ref, lam_ff = self.lambda_hold, 0.0
        refs = References._new(mode, R_ref, axis_only, lam_ref, q_ref, omega_ff, lam_ff, x_dot[:nv])
        return refs, fallback

    def undo_advance(self) -> None:
        """Put the shaping back to before the last `advance` (the controller's common tick
        shapes its references before the input's admission, and undoes that when the tick
        is not admitted), bit for bit (`RuckigSmoother._restore`): a step taken on the
        spare Ruckig (`set_targets`) is pending again, and the next `advance` takes it; a
        step that sampled the live Ruckig's profile is sampled again."""
        if not self.smoothing or self._taken is None:
            return
        step, mark, from_next = self._taken
        self._taken = None
        spare, changed = step[9], step[10]
        self.smoother._restore(mark, live_moved=changed and not spare)
        if from_next:
            self._next = step
