"""Robot models: URDF loading, locked joints, limits and configuration checks.

A `Robot` owns a pinocchio model (with non-arm joints locked) and its data.
Configurations `q` live in pinocchio's space (nq entries: a continuous joint
holds (cos, sin)), velocities in the tangent space (nv entries). For users and
problem files, `Robot.configuration(angles)` maps one angle per velocity
coordinate to q, and `Robot.angles(q)` maps back.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import FrameNotFound, InvalidValue, JointNotFound, UnknownRobot, UrdfError

# Joint kinds by pinocchio short name; the rest of rcmctl relies on this set only.
_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
_CONTINUOUS = {
    "JointModelRUBX",
    "JointModelRUBY",
    "JointModelRUBZ",
    "JointModelRevoluteUnboundedUnaligned",
}
SUPPORTED_JOINTS = _REVOLUTE | _PRISMATIC | _CONTINUOUS


@dataclass(frozen=True)
class BundledRobot:
    """A robot shipped by the example-robot-data wheel, with rcmctl's defaults."""

    urdf: str  # path below example-robot-data's robots/ folder
    locked_joints: tuple[str, ...]  # non-arm joints (grippers) locked at their lower limit
    mount_frame: str  # flange frame a laparoscope is mounted on by default


BUNDLED: dict[str, BundledRobot] = {
    "panda": BundledRobot(
        "panda_description/urdf/panda.urdf",
        ("panda_finger_joint1", "panda_finger_joint2"),
        "panda_link8",
    ),
    "xarm7": BundledRobot("xarm_description/urdf/xarm7.urdf", (), "link_eef"),
    "ur5": BundledRobot("ur_description/urdf/ur5_robot.urdf", (), "tool0"),
    # Kinova Jaco2 6-DoF: joints 1, 4 and 6 are continuous (nq = 2, nv = 1).
    "kinova": BundledRobot("kinova_description/robots/kinova.urdf", (), "j2s6s200_end_effector"),
}


def example_robot_data_share() -> Path:
    """The share/ folder of the example-robot-data wheel (holds example-robot-data/robots)."""
    candidates = [Path(p) / "cmeel.prefix" / "share" for p in sys.path if p]
    candidates.append(Path(sys.prefix) / "lib" / "cmeel.prefix" / "share")
    for share in candidates:
        if (share / "example-robot-data" / "robots").is_dir():
            return share
    raise UrdfError(
        "the example-robot-data wheel was not found (looked for "
        "cmeel.prefix/share/example-robot-data/robots on sys.path); "
        "install it with `pip install example-robot-data`"
    )


@dataclass(frozen=True)
class LimitViolation:
    """One coordinate of a configuration outside its position limits."""

    joint: str
    value: float  # [rad] or [m]
    lower: float
    upper: float

    def __str__(self) -> str:
        return f"{self.joint} = {self.value:.6g} outside [{self.lower:.6g}, {self.upper:.6g}]"


class Robot:
    """A serial arm: pinocchio model and data, joint limits, configuration checks.

    Attributes:
        name: bundled name or URDF stem.
        urdf_path: the URDF the model was built from.
        model, data: pinocchio model (locked joints removed) and its data.
        joint_names: the active joints, in velocity order (one per nv index).
        lower, upper: (nv,) position limits per velocity coordinate [rad or m];
            continuous joints have -inf / +inf.
        velocity_limit: (nv,) [rad/s or m/s].
        continuous: (nv,) bool, True for continuous joints.
        default_mount_frame: the flange frame a scope is mounted on by default.
    """

    def __init__(
        self,
        model: pin.Model,
        *,
        name: str,
        urdf_path: Path,
        package_dirs: Sequence[Path],
        default_mount_frame: str | None = None,
        position_limits: Mapping[str, tuple[float, float]] | None = None,
        velocity_limits: Mapping[str, float] | None = None,
    ):
        for j in range(1, model.njoints):
            kind = model.joints[j].shortname()
            if kind not in SUPPORTED_JOINTS:
                raise UrdfError(
                    f"{urdf_path}: joint {model.names[j]!r} has unsupported type {kind}; "
                    f"supported: revolute, prismatic, continuous, fixed"
                )
        self.name = name
        self.urdf_path = Path(urdf_path)
        self.package_dirs = [Path(p) for p in package_dirs]
        self.model = model
        self.data = model.createData()
        self.default_mount_frame = default_mount_frame
        self._collision_model: pin.GeometryModel | None = None

        nv = model.nv
        self.joint_names: list[str] = [""] * nv
        self.continuous = np.zeros(nv, dtype=bool)
        self.lower = np.empty(nv)
        self.upper = np.empty(nv)
        self.velocity_limit = np.array(model.velocityLimit, dtype=float, copy=True)
        for j in range(1, model.njoints):
            jm = model.joints[j]
            iv, iq = jm.idx_v, jm.idx_q
            self.joint_names[iv] = model.names[j]
            if jm.shortname() in _CONTINUOUS:
                self.continuous[iv] = True
                self.lower[iv], self.upper[iv] = -np.inf, np.inf
            else:
                self.lower[iv] = model.lowerPositionLimit[iq]
                self.upper[iv] = model.upperPositionLimit[iq]
        for joint, (lo, hi) in (position_limits or {}).items():
            iv = self.joint_index(joint)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise InvalidValue(
                    f"position limits of {joint!r}: expected finite lower < upper, got ({lo}, {hi})"
                )
            if self.continuous[iv]:
                raise InvalidValue(f"joint {joint!r} is continuous: it has no position limits")
            self.lower[iv], self.upper[iv] = float(lo), float(hi)
        for joint, vmax in (velocity_limits or {}).items():
            iv = self.joint_index(joint)
            if not (np.isfinite(vmax) and vmax > 0):
                raise InvalidValue(f"velocity limit of {joint!r}: expected > 0, got {vmax}")
            self.velocity_limit[iv] = float(vmax)
        # q indices of the (cos, sin) pairs of continuous joints
        self._cs_idx = np.array(
            [model.joints[j].idx_q for j in range(1, model.njoints) if model.joints[j].nq == 2],
            dtype=int,
        )
        bad = np.flatnonzero(~(self.velocity_limit > 0))
        if bad.size:
            joints = [self.joint_names[i] for i in bad]
            raise UrdfError(
                f"{urdf_path}: joints {joints} have no positive velocity limit; "
                "give one: robot.velocity_limits = { name = value } in a problem file "
                "(rcmctl solve-init --problem), velocity_limits={name: value} in load_robot"
            )
        # Keep pinocchio's own limits in sync (used by pin.randomConfiguration and PlaCo).
        for j in range(1, model.njoints):
            jm = model.joints[j]
            if jm.shortname() not in _CONTINUOUS:
                model.lowerPositionLimit[jm.idx_q] = self.lower[jm.idx_v]
                model.upperPositionLimit[jm.idx_q] = self.upper[jm.idx_v]
            model.velocityLimit[jm.idx_v] = self.velocity_limit[jm.idx_v]

    # -- sizes and names -------------------------------------------------------------
    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    def joint_index(self, joint: str) -> int:
        """Velocity index of an active joint, or `JointNotFound` listing the joints."""
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise JointNotFound(joint, self.joint_names) from None

    def frame_id(self, frame: str) -> int:
        """pinocchio frame id, or `FrameNotFound` listing the frames of the model. A name
        that several frames carry (a URDF whose link and joint share a name) is the link's
        (`find_frame`)."""
        fid = find_frame(self.model, frame)
        if fid is None:
            raise FrameNotFound(frame, [f.name for f in self.model.frames])
        return fid

    # -- configurations --------------------------------------------------------------
    def neutral(self) -> NDArray[np.float64]:
        """A configuration within the limits: the limits' midpoint, 0 for continuous joints."""
        finite = ~self.continuous
        mid = np.zeros(self.nv)
        mid[finite] = 0.5 * (self.lower[finite] + self.upper[finite])
        return self.configuration(mid)

    def configuration(self, angles: ArrayLike) -> NDArray[np.float64]:
        """q (nq,) from one joint value per velocity coordinate (nv,) [rad or m]."""
        theta = _validate.vector("joint angles", angles, self.nv)
        q = np.empty(self.nq)
        for j in range(1, self.model.njoints):
            jm = self.model.joints[j]
            if jm.shortname() in _CONTINUOUS:
                q[jm.idx_q] = np.cos(theta[jm.idx_v])
                q[jm.idx_q + 1] = np.sin(theta[jm.idx_v])
            else:
                q[jm.idx_q] = theta[jm.idx_v]
        return q

    def angles(self, q: ArrayLike) -> NDArray[np.float64]:
        """One joint value per velocity coordinate (nv,) from q (nq,)."""
        q = self.check_q(q)
        theta = np.empty(self.nv)
        for j in range(1, self.model.njoints):
            jm = self.model.joints[j]
            if jm.shortname() in _CONTINUOUS:
                theta[jm.idx_v] = np.arctan2(q[jm.idx_q + 1], q[jm.idx_q])
            else:
                theta[jm.idx_v] = q[jm.idx_q]
        return theta

    def check_q(self, q: ArrayLike, name: str = "q") -> NDArray[np.float64]:
        """Validate q: shape (nq,), finite, unit (cos, sin) pairs. Returns a copy.

        Out-of-limit values are *not* an error here (see `limit_violations`).
        """
        out = _validate.vector(name, q, self.nq)
        if self._cs_idx.size:
            norms = np.hypot(out[self._cs_idx], out[self._cs_idx + 1])
            bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-6)
            if bad.size:
                i = int(self._cs_idx[bad[0]])
                raise InvalidValue(
                    f"{name}[{i}:{i + 2}] = ({out[i]:.6g}, {out[i + 1]:.6g}) of a continuous joint "
                    f"must be a unit (cos, sin) pair (norm {norms[bad[0]]:.6g})"
                )
        return out

    def limit_violations(self, q: ArrayLike, tol: float = 0.0) -> list[LimitViolation]:
        """The coordinates of q outside [lower - tol, upper + tol] (empty when within)."""
        theta = self.angles(q)
        out = []
        for i in np.flatnonzero((theta < self.lower - tol) | (theta > self.upper + tol)):
            out.append(
                LimitViolation(
                    self.joint_names[i], float(theta[i]), float(self.lower[i]), float(self.upper[i])
                )
            )
        return out

    def integrate(self, q: ArrayLike, v: ArrayLike, dt: float = 1.0) -> NDArray[np.float64]:
        """q (+) v dt on the configuration manifold (pinocchio.integrate)."""
        q = self.check_q(q)
        v = _validate.vector("v", v, self.nv)
        return np.asarray(pin.integrate(self.model, q, v * dt))

    def difference(self, q0: ArrayLike, q1: ArrayLike) -> NDArray[np.float64]:
        """Tangent vector v (nv,) with q0 (+) v = q1 (pinocchio.difference)."""
        return np.asarray(pin.difference(self.model, self.check_q(q0), self.check_q(q1, "q1")))

    def random_configuration(self, rng: np.random.Generator) -> NDArray[np.float64]:
        """A configuration drawn uniformly within the limits (continuous: full circle)."""
        lo = np.where(self.continuous, -np.pi, self.lower)
        hi = np.where(self.continuous, np.pi, self.upper)
        return self.configuration(rng.uniform(lo, hi))

    # -- frames ------------------------------------------------------------------------
    def add_frame(self, name: str, parent_frame: str, placement: pin.SE3) -> int:
        """Add an operational frame rigidly attached to `parent_frame`; returns its id.

        Idempotent for an identical frame; a different frame of the same name raises.
        """
        parent_id = self.frame_id(parent_frame)
        parent = self.model.frames[parent_id]
        full = parent.placement * placement
        fid_or_none = find_frame(self.model, name)
        if fid_or_none is not None:
            fid = fid_or_none
            existing = self.model.frames[fid]
            if existing.parentJoint == parent.parentJoint and existing.placement.isApprox(full):
                return fid
            raise InvalidValue(f"frame {name!r} already exists with a different placement")
        fid = int(
            self.model.addFrame(
                pin.Frame(name, parent.parentJoint, parent_id, full, pin.FrameType.OP_FRAME)
            )
        )
        self.data = self.model.createData()
        return fid

    # -- collision geometry -----------------------------------------------------------
    @property
    def collision_model(self) -> pin.GeometryModel:
        """Collision geometry from the URDF (built on first use; meshes via package_dirs)."""
        if self._collision_model is None:
            try:
                self._collision_model = pin.buildGeomFromUrdf(
                    self.model,
                    str(self.urdf_path),
                    pin.GeometryType.COLLISION,
                    package_dirs=[str(p) for p in self.package_dirs],
                )
            except (ValueError, RuntimeError) as exc:
                raise UrdfError(
                    f"{self.urdf_path}: cannot build collision geometry: {exc}"
                ) from exc
        return self._collision_model

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, joints={self.joint_names})"


# the frame types a name is looked up in when several frames carry it: the link first
_FRAME_PREFERENCE = (pin.FrameType.BODY, pin.FrameType.FIXED_JOINT, pin.FrameType.JOINT)
_CLASH_SUFFIX = "\x00rcmctl-body"  # no URDF name holds a NUL


def find_frame(model: pin.Model, name: str) -> int | None:
    """The id of the frame called `name`, or None. pinocchio's `getFrameId(name)` refuses a
    name that several frames carry ("Several frames match the filter"), as in URDFs whose
    link and joint share a name (SO-100's `gripper`); then the link's frame is taken (a
    URDF link's frame is its parent joint's frame: the same placement). A name that is
    not a str raises `InvalidValue` (not pinocchio's Boost.Python argument error)."""
    try:
        if not model.existFrame(name):
            return None
    except TypeError:  # Boost.Python.ArgumentError: not a str (None: no mount frame given)
        raise InvalidValue(
            f"frame name: expected a str (a frame of the model), got {name!r}"
        ) from None
    try:
        return int(model.getFrameId(name))  # (C++: cheap for a task's per-tick query)
    except ValueError:  # several frames carry the name
        matches = [f.type for f in model.frames if f.name == name]
    for kind in _FRAME_PREFERENCE:
        if kind in matches:
            return int(model.getFrameId(name, kind))
    return int(model.getFrameId(name, matches[0]))


def _reduced(full: pin.Model, lock_ids: list[int], q_ref: np.ndarray) -> pin.Model:
    """`pin.buildReducedModel`, also for a model whose link and joint share a name, which
    pinocchio's reduction refuses ("Several frames match the filter"): such links' frames
    are renamed for the reduction and named back in the reduced model."""
    names = [f.name for f in full.frames]
    clash = {n for n in names if names.count(n) > 1}
    renamed = []
    for i, f in enumerate(full.frames):
        if f.name in clash and f.type == pin.FrameType.BODY:
            f.name = f.name + _CLASH_SUFFIX
            full.frames[i] = f
            renamed.append(i)
    try:
        model = pin.buildReducedModel(full, lock_ids, q_ref)
    finally:
        for i in renamed:  # (the full model too: it is the caller's)
            f = full.frames[i]
            f.name = f.name[: -len(_CLASH_SUFFIX)]
            full.frames[i] = f
    for i, f in enumerate(model.frames):
        if f.name.endswith(_CLASH_SUFFIX):
            f.name = f.name[: -len(_CLASH_SUFFIX)]
            model.frames[i] = f
    return model


def load_robot(
    name_or_path: str | Path,
    *,
    package_dirs: Iterable[str | Path] | None = None,
    locked_joints: Iterable[str] | None = None,
    locked_positions: Mapping[str, float] | None = None,
    position_limits: Mapping[str, tuple[float, float]] | None = None,
    velocity_limits: Mapping[str, float] | None = None,
) -> Robot:
    """Load a bundled robot by name or a serial arm from a URDF file.

    Args:
        name_or_path: a bundled name (see `BUNDLED`) or a path to a URDF file.
        package_dirs: folders to resolve `package://` URIs from (example-robot-data's
            share folder is always appended).
        locked_joints: joints removed from the model (grippers, fingers). `None`
            takes the bundled robot's defaults (none for a URDF path); `[]` locks nothing.
        locked_positions: value of each locked joint [rad or m]; default: the joint's
            lower limit if finite, else 0.
        position_limits: {joint: (lower, upper)} overrides of the URDF limits.
        velocity_limits: {joint: vmax} overrides of the URDF velocity limits.

    Raises:
        UnknownRobot: not a bundled name and not an existing file.
        UrdfError: the URDF is missing or malformed.
        JointNotFound: a locked or overridden joint is not in the model.
    """
    if not isinstance(name_or_path, (str, os.PathLike)):
        raise InvalidValue(
            f"load_robot needs a bundled robot name ({sorted(BUNDLED)}) or a URDF path, "
            f"got {name_or_path!r}"
        )
    share = example_robot_data_share()
    dirs = [Path(p) for p in (package_dirs or [])] + [share]
    key = str(name_or_path)
    bundled = BUNDLED.get(key)
    if bundled is not None:
        urdf_path = share / "example-robot-data" / "robots" / bundled.urdf
        name = key
        default_locked: tuple[str, ...] = bundled.locked_joints
        mount = bundled.mount_frame
    else:
        urdf_path = Path(name_or_path).expanduser()
        looks_like_path = urdf_path.suffix.lower() in {".urdf", ".xml"} or "/" in key
        if not urdf_path.is_file():
            if looks_like_path:
                raise UrdfError(f"URDF file not found: {str(urdf_path)!r}")
            raise UnknownRobot(key, sorted(BUNDLED))
        name = urdf_path.stem
        default_locked = ()
        mount = None
    try:
        full = pin.buildModelFromUrdf(str(urdf_path))
    except (ValueError, RuntimeError) as exc:
        raise UrdfError(f"cannot parse URDF {str(urdf_path)!r}: {exc}") from exc
    if full.nv == 0:
        raise UrdfError(f"URDF {str(urdf_path)!r} has no movable joint")

    lock_names = list(default_locked if locked_joints is None else locked_joints)
    all_joints = [full.names[j] for j in range(1, full.njoints)]
    lock_ids = []
    q_ref = pin.neutral(full)
    for joint in lock_names:
        if not full.existJointName(joint):
            raise JointNotFound(joint, all_joints)
        jid = full.getJointId(joint)
        jm = full.joints[jid]
        value = (locked_positions or {}).get(joint)
        if jm.nq == 1:
            lo = full.lowerPositionLimit[jm.idx_q]
            q_ref[jm.idx_q] = value if value is not None else (lo if np.isfinite(lo) else 0.0)
        elif value is not None:
            q_ref[jm.idx_q : jm.idx_q + 2] = [np.cos(value), np.sin(value)]
        lock_ids.append(jid)
    for joint in locked_positions or {}:
        if joint not in lock_names:
            raise JointNotFound(joint, lock_names)
    model = _reduced(full, sorted(lock_ids), q_ref) if lock_ids else full
    return Robot(
        model,
        name=name,
        urdf_path=urdf_path,
        package_dirs=dirs,
        default_mount_frame=mount,
        position_limits=position_limits,
        velocity_limits=velocity_limits,
    )
