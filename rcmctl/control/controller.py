"""`LaparoscopeController`: the embeddable object (initialize / track / step).

Per control tick (`step`, 1 kHz): one state update (FK + Jacobians), the tasks of the
current mode, the limits (joint position, joint and lambda velocity, insertion range,
Coal collision distance) and one hierarchical solve (`hqp` or `pinv`), then
q_next = q (+) v dt (pinocchio.integrate) and lam_next = lam + lambda_dot dt.

Per camera frame (`track`): back-projection + rotation alignment (IPOPT) -> R_des,
axial regulation -> lambda_target. IPOPT never runs inside `step`.

Modes and their priority levels (paper Sec. IV-C, highest first):

    hold        [RCM, orientation held] > [insertion held] > [posture held]
    initialize  [RCM, optical axis held (2 rows), insertion held] > [posture -> q*]
    track       [RCM, orientation -> R_des] > [insertion -> lambda_target] (> [posture])

References (q* in initialize, lambda_target, R_des) are shaped by Ruckig (jerk-limited,
streamed with their target velocity) and fed forward; the solver's output is never
filtered afterwards, so every command the hierarchy certified (RCM-consistent, within
the limits) is the command that leaves `step`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from rcmctl.problem import Problem

from rcmctl import _validate
from rcmctl.control.alignment import AlignmentResult, RotationAligner
from rcmctl.control.axial import AxialRegulator
from rcmctl.control.limits import (
    CollisionChecker,
    CollisionLimit,
    InsertionLimit,
    JointPositionLimit,
    Limit,
    LimitSet,
    VelocityLimit,
)
from rcmctl.control.references import RuckigSmoother
from rcmctl.control.solvers import HqpSolver, PinvSolver, Solution, Solver
from rcmctl.control.state import ControlState
from rcmctl.control.tasks import InsertionTask, OrientationTask, PostureTask, RcmTask, Task
from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput
from rcmctl.kinematics.camera import Intrinsics
from rcmctl.kinematics.obstacles import Obstacle
from rcmctl.kinematics.rcm import RcmKinematics

Vec = NDArray[np.float64]
_REANCHOR_ANGLE = 2.0  # [rad] |r| beyond which the orientation reference is re-anchored


@dataclass(frozen=True)
class ControllerConfig:
    """Every hyperparameter of the controller, with its default and where it comes from."""

    # task gains K [1/s], v = K e (paper Sec. IV-C: v_pr = K_pr e_pr, v_s = K_s e_s)
    k_rcm: float = 100.0  # RCM error decays by 10 % per 1 ms tick
    # weight of the RCM rows in its level: if the limits make [RCM, orientation] infeasible,
    # the least-squares trade-off costs the RCM 1e4 times more than the orientation
    rcm_weight: float = 100.0
    k_orientation: float = 5.0
    k_insertion: float = 5.0
    k_posture: float = 2.0  # toward q* (initialize) and the posture reference (track)
    max_angular_speed: float = 0.5  # [rad/s] reference and task saturation
    orientation_axis_only: bool = False  # track: 2-row optical-axis task (roll left free)
    track_posture: bool = True  # track: a third level pulling toward the posture reference
    # pinv: singular-value-dependent damping (Maciejewski & Klein)
    damping: float = 1e-3
    damping_threshold: float = 1e-2
    pinv_limit_mode: str = "velocity"  # "velocity" | "all" | "none" (see PinvSolver)
    # hqp
    regularization: float = 1e-9  # reg ||xi_dot||^2 in every (scaled) level
    # limits
    velocity_scale: float = 0.5  # fraction of the URDF velocity limits
    lambda_rate: float = 0.3  # [1/s] |lambda_dot| (0.1 m/s on a 0.35 m scope)
    joint_margin: float = 0.0  # [rad] kept from the position limits (problem limits.joint_margin)
    joint_gain: float = 0.05  # damper: distance to a bound shrinks <= 5 % per tick
    insertion_gain: float = 0.05
    d_safe: float = 0.02  # [m] (problem limits.d_safe)
    d_influence: float = 0.05  # [m] collision pairs farther than this are not rows
    collision_gain: float = 0.05
    max_collision_pairs: int = 8
    # Ruckig reference shaping
    smoothing: bool = True
    joint_reference_speed: float = 0.25  # fraction of the URDF velocity limits
    max_acceleration: float = 4.0  # [rad/s^2], [1/s^2] for lambda
    max_jerk: float = 80.0  # [rad/s^3]
    # alignment (paper Sec. IV-B) and axial regulation (Sec. III-C)
    eta: float = 1.0
    alignment_regularization: float = 1e-6
    working_distance: float = 0.08  # [m] back-projection depth of a target without depth
    k_d: float = -0.02  # < 0: deeper = smaller lambda
    # safety monitor
    rcm_stop: float = 2e-3  # [m]


@dataclass(frozen=True)
class Target:
    """A visual target from perception (pixels only: perception knows no robot)."""

    pixel: tuple[float, float] | Vec  # (u, v) [px], OpenCV convention
    depth: float | None = None  # [m] metric camera-frame depth of the target, if known
    depth_error: float | None = None  # e_d = d_op - d_set (larger = too far); None: no update
    valid: bool = True
    stamp: float | None = None  # [s]

    @classmethod
    def from_perception(cls, target: object) -> Target:
        """From a perception target (attributes or keys x, y, D, valid, stamp), e.g.
        `perception.depth.Target` or a line of `rcmctl perceive`'s output. D (the depth
        error d_op - d_set) becomes `depth_error`; a missing or null D gives None (no axial
        update). Duck-typed, so the control core never imports perception."""

        def get(name: str, default: object = None) -> object:
            if isinstance(target, dict):
                return target.get(name, default)
            return getattr(target, name, default)

        x, y = get("x"), get("y")
        if x is None or y is None:
            raise InvalidValue(f"perception target needs x and y [px], got {target!r}")
        D = get("D")
        stamp = get("stamp")
        return cls(
            pixel=(float(x), float(y)),
            depth_error=None if D is None else float(D),
            valid=bool(get("valid", True)),
            stamp=None if stamp is None else float(stamp),
        )


@dataclass(frozen=True)
class Diagnostics:
    """What happened in one `step`."""

    mode: str
    rcm_error: float  # [m] ||p_trocar - p_rcm(q, lam)|| at the input state
    orientation_error: float  # [rad] camera vs R_des (track), vs the held axis (initialize)
    active_limits: tuple[str, ...]
    residuals: tuple[float, ...]  # per level ||J_k xi_dot - v_k||
    level_status: tuple[str, ...]
    solve_time: float  # [s] whole step: state update + references + tasks + limits + solve
    stopped: bool
    reason: str
    lambda_target: float
    min_distance: float | None  # [m] closest robot-obstacle pair within d_influence, or None
    smoothing_fallback: bool = False
    # [s] of solve_time spent shaping the references (Ruckig step, q_ref, R_ref): what a
    # peer solver fed the same references does not pay
    reference_time: float = 0.0


@dataclass(frozen=True)
class Command:
    """Joint command of one tick. Always finite."""

    q_next: Vec  # (nq,)
    qdot: Vec  # (nv,)
    lam_next: float
    lam_dot: float
    diagnostics: Diagnostics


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


class LaparoscopeController:
    """RCM-constrained laparoscope controller (see docs/embedding.md).

    Args:
        kinematics: `RcmKinematics` (robot + scope).
        p_trocar: (3,) trocar position [m] in the robot base frame.
        hierarchy: "hqp" (ProxQP lexicographic cascade) or "pinv" (paper's projection).
        dt: control period [s].
        intrinsics: camera intrinsics (needed by `track`).
        config: `ControllerConfig`.
        obstacles: environment objects for collision limits.
        lambda_range: (lambda_min, lambda_max) insertion range.
    """

    def __init__(
        self,
        kinematics: RcmKinematics,
        p_trocar: ArrayLike,
        hierarchy: str = "hqp",
        dt: float = 1e-3,
        intrinsics: Intrinsics | None = None,
        config: ControllerConfig | None = None,
        obstacles: Sequence[Obstacle] = (),
        lambda_range: tuple[float, float] = (0.3, 0.95),
    ):
        if not isinstance(kinematics, RcmKinematics):
            raise InvalidValue(f"kinematics must be RcmKinematics, got {type(kinematics).__name__}")
        self.kinematics = kinematics
        self.robot = kinematics.robot
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)
        self.dt = _validate.scalar("dt", dt)
        if not 0 < self.dt <= 0.1:
            raise InvalidValue(f"dt must be in (0, 0.1] [s], got {self.dt}")
        self.config = config if config is not None else ControllerConfig()
        if not isinstance(self.config, ControllerConfig):
            raise InvalidValue(f"config must be a ControllerConfig, got {type(config).__name__}")
        cfg = self.config
        if len(lambda_range) != 2:
            raise InvalidShape("lambda_range", (2,), np.shape(lambda_range))
        self.lambda_min = _validate.scalar("lambda_min", lambda_range[0])
        self.lambda_max = _validate.scalar("lambda_max", lambda_range[1])
        if not 0.0 <= self.lambda_min < self.lambda_max <= 1.0:
            raise InvalidValue(
                f"lambda_range must satisfy 0 <= lambda_min < lambda_max <= 1, got {lambda_range}"
            )
        if hierarchy == "hqp":
            self.solver: Solver = HqpSolver(regularization=cfg.regularization)
        elif hierarchy == "pinv":
            self.solver = PinvSolver(cfg.damping, cfg.damping_threshold, cfg.pinv_limit_mode)
        else:
            raise InvalidValue(f"hierarchy must be 'hqp' or 'pinv', got {hierarchy!r}")
        self.hierarchy = hierarchy
        if not (np.isfinite(cfg.rcm_stop) and cfg.rcm_stop > 0):
            raise InvalidValue(f"rcm_stop must be > 0 [m], got {cfg.rcm_stop}")
        self.intrinsics = intrinsics
        self.obstacles = tuple(obstacles)
        robot = self.robot
        nv = robot.nv
        self.limits: list[Limit] = [
            JointPositionLimit(robot, self.dt, cfg.joint_margin, cfg.joint_gain),
            VelocityLimit(robot, cfg.velocity_scale, cfg.lambda_rate),
            InsertionLimit(self.lambda_min, self.lambda_max, nv, self.dt, cfg.insertion_gain),
        ]
        self.collision: CollisionLimit | None = None
        if self.obstacles:
            checker = CollisionChecker(robot, self.obstacles, cfg.d_influence)
            self.collision = CollisionLimit(
                checker, cfg.d_safe, self.dt, cfg.collision_gain, cfg.max_collision_pairs
            )
            self.limits.append(self.collision)
        self._limit_set = LimitSet(self.limits)
        # tasks (targets are set per mode)
        self._rcm = RcmTask(self.p_trocar, cfg.k_rcm, cfg.rcm_weight)
        self._orient = OrientationTask(
            np.eye(3), cfg.k_orientation, max_speed=cfg.max_angular_speed
        )
        self._axis = OrientationTask(np.eye(3), cfg.k_orientation, axis_only=True, max_speed=None)
        self._insert = InsertionTask(0.5, cfg.k_insertion)
        self._posture = PostureTask(robot.model, robot.neutral(), cfg.k_posture)
        # reference shaping
        # one Ruckig on [x (nv): tangent offset from the anchor q; lambda; r (3): rotation
        # vector of the orientation reference about the anchor orientation]
        vmax_ref = cfg.joint_reference_speed * robot.velocity_limit
        vmax = np.concatenate(
            [vmax_ref, [0.5 * cfg.lambda_rate], np.full(3, cfg.max_angular_speed)]
        )
        self._smoother = RuckigSmoother(nv + 4, self.dt, vmax, cfg.max_acceleration, cfg.max_jerk)
        self._aligner: RotationAligner | None = None
        self._axial = AxialRegulator(self.lambda_min, self.lambda_max, cfg.k_d)
        self.last_alignment: AlignmentResult | None = None
        self.reset()

    # -- construction from a problem file ---------------------------------------------------
    @classmethod
    def from_problem(
        cls,
        problem: Problem,
        hierarchy: str = "hqp",
        dt: float = 1e-3,
        config: ControllerConfig | None = None,
        kinematics: RcmKinematics | None = None,
    ) -> LaparoscopeController:
        """Controller for a `Problem`: its trocar, obstacles, insertion range, camera and limits."""
        cfg = config if config is not None else ControllerConfig()
        cfg = replace(
            cfg, d_safe=problem.limits["d_safe"], joint_margin=problem.limits["joint_margin"]
        )
        return cls(
            kinematics if kinematics is not None else problem.kinematics(),
            problem.p_trocar,
            hierarchy=hierarchy,
            dt=dt,
            intrinsics=problem.intrinsics(),
            config=cfg,
            obstacles=problem.obstacles,
            lambda_range=(problem.lambda_min, problem.lambda_max),
        )

    # -- modes ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to mode "hold" (references taken at the next step); clears the safety latch."""
        self.mode = "hold"
        self._pending = True  # references are anchored at the next step's state
        self._latched: str | None = None
        self._q_star: Vec | None = None
        self._q_last: Vec | None = None
        self._lam_last: float | None = None
        self._rcm_last = 0.0  # [m] RCM error of the last finite input
        self._R_des = np.eye(3)
        self._R_anchor = np.eye(3)
        self._q_anchor = self.robot.neutral()
        self._x_target = np.zeros(self.robot.nv + 1)
        self._x_target_vel = np.zeros(self.robot.nv + 1)
        self._r_target = np.zeros(3)
        self._r_target_vel = np.zeros(3)
        self._last_stamp: float | None = None
        self._refs: References | None = None
        self.solver.reset()
        if self._aligner is not None:
            self._aligner.reset()
        self.last_alignment = None

    def initialize(self, q_star: ArrayLike) -> None:
        """Mode "initialize": RCM with the scope held (axis, insertion), then move to q*.

        q* should lie on the self-motion manifold of the current scope pose (e.g. from
        `rcmctl.initconf`); clears the safety latch. A q* beyond the joint limits is
        accepted as a target: hqp stops at the limit, pinv (no inequalities) does not.
        """
        self._q_star = self.robot.check_q(q_star, "q_star")
        self.mode = "initialize"
        self._pending = True
        self._latched = None

    def track(self, target: Target, q: ArrayLike, lam: float) -> AlignmentResult | None:
        """Camera-rate update: alignment (IPOPT) -> R_des, axial regulation -> lambda_target.

        Enters mode "track" on the first call. An invalid target (valid=False) keeps the
        previous references and returns None. Raises `InvalidValue` without intrinsics,
        `InvalidShape` / `NonFiniteInput` for a malformed target.
        """
        if not isinstance(target, Target):
            raise InvalidValue(f"target must be a Target, got {type(target).__name__}")
        if self.intrinsics is None:
            raise InvalidValue("track needs camera intrinsics: pass intrinsics= to the controller")
        state = ControlState(self.kinematics, q, lam)
        if target.valid:  # validate before anything changes
            pixel = _validate.vector("target.pixel", target.pixel, 2)
            depth = None if target.depth is None else _validate.scalar("target.depth", target.depth)
            if depth is not None and depth <= 0:
                raise InvalidValue(f"target.depth must be > 0 [m], got {depth}")
            e_d = None
            if target.depth_error is not None:
                e_d = _validate.scalar("target.depth_error", target.depth_error)
        if self.mode != "track":
            self.mode = "track"
            self._anchor(state)
        if not target.valid:
            return None
        if self._aligner is None:
            cfg = self.config
            self._aligner = RotationAligner(
                self.intrinsics, cfg.eta, cfg.alignment_regularization, cfg.working_distance
            )
        result = self._aligner.align(pixel, depth, state.kinematics.T_cam_world, self.p_trocar)
        self.last_alignment = result
        stamp = None if target.stamp is None else _validate.scalar("target.stamp", target.stamp)
        dt_cam = None
        if stamp is not None and self._last_stamp is not None and stamp > self._last_stamp:
            dt_cam = stamp - self._last_stamp
        self._last_stamp = stamp
        if result.success:
            self._R_des = result.R_des
            r_new = np.asarray(pin.log3(result.R_des @ self._R_anchor.T))
            if np.linalg.norm(r_new) > _REANCHOR_ANGLE:
                self._reanchor_orientation()
                r_new = np.asarray(pin.log3(result.R_des @ self._R_anchor.T))
            self._r_target_vel = (
                np.zeros(3) if dt_cam is None else (r_new - self._r_target) / dt_cam
            )
            self._r_target = r_new
        if e_d is not None:
            lam_prev = self._axial.lambda_target
            lam_t = self._axial.update(e_d)
            self._x_target[-1] = lam_t
            self._x_target_vel[-1] = 0.0 if dt_cam is None else (lam_t - lam_prev) / dt_cam
        return result

    @property
    def references(self) -> References | None:
        """The references used by the last step (None before the first step)."""
        return self._refs

    @property
    def q_star(self) -> Vec | None:
        return None if self._q_star is None else self._q_star.copy()

    # -- internals ----------------------------------------------------------------------------
    def _anchor(self, state: ControlState) -> None:
        """Anchor the references at a state (mode entry)."""
        nv = self.robot.nv
        self._pending = False
        self._q_anchor = state.q.copy()
        self._lam_hold = state.lam
        self._R_hold = state.kinematics.R_cam_world.copy()
        self._R_anchor = self._R_hold.copy()
        self._R_des = self._R_hold.copy()
        self._r_target = np.zeros(3)
        self._r_target_vel = np.zeros(3)
        self._x_target = np.zeros(nv + 1)
        self._x_target[-1] = state.lam
        self._x_target_vel = np.zeros(nv + 1)
        self._axial.reset(state.lam)
        q_post = state.q
        if self.mode == "initialize" and self._q_star is not None:
            q_post = self._q_star
        elif self.mode == "track" and self._q_star is not None:
            q_post = self._q_star
        self._x_target[:nv] = pin.difference(self.robot.model, self._q_anchor, q_post)
        self._smoother.reset(np.concatenate([np.zeros(nv), [state.lam], np.zeros(3)]))
        self._axis.set_target(self._R_hold)

    def _reanchor_orientation(self) -> None:
        """Move the orientation reference's anchor to the current reference.

        The orientation reference is R_ref = exp(r) R_anchor with r shaped by Ruckig; the
        rotation vector wraps at pi, so before |r| gets there the anchor becomes the
        current R_ref, r restarts at 0 and the previous target is re-expressed about the
        new anchor. Velocity and acceleration of r are kept (exact at r = 0 up to the
        right Jacobian, which is the identity there).
        """
        nv = self.robot.nv
        st = self._smoother.state
        r = st.position[nv + 1 :]
        R_ref = np.asarray(pin.exp3(r)) @ self._R_anchor
        R_prev_target = np.asarray(pin.exp3(self._r_target)) @ self._R_anchor
        self._R_anchor = R_ref
        self._r_target = np.asarray(pin.log3(R_prev_target @ R_ref.T))
        pos = st.position.copy()
        pos[nv + 1 :] = 0.0
        self._smoother.reset(pos, st.velocity, st.acceleration)

    def _advance_references(self) -> tuple[References, bool]:
        nv = self.robot.nv
        if self.config.smoothing:
            sm = self._smoother.step(  # targets built here from validated inputs
                np.concatenate([self._x_target, self._r_target]),
                np.concatenate([self._x_target_vel, self._r_target_vel]),
                validate=False,
            )
            x, x_dot = sm.position[: nv + 1], sm.velocity[: nv + 1]
            r, r_dot = sm.position[nv + 1 :], sm.velocity[nv + 1 :]
            fallback = sm.fallback
        else:
            x, x_dot = self._x_target, np.zeros(nv + 1)
            r, r_dot = self._r_target, np.zeros(3)
            fallback = False
        q_ref = pin.integrate(self.robot.model, self._q_anchor, x[:nv])
        if self.mode == "track":
            E = np.asarray(pin.exp3(r))
            R_ref = E @ self._R_anchor
            omega_ff = E @ np.asarray(pin.Jexp3(r)) @ r_dot
            axis_only = self.config.orientation_axis_only
            lam_ref, lam_ff = float(x[-1]), float(x_dot[-1])
        else:
            R_ref = self._R_hold
            omega_ff = np.zeros(3)
            axis_only = self.mode == "initialize"
            lam_ref, lam_ff = self._lam_hold, 0.0
        refs = References(
            self.mode, R_ref, axis_only, lam_ref, np.asarray(q_ref), omega_ff, lam_ff, x_dot[:nv]
        )
        return refs, fallback

    def levels(self, refs: References) -> list[list[Task]]:
        """The priority levels of the current mode with the tasks set to `refs`."""
        # references are built by the controller from validated inputs: no re-validation
        self._insert.set_target(refs.lambda_ref, validate=False)
        self._insert.feedforward = np.array([refs.lambda_dot_ff])
        self._posture.set_target(refs.q_ref, validate=False)
        self._posture.feedforward = refs.v_ff
        if refs.mode == "initialize":
            self._axis.set_target(refs.R_ref, validate=False)
            return [[self._rcm, self._axis, self._insert], [self._posture]]
        orient = self._axis if refs.axis_only else self._orient
        orient.set_target(refs.R_ref, validate=False)
        # world angular velocity feedforward (the 2-row axis task has none)
        orient.feedforward = None if refs.axis_only else refs.omega_ff
        levels: list[list[Task]] = [[self._rcm, orient], [self._insert]]
        if refs.mode == "hold" or self.config.track_posture:
            levels.append([self._posture])
        return levels

    def _stop(self, q: Vec, lam: float, reason: str, t0: float, rcm_error: float) -> Command:
        nv = self.robot.nv
        diag = Diagnostics(
            mode=self.mode,
            rcm_error=rcm_error,
            orientation_error=0.0,
            active_limits=(),
            residuals=(),
            level_status=(),
            solve_time=time.perf_counter() - t0,
            stopped=True,
            reason=reason,
            lambda_target=float(self._x_target[-1]),
            min_distance=None,
        )
        return Command(q.copy(), np.zeros(nv), float(lam), 0.0, diag)

    # -- the control tick ---------------------------------------------------------------------
    def step(self, q: ArrayLike, lam: float) -> Command:
        """One control tick: (q, lam) -> Command(q_next, qdot, lam_next, lam_dot, diagnostics).

        q: (nq,) measured configuration; lam: current virtual insertion coordinate.
        Raises `InvalidShape` for a q of the wrong shape; non-finite inputs give a latched
        stop (q_next = the last finite q; `NonFiniteInput` if none was seen yet).
        """
        t0 = time.perf_counter()
        if np.ndim(lam) != 0:
            raise InvalidShape("lam", (), np.shape(lam))
        try:
            lam_f = float(lam)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise InvalidValue(f"lam must be a number, got {lam!r}") from None
        try:
            state = ControlState(self.kinematics, q, lam_f)  # validates shape and finiteness
        except NonFiniteInput:
            if self._q_last is None or self._lam_last is None:
                raise
            self._latched = "non-finite input (q or lam)"
            return self._stop(self._q_last, self._lam_last, self._latched, t0, self._rcm_last)
        self._q_last, self._lam_last = state.q.copy(), lam_f
        e_rcm = self.p_trocar - state.p_rcm
        rcm_error = math.sqrt(e_rcm @ e_rcm)
        self._rcm_last = rcm_error
        if self._latched is not None:
            return self._stop(state.q, lam_f, self._latched, t0, rcm_error)
        if rcm_error > self.config.rcm_stop:
            self._latched = (
                f"RCM error {rcm_error * 1e3:.3f} mm > rcm_stop {self.config.rcm_stop * 1e3:.3f} mm"
            )
            return self._stop(state.q, lam_f, self._latched, t0, rcm_error)
        if self._pending:
            self._anchor(state)
        t_ref = time.perf_counter()
        refs, fallback = self._advance_references()
        t_ref = time.perf_counter() - t_ref
        self._refs = refs
        levels = self.levels(refs)
        sol: Solution = self.solver.solve(levels, self._limit_set, state)
        xi = sol.xi_dot
        if not math.isfinite(xi.sum()):
            self._latched = "solver returned a non-finite velocity"
            return self._stop(state.q, lam_f, self._latched, t0, rcm_error)
        nv = self.robot.nv
        v = xi[:nv].copy()
        q_next = np.asarray(pin.integrate(self.robot.model, state.q, v * self.dt))
        lam_dot = float(xi[nv])
        if self.mode == "track":
            orient_err = _angle(state.kinematics.R_cam_world, self._R_des, refs.axis_only)
        else:
            orient_err = _angle(state.kinematics.R_cam_world, self._R_hold, axis_only=True)
        min_d = None
        if self.collision is not None and self.collision.last_distances:
            min_d = float(self.collision.last_distances[0].distance)
        diag = Diagnostics(
            mode=self.mode,
            rcm_error=rcm_error,
            orientation_error=orient_err,
            active_limits=sol.active_limits,
            residuals=sol.residuals,
            level_status=sol.status,
            solve_time=time.perf_counter() - t0,
            stopped=False,
            reason="",
            lambda_target=float(self._x_target[-1]),
            min_distance=min_d,
            smoothing_fallback=fallback,
            reference_time=t_ref,
        )
        return Command(q_next, v, lam_f + lam_dot * self.dt, lam_dot, diag)


def _angle(R: Vec, R_goal: Vec, axis_only: bool) -> float:
    if axis_only:
        return float(np.arccos(np.clip(R[:, 2] @ R_goal[:, 2], -1.0, 1.0)))
    return float(np.linalg.norm(pin.log3(R_goal @ R.T)))
