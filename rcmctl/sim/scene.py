"""The MuJoCo laparoscope scene, built from the same `Problem` the controller uses.

Contents (world = robot base frame, SI units):

- the arm, imported by MuJoCo from its URDF (collision geometry only, see
  `rcmctl.sim.urdf`), locked joints welded at the value `load_robot` uses;
- one joint servo per arm joint: a position actuator (kp) plus a velocity
  actuator (kv), so the torque is kp (q_des - q) + kv (qdot_des - qdot),
  clipped to the URDF effort limit, with the arm's weight compensated (as the
  Panda's and xArm's own controllers do); gains from a closed-loop bandwidth:
  kp = M_ii w^2, kv = 2 zeta M_ii w with M_ii the joint-space inertia at q0;
- the laparoscope: a body on the mount frame carrying the shaft, sites
  `scope_base` (p_ee) and `scope_camera` (p_cam) and the camera `laparoscope`
  whose pose equals rcmctl's camera frame (OpenCV) turned to MuJoCo's
  (looking along -z, y up): R_mj = R_cv diag(1, -1, -1); a spotlight on the tip;
- the problem's obstacles (table, patient) as distance-only geometry (group 3,
  not rendered); the abdominal cavity (wall with a hole, trocar marker), a
  textured tissue slab (mocap body, so a scenario can move it), bleeding discs
  on the tissue, and mocap instruments pivoting about their own trocars.

Contacts are disabled: the controller's collision limits keep the arm away
from the environment, and `min_collision_distance` measures how well.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import SimError
from rcmctl.kinematics.camera import Intrinsics
from rcmctl.kinematics.rcm import RcmKinematics
from rcmctl.problem import Problem
from rcmctl.sim._mujoco import mujoco
from rcmctl.sim.texture import tissue_texture
from rcmctl.sim.urdf import mujoco_urdf

Vec = NDArray[np.float64]

CAMERA = "laparoscope"
SCOPE_BODY = "laparoscope_scope"
TISSUE_BODY = "tissue"
OBSTACLE_GROUP = 3  # geom group of distance-only obstacles; the renderer shows groups 0-2
_CV_TO_MJ = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes -> MuJoCo camera axes
_CAVITY_RGBA = [0.55, 0.25, 0.25, 1.0]  # abdominal wall and cavity sides


def _quat(R: ArrayLike) -> Vec:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).reshape(9))
    return q


def _rotation_z_to(direction: Vec) -> Vec:
    """A rotation whose z axis is `direction` (unit)."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class ServoConfig:
    """Joint servo model (torque = kp (q_des - q) + kv (qdot_des - qdot), clipped)."""

    bandwidth_hz: float = 20.0  # closed-loop natural frequency w / (2 pi); stiff industrial servo
    damping_ratio: float = 1.0  # critically damped
    armature: float = 0.1  # [kg m^2] reflected rotor inertia per joint (harmonic drives)
    joint_damping: float = 0.5  # [N m s / rad] viscous friction
    gravity_compensation: bool = True  # the robot's own controller cancels the arm's weight
    stop_margin: float = 0.05  # [rad] mechanical stops this far beyond the software limits

    def __post_init__(self) -> None:
        for name in ("bandwidth_hz", "damping_ratio"):
            if not getattr(self, name) > 0:
                raise SimError(f"ServoConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("armature", "joint_damping", "stop_margin"):
            if not getattr(self, name) >= 0:
                raise SimError(f"ServoConfig.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class SceneConfig:
    """Scene settings; defaults give a 0.08 m camera-to-tissue working distance at q0."""

    timestep: float = 1e-3  # [s] physics step = controller dt
    working_distance: float = 0.08  # [m] camera to tissue along the optical axis at q0
    tissue_half_size: tuple[float, float] = (0.16, 0.13)  # [m] half extents of the tissue slab
    n_instruments: int = 2
    instrument_ports: tuple[tuple[float, float], ...] = ((-0.03, 0.11), (-0.03, -0.11))
    # ^ [m] (x, y) of each instrument's trocar relative to the laparoscope's trocar
    n_bleeding_discs: int = 8
    texture_size: int = 512  # [px]
    texture_seed: int = 0
    max_render_size: tuple[int, int] = (1280, 960)  # offscreen buffer (width, height) [px]
    servo: ServoConfig = field(default_factory=ServoConfig)

    def __post_init__(self) -> None:
        if not 0 < self.timestep <= 0.01:
            raise SimError(f"timestep must be in (0, 0.01] s, got {self.timestep}")
        if not self.working_distance > 0:
            raise SimError(f"working_distance must be > 0 [m], got {self.working_distance}")
        if len(self.instrument_ports) < self.n_instruments:
            raise SimError(
                f"n_instruments = {self.n_instruments} needs as many instrument_ports, "
                f"got {len(self.instrument_ports)}"
            )
        if self.n_instruments < 1 or self.n_bleeding_discs < 0:
            raise SimError(
                f"need n_instruments >= 1 and n_bleeding_discs >= 0, got "
                f"{self.n_instruments} and {self.n_bleeding_discs}"
            )


@dataclass(frozen=True)
class Anatomy:
    """Where things are, computed from the problem at q0 (world frame)."""

    p_trocar: Vec  # laparoscope trocar
    camera0: Vec  # optical centre at q0
    view_center: Vec  # c0: the optical axis at q0 meets the tissue here
    view_axis: Vec  # optical axis at q0 (unit, pointing into the patient)
    image_x: Vec  # unit tangent of the tissue plane along image +x at q0
    image_y: Vec  # unit tangent of the tissue plane along image +y at q0
    tissue_z: float  # height of the tissue surface at rest
    instrument_trocars: Vec  # (n_instruments, 3)


class Scene:
    """A compiled MuJoCo scene plus the maps between it and rcmctl's kinematics.

    Build with `Scene.from_problem`. The physics advances with `step()`;
    commands enter through `command(q_des, qdot_des)` (servo set points), the
    state is read with `q()` (pinocchio coordinates, nq) and `qdot()` (nv).
    """

    def __init__(self, problem: Problem, config: SceneConfig | None = None):
        self.problem = problem
        self.config = config or SceneConfig()
        self.kin: RcmKinematics = problem.kinematics()
        self.robot = self.kin.robot
        self.intrinsics: Intrinsics = problem.intrinsics()
        self.q0 = problem.q0_configuration(self.robot)
        self.anatomy = self._anatomy()
        spec = self._build_spec()
        try:
            self.model: mujoco.MjModel = spec.compile()
        except ValueError as exc:
            raise SimError(f"MuJoCo cannot compile the scene of {problem.name!r}: {exc}") from exc
        self.data = mujoco.MjData(self.model)
        self._index()
        self._tune_servos()
        self.reset()

    @classmethod
    def from_problem(cls, problem: Problem | str, config: SceneConfig | None = None) -> Scene:
        """Build the scene of a problem (a `Problem`, a TOML path or a bundled name)."""
        return cls(problem if isinstance(problem, Problem) else Problem.load(problem), config)

    # -- building ------------------------------------------------------------------------
    def _anatomy(self) -> Anatomy:
        state = self.kin.state(self.q0)
        axis = state.optical_axis.copy()
        if axis[2] > -0.2:
            raise SimError(
                f"the optical axis at q0 is {axis.round(3).tolist()}; the testbed needs it to "
                "point down into the patient (z component < -0.2)"
            )
        center = state.p_cam + self.config.working_distance * axis
        image_x = state.R_cam_world[:, 0].copy()
        image_x[2] = 0.0
        image_x /= np.linalg.norm(image_x)
        image_y = np.cross(np.array([0.0, 0.0, -1.0]), image_x)  # x, y, -z right-handed
        if np.dot(image_y, state.R_cam_world[:, 1]) < 0:
            image_y = -image_y
        p_t = np.asarray(self.problem.p_trocar, dtype=float)
        ports = np.array(
            [
                p_t + np.array([dx, dy, 0.0])
                for dx, dy in self.config.instrument_ports[: self.config.n_instruments]
            ]
        )
        return Anatomy(
            p_t, state.p_cam.copy(), center, axis, image_x, image_y, float(center[2]), ports
        )

    def _build_spec(self) -> mujoco.MjSpec:
        cfg = self.config
        try:
            spec = mujoco.MjSpec.from_string(
                mujoco_urdf(self.robot.urdf_path, self.robot.package_dirs)
            )
        except ValueError as exc:
            raise SimError(f"MuJoCo cannot read {self.robot.urdf_path}: {exc}") from exc
        spec.modelname = f"rcmctl_{self.problem.name}"
        spec.option.timestep = cfg.timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        spec.visual.global_.offwidth, spec.visual.global_.offheight = cfg.max_render_size
        spec.visual.headlight.ambient = [0.15, 0.15, 0.15]
        spec.visual.headlight.diffuse = [0.2, 0.2, 0.2]
        spec.visual.headlight.specular = [0.0, 0.0, 0.0]
        self._robot_bodies = [b.name for b in spec.bodies if b.name != "world"]
        self._lock_joints(spec)
        self._setup_joints(spec)
        self._add_scope(spec)
        self._add_environment(spec)
        return spec

    def _lock_joints(self, spec: mujoco.MjSpec) -> None:
        """Weld joints the pinocchio model locked, at the value `load_robot` used."""
        active = set(self.robot.joint_names)
        locked = {j.name for j in spec.joints if j.name not in active}
        for eq in list(spec.equalities):  # URDF <mimic> couplings of locked joints
            if eq.name1 in locked or eq.name2 in locked:
                spec.delete(eq)
        for joint in list(spec.joints):
            if joint.name in active:
                continue
            body = joint.parent
            lo, _ = joint.range
            value = float(lo) if joint.limited != mujoco.mjtLimited.mjLIMITED_FALSE else 0.0
            axis = np.asarray(joint.axis, dtype=float)
            if joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
                R = np.empty(9)
                mujoco.mju_quat2Mat(R, np.asarray(body.quat, dtype=float))
                body.pos = np.asarray(body.pos) + R.reshape(3, 3) @ (axis * value)
            elif joint.type == mujoco.mjtJoint.mjJNT_HINGE:
                dq = np.empty(4)
                mujoco.mju_axisAngle2Quat(dq, axis, value)
                out = np.empty(4)
                mujoco.mju_mulQuat(out, np.asarray(body.quat, dtype=float), dq)
                body.quat = out
            else:
                raise SimError(f"cannot lock joint {joint.name!r} of MuJoCo type {joint.type}")
            spec.delete(joint)

    def _setup_joints(self, spec: mujoco.MjSpec) -> None:
        servo = self.config.servo
        robot = self.robot
        effort = np.asarray(robot.model.effortLimit, dtype=float)
        for body in spec.bodies:
            if body.name != "world":
                body.gravcomp = 1.0 if servo.gravity_compensation else 0.0
        for i, name in enumerate(robot.joint_names):
            joint = spec.joint(name)
            if joint is None:
                raise SimError(f"joint {name!r} of the pinocchio model is not in the MuJoCo model")
            joint.armature = servo.armature
            joint.damping = [servo.joint_damping, 0.0, 0.0]  # linear viscous term only
            joint.frictionloss = 0.0
            if robot.continuous[i]:
                joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
            else:
                joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
                joint.range = [
                    robot.lower[i] - servo.stop_margin,
                    robot.upper[i] + servo.stop_margin,
                ]
            if np.isfinite(effort[i]) and effort[i] > 0:
                joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
                joint.actfrcrange = [-effort[i], effort[i]]
            pos = spec.add_actuator(name=f"servo_pos_{name}", target=name)
            pos.trntype = mujoco.mjtTrn.mjTRN_JOINT
            pos.set_to_position(kp=1.0)
            vel = spec.add_actuator(name=f"servo_vel_{name}", target=name)
            vel.trntype = mujoco.mjtTrn.mjTRN_JOINT
            vel.set_to_velocity(kv=1.0)

    def _add_scope(self, spec: mujoco.MjSpec) -> None:
        model = self.robot.model
        frame = model.frames[self.kin.frame_base]
        parent_joint = model.names[frame.parentJoint]
        joint = spec.joint(parent_joint)
        if joint is None:
            raise SimError(f"the scope's parent joint {parent_joint!r} is not in the MuJoCo model")
        placement: pin.SE3 = frame.placement  # shaft base in the parent joint's frame
        scope = self.kin.scope
        body = joint.parent.add_body(
            name=SCOPE_BODY, pos=placement.translation, quat=_quat(placement.rotation)
        )
        body.gravcomp = 1.0 if self.config.servo.gravity_compensation else 0.0
        length = scope.length
        body.add_geom(
            name="scope_shaft",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            fromto=[0, 0, 0, 0, 0, length],
            size=[0.005, 0, 0],
            rgba=[0.75, 0.75, 0.78, 1.0],
            mass=0.3,
            group=0,  # not in the line-of-sight group: the camera sits on the shaft's end
        )
        T_cam = scope.T_camera_base
        body.add_site(name="scope_base", pos=[0, 0, 0], size=[0.004, 0, 0])
        body.add_site(
            name="scope_camera",
            pos=T_cam.translation,
            quat=_quat(T_cam.rotation),
            size=[0.003, 0, 0],
        )
        K = self.intrinsics
        fovy = float(np.rad2deg(2.0 * np.arctan(0.5 * K.height / K.fy)))
        body.add_camera(
            name=CAMERA,
            pos=T_cam.translation,
            quat=_quat(T_cam.rotation @ _CV_TO_MJ),
            fovy=fovy,
        )
        # the scope's own light: a spot along the optical axis, as in a real laparoscope
        body.add_light(
            name="scope_light",
            pos=T_cam.translation,
            dir=T_cam.rotation[:, 2],
            diffuse=[0.9, 0.85, 0.8],
            specular=[0.3, 0.3, 0.3],
            ambient=[0.05, 0.05, 0.05],
            cutoff=70.0,
            exponent=2.0,
            attenuation=[1.0, 0.0, 0.0],
            castshadow=False,
        )

    def _add_environment(self, spec: mujoco.MjSpec) -> None:
        """Everything but the arm and the scope, in this order (the model's geom order)."""
        world = spec.worldbody
        self._add_room(world)
        self._add_obstacles(world)
        self._add_cavity(world)
        self._add_trocar(world)
        self._add_tissue(spec, world)
        self._add_instruments(world)

    def _add_room(self, world: mujoco.MjsBody) -> None:
        """The operating room's light and floor."""
        # no shadows: they would project the port hole on the tissue
        world.add_light(
            name="room", pos=[0.5, 0.0, 2.0], dir=[0, 0, -1], diffuse=[0.3] * 3, castshadow=False
        )
        world.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[2, 2, 0.1],
            rgba=[0.3, 0.32, 0.35, 1],
            group=2,
        )

    def _add_obstacles(self, world: mujoco.MjsBody) -> None:
        """The problem's obstacles (table, patient) as distance-only geoms (OBSTACLE_GROUP,
        not rendered): `min_collision_distance` measures against them."""
        for ob in self.problem.obstacles:
            kind = {
                "box": mujoco.mjtGeom.mjGEOM_BOX,
                "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
                "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
                "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
            }[ob.shape]
            size = [*ob.half_extents, 0.0, 0.0][:3]
            world.add_geom(
                name=f"obstacle_{ob.name}",
                type=kind,
                size=size,
                pos=list(ob.position),
                quat=_quat(pin.rpy.rpyToMatrix(*ob.rpy)),
                rgba=[0.6, 0.6, 0.6, 0.3],
                group=OBSTACLE_GROUP,
            )

    def _add_cavity(self, world: mujoco.MjsBody) -> None:
        """The abdominal cavity: a wall at the trocar's height with a 4 cm square hole
        around the laparoscope's port (four slabs), and side walls down to the tissue."""
        an = self.anatomy
        hx, hy = self.config.tissue_half_size
        c = an.view_center
        z_wall, z_t = float(an.p_trocar[2]), an.tissue_z
        wall_t = 0.01
        hole = 0.02
        px, py = float(an.p_trocar[0]), float(an.p_trocar[1])
        x0, x1, y0, y1 = c[0] - hx, c[0] + hx, c[1] - hy, c[1] + hy
        slabs = [  # (xmin, xmax, ymin, ymax) of the wall around the laparoscope's port
            (x0, px - hole, y0, y1),
            (px + hole, x1, y0, y1),
            (px - hole, px + hole, y0, py - hole),
            (px - hole, px + hole, py + hole, y1),
        ]
        for k, (a, b, d, e) in enumerate(slabs):
            if b > a and e > d:
                world.add_geom(
                    name=f"abdominal_wall_{k}",
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[0.5 * (b - a), 0.5 * (e - d), 0.5 * wall_t],
                    pos=[0.5 * (a + b), 0.5 * (d + e), z_wall - 0.5 * wall_t],
                    rgba=_CAVITY_RGBA,
                    group=1,
                )
        depth = z_wall - z_t
        for k, (pos, size) in enumerate(
            [
                ([x0, c[1], z_t + 0.5 * depth], [0.002, hy, 0.5 * depth]),
                ([x1, c[1], z_t + 0.5 * depth], [0.002, hy, 0.5 * depth]),
                ([c[0], y0, z_t + 0.5 * depth], [hx, 0.002, 0.5 * depth]),
                ([c[0], y1, z_t + 0.5 * depth], [hx, 0.002, 0.5 * depth]),
            ]
        ):
            world.add_geom(
                name=f"cavity_side_{k}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=size,
                pos=pos,
                rgba=_CAVITY_RGBA,
                group=1,
            )

    def _add_trocar(self, world: mujoco.MjsBody) -> None:
        """The trocar: a short cylinder along the shaft at q0, and the site `trocar`."""
        an = self.anatomy
        trocar_axis = an.p_trocar - self.kin.state(self.q0).p_ee
        world.add_geom(
            name="trocar",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.009, 0.015, 0],
            pos=an.p_trocar,
            quat=_quat(_rotation_z_to(trocar_axis)),
            rgba=[1.0, 0.55, 0.0, 1.0],
            group=1,
        )
        world.add_site(name="trocar", pos=an.p_trocar, size=[0.003, 0, 0], rgba=[1, 0.5, 0, 1])

    def _add_tissue(self, spec: mujoco.MjSpec, world: mujoco.MjsBody) -> None:
        """The textured tissue slab (mocap body TISSUE_BODY, so a scenario can move it) with
        its hidden bleeding discs (`set_bleeding` sizes and shows them)."""
        cfg, an = self.config, self.anatomy
        hx, hy = cfg.tissue_half_size
        c = an.view_center
        tex = spec.add_texture(
            name="tissue",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            width=cfg.texture_size,
            height=cfg.texture_size,
            nchannel=3,
        )
        tex.data = tissue_texture(cfg.texture_size, cfg.texture_seed).tobytes()
        spec.add_material(
            name="tissue",
            textures=["", "tissue"],
            texrepeat=[3.0, 3.0],
            texuniform=True,
            specular=0.3,
            shininess=0.4,
        )
        tissue = world.add_body(name=TISSUE_BODY, pos=[c[0], c[1], an.tissue_z], mocap=True)
        tissue.add_geom(
            name="tissue",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[hx, hy, 0.01],
            pos=[0, 0, -0.01],
            material="tissue",
            group=1,
        )
        for k in range(cfg.n_bleeding_discs):
            tissue.add_geom(
                name=f"blood_{k}",
                type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[1e-4, 2e-4, 0],
                pos=[0, 0, 2e-4 + 1e-5 * k],
                rgba=[0.45, 0.0, 0.02, 0.0],
                group=1,
            )

    def _add_instruments(self, world: mujoco.MjsBody) -> None:
        """The mocap instruments (shaft + two jaws each), posed by `set_instrument`."""
        for i in range(self.config.n_instruments):
            body = world.add_body(name=f"instrument_{i}", mocap=True)
            shaft_len = 0.32
            body.add_geom(
                name=f"instrument_{i}_shaft",
                type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[0, 0, 0.012, 0, 0, 0.012 + shaft_len],
                size=[0.0028, 0, 0],
                rgba=[0.25, 0.25, 0.28, 1.0],
                group=1,
            )
            for side in (-1.0, 1.0):
                body.add_geom(
                    name=f"instrument_{i}_jaw_{'ab'[side > 0]}",
                    type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[0.0012, 0.0018, 0.006],
                    pos=[0.0016 * side, 0.0, 0.006],
                    rgba=[0.7, 0.7, 0.72, 1.0],
                    group=1,
                )

    # -- indices -------------------------------------------------------------------------
    def _index(self) -> None:
        m = self.model
        names = self.robot.joint_names
        self.joint_ids = np.array([m.joint(n).id for n in names], dtype=int)
        self.qpos_adr = m.jnt_qposadr[self.joint_ids].copy()
        self.dof_adr = m.jnt_dofadr[self.joint_ids].copy()
        self.act_pos = np.array([m.actuator(f"servo_pos_{n}").id for n in names], dtype=int)
        self.act_vel = np.array([m.actuator(f"servo_vel_{n}").id for n in names], dtype=int)
        self.camera_id = int(m.camera(CAMERA).id)
        self.site_base = int(m.site("scope_base").id)
        self.site_camera = int(m.site("scope_camera").id)
        self.scope_body = int(m.body(SCOPE_BODY).id)
        self.tissue_mocap = int(m.body_mocapid[m.body(TISSUE_BODY).id])
        self.instrument_bodies = np.array(
            [m.body(f"instrument_{i}").id for i in range(self.config.n_instruments)], dtype=int
        )
        self.instrument_mocap = m.body_mocapid[self.instrument_bodies].copy()
        self.blood_geoms = np.array(
            [m.geom(f"blood_{k}").id for k in range(self.config.n_bleeding_discs)], dtype=int
        )
        robot_bodies = {m.body(n).id for n in self._robot_bodies}
        moving = {b for b in robot_bodies if m.body_weldid[b] != 0}
        self.robot_geoms = np.array(
            [g for g in range(m.ngeom) if m.geom_bodyid[g] in moving], dtype=int
        )
        self.obstacle_geoms = np.array(
            [m.geom(f"obstacle_{o.name}").id for o in self.problem.obstacles], dtype=int
        )
        self.obstacle_names = [o.name for o in self.problem.obstacles]

    def _tune_servos(self) -> None:
        servo = self.config.servo
        m, d = self.model, self.data
        self.set_q(self.q0)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        inertia = np.diag(M)[self.dof_adr]  # includes the armature
        w = 2.0 * np.pi * servo.bandwidth_hz
        self.kp = inertia * w**2  # [N m / rad]
        self.kv = 2.0 * servo.damping_ratio * inertia * w  # [N m s / rad]
        m.actuator_gainprm[self.act_pos, 0] = self.kp
        m.actuator_biasprm[self.act_pos, 1] = -self.kp
        m.actuator_gainprm[self.act_vel, 0] = self.kv
        m.actuator_biasprm[self.act_vel, 2] = -self.kv
        for a in (*self.act_pos, *self.act_vel):
            m.actuator_ctrllimited[a] = 0

    # -- state and commands --------------------------------------------------------------
    def set_q(self, q: ArrayLike, qdot: ArrayLike | None = None) -> None:
        """Place the arm at q (pinocchio coordinates) with velocity qdot (default 0)."""
        theta = self.robot.angles(self.robot.check_q(q))
        v = np.zeros(self.robot.nv) if qdot is None else _validate.vector("qdot", qdot, self.nv)
        self.data.qpos[self.qpos_adr] = theta
        self.data.qvel[self.dof_adr] = v
        mujoco.mj_forward(self.model, self.data)

    def reset(self, q: ArrayLike | None = None) -> None:
        """Time 0, arm at rest at q (default q0), servos holding it there."""
        mujoco.mj_resetData(self.model, self.data)
        q = self.q0 if q is None else q
        self.set_q(q)
        self.command(q, np.zeros(self.nv))
        self.set_tissue_offset(np.zeros(3))
        for i in range(self.config.n_instruments):
            port = self.anatomy.instrument_trocars[i]
            self.set_instrument(i, port + 0.06 * (self.anatomy.view_center - port))
        self.set_bleeding(np.zeros((0, 3)))
        mujoco.mj_forward(self.model, self.data)

    @property
    def nv(self) -> int:
        return self.robot.nv

    @property
    def time(self) -> float:
        return float(self.data.time)

    def q(self) -> Vec:
        """Measured configuration (nq,), pinocchio coordinates."""
        return self.robot.configuration(self.data.qpos[self.qpos_adr])

    def qdot(self) -> Vec:
        """Measured joint velocity (nv,)."""
        return self.data.qvel[self.dof_adr].copy()

    def command(self, q_des: ArrayLike, qdot_des: ArrayLike) -> None:
        """Servo set points: desired configuration (nq,) and velocity (nv,)."""
        theta = self.robot.angles(self.robot.check_q(q_des, "q_des"))
        v = _validate.vector("qdot_des", qdot_des, self.nv)
        self.data.ctrl[self.act_pos] = theta
        self.data.ctrl[self.act_vel] = v

    def step(self) -> None:
        """Advance the physics by one timestep."""
        mujoco.mj_step(self.model, self.data)

    def forward_kinematics(self) -> None:
        """Recompute poses from qpos and mocap (after moving the scene, before rendering)."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    # -- poses ---------------------------------------------------------------------------
    def camera_pose(self) -> pin.SE3:
        """T_cam_world of the MuJoCo camera, in rcmctl's (OpenCV) camera convention."""
        R_mj = self.data.cam_xmat[self.camera_id].reshape(3, 3)
        return pin.SE3(R_mj @ _CV_TO_MJ, self.data.cam_xpos[self.camera_id].copy())

    def site_position(self, name: str) -> Vec:
        """World position of a site ('scope_base', 'scope_camera', 'trocar')."""
        return self.data.site(name).xpos.copy()

    # -- scene objects -------------------------------------------------------------------
    def set_tissue_offset(self, offset: ArrayLike) -> None:
        """Move the tissue slab by `offset` (3,) [m] from its rest pose."""
        off = _validate.vector("tissue offset", offset, 3)
        rest = np.array([*self.anatomy.view_center[:2], self.anatomy.tissue_z])
        self.data.mocap_pos[self.tissue_mocap] = rest + off

    def set_instrument(self, index: int, tip: ArrayLike) -> None:
        """Put instrument `index`'s tip at `tip` (3,), its shaft through its own trocar."""
        if not 0 <= index < self.config.n_instruments:
            raise SimError(
                f"instrument index {index} out of range [0, {self.config.n_instruments})"
            )
        p = _validate.vector("instrument tip", tip, 3)
        port = self.anatomy.instrument_trocars[index]
        direction = port - p
        if np.linalg.norm(direction) < 1e-6:
            raise SimError(f"instrument {index} tip {p.tolist()} is at its trocar")
        mid = self.instrument_mocap[index]
        self.data.mocap_pos[mid] = p
        self.data.mocap_quat[mid] = _quat(_rotation_z_to(direction))

    def set_bleeding(self, discs: ArrayLike) -> None:
        """Bleeding discs (k, 3): rows (x, y, radius) [m] in the tissue's frame; 0 hides one.

        At most `config.n_bleeding_discs` rows; the remaining discs are hidden.
        """
        arr = np.asarray(discs, dtype=float).reshape(-1, 3)
        n = self.config.n_bleeding_discs
        if arr.shape[0] > n:
            raise SimError(f"{arr.shape[0]} bleeding discs given, the scene has {n}")
        m = self.model
        for k, g in enumerate(self.blood_geoms):
            x, y, r = arr[k] if k < arr.shape[0] else (0.0, 0.0, 0.0)
            shown = r > 1e-5
            m.geom_size[g, 0] = r if shown else 1e-4
            m.geom_rbound[g] = max(m.geom_size[g, 0], m.geom_size[g, 1]) * 1.01
            m.geom_pos[g, :2] = (x, y)
            m.geom_rgba[g, 3] = 1.0 if shown else 0.0

    def line_of_sight(self, point: ArrayLike, ignore_body: int | None = None) -> bool:
        """True when no scene object (group 1) lies between the camera and `point`.

        Hits within 2 mm before the point (the surface it lies on) do not count;
        `ignore_body` (e.g. the instrument whose tip is the point) is skipped.
        """
        p = _validate.vector("point", point, 3)
        origin = self.data.cam_xpos[self.camera_id].copy()
        vec = p - origin
        dist = float(np.linalg.norm(vec))
        if dist < 1e-9:
            return True
        geomid = np.zeros(1, dtype=np.int32)
        groups = np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)
        hit = mujoco.mj_ray(
            self.model,
            self.data,
            origin,
            vec / dist,
            groups,
            1,
            -1 if ignore_body is None else int(ignore_body),
            geomid,
            None,
        )
        return hit < 0 or hit > dist - 0.002

    def min_collision_distance(self, distmax: float = 1.0) -> tuple[float, str]:
        """Smallest distance [m] from a moving robot link to an obstacle, and the pair's names.

        The laparoscope itself is excluded (it passes through the abdominal wall by
        design). Meshes count by their convex hulls, as in MuJoCo's collision.
        """
        best, pair = float(distmax), ""
        m, d = self.model, self.data
        for g in self.robot_geoms:
            for k, o in enumerate(self.obstacle_geoms):
                dist = mujoco.mj_geomDistance(m, d, int(g), int(o), distmax, None)
                if dist < best:
                    body = m.body(m.geom_bodyid[g]).name
                    best, pair = float(dist), f"{body}-{self.obstacle_names[k]}"
        return best, pair

    def render_intrinsics(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the laparoscope camera rendered at width x height [px].

        The rendering must keep the problem camera's aspect ratio (MuJoCo fixes fovy).
        """
        K = self.intrinsics
        if abs(height * K.width - width * K.height) > K.width:
            raise SimError(
                f"render size {width}x{height} does not keep the camera's aspect ratio "
                f"{K.width}x{K.height}"
            )
        s = width / K.width
        return Intrinsics(K.fx * s, K.fy * s, K.cx * s, K.cy * s, int(width), int(height))
