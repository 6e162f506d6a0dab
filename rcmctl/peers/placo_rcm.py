"""PlaCo solving the controller's RCM problem, with the same step(q, lam) -> Command contract.

PlaCo has no virtual-axis RCM; it expresses the RCM as a hard position task on a frame
carried by a virtual prismatic joint along the shaft. `placo_urdf` writes such a URDF:
the robot's URDF (visual and collision geometry stripped: PlaCo only needs kinematics),
locked joints made fixed, and

    <mount link> --fixed (mount offset)--> scope_base --prismatic z, s--> rcm_point
                                           scope_base --fixed (0, 0, L), R_x(angle)--> scope_camera

so rcm_point = p_ee + s u, i.e. s = lambda L. Tasks (PlaCo's priorities are "hard" or
weighted "soft", no strict levels): rcm_point -> p_trocar hard; camera orientation ->
R_ref soft (weight 1); s -> lambda_ref L soft; posture soft (small weight). Joint and
velocity limits are PlaCo's (`enable_joint_limits`, `enable_velocity_limits`), set from
the `Robot` (its position-limit overrides included) and the controller's velocity scale.

The tick is driven lean (`PlacoRcmSolver.step`): PlaCo's state vector is written and read
back in one array operation each, through index arrays built once; nothing is converted
joint by joint, and the timed part ends before the diagnostics are built.
"""

from __future__ import annotations

import math
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import placo
from numpy.typing import ArrayLike

from rcmctl import _validate
from rcmctl.control.command import Command, Diagnostics
from rcmctl.control.references import References
from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput
from rcmctl.kinematics.rcm import RcmKinematics, rcm_error_norm
from rcmctl.kinematics.rotation import rotation_angle

SLIDE_JOINT = "rcm_slide"
RCM_FRAME = "rcm_point"
CAMERA_FRAME = "scope_camera"


def _fmt(v) -> str:
    return " ".join(f"{float(x):.17g}" for x in v)


def placo_urdf(kin: RcmKinematics, lambda_range: tuple[float, float], out_dir: Path) -> Path:
    """Write the robot's URDF with the scope and the virtual prismatic joint; returns its path."""
    robot = kin.robot
    scope = kin.scope
    tree = ET.parse(robot.urdf_path)
    root = tree.getroot()
    for link in root.findall("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
    links = {link.get("name") for link in root.findall("link")}
    if scope.mount_frame not in links:
        raise InvalidValue(
            f"PlaCo adapter: the scope's mount frame {scope.mount_frame!r} must be a URDF link; "
            f"links: {sorted(links)}"
        )
    active = set(robot.joint_names)
    for joint in root.findall("joint"):
        if (
            joint.get("type") in ("revolute", "prismatic", "continuous")
            and joint.get("name") not in active
        ):
            # locked joint (e.g. gripper fingers, locked at their lower limit)
            limit = joint.find("limit")
            lower = float(limit.get("lower", 0.0)) if limit is not None else 0.0
            if abs(lower) > 1e-12:
                raise InvalidValue(
                    f"PlaCo adapter: locked joint {joint.get('name')!r} has lower limit {lower}; "
                    "only joints locked at 0 are supported"
                )
            joint.set("type", "fixed")
    rpy = np.array(_rpy(scope.mount_offset.rotation))
    xyz = scope.mount_offset.translation
    L = scope.length
    lo, hi = lambda_range
    ET.SubElement(root, "link", name="scope_base")
    ET.SubElement(root, "link", name=RCM_FRAME)
    ET.SubElement(root, "link", name=CAMERA_FRAME)
    j = ET.SubElement(root, "joint", name="scope_mount", type="fixed")
    ET.SubElement(j, "parent", link=scope.mount_frame)
    ET.SubElement(j, "child", link="scope_base")
    ET.SubElement(j, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
    j = ET.SubElement(root, "joint", name=SLIDE_JOINT, type="prismatic")
    ET.SubElement(j, "parent", link="scope_base")
    ET.SubElement(j, "child", link=RCM_FRAME)
    ET.SubElement(j, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(j, "axis", xyz="0 0 1")
    ET.SubElement(j, "limit", lower=repr(lo * L), upper=repr(hi * L), effort="1", velocity="1")
    j = ET.SubElement(root, "joint", name="scope_optics", type="fixed")
    ET.SubElement(j, "parent", link="scope_base")
    ET.SubElement(j, "child", link=CAMERA_FRAME)
    ET.SubElement(j, "origin", xyz=_fmt([0.0, 0.0, L]), rpy=_fmt([scope.angle, 0.0, 0.0]))
    path = Path(out_dir) / f"{robot.name}_rcm_slide.urdf"
    tree.write(path)
    return path


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    import pinocchio as pin

    r = pin.rpy.matrixToRpy(R)
    return float(r[0]), float(r[1]), float(r[2])


class PlacoRcmSolver:
    """PlaCo KinematicsSolver on the robot + virtual prismatic joint (see module doc).

    Driven lean, as PlaCo's authors drive it: one tick writes PlaCo's state vector
    `placo_robot.state.q` in one array operation (its first 7 entries are the floating
    base, masked; each joint's entries start at `get_joint_offset(name)`, and a
    continuous joint holds (cos, sin) there exactly as rcmctl's q does, so q is copied
    as it is), sets the task targets, calls `update_kinematics()` and `solve(True)`, and
    reads the state vector back. The index arrays are built once here. The posture
    target is the one part that crosses by joint name: PlaCo 0.10.2's `JointsTask`
    takes its targets only by name (`set_joint` or `set_joints(dict)`, kept as a
    name -> value map in C++), so one reused dict is refreshed and passed per tick.

    Args:
        kin: the controller's kinematics (robot + scope).
        p_trocar: (3,) [m].
        dt: control period [s].
        lambda_range: insertion range.
        velocity_scale, lambda_rate: as `ControllerConfig` (velocity limits given to PlaCo).
        posture_weight, insertion_weight: soft-task weights.

    Attributes:
        last_cpu_time: [s] thread CPU time of the last tick's timed part (the part
            `Diagnostics.step_time` measures), for benchmarks.
    """

    name = "placo"

    def __init__(
        self,
        kin: RcmKinematics,
        p_trocar: ArrayLike,
        dt: float = 1e-3,
        lambda_range: tuple[float, float] = (0.3, 0.95),
        velocity_scale: float = 0.5,
        lambda_rate: float = 0.3,
        posture_weight: float = 1e-3,
        insertion_weight: float = 0.1,
    ):
        self.kin = kin
        self.robot = kin.robot
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)
        self.dt = _validate.positive("dt [s]", dt)
        self.length = kin.scope.length
        self._tmp = tempfile.TemporaryDirectory(prefix="rcmctl_placo_")
        urdf = placo_urdf(kin, lambda_range, Path(self._tmp.name))
        self.placo_robot = placo.RobotWrapper(str(urdf), placo.Flags.ignore_collisions)
        names = list(self.placo_robot.joint_names())
        missing = [n for n in self.robot.joint_names if n not in names]
        if missing:
            raise InvalidValue(f"PlaCo model lacks joints {missing}; it has {names}")
        for i, n in enumerate(self.robot.joint_names):
            self.placo_robot.set_velocity_limit(
                n, float(velocity_scale * self.robot.velocity_limit[i])
            )
            if not self.robot.continuous[i]:  # the Robot's limits, overrides included
                self.placo_robot.set_joint_limits(
                    n, float(self.robot.lower[i]), float(self.robot.upper[i])
                )
        self.placo_robot.set_velocity_limit(SLIDE_JOINT, float(lambda_rate * self.length))
        self._build_index(names)
        solver = placo.KinematicsSolver(self.placo_robot)
        solver.mask_fbase(True)
        # the solver's limit switches, kept for `limit_rows` (what PlaCo's QP holds)
        self.joint_limits = True
        self.velocity_limits = True
        solver.enable_joint_limits(self.joint_limits)
        solver.enable_velocity_limits(self.velocity_limits)
        solver.dt = self.dt
        self.rcm_task = solver.add_position_task(RCM_FRAME, self.p_trocar)
        self.rcm_task.configure("rcm", "hard", 1.0)
        self.orientation_task = solver.add_orientation_task(CAMERA_FRAME, np.eye(3))
        self.orientation_task.configure("orientation", "soft", 1.0)
        self.insertion_task = solver.add_joints_task()
        self.insertion_task.configure("insertion", "soft", float(insertion_weight))
        self.posture_task = solver.add_joints_task()
        self.posture_task.configure("posture", "soft", float(posture_weight))
        self.solver = solver
        self.last_cpu_time = 0.0

    @property
    def collision_geometries(self) -> int:
        """Collision geometries in PlaCo's model: 0, since the URDF's geometry is stripped and
        the model loaded with `Flags.ignore_collisions` (PlaCo needs only kinematics)."""
        return int(self.placo_robot.collision_model.ngeoms)

    def limit_rows(self) -> dict[str, str]:
        """The limit rows of PlaCo's QP, read back from the solver's switches and PlaCo's
        model (for a benchmark's printout; nothing here is on the tick).

        Keyed by the `Limit.name` of the rcmctl limit each stands for: "joint_position"
        (the Robot's position limits, continuous joints have none), "velocity" (joints and
        the insertion rate) and "insertion" (the insertion range: the virtual slide joint's
        position limits). There is never a "collision" entry: no distance constraint is
        added to the solver and its model holds `collision_geometries` (0), so the
        problem's obstacles are not part of PlaCo's problem."""
        pr, robot, L = self.placo_robot, self.robot, self.length
        rows: dict[str, str] = {}
        if self.joint_limits:
            # a joint without limits holds +-DBL_MAX (pinocchio's default) or infinities
            bounded = sum(
                bool(np.all(np.abs(pr.get_joint_limits(n)) < 1e300)) for n in robot.joint_names
            )
            rows["joint_position"] = f"joint position ({bounded} joints)"
            lo, hi = (float(x) / L for x in pr.get_joint_limits(SLIDE_JOINT))
            rows["insertion"] = f"insertion range [{lo:.4g}, {hi:.4g}]"
        if self.velocity_limits:
            v = np.asarray(pr.model.velocityLimit)
            joints = np.array([v[pr.get_joint_v_offset(n)] for n in robot.joint_names])
            scale = joints / robot.velocity_limit
            lo, hi = float(scale.min()), float(scale.max())
            scales = f"{lo:.4g}x" if hi - lo < 1e-12 else f"{lo:.4g}-{hi:.4g}x"
            rate = v[pr.get_joint_v_offset(SLIDE_JOINT)] / L
            rows["velocity"] = f"velocity (joints {scales} URDF, insertion {rate:.4g}/s)"
        return rows

    def _build_index(self, placo_names: list[str]) -> None:
        """Index arrays between rcmctl's q (nq,) and PlaCo's state vector, built once.

        `_q_idx[i]`: PlaCo's entry of q[i] (joint by joint, the same layout: pinocchio on
        both sides); `_slide`: the virtual joint's entry. For the posture target (angles,
        one per velocity coordinate): `_v_to_q` (q entry of each angle; the cos entry of
        a continuous joint) and `_cont_v` / `_cont_q` (continuous joints' angle and cos
        entries: angle = atan2(q[cos + 1], q[cos]))."""
        pr, model = self.placo_robot, self.robot.model
        nq_placo = int(np.asarray(pr.state.q).shape[0])
        q_idx = np.empty(self.robot.nq, dtype=np.intp)
        v_to_q = np.empty(self.robot.nv, dtype=np.intp)
        for j in range(1, model.njoints):
            jm = model.joints[j]
            name = model.names[j]
            if name not in placo_names:  # pragma: no cover (checked by the caller)
                raise InvalidValue(f"PlaCo model lacks joint {name!r}; it has {placo_names}")
            if int(pr.get_joint_size(name)) != jm.nq:
                raise InvalidValue(
                    f"PlaCo holds joint {name!r} in {pr.get_joint_size(name)} entries, "
                    f"rcmctl in {jm.nq}"
                )
            off = int(pr.get_joint_offset(name))
            q_idx[jm.idx_q : jm.idx_q + jm.nq] = np.arange(off, off + jm.nq)
            v_to_q[jm.idx_v] = jm.idx_q
        self._q_idx = q_idx
        self._slide = int(pr.get_joint_offset(SLIDE_JOINT))
        if self._slide >= nq_placo or np.any(q_idx >= nq_placo):  # pragma: no cover
            raise InvalidValue(f"PlaCo state has {nq_placo} entries; offsets {q_idx.tolist()}")
        self._v_to_q = v_to_q
        cont = np.flatnonzero(self.robot.continuous)
        self._cont_v = cont
        self._cont_q = v_to_q[cont]
        self._posture_names = list(self.robot.joint_names)
        self._posture_targets = dict.fromkeys(self._posture_names, 0.0)  # reused every tick

    def _angles(self, q: np.ndarray) -> np.ndarray:
        """One value per velocity coordinate from q (nq,) by the precomputed gathers."""
        theta = q[self._v_to_q]
        if self._cont_v.size:
            c = self._cont_q
            theta[self._cont_v] = np.arctan2(q[c + 1], q[c])
        return theta

    def _velocity(self, q: np.ndarray, q_next: np.ndarray) -> np.ndarray:
        """(q_next (-) q) / dt (nv,): angle differences, wrapped for continuous joints."""
        qdot = (q_next[self._v_to_q] - q[self._v_to_q]) / self.dt
        if self._cont_v.size:
            c = self._cont_q
            sin_d = q[c] * q_next[c + 1] - q[c + 1] * q_next[c]
            cos_d = q[c] * q_next[c] + q[c + 1] * q_next[c + 1]
            qdot[self._cont_v] = np.arctan2(sin_d, cos_d) / self.dt
        return qdot

    def step(self, q: ArrayLike, lam: float, references: References) -> Command:
        """One tick: write the state vector, set the targets, solve, read the state back.

        The clock (`Diagnostics.step_time`, `last_cpu_time`) covers exactly that; the
        diagnostics (rcmctl's own forward kinematics) are built after it stops.
        `references` None (a controller that stopped before shaping any, e.g. at an RCM
        error above its rcm_stop) is an `InvalidValue`, which `PeerMethod` records as a stop.
        """
        if references is None:
            raise InvalidValue(
                "PlaCo step: no references (the controller that shapes them stopped before "
                "its first reference, e.g. with the shaft not through the trocar)"
            )
        t0 = time.perf_counter()
        c0 = time.thread_time()
        q_in = np.asarray(q, dtype=float)
        if q_in.shape != (self.robot.nq,):
            raise InvalidShape("q", (self.robot.nq,), q_in.shape)
        lam = float(lam)
        if not math.isfinite(q_in.sum() + lam):
            raise NonFiniteInput("q, lam", f"q={q_in.tolist()}, lam={lam}")
        pr = self.placo_robot
        x = pr.state.q  # a view of PlaCo's state vector
        x[self._q_idx] = q_in
        x[self._slide] = lam * self.length
        pr.update_kinematics()
        self.orientation_task.R_world_frame = references.R_ref
        self.insertion_task.set_joint(SLIDE_JOINT, references.lambda_ref * self.length)
        targets = self._posture_targets
        targets.update(
            zip(self._posture_names, self._angles(references.q_ref).tolist(), strict=True)
        )
        self.posture_task.set_joints(targets)
        self.solver.solve(True)
        x = pr.state.q
        q_next = x[self._q_idx]  # a copy (fancy index)
        lam_next = float(x[self._slide]) / self.length
        qdot = self._velocity(q_in, q_next)
        lam_dot = (lam_next - lam) / self.dt
        ok = math.isfinite(q_next.sum() + lam_next)
        # the clock stops here: what follows (rcmctl's own FK for the diagnostics) is not
        # part of PlaCo's tick and must not weigh on the comparison
        step_time = time.perf_counter() - t0
        self.last_cpu_time = time.thread_time() - c0
        state = self.kin.state(q_in)
        diag = Diagnostics(
            mode=references.mode,
            rcm_error=rcm_error_norm(self.p_trocar, state.p_rcm(lam)),
            orientation_error=rotation_angle(state.R_cam_world, references.R_ref),
            active_limits=(),
            residuals=(),
            level_status=("solved" if ok else "failed",),
            step_time=step_time,
            stopped=not ok,
            reason="" if ok else "PlaCo returned a non-finite configuration",
            lambda_target=references.lambda_ref,
            min_distance=None,
        )
        if not ok:
            return Command(q_in.copy(), np.zeros(self.robot.nv), lam, 0.0, diag)
        return Command(q_next, qdot, lam_next, float(lam_dot), diag)
