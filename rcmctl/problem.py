"""Declarative problem instances (TOML): robot, scope, camera, trocar, q0, weights, limits.

A problem file is validated completely on load: an unknown key, a missing
required key or a value of the wrong type or outside its range raises `ProblemError`
naming the key (as `section.key`) and what was expected. See docs/problems.md for the
schema, the ranges and why, and problems/panda.toml for an example.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rcmctl.errors import InfeasibleProblem, ProblemError
from rcmctl.kinematics.camera import Intrinsics
from rcmctl.kinematics.obstacles import SHAPE_SIZES, Obstacle
from rcmctl.kinematics.rcm import RcmKinematics
from rcmctl.kinematics.robot import Robot, load_robot
from rcmctl.kinematics.tool import Laparoscope

if TYPE_CHECKING:
    from rcmctl.control.controller import ControllerConfig


def _problems_dir() -> Path:
    """The bundled problem files: inside the installed wheel (rcmctl/_problems, mapped from
    the top-level problems/ at build time) or, in a source checkout, problems/ itself."""
    installed = Path(__file__).resolve().parent / "_problems"
    return installed if installed.is_dir() else Path(__file__).resolve().parent.parent / "problems"


PROBLEMS_DIR = _problems_dir()

_REQUIRED = object()
# [rad or m] |q0_i| beyond this is no joint value (sin/cos of 1e300 are noise), whatever the
# joint's limits: refused at load, before any kinematics is evaluated. The same bound applies
# to the other angles of a file (scope.offset_rpy, obstacle rpy) and to limits.joint_margin.
MAX_JOINT_VALUE = 1e3
# [m] a position, offset, size or distance of a problem (trocar, scope offset, obstacles,
# limits.d_safe) is within this of the robot base: a generous bound (a robot cell is a few
# metres) that keeps 1e300 m out of the kinematics, the QP and MuJoCo (docs/problems.md)
MAX_DISTANCE = 100.0
SCOPE_LENGTH_RANGE = (1e-3, 5.0)  # [m] scope.length: clinical scopes are 0.2-0.5 m
IMAGE_SIZE_RANGE = (16, 16384)  # [px] camera.width, camera.height (16: --render-size's minimum)
VELOCITY_LIMIT_RANGE = (1e-3, 1e3)  # [rad/s or m/s] robot.velocity_limits overrides
# weights.w_kappa, weights.w_m: beyond 1e6 one term swamps the others by more than the score's
# resolution, and IPOPT fails on 1e300 (Error_In_Step_Computation)
MAX_WEIGHT = 1e6
# initconf.grid: seeds per direction; grid**2 seeds for 7+ joints (1e8 at 10000, about 14 h
# at 0.5 ms a seed: solve-init's --force territory); far beyond, numpy cannot even allocate
# the grid ("Maximum allowed size exceeded")
GRID_RANGE = (1, 10_000)


def _float(v: Any) -> float | None:
    """`v` as a finite float, or None: not a number (a bool, a string), NaN, infinite, or an
    integer beyond float range (TOML integers are unbounded; float() overflows on them)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return None
    try:
        x = float(v)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def _number(v: Any) -> bool:
    return _float(v) is not None


def _in(lo: float, hi: float, unit: str, open_low: bool = False):
    def check(v: Any) -> bool:
        x = _float(v)
        return x is not None and (lo < x if open_low else lo <= x) and x <= hi

    unit_text = f" ({unit})" if unit else ""
    check.__doc__ = f"a number in {'(' if open_low else '['}{lo:g}, {hi:g}]{unit_text}"
    return check


def _vec(n: int | None, bound: float | None = None, unit: str = ""):
    def check(v: Any) -> bool:
        return (
            isinstance(v, list)
            and (n is None or len(v) == n)
            and all(_number(x) and (bound is None or abs(x) <= bound) for x in v)
        )

    within = f" within +-{bound:g} ({unit})" if bound is not None else ""
    check.__doc__ = f"a list of {n if n is not None else 'N'} finite numbers{within}"
    return check


def _positive(v: Any) -> bool:
    return _number(v) and v > 0


def _string(v: Any) -> bool:
    return isinstance(v, str) and v != ""


def _name(v: Any) -> bool:
    # printable: MuJoCo cuts a name at NUL, a newline splits a one-line message or title
    return _string(v) and v.isprintable()


def _line(v: Any) -> bool:
    return isinstance(v, str) and v.replace("\t", " ").isprintable()  # a tab is whitespace


def _strings(v: Any) -> bool:
    return isinstance(v, list) and all(_string(x) for x in v)


def _integer_in(lo: int, hi: int):
    def check(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi

    check.__doc__ = f"an integer in [{lo}, {hi}]"
    return check


def _table(v: Any) -> bool:
    return isinstance(v, dict)


def _show(value: Any, limit: int = 120) -> str:
    """repr(value) for a message, shortened when long (a 400-digit integer, a long list)."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[: limit // 2]}...{text[-20:]} ({len(text)} characters)"


_number.__doc__ = "a finite number"
_positive.__doc__ = "a number > 0"
_string.__doc__ = "a non-empty string"
_name.__doc__ = "a non-empty string of printable characters (no NUL, newline or other control)"
_line.__doc__ = "one line of printable characters or tabs (no NUL, newline or other control)"
_strings.__doc__ = "a list of strings"
_table.__doc__ = "a table"

_METRES = _vec(3, MAX_DISTANCE, "m")
_WEIGHT = _in(0.0, MAX_WEIGHT, "")
_RADIANS = _vec(3, MAX_JOINT_VALUE, "rad")

# section -> key -> (check, default or _REQUIRED)
_SCHEMA: dict[str, dict[str, tuple[Any, Any]]] = {
    "": {"name": (_name, _REQUIRED), "description": (_line, "")},
    "robot": {
        "name": (_string, None),
        "urdf": (_string, None),
        "package_dirs": (_strings, []),
        "locked_joints": (_strings, None),
        "position_limits": (_table, {}),
        "velocity_limits": (_table, {}),
    },
    "scope": {
        "mount_frame": (_string, None),
        "length": (_in(*SCOPE_LENGTH_RANGE, "m"), _REQUIRED),
        "angle_deg": (_number, 0.0),
        "offset_xyz": (_METRES, [0.0, 0.0, 0.0]),
        "offset_rpy": (_RADIANS, [0.0, 0.0, 0.0]),
    },
    "camera": {
        "width": (_integer_in(*IMAGE_SIZE_RANGE), 640),
        "height": (_integer_in(*IMAGE_SIZE_RANGE), 480),
        "hfov_deg": (_positive, 70.0),
    },
    "trocar": {"position": (_METRES, _REQUIRED)},
    "initial": {"q0": (_vec(None), _REQUIRED)},
    "insertion": {"lambda_min": (_number, 0.3), "lambda_max": (_number, 0.95)},
    "weights": {
        "w_kappa": (_WEIGHT, 0.05),  # weight of the condition number in the init score
        "w_m": (_WEIGHT, 1.0),  # weight of the joint-limit margin in the init score
    },
    "initconf": {
        "grid": (_integer_in(*GRID_RANGE), 9),  # seeds per null-space direction
        "radius": (_positive, 2.0),  # r: alpha, beta in [-r, r] [rad]
        "sigma_tol": (_positive, 1e-9),
    },
    "limits": {
        # [m] minimum robot-environment distance
        "d_safe": (_in(0.0, MAX_DISTANCE, "m", open_low=True), 0.02),
        # [rad] kept from the position limits
        "joint_margin": (_in(0.0, MAX_JOINT_VALUE, "rad or m"), 0.0),
    },
    "obstacles": {},  # array of tables, checked by _obstacle
}

_OBSTACLE_KEYS = {
    "name": (_name, _REQUIRED),
    "shape": (_string, _REQUIRED),
    "size": (_vec(None), _REQUIRED),
    "position": (_METRES, _REQUIRED),
    "rpy": (_RADIANS, [0.0, 0.0, 0.0]),
}


@dataclass(frozen=True)
class Problem:
    """A validated problem instance. Build the objects with `robot()`, `kinematics()`."""

    name: str
    description: str
    source: Path | None
    robot_spec: dict[str, Any]
    scope_spec: dict[str, Any]
    camera_spec: dict[str, Any]
    p_trocar: tuple[float, float, float]
    q0: tuple[float, ...]  # one value per velocity coordinate [rad or m]
    lambda_min: float
    lambda_max: float
    weights: dict[str, float]
    initconf: dict[str, Any]
    limits: dict[str, float]
    obstacles: tuple[Obstacle, ...] = field(default_factory=tuple)

    @classmethod
    def load(cls, path: str | Path) -> Problem:
        """Load a TOML problem file, or a bundled problem by name (e.g. "panda")."""
        data, source = read_problem_file(path)
        return cls.from_dict(data, source=source)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: Path | None = None) -> Problem:
        where = f"{source}: " if source else ""
        sections: dict[str, dict[str, Any]] = {}
        for key in data:
            if key not in _SCHEMA and key not in _SCHEMA[""]:
                known = sorted(set(_SCHEMA) - {""} | set(_SCHEMA[""]))
                raise ProblemError(f"{where}unknown key {key!r}; expected one of {known}")
        for section, spec in _SCHEMA.items():
            if section == "obstacles":
                continue
            if section == "":
                raw = {k: v for k, v in data.items() if k in _SCHEMA[""]}
            else:
                raw = data.get(section, {})
            if not isinstance(raw, dict):
                raise ProblemError(f"{where}[{section}] must be a table, got {type(raw).__name__}")
            sections[section] = _check_section(where, section, raw, spec)

        robot = sections["robot"]
        if (robot["name"] is None) == (robot["urdf"] is None):
            raise ProblemError(f"{where}[robot] needs exactly one of 'name' or 'urdf'")
        if robot["urdf"] is not None and source is not None:
            urdf = Path(robot["urdf"]).expanduser()
            robot["urdf"] = str(urdf if urdf.is_absolute() else source.parent / urdf)
            robot["package_dirs"] = [
                str(d if Path(d).is_absolute() else source.parent / d)
                for d in robot["package_dirs"]
            ]
        for key, value in robot["position_limits"].items():
            if not _vec(2)(value) or not value[0] < value[1]:
                raise ProblemError(
                    f"{where}robot.position_limits.{key}: "
                    "expected [lower, upper] with lower < upper, "
                    f"got {_show(value)}"
                )
        velocity = _in(*VELOCITY_LIMIT_RANGE, "rad/s or m/s")
        for key, value in robot["velocity_limits"].items():
            if not velocity(value):
                raise ProblemError(
                    f"{where}robot.velocity_limits.{key}: expected {velocity.__doc__}, "
                    f"got {_show(value)}"
                )
        # every number as a float from here on: a TOML integer stays a Python int, which
        # numpy holds as an object array beyond int64 (np.isfinite then fails)
        robot["position_limits"] = {
            k: [float(v[0]), float(v[1])] for k, v in robot["position_limits"].items()
        }
        robot["velocity_limits"] = {k: float(v) for k, v in robot["velocity_limits"].items()}
        scope = sections["scope"]
        for key in ("length", "angle_deg"):
            scope[key] = float(scope[key])
        for key in ("offset_xyz", "offset_rpy"):
            scope[key] = [float(x) for x in scope[key]]
        sections["camera"]["hfov_deg"] = float(sections["camera"]["hfov_deg"])
        for key in ("radius", "sigma_tol"):
            sections["initconf"][key] = float(sections["initconf"][key])
        ins = sections["insertion"]
        if not 0.0 <= ins["lambda_min"] < ins["lambda_max"] <= 1.0:
            raise ProblemError(
                f"{where}insertion: expected 0 <= lambda_min < lambda_max <= 1, "
                f"got lambda_min={ins['lambda_min']}, lambda_max={ins['lambda_max']}"
            )
        if abs(sections["scope"]["angle_deg"]) >= 90.0:
            raise ProblemError(
                f"{where}scope.angle_deg: expected |angle| < 90, "
                f"got {sections['scope']['angle_deg']}"
            )
        hfov = sections["camera"]["hfov_deg"]
        if not 0.0 < hfov < 180.0:
            raise ProblemError(f"{where}camera.hfov_deg: expected a number in (0, 180), got {hfov}")
        for i, x in enumerate(sections["initial"]["q0"]):
            if abs(x) > MAX_JOINT_VALUE:
                raise ProblemError(
                    f"{where}initial.q0[{i}]: expected a joint value within "
                    f"+-{MAX_JOINT_VALUE:g} (rad or m), got {x!r}"
                )
        obstacles = tuple(_obstacle(where, i, o) for i, o in enumerate(_obstacle_list(where, data)))
        _check_unique_names(where, obstacles)
        return cls(
            name=sections[""]["name"],
            description=sections[""]["description"],
            source=source,
            robot_spec=robot,
            scope_spec=sections["scope"],
            camera_spec=sections["camera"],
            p_trocar=tuple(float(x) for x in sections["trocar"]["position"]),  # type: ignore[arg-type]
            q0=tuple(float(x) for x in sections["initial"]["q0"]),
            lambda_min=float(ins["lambda_min"]),
            lambda_max=float(ins["lambda_max"]),
            weights={k: float(v) for k, v in sections["weights"].items()},
            initconf=dict(sections["initconf"]),
            limits={k: float(v) for k, v in sections["limits"].items()},
            obstacles=obstacles,
        )

    # -- building the objects ----------------------------------------------------------
    def robot(self) -> Robot:
        spec = self.robot_spec
        return load_robot(
            spec["name"] if spec["name"] is not None else spec["urdf"],
            package_dirs=spec["package_dirs"],
            locked_joints=spec["locked_joints"],
            position_limits={k: tuple(v) for k, v in spec["position_limits"].items()},
            velocity_limits=dict(spec["velocity_limits"]),
        )

    def scope(self, robot: Robot) -> Laparoscope:
        spec = self.scope_spec
        mount = spec["mount_frame"] or robot.default_mount_frame
        if mount is None:
            raise ProblemError(
                "scope.mount_frame is required for a robot loaded from a URDF: the frame "
                "the scope is clamped to (--mount-frame FRAME with rcmctl solve-init --urdf)"
            )
        return Laparoscope.from_xyz_rpy(
            mount,
            spec["length"],
            spec["angle_deg"],
            tuple(spec["offset_xyz"]),
            tuple(spec["offset_rpy"]),
        )

    def kinematics(self) -> RcmKinematics:
        """Robot + scope as `RcmKinematics`; checks that q0 has one value per joint."""
        robot = self.robot()
        kin = RcmKinematics(robot, self.scope(robot))
        check_q0_length(self.q0, robot, self.source)
        return kin

    def q0_configuration(self, robot: Robot) -> np.ndarray:
        return robot.configuration(self.q0)

    def q0_limit_violations(self, robot: Robot) -> list[str]:
        """The joints whose q0 lies outside their position limits, as readable strings."""
        return [str(v) for v in robot.limit_violations(self.q0_configuration(robot))]

    def check_insertion(self, kin: RcmKinematics) -> None:
        """Refuse (`InfeasibleProblem`) a q0 whose shaft meets the trocar outside the
        insertion range [lambda_min, lambda_max]: no controller can start from there (e.g. a
        scope so long that the trocar lies at its base). A q0 whose shaft misses the trocar
        is left to the solver's own check, which names the distance."""
        at = kin.lambda_at(self.q0_configuration(kin.robot), self.p_trocar)
        if at.distance > 1e-3 or not np.isfinite(at.lam):
            return
        if not self.lambda_min <= at.lam <= self.lambda_max:
            where = f"{self.source}: " if self.source else ""
            raise InfeasibleProblem(
                f"{where}at q0 the trocar meets the shaft at lambda = {at.lam:.6f} (insertion "
                f"depth {at.insertion_depth * 1e3:.1f} mm of a {kin.scope.length:g} m scope), "
                f"outside the insertion range [{self.lambda_min}, {self.lambda_max}]"
            )

    def check_closed_loop_start(
        self, kin: RcmKinematics, config: ControllerConfig, cause: str = ""
    ) -> None:
        """Refuse (`ProblemError`) a problem that a closed-loop run (bench control, compare,
        track) with controllers configured by `config` cannot start from, before any
        controller is built: a joint of q0 outside its position limits (`cause` says what
        set them, e.g. a --position-limit flag), a shaft farther than `config.rcm_stop` from
        the trocar (the controllers' safety monitor would stop at the first tick, with no
        references to give a peer), a trocar that meets the shaft outside [lambda_min,
        lambda_max] (PlaCo's insertion limits are hard). (A limits.d_safe beyond
        `config.d_influence` is no reason: `LaparoscopeController.from_problem` widens
        d_influence.)"""
        where = f"{self.source}: " if self.source else ""
        rcm_stop = config.rcm_stop
        outside = self.q0_limit_violations(kin.robot)
        if outside:
            raise ProblemError(
                f"{where}q0 of {self.name} is outside the joint limits{cause}: "
                f"{'; '.join(outside)}; "
                "a closed-loop run must start within them"
            )
        at = kin.lambda_at(self.q0_configuration(kin.robot), self.p_trocar)
        if not at.distance <= rcm_stop:  # NaN included
            raise ProblemError(
                f"{where}initial.q0 does not put the shaft through the trocar: trocar.position "
                f"{list(self.p_trocar)} is {at.distance * 1e3:.2f} mm from the shaft at q0, more "
                f"than the {rcm_stop * 1e3:g} mm at which the controllers stop (rcm_stop); a "
                "closed-loop run starts from a q0 whose shaft passes through the trocar "
                "(`rcmctl info` shows the RCM error at q0)"
            )
        if not self.lambda_min <= at.lam <= self.lambda_max:
            raise ProblemError(
                f"{where}at initial.q0 the trocar meets the shaft at lambda = {at.lam:.4f} "
                f"(insertion depth {at.insertion_depth * 1e3:.1f} mm), outside the insertion "
                f"range [{self.lambda_min}, {self.lambda_max}] (insertion.lambda_min, "
                "insertion.lambda_max); a closed-loop run must start within it"
            )

    def intrinsics(self) -> Intrinsics:
        c = self.camera_spec
        return Intrinsics.from_fov(c["width"], c["height"], c["hfov_deg"])


def resolve_problem_path(path: str | Path) -> Path:
    """The file for `path`: an existing file, or problems/<name>.toml for a bundled name."""
    if not isinstance(path, (str, os.PathLike)) or isinstance(path, bytes):
        raise ProblemError(
            f"a problem is a file path or a bundled name (str or path), got {type(path).__name__} "
            f"{path!r}"
        )
    p = Path(path)
    if not p.is_file() and p.suffix == "" and (PROBLEMS_DIR / f"{p.name}.toml").is_file():
        p = PROBLEMS_DIR / f"{p.name}.toml"
    if not p.is_file():
        bundled = sorted(x.stem for x in PROBLEMS_DIR.glob("*.toml"))
        raise ProblemError(f"problem file not found: {str(path)!r} (bundled problems: {bundled})")
    return p


def read_problem_file(path: str | Path) -> tuple[dict[str, Any], Path]:
    """The raw TOML table of a problem file (not yet validated) and its resolved path."""
    p = resolve_problem_path(path)
    try:
        return tomllib.loads(p.read_text()), p
    except tomllib.TOMLDecodeError as exc:
        raise ProblemError(f"{p}: not valid TOML: {exc}") from exc
    except ValueError as exc:  # an integer of more than 4300 digits (int()'s limit)
        reason = str(exc).split(";")[0]  # without "use sys.set_int_max_str_digits()"
        raise ProblemError(
            f"{p}: not valid TOML: a number the parser cannot read ({reason})"
        ) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ProblemError(f"{p}: cannot read the problem file: {exc}") from exc


def check_q0_length(q0: Sequence[float], robot: Robot, source: Path | None = None) -> None:
    """ProblemError naming initial.q0 (and the problem file, if any) unless q0 has one value
    per velocity coordinate of `robot`."""
    if len(q0) != robot.nv:
        where = f"{source}: " if source else ""
        raise ProblemError(
            f"{where}initial.q0 has {len(q0)} values; robot {robot.name!r} has {robot.nv} "
            f"joints {robot.joint_names}"
        )


def _check_section(
    where: str, section: str, raw: dict[str, Any], spec: dict[str, tuple[Any, Any]]
) -> dict[str, Any]:
    prefix = f"{section}." if section else ""
    out: dict[str, Any] = {}
    for key in raw:
        if key not in spec:
            raise ProblemError(
                f"{where}unknown key {prefix}{key!r}; expected one of {sorted(spec)}"
            )
    for key, (check, default) in spec.items():
        if key not in raw:
            if default is _REQUIRED:
                raise ProblemError(f"{where}missing required key {prefix}{key}")
            out[key] = default
            continue
        value = raw[key]
        if not check(value):
            raise ProblemError(
                f"{where}{prefix}{key}: expected {check.__doc__}, got {_show(value)}"
            )
        out[key] = value
    return out


def _obstacle_list(where: str, data: dict[str, Any]) -> list[Any]:
    obstacles = data.get("obstacles", [])
    if not isinstance(obstacles, list):
        raise ProblemError(
            f"{where}obstacles must be an array of tables ([[obstacles]]), got {obstacles!r}"
        )
    return obstacles


def _obstacle(where: str, index: int, raw: Any) -> Obstacle:
    if not isinstance(raw, dict):
        raise ProblemError(f"{where}obstacles[{index}] must be a table, got {raw!r}")
    o = _check_section(where, f"obstacles[{index}]", raw, _OBSTACLE_KEYS)
    if o["shape"] not in SHAPE_SIZES:
        raise ProblemError(
            f"{where}obstacles[{index}].shape: expected one of {sorted(SHAPE_SIZES)}, "
            f"got {o['shape']!r}"
        )
    n = SHAPE_SIZES[o["shape"]]
    if len(o["size"]) != n or not all(0 < s <= MAX_DISTANCE for s in o["size"]):
        raise ProblemError(
            f"{where}obstacles[{index}].size: a {o['shape']} takes {n} sizes in "
            f"(0, {MAX_DISTANCE:g}] (m), got {_show(o['size'])}"
        )
    return Obstacle(
        o["name"],
        o["shape"],
        tuple(float(x) for x in o["size"]),
        tuple(float(x) for x in o["position"]),  # type: ignore[arg-type]
        tuple(float(x) for x in o["rpy"]),  # type: ignore[arg-type]
    )


def _check_unique_names(where: str, obstacles: Sequence[Obstacle]) -> None:
    """ProblemError naming the first obstacle whose name an earlier one already has (the
    names identify the obstacles in the controller's distances and in the MuJoCo scene)."""
    first: dict[str, int] = {}
    for i, o in enumerate(obstacles):
        if o.name in first:
            raise ProblemError(
                f"{where}obstacles[{i}].name: {o.name!r} is already the name of "
                f"obstacles[{first[o.name]}]; obstacle names must be unique"
            )
        first[o.name] = i
