"""`LaparoscopeController`: the embeddable object (initialize / track / step).

Per control tick (`step`, 1 kHz): the safety monitor admits the input (`safety`), one state
update (FK + Jacobians), the references of the tick (`references`: Ruckig-shaped), the
tasks of the current mode at those references, the limits (joint position, joint and
lambda velocity, insertion range, Coal collision distance) and one hierarchical solve
(`hqp` or `pinv`), then

    q_next = q (+) v dt   (pinocchio.integrate),   lam_next = lam + lambda_dot dt.

Per camera frame (`track`): back-projection + rotation alignment (IPOPT) -> R_des,
axial regulation -> lambda_target. IPOPT never runs inside `step`.

Modes and their priority levels (paper Sec. IV-C, highest first; `apply_references`):

    hold        [RCM, orientation held] > [insertion held] > [posture held]
    initialize  [RCM, optical axis held (2 rows), insertion held] > [posture -> q*]
    track       [RCM, orientation -> R_des] > [insertion -> lambda_target] (> [posture])

References (q* in initialize, lambda_target, R_des) are shaped by Ruckig (jerk-limited,
streamed with their target velocity) and fed forward; the solver's output is never
filtered afterwards, so every command the hierarchy certified (RCM-consistent, within
the limits) is the command that leaves `step`.
"""

from __future__ import annotations

import decimal
import json
import math
import numbers
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from rcmctl.problem import Problem

from rcmctl import _validate
from rcmctl.control import _jit, kernel
from rcmctl.control._checks import NonFiniteRows
from rcmctl.control.alignment import AlignmentResult, RotationAligner
from rcmctl.control.axial import AxialRegulator
from rcmctl.control.command import Command, Diagnostics
from rcmctl.control.limits import (
    CollisionChecker,
    CollisionLimit,
    InsertionLimit,
    JointPositionLimit,
    Limit,
    LimitSet,
    VelocityLimit,
)
from rcmctl.control.references import ReferenceGenerator, References
from rcmctl.control.safety import SafetyMonitor, Stop, stop_command
from rcmctl.control.solvers import (
    HierarchyProblem,
    HqpSolver,
    PinvSolver,
    Solution,
    Solver,
    active_set,
    make_solver,
)
from rcmctl.control.solvers.hqp import ROW_RTOL2
from rcmctl.control.state import ControlState, kernel_model
from rcmctl.control.tasks import (
    InsertionTask,
    OrientationTask,
    PostureTask,
    RcmTask,
    Task,
)
from rcmctl.control.tasks.base import checked_rows
from rcmctl.errors import InvalidShape, InvalidValue
from rcmctl.kinematics.camera import Intrinsics
from rcmctl.kinematics.obstacles import Obstacle
from rcmctl.kinematics.rcm import RcmKinematics
from rcmctl.kinematics.tolerances import GRAM_RANK_RTOL

# the controller's I/O types, importable from here (rcmctl maps its public names here)
__all__ = [
    "MODES",
    "Command",
    "ControllerConfig",
    "Diagnostics",
    "ExtraTask",
    "LaparoscopeController",
    "References",
    "Target",
]

Vec = NDArray[np.float64]


MAX_DT = 0.02
"""[s] the longest control period `LaparoscopeController` accepts (50 Hz): the kinematic
closed loop tracking moving targets holds the RCM within 0.31 mm at it (3 s, six seeds;
0.05 mm in tests/test_rcm_gain.py's 1.5 s run); one tick's second-order term grows as
dt^2."""


@dataclass(frozen=True)
class ControllerConfig:
    """Every hyperparameter of the controller, with its default and where it comes from."""

    # task gains K [1/s], v = K e (paper Sec. IV-C: v_pr = K_pr e_pr, v_s = K_s e_s); a
    # first-order task removes the fraction K dt of its error per tick, so every K dt must
    # be in (0, 1] (checked at construction: dt <= 1 / K)
    # RCM: the per-tick gain K_rcm dt; 1 = deadbeat (v_rcm = e / dt: the whole error is
    # corrected to first order in one tick, as PlaCo's hard task does), K_rcm = it / dt
    rcm_gain_per_tick: float = 1.0
    # weight of the RCM rows in its level: if the limits make [RCM, orientation] infeasible,
    # the least-squares trade-off costs the RCM 1e4 times more than the orientation
    rcm_weight: float = 100.0
    # orientation (and the optical-axis task): None = deadbeat, K = 1 / dt (per-tick gain
    # 1, like the RCM's): the commanded camera orientation is the shaped reference R_ref,
    # as PlaCo's position-level task gives it; a number is a first-order K [1/s] (the
    # former default, 5 /s: the command then integrates the reference's rate from the
    # measured, lagging orientation, and the MuJoCo compare's RCM error was higher than
    # PlaCo's in 18 of 25 runs; docs/benchmarks.md, "Compare")
    k_orientation: float | None = None
    k_insertion: float = 5.0
    k_posture: float = 2.0  # toward q* (initialize) and the posture reference (track)
    # [rad/s] the reference's angular speed (Ruckig) and the orientation task's saturation:
    # sat(K e + omega_ff) at max_angular_speed for a first-order k_orientation, at twice it
    # for the deadbeat one (None, or K = 1 / dt given as a number), whose velocity is the
    # reference's rate plus this tick's residual error / dt (a cap at the reference's own
    # limit stops the task from following its reference: 0.11 mm RCM transients in the
    # compare)
    max_angular_speed: float = 0.5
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
    # a measured q that moved more than jump_factor x its URDF velocity limit x dt since
    # the last measurement is a glitch: a latched stop (real motion stays below the
    # velocity_scale fraction of the limits)
    jump_factor: float = 3.0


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
        """From a perception target: a JSON line of `rcmctl perceive`'s output (str), a dict,
        or an object with attributes (e.g. `perception.depth.Target`), with fields x, y
        [px], D, valid, stamp. D (the depth error d_op - d_set) becomes `depth_error`; a
        missing or null D gives None (no axial update). Duck-typed, so the control core
        never imports perception. Raises `InvalidValue` naming the field for a missing x or
        y, a field that is not a number (or not a bool, for valid), or a line that is not a
        JSON object."""
        if isinstance(target, (str, bytes)):
            try:
                target = json.loads(target)
            except ValueError as exc:
                raise InvalidValue(
                    f"perception target: not a JSON line ({exc}): {target!r}"
                ) from None
            if not isinstance(target, dict):
                raise InvalidValue(f"perception target: expected a JSON object, got {target!r}")

        def get(name: str, default: object = None) -> object:
            if isinstance(target, dict):
                return target.get(name, default)
            return getattr(target, name, default)

        def number(name: str, value: object) -> float:
            if isinstance(value, bool):
                raise InvalidValue(
                    f"perception target field {name!r} must be a number, got {value!r}"
                )
            try:
                return float(value)  # type: ignore[arg-type]
            except OverflowError:  # an int (or Fraction) beyond the float range
                got = (
                    f"an integer of {int(value.bit_length() * 0.30103) + 1} digits"
                    if isinstance(value, int)  # (str() of a long int may raise)
                    else f"a {type(value).__name__} beyond it"
                )
                raise InvalidValue(
                    f"perception target field {name!r} must be a number within the float "
                    f"range (|x| < 1.8e308), got {got}"
                ) from None
            except (TypeError, ValueError):
                raise InvalidValue(
                    f"perception target field {name!r} must be a number, got {value!r}"
                ) from None

        x, y = get("x"), get("y")
        if x is None or y is None:
            raise InvalidValue(
                f"perception target needs x and y [px] (fields 'x', 'y'), got {target!r}"
            )
        D = get("D")
        stamp = get("stamp")
        valid = get("valid", True)
        if not isinstance(valid, (bool, np.bool_)):
            raise InvalidValue(f"perception target field 'valid' must be a bool, got {valid!r}")
        return cls(
            pixel=(number("x", x), number("y", y)),
            depth_error=None if D is None else number("D", D),
            valid=bool(valid),
            stamp=None if stamp is None else number("stamp", stamp),
        )


MODES = ("hold", "initialize", "track")


@dataclass(frozen=True)
class ExtraTask:
    """A user task in the controller's hierarchies: `task` joins level `level` (counted
    within each mode's own hierarchy, 0 = the top) of the modes in `modes`."""

    task: Task
    level: int
    modes: tuple[str, ...] = MODES


def _extras(name: str, value: object, what: str) -> tuple:
    """The entries of `extra_tasks` / `extra_limits` (None: none), or `InvalidValue`."""
    if value is None:
        return ()
    if isinstance(value, (str, bytes, Limit, Task)) or not isinstance(value, Iterable):
        raise InvalidValue(f"{name} must be a sequence of {what} (or None), got {value!r}")
    return tuple(value)


def _task_settings(task: Task) -> None:
    """The attributes `Task.__init__` sets, present and valid (a subclass may skip
    super().__init__, or assign them later), or `InvalidValue` naming the task."""
    label = f"extra task {task.name!r} ({type(task).__name__})"
    missing = [a for a in ("gain", "max_speed", "weight", "feedforward") if not hasattr(task, a)]
    if missing:
        raise InvalidValue(
            f"{label} has no {', '.join(missing)}: its __init__ must call "
            f"super().__init__(gain, max_speed=None, weight=1.0)"
        )
    for attr, value in (
        ("gain", task.gain),
        ("weight", task.weight),
        ("max_speed", task.max_speed),
    ):
        if attr == "max_speed" and value is None:
            continue
        if not (_is_real(value) and math.isfinite(value) and value > 0):
            raise InvalidValue(f"{label}: {attr} must be a number > 0, got {value!r}")


def _extra_task(entry: object) -> ExtraTask:
    """An `ExtraTask` from `(task, level)` or `(task, level, modes)`, validated."""
    if isinstance(entry, ExtraTask):
        entry = (entry.task, entry.level, entry.modes)
    if not isinstance(entry, tuple) or len(entry) not in (2, 3):
        raise InvalidValue(
            f"extra_tasks entries are (task, level) or (task, level, modes), got {entry!r}"
        )
    task, level = entry[0], entry[1]
    modes = entry[2] if len(entry) == 3 else MODES
    if not isinstance(task, Task):
        raise InvalidValue(
            f"extra task must be a rcmctl.control.tasks.Task (error, jacobian), "
            f"got {type(task).__name__}"
        )
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or level < 0:
        raise InvalidValue(f"extra task {task.name!r}: level must be an int >= 0, got {level!r}")
    _task_settings(task)
    if isinstance(modes, str):
        modes = (modes,)
    if not isinstance(modes, Iterable):
        raise InvalidValue(
            f"extra task {task.name!r}: modes must be a mode name or a sequence of them "
            f"(some of {list(MODES)}), got {modes!r}"
        )
    modes = tuple(modes)
    bad = [m for m in modes if not isinstance(m, str) or m not in MODES]
    if bad or not modes:
        raise InvalidValue(
            f"extra task {task.name!r}: modes {list(modes)} must be some of {list(MODES)}"
        )
    return ExtraTask(task, int(level), modes)


def _is_real(value: object) -> bool:
    """A real number (int, float, numpy's, a Fraction or a Decimal), not a bool, str or
    complex."""
    real = (numbers.Real, decimal.Decimal, np.integer, np.floating)
    return isinstance(value, real) and not isinstance(value, (bool, np.bool_))


def _check_config(cfg: ControllerConfig) -> None:
    """Every field of the type of its default (a finite real number, an integer, a bool,
    a str: float() would parse "5", and a str gain multiplied as a sequence) and the
    settings the components cannot check alone, as `InvalidValue` naming the field (the
    components validate their own settings' ranges)."""
    for f in fields(cfg):
        value, default = getattr(cfg, f.name), f.default
        name = f"ControllerConfig.{f.name}"
        if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "biuf":
            value = value.item()  # a 0-d numpy array stands for its number
        if isinstance(default, bool):
            if not (isinstance(value, (bool, np.bool_)) or (_is_real(value) and value in (0, 1))):
                raise InvalidValue(f"{name} must be a bool, got {value!r}")
        elif isinstance(default, int):
            if not (_is_real(value) and math.isfinite(value) and value == int(value)):
                raise InvalidValue(f"{name} must be an integer, got {value!r}")
        elif isinstance(default, float):
            if not _is_real(value):
                raise InvalidValue(f"{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise InvalidValue(f"{name} must be finite, got {value!r}")
        elif isinstance(default, str) and not isinstance(value, str):
            raise InvalidValue(f"{name} must be a str, got {value!r}")
        elif default is None and value is not None:  # None (a documented default) or a number
            if not _is_real(value):
                raise InvalidValue(f"{name} must be None or a number, got {value!r}")
            if not math.isfinite(value):
                raise InvalidValue(f"{name} must be None or finite, got {value!r}")
    if not cfg.joint_margin >= 0:  # a negative margin moves the bounds past the URDF's
        raise InvalidValue(
            f"ControllerConfig.joint_margin must be >= 0 [rad] (kept inside the URDF "
            f"position limits), got {cfg.joint_margin!r}"
        )


def check_gains(dt: float, gains: Sequence[tuple[str, float]]) -> None:
    """Reject a dt at which a first-order task gain K [1/s] would remove more than its
    whole error in one tick: K dt > 1 overshoots (the discrete error e_{k+1} = (1 - K dt) e_k
    changes sign; K dt >= 2 diverges). Raises `InvalidValue` naming the gain with the
    largest K, its value and the bound dt <= 1 / K."""
    bad = [(k, name) for name, k in gains if k * dt > 1.0]
    if bad:
        k, name = max(bad)
        others = ", ".join(f"{n} = {g:g}" for g, n in sorted(bad, reverse=True)[1:])
        raise InvalidValue(
            f"{name} = {k:g} [1/s] at dt = {dt:g} s corrects {k * dt:.3g} times its error per "
            f"tick (K dt must be <= 1): needs dt <= 1 / K = {1.0 / k:.6g} s, or a smaller gain"
            + (f" (also over the bound: {others})" if others else "")
        )


def join_extra_tasks(
    levels: list[list[Task]], extras: Sequence[ExtraTask], mode: str
) -> list[list[Task]]:
    """`levels` (a mode's hierarchy, highest first) with the extra tasks of `mode` joined:
    a task of level k < len(levels) joins level k (after its tasks); tasks of levels at or
    past the last form new levels below, one per distinct level number, in their order."""
    out = [list(level) for level in levels]
    below: dict[int, list[Task]] = {}
    for e in extras:
        if mode not in e.modes:
            continue
        if e.level < len(levels):
            out[e.level].append(e.task)
        else:
            below.setdefault(e.level, []).append(e.task)
    out.extend(below[k] for k in sorted(below))
    return out


class LaparoscopeController:
    """RCM-constrained laparoscope controller (see docs/embedding.md).

    Composes a `ReferenceGenerator` (`reference_generator`: anchors and Ruckig shaping
    of the references), a `SafetyMonitor` (`safety`: latched stops), the tasks, the
    limits and one `Solver`; it owns the mode and the mode-to-levels policy
    (`apply_references`).

    Args:
        kinematics: `RcmKinematics` (robot + scope).
        p_trocar: (3,) trocar position [m] in the robot base frame.
        hierarchy: "hqp" (ProxQP lexicographic cascade) or "pinv" (paper's projection).
        dt: control period [s].
        intrinsics: camera intrinsics (needed by `track`).
        config: `ControllerConfig`.
        obstacles: environment objects for collision limits.
        lambda_range: (lambda_min, lambda_max) insertion range.
        extra_tasks: user tasks joining the modes' hierarchies, each `(task, level)` or
            `(task, level, modes)`: `task` a `Task`, `level` (int >= 0) counted within each
            mode's own hierarchy (0 = the top level, with the RCM; a level at or past the
            mode's last adds new levels below it, in the order of their numbers), `modes`
            the mode names it joins (default: all of `MODES`).
        extra_limits: user limits (`Limit`: a `kind` and `rows(state)`) added to the
            built-in ones, held at every level of every mode.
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
        extra_tasks: Sequence[tuple] = (),
        extra_limits: Sequence[Limit] = (),
    ):
        if not isinstance(kinematics, RcmKinematics):
            raise InvalidValue(f"kinematics must be RcmKinematics, got {type(kinematics).__name__}")
        self.kinematics = kinematics
        self.robot = kinematics.robot
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)
        if not _is_real(dt) and not (isinstance(dt, np.ndarray) and dt.dtype.kind in "fiu"):
            raise InvalidValue(f"dt [s] must be a number, got {dt!r}")  # float() parses "1e-3"
        self.dt = _validate.positive("dt [s]", dt)
        if self.dt > MAX_DT:
            raise InvalidValue(
                f"dt = {self.dt:g} s is above the longest control period, {MAX_DT:g} s "
                f"({1 / MAX_DT:g} Hz): what one tick leaves of the RCM error grows as dt^2 "
                "(tracking moving targets, up to 0.3 mm at 0.02 s, 0.4-1.5 mm at 0.05 s, past "
                "the 2 mm stop at 0.1 s); run the controller at 50 Hz or faster"
            )
        self.config = config if config is not None else ControllerConfig()
        if not isinstance(self.config, ControllerConfig):
            raise InvalidValue(f"config must be a ControllerConfig, got {type(config).__name__}")
        cfg = self.config
        _check_config(cfg)
        rcm_gain = _validate.in_range(
            "ControllerConfig.rcm_gain_per_tick", cfg.rcm_gain_per_tick, 0.0, 1.0
        )
        if len(lambda_range) != 2:
            raise InvalidShape("lambda_range", (2,), np.shape(lambda_range))
        self.lambda_min, self.lambda_max = _validate.interval(
            "lambda_min", lambda_range[0], "lambda_max", lambda_range[1], (0.0, 1.0), "lambda_range"
        )
        solver_options = {
            "hqp": {"regularization": cfg.regularization},
            "pinv": {
                "damping": cfg.damping,
                "threshold": cfg.damping_threshold,
                "limit_mode": cfg.pinv_limit_mode,
            },
        }
        options = solver_options.get(hierarchy, {}) if isinstance(hierarchy, str) else {}
        self.solver: Solver = make_solver(hierarchy, **options)  # names a bad hierarchy
        # every cached kernel function loaded now, not at the tick that first needs it
        _jit.preload()
        self.hierarchy = hierarchy
        self.safety = SafetyMonitor(
            kinematics, self.p_trocar, cfg.rcm_stop, self.dt, cfg.jump_factor
        )
        self.intrinsics = intrinsics
        self.obstacles = tuple(obstacles)
        robot = self.robot
        nv = robot.nv
        limits: list[Limit] = [
            JointPositionLimit(robot, self.dt, cfg.joint_margin, cfg.joint_gain),
            VelocityLimit(robot, cfg.velocity_scale, cfg.lambda_rate),
            InsertionLimit(self.lambda_min, self.lambda_max, nv, self.dt, cfg.insertion_gain),
        ]
        self.collision: CollisionLimit | None = None
        if self.obstacles:
            if not cfg.d_safe < cfg.d_influence:  # pairs beyond d_influence are no rows
                raise InvalidValue(
                    f"ControllerConfig.d_safe = {cfg.d_safe!r} m must be < "
                    f"ControllerConfig.d_influence = {cfg.d_influence!r} m: collision pairs "
                    f"farther than d_influence are not rows, so the distance d_safe would "
                    f"never be enforced (raise d_influence above d_safe)"
                )
            checker = CollisionChecker(robot, self.obstacles, cfg.d_influence)
            self.collision = CollisionLimit(
                checker, cfg.d_safe, self.dt, cfg.collision_gain, cfg.max_collision_pairs
            )
            limits.append(self.collision)
        n_builtin = len(limits)
        limits.extend(_extras("extra_limits", extra_limits, "Limit objects"))
        # validates every limit's kind; the extra limits' rows are checked every tick
        self._limit_set = LimitSet(limits, user_from=n_builtin)
        self._extra_tasks: tuple[ExtraTask, ...] = tuple(
            _extra_task(e)
            for e in _extras("extra_tasks", extra_tasks, "(task, level[, modes]) entries")
        )
        k_orientation = 1.0 / self.dt if cfg.k_orientation is None else float(cfg.k_orientation)
        if not k_orientation > 0:
            raise InvalidValue(
                f"ControllerConfig.k_orientation must be > 0 [1/s], or None for the deadbeat "
                f"gain 1 / dt, got {cfg.k_orientation!r}"
            )
        # deadbeat: None, or a number that is 1 / dt (a larger one is refused just below)
        deadbeat = cfg.k_orientation is None or k_orientation * self.dt >= 1.0 - 1e-9
        check_gains(
            self.dt,
            [
                *(
                    ()
                    if cfg.k_orientation is None
                    else (("ControllerConfig.k_orientation", k_orientation),)
                ),
                ("ControllerConfig.k_insertion", cfg.k_insertion),
                ("ControllerConfig.k_posture", cfg.k_posture),
                *((f"extra task {e.task.name!r} gain", e.task.gain) for e in self._extra_tasks),
            ],
        )
        # tasks (the tick reads its targets from the references; `apply_references` sets them
        # on these objects for a caller that evaluates them through the protocol)
        self._rcm = RcmTask(self.p_trocar, rcm_gain / self.dt, cfg.rcm_weight)
        self._orient = OrientationTask(
            np.eye(3),
            k_orientation,
            max_speed=cfg.max_angular_speed * (2.0 if deadbeat else 1.0),
        )
        self._axis = OrientationTask(np.eye(3), k_orientation, axis_only=True, max_speed=None)
        self._insert = InsertionTask(0.5, cfg.k_insertion)
        self._posture = PostureTask(robot.model, robot.neutral(), cfg.k_posture)
        self.reference_generator = ReferenceGenerator(
            robot,
            self.dt,
            AxialRegulator(self.lambda_min, self.lambda_max, cfg.k_d),
            joint_speed=cfg.joint_reference_speed,
            lambda_speed=0.5 * cfg.lambda_rate,
            angular_speed=cfg.max_angular_speed,
            max_acceleration=cfg.max_acceleration,
            max_jerk=cfg.max_jerk,
            smoothing=cfg.smoothing,
            track_axis_only=cfg.orientation_axis_only,
        )
        self._aligner: RotationAligner | None = None
        self.last_alignment: AlignmentResult | None = None
        self._init_kernel(limits[0], limits[1], limits[2])  # type: ignore[arg-type]
        self.reset()

    @property
    def limits(self) -> tuple[Limit, ...]:
        """Every limit, built-in first, then `extra_limits`: fixed at construction (a tuple,
        and read-only: a limit added later could not join the stacked rows, so the attempt
        is an error rather than a limit silently ignored)."""
        return self._limit_set.limits

    @property
    def extra_tasks(self) -> tuple[ExtraTask, ...]:
        """The `extra_tasks` entries as constructed (read-only, like `limits`)."""
        return self._extra_tasks

    def _init_kernel(
        self, joint: JointPositionLimit, velocity: VelocityLimit, insertion: InsertionLimit
    ) -> None:
        """The tick's kernel data: the packed robot, the built-in limits' constants, the
        row buffers and the task codes of the level programs (see `step`)."""
        km = kernel_model(self.kinematics)
        self._km = km
        nv = self.robot.nv
        n = nv + 1
        self._lim_consts = (
            joint._bound, joint._sign, joint._q_rows, joint.gain / joint.dt, velocity.vmax,
            insertion.lambda_min, insertion.lambda_max, insertion.gain / insertion.dt,
        )  # fmt: skip
        rows = 3 + 3 + 1 + 1 + nv  # the most rows of a built-in program
        self._J = np.zeros((rows, n))
        self._v = np.zeros(rows)
        self._lev = np.zeros(5, dtype=np.int64)
        self._P = np.zeros(kernel.N_PARAMS)
        P = self._P
        P[kernel.PR_PT0 : kernel.PR_PT0 + 3] = self.p_trocar
        P[kernel.PR_KRCM] = self._rcm.gain
        P[kernel.PR_WRCM] = self._rcm.weight
        P[kernel.PR_KORI] = self._orient.gain
        P[kernel.PR_KAXIS] = self._axis.gain
        P[kernel.PR_KINS] = self._insert.gain
        P[kernel.PR_KPOST] = self._posture.gain
        self._codes = {
            id(self._rcm): kernel.T_RCM,
            id(self._orient): kernel.T_ORIENT,
            id(self._axis): kernel.T_AXIS,
            id(self._insert): kernel.T_INSERT,
            id(self._posture): kernel.T_POSTURE,
        }
        self._programs: dict[tuple, NDArray[np.int64]] = {}
        self._active = np.empty(0, dtype=np.int64)  # sized at the first tick's layout
        self._qn = np.empty(self.robot.nq)
        self._pinv = isinstance(self.solver, PinvSolver)

    # -- construction from a problem file ---------------------------------------------------
    @classmethod
    def from_problem(
        cls,
        problem: Problem,
        hierarchy: str = "hqp",
        dt: float = 1e-3,
        config: ControllerConfig | None = None,
        kinematics: RcmKinematics | None = None,
        extra_tasks: Sequence[tuple] = (),
        extra_limits: Sequence[Limit] = (),
    ) -> LaparoscopeController:
        """Controller for a `Problem`: its trocar, obstacles, insertion range, camera and
        limits; `extra_tasks` and `extra_limits` as in the constructor. The problem's
        limits.d_safe and joint_margin replace `config`'s; a d_safe at or beyond
        `config.d_influence` raises d_influence to d_safe plus the defaults' band (0.03 m),
        so that the collision rows start that far before d_safe, as they do by default."""
        cfg = config if config is not None else ControllerConfig()
        if not isinstance(cfg, ControllerConfig):  # (`replace` would raise a TypeError)
            raise InvalidValue(f"config must be a ControllerConfig, got {type(config).__name__}")
        d_safe = problem.limits["d_safe"]
        d_influence = cfg.d_influence
        if not d_safe < d_influence:  # keep the default band of rows above the file's d_safe
            d_influence = d_safe + (ControllerConfig.d_influence - ControllerConfig.d_safe)
        cfg = replace(
            cfg, d_safe=d_safe, d_influence=d_influence, joint_margin=problem.limits["joint_margin"]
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
            extra_tasks=extra_tasks,
            extra_limits=extra_limits,
        )

    # -- modes ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to mode "hold" (references taken at the next step); clears the safety latch."""
        self.mode = "hold"
        self._fast: _FastTick | None = None  # rebuilt at the next checked tick
        self._q_star: Vec | None = None
        self._refs: References | None = None
        self.reference_generator.reset()
        self.safety.reset()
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
        self.reference_generator.request_anchor()
        self.safety.clear_latch()

    def track(self, target: Target, q: ArrayLike, lam: float) -> AlignmentResult | None:
        """Camera-rate update: alignment (IPOPT) -> R_des, axial regulation -> lambda_target.

        Enters mode "track" on the first call. An invalid target (valid=False) keeps the
        previous references and returns None (its pixel, depth and depth error are not
        read). Everything is validated, and the alignment solved, before anything changes:
        `InvalidValue` without intrinsics or for a `valid` that is not a bool,
        `InvalidShape` / `NonFiniteInput` / `InvalidValue` for a malformed target (its
        stamp, when given, must be finite whether the target is valid or not) or (q, lam)
        (the same argument rules as `step`).

        The measured (q, lam) passes the safety monitor's rules as a tick's would
        (`SafetyMonitor.check_measurement`: non-finite, jump since the last tick's
        measurement, RCM error): one they reject latches that stop (the next `step`
        holds; its reason starts with "track: ") and track returns None with nothing else
        changed, so a glitched measurement never anchors the references.
        """
        if not isinstance(target, Target):
            raise InvalidValue(f"target must be a Target, got {type(target).__name__}")
        if self.intrinsics is None:
            raise InvalidValue("track needs camera intrinsics: pass intrinsics= to the controller")
        q, lam_f = self._arguments(q, lam)
        if not isinstance(target.valid, (bool, np.bool_)):
            raise InvalidValue(f"target.valid must be a bool, got {target.valid!r}")
        stamp = None if target.stamp is None else _validate.scalar("target.stamp", target.stamp)
        result = None
        if target.valid:
            pixel = _validate.vector("target.pixel", target.pixel, 2)
            depth = None if target.depth is None else _validate.scalar("target.depth", target.depth)
            if depth is not None and depth <= 0:
                raise InvalidValue(f"target.depth must be > 0 [m], got {depth}")
            e_d = None
            if target.depth_error is not None:
                e_d = _validate.scalar("target.depth_error", target.depth_error)
        admitted = self.safety.check_measurement(q, lam_f)  # rules 1, 2, 4 (may latch)
        if isinstance(admitted, Stop):
            return None
        state = admitted
        if target.valid:
            if self._aligner is None:
                cfg = self.config
                self._aligner = RotationAligner(
                    self.intrinsics, cfg.eta, cfg.alignment_regularization, cfg.working_distance
                )
            # from the measured camera pose only: solved before the mode and anchor change
            result = self._aligner.align(pixel, depth, state.kinematics.T_cam_world, self.p_trocar)
        if self.mode != "track":
            self.mode = "track"
            self.reference_generator.anchor(state, self._posture_target(state))
        if result is None:
            return None
        self.last_alignment = result
        self.reference_generator.set_targets(stamp, result.R_des if result.success else None, e_d)
        return result

    @property
    def references(self) -> References | None:
        """The references used by the last step (None before the first step)."""
        return self._refs

    @property
    def q_star(self) -> Vec | None:
        return None if self._q_star is None else self._q_star.copy()

    # -- the mode-to-levels policy --------------------------------------------------------
    def _posture_target(self, state: ControlState) -> Vec:
        """The posture reference's target at a mode's anchor: q* (initialize, and track
        after an initialize), else the anchor configuration itself."""
        if self.mode in ("initialize", "track") and self._q_star is not None:
            return self._q_star
        return state.q

    def apply_references(self, refs: References) -> list[list[Task]]:
        """Set the tasks' targets and feedforward to `refs` and return the priority levels
        of `refs.mode` (highest first; see the module docstring), with the extra tasks of
        that mode joined (`join_extra_tasks`). Mutates the tasks."""
        levels = self._builtin_levels(refs)
        if self.extra_tasks:
            return join_extra_tasks(levels, self.extra_tasks, refs.mode)
        return levels

    def _builtin_levels(self, refs: References) -> list[list[Task]]:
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

    def _stop(self, stop: Stop, t0: float) -> Command:
        cmd = stop_command(
            stop.q,
            stop.lam,
            self.robot.nv,
            mode=self.mode,
            reason=stop.reason,
            rcm_error=stop.rcm_error,
            step_time=time.perf_counter() - t0,
            lambda_target=self.reference_generator.lambda_target,
        )
        self.safety.commanded(cmd.q_next, cmd.lam_next)
        return cmd

    # -- the control tick ---------------------------------------------------------------------
    def step(self, q: ArrayLike, lam: float) -> Command:
        """One control tick: (q, lam) -> Command(q_next, qdot, lam_next, lam_dot, diagnostics).

        q: (nq,) measured configuration; lam: current virtual insertion coordinate.
        Arguments of the wrong type or shape raise (`InvalidShape`, `InvalidValue`) before
        anything changes; measurements that cannot be trusted are latched stops
        (`rcmctl.control.safety`): a non-finite q or lam (`NonFiniteInput` if nothing finite
        was seen yet) and a jump beyond `jump_factor` x the velocity limits hold the last
        command; an RCM error above `rcm_stop`, and non-finite rows from an extra task or
        limit (the reason names it), hold the measured state. Malformed output of an
        extra task or limit raises `InvalidValue` / `InvalidShape` naming it; a tick that
        raises changes nothing (the references and the monitor's record are put back).

        The common tick (pinv or hqp without extra tasks or limits, no stop latched, no
        anchor pending) runs on data packed once (`_fast_step`). Its references come
        first (`ReferenceGenerator.advance`; undone, bit for bit, when the input is not
        admitted); then a pinv tick is one kernel call (`kernel.pinv_admit_fast`: the
        admission, the rows, the solve and q_next), an hqp tick two (`kernel.admit_tick`,
        then `active_set.fast_tick`: the rows, the cascade and q_next). When the broad
        phase's cached bound does not put every collision pair beyond d_influence, the
        admission returns first and the collision candidates come next (pinv: in a
        second call, `kernel.pinv_near_fast`, which also solves the tick when no pair is
        left for Coal; hqp: `CollisionChecker.candidates`); with pairs left, Coal's
        narrow phase runs (`CollisionLimit.fill` into the limit rows) and the pinv solve
        is a last call (`kernel.pinv_fast`). Any
        other tick, and any tick whose input the admission does not pass as is, takes the
        checked path (`SafetyMonitor.check_input`, the limits' objects, `_solve`), which
        decides what the tick does. Both compute the same numbers with the same kernel
        functions.
        """
        t0 = time.perf_counter()
        fast = self._fast
        if (
            fast is not None
            and lam.__class__ is float
            and q.__class__ is np.ndarray
            and q.dtype is _F64  # type: ignore[union-attr]
            and q.shape == fast.q_shape  # type: ignore[union-attr]
            and self.safety.latched is None
            and self.safety._q_last is not None
            and not self.reference_generator.pending
        ):
            cmd = self._fast_step(fast, q, lam, t0)  # type: ignore[arg-type]
            if cmd is not None:
                return cmd
        return self._checked_step(q, lam, t0)

    def _arguments(self, q: ArrayLike, lam: float) -> tuple[ArrayLike, float]:
        """(q, lam as a float), or the typed error of a q or lam that is no number (the
        monitor checks q's shape and finiteness): strings, which float() would parse
        ("0.5"), and complex numbers, whose imaginary part float() drops with only a
        warning, are `InvalidValue`."""
        if lam.__class__ is float:
            lam_f: float = lam
        else:
            if isinstance(lam, (str, bytes)):  # float() would parse "0.5"
                raise InvalidValue(f"lam must be a number, got {lam!r}")
            if isinstance(lam, (complex, np.complexfloating)):
                raise InvalidValue(f"lam must be a real number, got {lam!r}")
            if np.ndim(lam) != 0:
                raise InvalidShape("lam", (), np.shape(lam))
            try:
                lam_f = float(lam)  # type: ignore[arg-type]
            except (TypeError, ValueError):
                raise InvalidValue(f"lam must be a number, got {lam!r}") from None
        if q.__class__ is np.ndarray:
            kind = q.dtype.kind  # type: ignore[union-attr]
            if kind in "fiu":
                return q, lam_f
        elif isinstance(q, (list, tuple)):
            try:
                kind = np.asarray(q).dtype.kind
            except (TypeError, ValueError):  # ragged: the monitor names its shape
                return q, lam_f
        else:
            return q, lam_f
        if kind in "USc" or (
            kind == "O"
            and any(isinstance(x, (str, bytes, complex, np.complexfloating)) for x in np.ravel(q))
        ):
            raise InvalidValue(
                f"q has non-numeric entries (expected {self.robot.nq} real numbers), got {q!r}"
            )
        return q, lam_f

    def _checked_step(self, q: ArrayLike, lam: float, t0: float) -> Command:
        """`step` through the safety monitor's checks and the limits' objects."""
        q, lam_f = self._arguments(q, lam)
        safety = self.safety
        record = safety.record()  # the last measurement, restored if the tick raises
        admitted = safety.check_input(q, lam_f)
        if isinstance(admitted, Stop):
            return self._stop(admitted, t0)
        state = admitted
        gen = self.reference_generator
        pending, refs_before, advanced = gen.pending, self._refs, False
        try:  # an exception (user code, a malformed extra) leaves everything as it was
            if pending:
                gen.anchor(state, self._posture_target(state))
            t_ref = time.perf_counter()
            refs, fallback = gen.advance(self.mode)
            advanced = True
            t_ref = time.perf_counter() - t_ref
            self._refs = refs
            q_next = self._qn.copy()
            if self.mode == "track":  # the orientation diagnostic's goal
                R_goal, axis_only = gen.R_des, refs.axis_only
            else:
                R_goal, axis_only = gen.R_hold, True
            try:
                sol, xi, orient_err = self._solve(refs, state, q_next, R_goal, axis_only)
            except NonFiniteRows as exc:  # an extra task's or limit's data: rule 6, a stop
                return self._stop(safety.fault(state, str(exc)), t0)
            if orient_err is None:
                if not math.isfinite(xi.sum()):  # (pinv_solve zeroes a non-finite result)
                    stop = safety.check_velocity(state, xi)
                    if stop is not None:
                        return self._stop(stop, t0)
                orient_err = kernel.finish(
                    self._km.JT, state.q, xi, self.dt, q_next, state.kb, R_goal, axis_only
                )
        except BaseException:
            if advanced:
                gen.undo_advance()
            if pending:  # anchored at this tick: anchor again at the next
                gen.request_anchor()
            self._refs = refs_before
            safety.restore(record)
            raise
        nv = self._km.nv
        v = xi[:nv].copy()
        lam_dot = float(xi[nv])
        min_d = None if self.collision is None else self.collision.last_min_distance
        lam_next = state.lam + lam_dot * self.dt
        self.safety.commanded(q_next, lam_next)
        diag = Diagnostics._new(
            {
                "mode": self.mode,
                "rcm_error": self.safety.rcm_error,
                "orientation_error": float(orient_err),
                "active_limits": sol.active_limits,
                "residuals": sol.residuals,
                "level_status": sol.status,
                "step_time": time.perf_counter() - t0,
                "stopped": False,
                "reason": "",
                "lambda_target": gen.lambda_target,
                "min_distance": min_d,
                "smoothing_fallback": fallback,
                "reference_time": t_ref,
            }
        )
        if self._fast is None:
            self._fast = self._make_fast()
        return Command._new(q_next, v, lam_next, lam_dot, diag)

    def _make_fast(self) -> _FastTick | None:
        """The common tick's packed data (`_FastTick`), or None where every tick takes the
        checked path: a solver other than pinv, extra tasks or limits, continuous joints
        (their (cos, sin) pairs are validated by `Robot.check_q`), limit rows not laid out
        yet. Built at the first checked tick after construction or `reset` (the solver's
        damping, threshold and limit mode are read then)."""
        ls = self._limit_set
        n_builtin = 3 + (self.collision is not None)
        if (
            not isinstance(self.solver, (PinvSolver, HqpSolver))
            or self.extra_tasks
            or len(ls.limits) != n_builtin
            or self._km.continuous
            or ls.laid_out_for != self.robot.nv + 1
        ):
            return None
        return _FastTick(self)

    def _fast_step(self, f: _FastTick, q: Vec, lam: float, t0: float) -> Command | None:
        """The common tick (see `step`), or None (nothing changed) for the checked path."""
        s = self.safety
        F = f.F
        sv = self.solver
        if f.pinv and (  # the solver's settings as packed (a caller may change them)
            sv.damping != f.damping  # type: ignore[union-attr]
            or sv.threshold != f.threshold  # type: ignore[union-attr]
            or sv.limit_mode != f.limit_mode  # type: ignore[union-attr]
        ):
            self._fast = None  # packed again at the next checked tick
            return None
        if s._q_last is not f.q:  # the checked path measured last: its q is the jump's base
            f.q[:] = s._q_last
        coll = self.collision
        ls = self._limit_set
        if coll is None:
            use_coll, max_cand, (Fc, Ic, near) = False, 0, f.no_coll
        else:
            ch = coll.checker
            if ch._q_broad is None or not f.coll_ok:
                return None
            use_coll, max_cand, (Fc, Ic, near) = True, 2 * coll.max_pairs, ch._packed
        # the references first, so that a free tick is one kernel call; undone
        # (`ReferenceGenerator.undo_advance`) if the tick is not admitted
        gen = self.reference_generator
        t_ref = time.perf_counter()
        refs, fallback = gen.advance(self.mode)
        t_ref = time.perf_counter() - t_ref
        try:  # (an exception before the admission's outcome undoes the references too)
            prog, L, orient = self._program(refs)
            if self.mode == "track":  # the orientation diagnostic's goal
                R_goal, axis_only = gen.R_des, refs.axis_only
            else:
                R_goal, axis_only = gen.R_hold, True
            v_ff = refs.v_ff
            if v_ff is None:
                v_ff, post_ff = f.zeros_nv, 0.0
            else:
                post_ff = 1.0
            if orient is self._axis or refs.omega_ff is None:
                omega_ff, ori_ff = _ZERO3, 0.0
            else:
                omega_ff, ori_ff = refs.omega_ff, 1.0
            max_w = orient.max_speed or 0.0
            q_next = np.empty(f.nq)
            solved = False  # the pinv tick done in one of the kernel calls below
            if f.pinv and (coll is None or ls._last_parts[f.coll_index] is f.coll_idle):
                code, rcm_error, nact, flags, orient_err = kernel.pinv_admit_fast(
                    q, lam, s._ticks_since, use_coll, Fc, Ic, prog, refs.R_ref, refs.q_ref,
                    v_ff, omega_ff, R_goal, axis_only, max_w, refs.lambda_ref,
                    refs.lambda_dot_ff, ori_ff, post_ff, F, f.I, f.JT, f.FR, self._J, ls._G,
                    ls._h, q_next,
                )  # fmt: skip
                if code == kernel.A_NEAR:  # the candidates, and the solve if none is left
                    n, nact, flags, orient_err = kernel.pinv_near_fast(
                        q, lam, max_cand, Fc, Ic, near, prog, refs.R_ref, refs.q_ref, v_ff,
                        omega_ff, R_goal, axis_only, max_w, refs.lambda_ref,
                        refs.lambda_dot_ff, ori_ff, post_ff, F, f.I, f.JT, self._J, ls._G,
                        ls._h, q_next,
                    )  # fmt: skip
                    if not n:
                        code = kernel.A_OK
                solved = code == kernel.A_OK
            else:
                code, rcm_error = kernel.admit_tick(
                    q, lam, s._ticks_since, F, f.I, f.JT, f.FR, use_coll, Fc, Ic
                )
                if code == kernel.A_NEAR:
                    n = ch.candidates(f.JT, f.kb, q, max_cand)  # (stored as `rows`)
            live = False  # collision rows of this tick in the buffers
            if code == kernel.A_NEAR:  # admitted; the broad phase does not decide alone
                if n:
                    G, h = f.coll_rows
                    labels = coll.fill(f.kb, f.JT, n, G, h)  # Coal's narrow phase
                    live = labels is not coll._pad_labels
                    if live:
                        ls.part_written(f.coll_index, labels, None)
                f.q[:] = q  # the admitted q (`admit_tick` copies it on A_OK only)
                code = kernel.A_OK
            if code:
                gen.undo_advance()
                return None
        except BaseException:
            gen.undo_advance()
            raise
        if coll is not None and not live:
            coll.clear()
            idle = f.coll_idle
            if ls._last_parts[f.coll_index] is not idle:  # an earlier tick's rows are there
                G, h = f.coll_rows
                G[:] = 0.0
                h[:] = idle.h
                ls.part_written(f.coll_index, idle.labels, idle)
        # admitted: the monitor's record of the input (`check_input`'s, for rules 1-4)
        s._q_last, s._lam_last, s._ticks_since, s.rcm_error = f.q, lam, 1, rcm_error
        self._refs = refs
        if f.pinv:
            if not solved:
                nact, flags, orient_err = kernel.pinv_fast(
                    prog, lam, refs.R_ref, refs.q_ref, v_ff, omega_ff, R_goal, axis_only,
                    max_w, refs.lambda_ref, refs.lambda_dot_ff, ori_ff, post_ff, F, f.I, f.JT,
                    self._J, ls._G, ls._h, q_next,
                )  # fmt: skip
            residuals = tuple(f.res[L].tolist())
            status = (_FAILED if flags & kernel.F_FAILED else _SOLVED)[L]
            if nact:
                labels = ls._labels
                active = tuple([labels[i] for i in f.active[:nact].tolist()])
            else:
                active = ()
            v = f.xi_v.copy()
            lam_dot = float(F[f.o_lam_dot])
        else:  # hqp: rows, the cascade and q_next in one kernel call
            sv = self.solver
            n = f.nv + 1
            x1 = sv._x1  # type: ignore[union-attr]
            use_start = x1 is not None and x1.shape == (n,)
            W1 = sv._W1  # type: ignore[union-attr]
            if W1.shape[0] != n + 1:
                W1 = sv._W1 = np.zeros(n + 1, dtype=np.int64)  # type: ignore[union-attr]
            x1_new = np.empty(n)
            m, code, nact, orient_err = active_set.fast_tick(
                prog, lam, refs.R_ref, refs.q_ref, v_ff, omega_ff, R_goal, axis_only, max_w,
                refs.lambda_ref, refs.lambda_dot_ff, ori_ff, post_ff, F, f.I, f.JT, self._J,
                ls._G, ls._h,
                sv.regularization, GRAM_RANK_RTOL, ROW_RTOL2, 1e-12, _ACTIVE_TOL,  # type: ignore[union-attr]
                sv.active_set, x1 if use_start else x1_new, use_start,  # type: ignore[union-attr]
                sv.ACTIVE_SET_MAX_ITER, x1_new, W1, q_next,  # type: ignore[union-attr]
            )  # fmt: skip
            if code == 4 or code == 5:
                sv._x1 = x1_new  # type: ignore[union-attr]
            if code != 1:  # solved in the kernel: `HqpSolver.solve_stacked`'s outputs
                xi = f.xi
                residuals = tuple(f.res[L].tolist())
                status = _SOLVED[L]
                if nact:
                    labels = ls._labels
                    active = tuple([labels[i] for i in f.active[:nact].tolist()])
                else:
                    active = ()
            else:  # the general cascade (ProxQP levels) on the same rows
                sol = sv.solve_stacked(  # type: ignore[union-attr]
                    self._J[:m], f.v[:m], f.lev[: L + 1], ls._out, free_failed=True,
                    cascade_failed=True,
                )  # fmt: skip
                xi = sol.xi_dot
                residuals, status, active = sol.residuals, sol.status, sol.active_limits
            if code not in (0, 4):
                if not math.isfinite(xi.sum()):  # the checked path's rule 5 (a latched stop)
                    stop = s.check_velocity(_Admitted(f.q.copy(), lam), xi)  # type: ignore[arg-type]
                    if stop is not None:
                        return self._stop(stop, t0)
                orient_err = kernel.finish(f.JT, f.q, xi, self.dt, q_next, f.kb, R_goal, axis_only)
            v = xi[: f.nv].copy()
            lam_dot = float(xi[f.nv])
        lam_next = lam + lam_dot * self.dt
        s._q_cmd, s._lam_cmd = q_next.copy(), lam_next  # `SafetyMonitor.commanded`
        diag = Diagnostics._new(
            {
                "mode": self.mode,
                "rcm_error": rcm_error,
                "orientation_error": float(orient_err),
                "active_limits": active,
                "residuals": residuals,
                "level_status": status,
                "step_time": time.perf_counter() - t0,
                "stopped": False,
                "reason": "",
                "lambda_target": gen.lambda_target,
                "min_distance": coll.last_min_distance if live else None,
                "smoothing_fallback": fallback,
                "reference_time": t_ref,
            }
        )
        f.ticks += 1
        return Command._new(q_next, v, lam_next, lam_dot, diag)

    def _program(self, refs: References) -> tuple[NDArray[np.int64], int, OrientationTask]:
        """The level program of the references' mode (cached; from `_builtin_levels`):
        (task table for `kernel.build_rows`, number of levels, the orientation task)."""
        pk = (refs.mode, refs.axis_only)
        entry = self._programs.get(pk)
        if entry is None:  # the mode's level program, from the policy (`_builtin_levels`)
            levels = self._builtin_levels(refs)
            prog = np.array(
                [
                    (k, self._codes[id(t)], int(len(level) > 1))
                    for k, level in enumerate(levels)
                    for t in level
                ],
                dtype=np.int64,
            )
            orient = self._axis if refs.mode == "initialize" or refs.axis_only else self._orient
            entry = self._programs[pk] = (prog, len(levels), orient)
        return entry

    def _solve(
        self, refs: References, state: ControlState, q_next: Vec, R_goal: Vec, axis_only: bool
    ) -> tuple[Solution, Vec, float | None]:
        """The tick's solve: the built-in tasks' rows of the mode's levels in one kernel
        call (`kernel.build_rows`), the extra tasks' rows appended level by level, the
        built-in limits' h in one kernel call (`kernel.limit_h`) and the other limits'
        rows (collision, extra limits) from their objects; then `kernel.pinv_solve` (pinv)
        or the HQP cascade on those rows. pinv without extra tasks runs as one kernel call
        (`kernel.pinv_tick`: rows, solve, q_next and the orientation error to R_goal);
        returns (solution, xi_dot, that error, or None when the caller computes it)."""
        prog, L, orient = self._program(refs)
        # the tasks' targets and feedforward as `_builtin_levels` sets them, read from refs
        P = self._P  # the gains and weights are set once (`_init_kernel`)
        P[kernel.PR_MAXW] = orient.max_speed or 0.0
        P[kernel.PR_LREF] = refs.lambda_ref
        P[kernel.PR_LFF] = refs.lambda_dot_ff
        omega_ff = None if orient is self._axis else refs.omega_ff
        P[kernel.PR_ORI_FF] = 0.0 if omega_ff is None else 1.0
        v_ff = refs.v_ff
        P[kernel.PR_POST_FF] = 0.0 if v_ff is None else 1.0
        km = self._km
        J, v, lev = self._J, self._v, self._lev
        ls = self._limit_set
        if self._pinv and not self.extra_tasks and ls.laid_out_for == state.n:
            rows = ls.rows(state, skip=3)  # collision and extra limits (Python)
            t0 = time.perf_counter()
            xi = np.empty(state.n)
            res, scales = np.empty(L), np.empty(L)
            sv = self.solver
            nact, flags, err = kernel.pinv_tick(
                prog, state.kb, km.JT, state.q, state.lam, P, refs.R_ref, refs.q_ref,
                km.zeros_nv if v_ff is None else v_ff,
                _ZERO3 if omega_ff is None else omega_ff, J, v, lev, *self._lim_consts,
                rows.G, rows.h, sv.scale_rows(rows), sv.damping, sv.threshold,
                GRAM_RANK_RTOL, _ACTIVE_TOL, xi, res, scales, self._active,
                self.dt, q_next, R_goal, axis_only,
            )  # fmt: skip
            sol = PinvSolver.solution(
                rows, xi, res, scales, self._active, nact, flags, time.perf_counter() - t0
            )
            return sol, xi, err
        if ls.laid_out_for == state.n:
            m = kernel.build_tick(
                prog, state.kb, km.JT, state.q, state.lam, P, refs.R_ref, refs.q_ref,
                km.zeros_nv if v_ff is None else v_ff,
                _ZERO3 if omega_ff is None else omega_ff, J, v, lev,
                *self._lim_consts, ls.h_buffer,
            )  # fmt: skip
            rows = ls.rows(state, skip=3)
        else:  # the first tick lays the limit rows out
            m = kernel.build_rows(
                prog, state.kb, km.JT, state.q, state.lam, P, refs.R_ref, refs.q_ref,
                km.zeros_nv if v_ff is None else v_ff,
                _ZERO3 if omega_ff is None else omega_ff, J, v, lev,
            )  # fmt: skip
            rows = ls.rows(state)
            self._active = np.empty(rows.size, dtype=np.int64)
        if self.extra_tasks:
            J, v, lev, L = self._with_extra_tasks(refs.mode, state, J, v, lev, L)
            m = int(lev[L])
        if self._pinv:
            t0 = time.perf_counter()
            xi = np.empty(state.n)
            res, scales = np.empty(L), np.empty(L)
            sv = self.solver
            nact, flags = kernel.pinv_solve(
                J[:m], v[:m], lev[: L + 1], rows.G, rows.h, sv.scale_rows(rows), sv.damping,
                sv.threshold, GRAM_RANK_RTOL, _ACTIVE_TOL, xi, res, scales, self._active,
            )  # fmt: skip
            sol = PinvSolver.solution(
                rows, xi, res, scales, self._active, nact, flags, time.perf_counter() - t0
            )
            return sol, xi, None
        solver = self.solver
        if isinstance(solver, HqpSolver):
            sol = solver.solve_stacked(J[:m], v[:m], lev[: L + 1], rows)
        else:  # another Solver: through its protocol
            bounds = lev[: L + 1].tolist()
            problem = HierarchyProblem(
                tuple(J[bounds[k] : bounds[k + 1]] for k in range(L)),
                tuple(v[bounds[k] : bounds[k + 1]] for k in range(L)),
                rows,
                state.n,
            )
            sol = solver.solve_problem(problem)
        return sol, sol.xi_dot, None

    def _with_extra_tasks(self, mode: str, state: ControlState, J, v, lev, L: int):
        """(J, v, lev, levels) with the extra tasks of `mode` joined (`join_extra_tasks`'
        rule): a task of an existing level appended to its rows (weighted: the level then
        has several tasks; the built-in rows are unchanged, their weights being in place
        already), tasks past the last level stacked into new levels (`stack`)."""
        bounds = lev[: L + 1].tolist()
        Js = [J[bounds[k] : bounds[k + 1]] for k in range(L)]
        vs = [v[bounds[k] : bounds[k + 1]] for k in range(L)]
        below: dict[int, list[tuple[Task, Vec, Vec]]] = {}
        for e in self.extra_tasks:
            if mode not in e.modes:
                continue
            Jt, vt = checked_rows(e.task, state)  # typed errors, NonFiniteRows (a stop)
            if e.level < L:
                w = e.task.weight
                Js[e.level] = np.vstack([Js[e.level], np.multiply(Jt, w)])
                vs[e.level] = np.concatenate([vs[e.level], np.multiply(vt, w)])
            else:
                below.setdefault(e.level, []).append((e.task, Jt, vt))
        for k in sorted(below):
            level = below[k]
            if len(level) == 1:  # `stack`'s rule: a single task unweighted
                Js.append(level[0][1])
                vs.append(level[0][2])
                continue
            Js.append(np.vstack([np.multiply(Jt, t.weight) for t, Jt, _ in level]))
            vs.append(np.concatenate([np.multiply(vt, t.weight) for t, _, vt in level]))
        sizes = [x.shape[0] for x in Js]
        lev_out = np.zeros(len(Js) + 1, dtype=np.int64)
        np.cumsum(sizes, out=lev_out[1:])
        return np.vstack(Js), np.concatenate(vs), lev_out, len(Js)


class _FastTick:
    """The common tick's data (`LaparoscopeController._fast_step`), packed once into a float
    and an int block (`kernel.pack_fast`): the robot tables, the built-in limits' and the
    pinv solver's constants, the jump bound, the task parameters (the controller's `_P`
    becomes F's view), the kinematics buffer, the admitted q and the outputs."""

    def __init__(self, ctrl: LaparoscopeController):
        km = ctrl._km
        nv = km.nv
        self.nv, self.nq = nv, ctrl.robot.nq
        self.q_shape = km.q_shape
        self.JT, self.FR = km.JT, km.FR
        self.zeros_nv = km.zeros_nv
        ls = ctrl._limit_set
        sv = ctrl.solver
        mG = ls.h_buffer.shape[0]
        self.pinv = isinstance(sv, PinvSolver)
        damping = threshold = 0.0
        if not isinstance(sv, PinvSolver):  # hqp: the rows only
            scale = np.zeros(0, dtype=np.int64)
        else:  # by kind, or every row ("all"): fixed for the limit set's layout
            scale = np.asarray(sv.scale_rows(ls._out), dtype=np.int64)
        self.limit_mode = None
        if isinstance(sv, PinvSolver):
            damping, threshold, self.limit_mode = sv.damping, sv.threshold, sv.limit_mode
        self.damping, self.threshold = damping, threshold
        bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki = ctrl._lim_consts
        rows = ctrl._J.shape[0]
        coll = ctrl.collision
        n_geoms = len(coll.checker.geoms) if coll is not None else 0
        s = ctrl.safety
        F, I = kernel.pack_fast(
            nv, self.nq, n_geoms, rows, bound, sign, q_rows, kj, vmax, lam_min, lam_max, ki,
            damping, threshold, GRAM_RANK_RTOL, _ACTIVE_TOL, ctrl.dt, s.rcm_stop,
            s._step_max, s.p_trocar, ctrl._P, scale, mG,
        )  # fmt: skip
        self.F, self.I = F, I
        oP = int(I[kernel.I_P])
        ctrl._P = F[oP : oP + kernel.N_PARAMS]  # one parameter vector for both paths
        oq = int(I[kernel.I_Q])
        self.q = F[oq : oq + self.nq]  # the admitted q (the monitor's last measurement)
        okb, ov, olev = int(I[kernel.I_KB]), int(I[kernel.I_V]), int(I[kernel.I_LEV])
        self.kb = F[okb : okb + km.kb_size]
        self.v = F[ov : ov + rows]
        self.lev = I[olev : olev + 5]
        o_xi, o_res = int(I[kernel.I_XI]), int(I[kernel.I_RES])
        self.xi = F[o_xi : o_xi + nv + 1]  # the solve's output xi = [qdot; lam_dot]
        self.xi_v = F[o_xi : o_xi + nv]
        self.o_lam_dot = o_xi + nv
        self.res = [F[o_res : o_res + k] for k in range(kernel.MAX_LEVELS + 1)]  # per L
        self.active = I[int(I[kernel.I_ACT]) :]
        # the packed checker's placeholders without obstacles (`CollisionChecker._packed`)
        self.no_coll = (np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=bool))
        self.coll_ok = coll is None or bool(
            coll.checker._cache_ok and coll.checker.geoms and coll.checker.obstacles
        )
        if coll is not None:  # the collision limit's rows in the limit set's buffers
            self.coll_index = ls.limits.index(coll)
            self.coll_rows = ls.part_view(self.coll_index)
            self.coll_idle = coll.idle_rows(nv + 1)
        self.ticks = 0  # fast ticks since it was built (tests)


class _Admitted:
    """The (q, lam) of an admitted tick, for `SafetyMonitor.check_velocity`."""

    __slots__ = ("lam", "q")

    def __init__(self, q: Vec, lam: float):
        self.q, self.lam = q, lam


_SOLVED = tuple(("solved",) * k for k in range(kernel.MAX_LEVELS + 1))
_FAILED = tuple(("failed",) * k for k in range(kernel.MAX_LEVELS + 1))
_F64 = np.dtype(np.float64)
_ZERO3 = np.zeros(3)
_ACTIVE_TOL = 1e-6  # `limits.active_rows`' default tolerance
