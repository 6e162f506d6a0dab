"""Robot-environment distances through Coal (robot collision geometry vs problem obstacles).

The robot's collision geometry comes from its URDF (`Robot.collision_model`); meshes are
replaced by their convex hulls (qhull through coal: a superset of the mesh, so distances
are conservative; GJK on the hull takes 4-12 us a pair against 70-1000 us for the
triangle mesh, checked to agree within 1e-6 m where the mesh is convex enough).
Geometry fixed to the world (the robot base) is skipped: no joint can move it, so no
velocity constraint exists for it.

For each (robot geometry, obstacle) pair, `distances(state)` returns the signed distance
d [m], the witness points and the unit normal n pointing from the obstacle to the robot,
with the distance rate d_dot = n^T J_p v, J_p the world-aligned point Jacobian of the
robot witness point: J_p = J_lin(joint) - [p - p_joint]x J_ang(joint) (from the control
kernel's forward kinematics, `kernel.point_row`). A bounding-sphere
broad phase skips pairs farther than `d_influence` before calling Coal, and is itself
reused while the robot provably cannot have closed the smallest skipped margin; a pair
it keeps still goes to Coal only if no lower bound of its distance (a box's face planes,
the separation along the pair's last witness direction) puts it beyond `d_influence`.

Per tick: one kernel call decides the pairs for Coal (`CollisionChecker.candidates`),
Python calls Coal for each of them (`_coal`), and one kernel call turns the results into
sorted pairs and rows (`kernel.collision_pairs`, `kernel.collision_limit_rows`); the
controller's common tick runs all three and writes the rows into the limit set's
buffers (`CollisionLimit.fill`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import coal
import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from rcmctl import _validate
from rcmctl.control import kernel
from rcmctl.control.limits.base import INACTIVE, Limit, LimitKind, LimitRows
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidValue, UrdfError
from rcmctl.kinematics.obstacles import Obstacle, coal_geometry
from rcmctl.kinematics.robot import Robot

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class Distance:
    """One robot-obstacle pair at one configuration."""

    pair: str  # "<robot geometry>|<obstacle>"
    distance: float  # [m] signed (negative: penetration)
    p_robot: Vec  # (3,) witness point on the robot [m], world
    p_obstacle: Vec  # (3,) witness point on the obstacle [m], world
    normal: Vec  # (3,) unit, from the obstacle toward the robot
    jacobian: Vec  # (1, nv + 1) d distance / d xi_dot (zero lambda column)

    @classmethod
    def _new(cls, pair, distance, p_robot, p_obstacle, normal, jacobian) -> Distance:
        """`Distance(...)` without the frozen `__init__`'s per-field cost (narrow phase)."""
        out = object.__new__(cls)
        object.__setattr__(
            out,
            "__dict__",
            {
                "pair": pair, "distance": distance, "p_robot": p_robot,
                "p_obstacle": p_obstacle, "normal": normal, "jacobian": jacobian,
            },
        )  # fmt: skip
        return out


class Pairs(NamedTuple):
    """One narrow phase's pairs within influence (`CollisionChecker._pairs`): Coal's
    results W (n, 10: d, robot witness point, obstacle witness point, Coal's normal), the
    unit normals (n, 3), the rows n^T J_p (n, nv + 1), the indices of the pairs with a row
    sorted by distance, and the candidates (n, 2: geometry, obstacle)."""

    W: Vec
    normals: Vec
    rows: Vec
    order: NDArray[np.int64]
    cand: NDArray[np.int64]


def _vertices(shape: coal.CollisionGeometry) -> Vec:
    """Points whose convex hull contains the shape (its frame): a hull's or mesh's
    vertices, a box's corners, else its local AABB's corners."""
    if isinstance(shape, coal.ConvexBase):
        return np.asarray(shape.points(), dtype=float).reshape(-1, 3)
    if isinstance(shape, coal.BVHModelBase):
        return np.asarray(shape.vertices(), dtype=float).reshape(-1, 3)
    shape.computeLocalAABB()
    lo, hi = np.asarray(shape.aabb_local.min_), np.asarray(shape.aabb_local.max_)
    return np.array(
        [
            [(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
            for i in (0, 1)
            for j in (0, 1)
            for k in (0, 1)
        ]
    )


class _Geom:
    def __init__(self, name: str, joint: int, placement: pin.SE3, shape: coal.CollisionGeometry):
        self.name = name
        self.joint = joint
        self.placement = placement
        self.shape = shape
        if isinstance(shape, coal.BVHModelBase):
            pts = np.asarray(shape.vertices(), dtype=float).reshape(-1, 3)
        elif isinstance(shape, coal.ConvexBase):
            pts = np.asarray(shape.points(), dtype=float).reshape(-1, 3)
        else:
            shape.computeLocalAABB()
            aabb = shape.aabb_local
            pts = np.array([aabb.min_, aabb.max_])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        center = 0.5 * (lo + hi)  # bounding sphere, geometry frame
        self.radius = float(np.max(np.linalg.norm(pts - center, axis=1)))
        self.center_joint = placement.act(center)  # its centre in the parent joint frame


def _levers(robot: Robot, geoms: Sequence[_Geom]) -> Vec:
    """(n_geoms, nv) upper bounds of |d c_g / d q_i| for each geometry's sphere centre c_g.

    Walking from the geometry's parent joint toward the base, r bounds the distance from
    the current joint's origin to c_g (the chain of joint offsets, prismatic strokes
    included, plus the centre's offset in its parent frame). A revolute or continuous joint
    moves c_g by at most r |dq_i|, a prismatic joint by |dq_i|, any other joint type by
    max(1, r) |dq_i| per coordinate; a joint of unbounded stroke makes the bounds above it
    infinite: the caller then recomputes the broad phase every tick.
    """
    model = robot.model
    levers = np.zeros((len(geoms), model.nv))
    for gi, g in enumerate(geoms):
        r = float(np.linalg.norm(g.center_joint))
        for j in reversed(list(model.supports[g.joint])[1:]):
            jm = model.joints[j]
            kind = jm.shortname()
            sl = slice(jm.idx_v, jm.idx_v + jm.nv)
            prismatic = jm.nv == 1 and kind.startswith("JointModelP")
            if prismatic:
                levers[gi, sl] = 1.0
                lo = model.lowerPositionLimit[jm.idx_q]
                hi = model.upperPositionLimit[jm.idx_q]
                stroke = max(abs(lo), abs(hi))
            elif jm.nv == 1 and kind.startswith("JointModelR"):
                levers[gi, sl] = r
                stroke = 0.0
            else:
                levers[gi, sl] = max(1.0, r)
                stroke = 0.0 if kind == "JointModelSpherical" else np.inf
            r += float(np.linalg.norm(model.jointPlacements[j].translation)) + stroke
    return levers


def _setting(name: str, value: object) -> float:
    """A `CollisionChecker` setting [m] as a float: d_influence > 0, broad_margin >= 0;
    anything else is an InvalidValue naming it."""
    if isinstance(value, (str, bytes)):  # float() would parse "0.05"
        raise InvalidValue(f"{name} must be a number [m], got {value!r}")
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InvalidValue(f"{name} must be a number [m], got {value!r}") from None
    bound = "> 0" if name == "d_influence" else ">= 0"
    if not (math.isfinite(out) and (out > 0 if name == "d_influence" else out >= 0)):
        raise InvalidValue(f"{name} must be {bound} [m], got {value!r}")
    return out


class CollisionChecker:
    """Distances between the robot's moving collision geometry and a set of obstacles.

    Args:
        robot: the robot (its URDF collision geometry is used).
        obstacles: environment objects (e.g. `Problem.obstacles`).
        d_influence: [m] pairs farther than this are not reported.
        exclude: names of robot geometries to ignore (e.g. parts that always touch).
        broad_margin: [m] the broad phase keeps pairs within d_influence + broad_margin,
            so its result stays valid until the robot may have moved that far.
    """

    def __init__(
        self,
        robot: Robot,
        obstacles: Sequence[Obstacle],
        d_influence: float = 0.05,
        exclude: Sequence[str] = (),
        broad_margin: float = 0.02,
    ):
        d_influence = _setting("d_influence", d_influence)
        broad_margin = _setting("broad_margin", broad_margin)
        self.robot = robot
        gm = robot.collision_model
        names = [g.name for g in gm.geometryObjects]
        for e in exclude:
            if e not in names:
                raise InvalidValue(f"exclude: no robot collision geometry {e!r}; have {names}")
        self.geoms: list[_Geom] = []
        for g in gm.geometryObjects:
            if g.parentJoint == 0 or g.name in exclude:
                continue
            shape = g.geometry
            if isinstance(shape, coal.BVHModelBase):
                # The convex hull (qhull) of the mesh: a superset, so distances are
                # conservative, and GJK on it is 10-100x faster than the triangle BVH.
                # (Not `buildConvexRepresentation`: it keeps the mesh triangles as a
                # polytope without taking a hull, and GJK's support search on that
                # non-convex polytope gave distances 20 mm too large on xarm7's link3.)
                shape.buildConvexHull(True, "Qt")  # returns whether the mesh was convex
                if shape.convex is None:
                    raise UrdfError(f"cannot build the convex hull of collision mesh {g.name!r}")
                shape = shape.convex
            self.geoms.append(_Geom(g.name, int(g.parentJoint), g.placement.copy(), shape))
        self.obstacles = tuple(obstacles)
        self._obs_shapes = [coal_geometry(o) for o in self.obstacles]
        self._pair_names = [[f"{g.name}|{o.name}" for o in self.obstacles] for g in self.geoms]
        self._obs_tf: list[coal.Transform3s] = []
        self._obs_R: list[Vec] = []
        self._obs_p: list[Vec] = []
        for o in self.obstacles:
            R = pin.rpy.rpyToMatrix(*o.rpy)
            p = np.asarray(o.position, dtype=float)
            self._obs_tf.append(coal.Transform3s(R, p))
            self._obs_R.append(R)
            self._obs_p.append(p)
        # broad phase: one bounding sphere per geometry
        self._geom_radii = np.array([g.radius for g in self.geoms])
        self._half = [0.5 * np.asarray(o.size, dtype=float) for o in self.obstacles]
        boxes = [k for k, o in enumerate(self.obstacles) if o.shape == "box"]
        self._box_idx = np.array(boxes, dtype=int)
        self._box_R = np.array([self._obs_R[k] for k in boxes]).reshape(-1, 3, 3)
        # p_k in each box frame, so local = einsum(c, R) - R^T p
        self._box_p = np.array([self._obs_R[k].T @ self._obs_p[k] for k in boxes]).reshape(-1, 3)
        self._box_half = np.array([self._half[k] for k in boxes]).reshape(-1, 3)
        self._round_idx = [k for k, o in enumerate(self.obstacles) if o.shape != "box"]
        self._round_r = {}
        for k in self._round_idx:  # bounding-sphere radius of a sphere, capsule, cylinder
            o = self.obstacles[k]
            r, length = o.size[0], (o.size[1] if len(o.size) > 1 else 0.0)
            if o.shape == "sphere":
                self._round_r[k] = r
            elif o.shape == "capsule":
                self._round_r[k] = r + 0.5 * length
            else:
                self._round_r[k] = float(np.hypot(r, 0.5 * length))
        # the same, packed for the kernel (`kernel.sphere_lower_bounds`, `geom_poses`)
        ng = len(self.geoms)
        self._geom_joint = np.array([g.joint for g in self.geoms], dtype=np.int64)
        self._center_joint = np.array([g.center_joint for g in self.geoms]).reshape(ng, 3)
        self._placement = np.zeros((ng, 12))
        for i, g in enumerate(self.geoms):
            self._placement[i, :9] = np.asarray(g.placement.rotation).reshape(9)
            self._placement[i, 9:] = g.placement.translation
        self._box_idx = self._box_idx.astype(np.int64)
        self._box_R = np.ascontiguousarray(self._box_R, dtype=float)
        self._box_p = np.ascontiguousarray(self._box_p, dtype=float)
        self._box_half = np.ascontiguousarray(self._box_half, dtype=float)
        self._rnd_idx = np.array(self._round_idx, dtype=np.int64)
        self._rnd_R = np.array([self._obs_R[k] for k in self._round_idx]).reshape(-1, 3, 3)
        self._rnd_p = np.array([self._obs_p[k] for k in self._round_idx]).reshape(-1, 3)
        self._rnd_r = np.array([self._round_r[k] for k in self._round_idx], dtype=float)
        # the geometries' vertices in their parent joint's frame (`kernel.pair_bound`)
        verts, starts = [], [0]
        for g in self.geoms:
            pts = _vertices(g.shape)
            R, p = np.asarray(g.placement.rotation), np.asarray(g.placement.translation)
            verts.append(pts @ R.T + p)
            starts.append(starts[-1] + pts.shape[0])
        self._verts = np.ascontiguousarray(np.vstack(verts)) if verts else np.zeros((0, 3))
        self._vstart = np.array(starts, dtype=np.int64)
        self._box_of = np.full(len(self.obstacles), -1, dtype=np.int64)
        self._box_of[self._box_idx] = np.arange(self._box_idx.size)
        # levers[g, i]: how far geometry g's bounding-sphere centre can move per unit of
        # |dq_i| (conservative, configuration independent; see `_levers`)
        self._levers = _levers(robot, self.geoms)
        self._cache_ok = bool(np.all(np.isfinite(self._levers)))  # else: no reuse
        self._q_broad: Vec | None = None
        self._near = np.zeros((len(self.geoms), len(self.obstacles)), dtype=bool)
        self._skip_margin = np.full(len(self.geoms), -1.0)  # per geometry, skipped pairs
        self._near_margin = np.full(len(self.geoms), -1.0)  # per geometry, kept pairs
        self._dq = np.empty(robot.nv)
        self._motion = np.empty(len(self.geoms))
        # every obstacle's pose and support (`kernel.pair_bound`), and each pair's last
        # witness direction (NaN: none yet), the separating axis of its next lower bound
        no = len(self.obstacles)
        self._obs_Rs = np.array(self._obs_R).reshape(no, 3, 3)
        self._obs_ps = np.array(self._obs_p).reshape(no, 3)
        self._obs_sup = np.zeros((no, 4))
        kinds = {"box": kernel.OB_BOX, "sphere": kernel.OB_SPHERE}
        kinds.update(capsule=kernel.OB_CAPSULE, cylinder=kernel.OB_CYLINDER)
        for k, o in enumerate(self.obstacles):
            self._obs_sup[k, 0] = kinds[o.shape]
            if o.shape == "box":
                self._obs_sup[k, 1:] = self._half[k]
            else:  # radius, half length (Coal's capsule and cylinder lie along local z)
                self._obs_sup[k, 1] = o.size[0]
                self._obs_sup[k, 2] = 0.5 * o.size[1] if len(o.size) > 1 else 0.0
        self._axis = np.full((ng, no, 4), np.nan)  # (and the pair's last Coal distance)
        n_pairs = ng * len(self.obstacles)
        self._cand = np.zeros((n_pairs, 2), dtype=np.int64)
        self._poses = np.zeros((n_pairs, 12))
        self._q_broad_buf = np.zeros(robot.nq)
        self._pack(robot, d_influence, broad_margin)
        self._pose_R = self._poses[:, :9].reshape(n_pairs, 3, 3)  # views
        self._pose_p = self._poses[:, 9:]
        self._tf = coal.Transform3s()
        self._shapes = [g.shape for g in self.geoms]
        # one Coal distance functor per pair: the shape pair's function looked up once,
        # not at every call (`coal.distance` does; the same GJK, the same numbers)
        self._distance_fns = [
            [coal.ComputeDistance(shape, obs) for obs in self._obs_shapes] for shape in self._shapes
        ]
        self._request = coal.DistanceRequest()
        self._result = coal.DistanceResult()

    # the attribute behind each of the kernel's blocks (`kernel.pack_collision`; the
    # float block CF_SCALARS holds d_influence and broad_margin)
    _FLOAT_BLOCKS: ClassVar[dict[int, str]] = {
        kernel.CF_CENTER: "_center_joint", kernel.CF_RADII: "_geom_radii",
        kernel.CF_BOX_R: "_box_R", kernel.CF_BOX_P: "_box_p", kernel.CF_BOX_HALF: "_box_half",
        kernel.CF_RND_R: "_rnd_R", kernel.CF_RND_P: "_rnd_p", kernel.CF_RND_RAD: "_rnd_r",
        kernel.CF_VERTS: "_verts", kernel.CF_PLACEMENT: "_placement", kernel.CF_OBS_R: "_obs_Rs",
        kernel.CF_OBS_P: "_obs_ps", kernel.CF_OBS_SUP: "_obs_sup", kernel.CF_AXIS: "_axis",
        kernel.CF_LEVERS: "_levers", kernel.CF_SKIP: "_skip_margin",
        kernel.CF_NEARM: "_near_margin", kernel.CF_DQ: "_dq", kernel.CF_MOTION: "_motion",
        kernel.CF_POSES: "_poses", kernel.CF_QBROAD: "_q_broad_buf",
    }  # fmt: skip
    _INT_BLOCKS: ClassVar[dict[int, str]] = {
        kernel.CI_GEOM_JOINT: "_geom_joint", kernel.CI_BOX_IDX: "_box_idx",
        kernel.CI_RND_IDX: "_rnd_idx", kernel.CI_VSTART: "_vstart", kernel.CI_BOX_OF: "_box_of",
        kernel.CI_CAND: "_cand",
    }  # fmt: skip

    def _pack(self, robot: Robot, d_influence: float, broad_margin: float) -> None:
        """Every array the kernels read becomes a view of one float and one int block
        (`kernel.pack_collision`), so that a kernel takes the checker as two arguments
        (`_packed`: Fc, Ic, and the near mask); d_influence and broad_margin are kept in
        Fc (see their properties)."""
        fnames = [self._FLOAT_BLOCKS[k] for k in range(kernel.CF_SCALARS)]  # in block order
        inames = [self._INT_BLOCKS[k] for k in range(kernel.N_CI)]
        floats = [getattr(self, a) for a in fnames]
        floats.append(np.array([d_influence, broad_margin]))
        ints = [getattr(self, a) for a in inames]
        dims = (
            len(self.geoms), len(self.obstacles), self._box_idx.size, self._rnd_idx.size,
            self._verts.shape[0], robot.nv, robot.nq,
        )  # fmt: skip
        Fc, Ic, fviews, iviews = kernel.pack_collision(dims, floats, ints)
        for a, v in zip(fnames, fviews[:-1], strict=True):
            setattr(self, a, v)
        for a, v in zip(inames, iviews, strict=True):
            setattr(self, a, v)
        self._scalars = fviews[-1]
        self._packed = (Fc, Ic, self._near)

    def _set_scalar(self, k: int, value: float) -> None:
        """Setting k of the float block (0: d_influence, 1: broad_margin), where the
        kernels read it; the stored broad phase, kept for the old value, is dropped."""
        self._scalars[k] = value
        self._q_broad = None

    @property
    def d_influence(self) -> float:
        """[m] pairs farther than this are not reported."""
        return float(self._scalars[0])

    @d_influence.setter
    def d_influence(self, value: float) -> None:
        self._set_scalar(0, _setting("d_influence", value))

    @property
    def broad_margin(self) -> float:
        """[m] the broad phase keeps pairs within d_influence + broad_margin."""
        return float(self._scalars[1])

    @broad_margin.setter
    def broad_margin(self, value: float) -> None:
        self._set_scalar(1, _setting("broad_margin", value))

    @property
    def pairs(self) -> list[str]:
        """Every (robot geometry, obstacle) pair name, in a fixed order."""
        return [f"{g.name}|{o.name}" for g in self.geoms for o in self.obstacles]

    def idle(self, state: ControlState) -> bool:
        """True when no pair can be within d_influence at the state without a narrow
        phase (the cached broad phase holds and no geometry moved as far as its kept
        pairs' margin): `distances` would return [] (one kernel call)."""
        if self._q_broad is None or not self._cache_ok or not self.geoms or not self.obstacles:
            return False
        Fc, Ic, _ = self._packed
        reuse, near = kernel.broad_motion(state.model.JT, Fc, Ic, state.q, self._dq, self._motion)
        return reuse and not near

    def candidates(self, JT: Vec, kb: Vec, q: Vec, max_candidates: int | None) -> int:
        """How many pairs `distances(state, max_candidates=max_candidates)` hands to Coal
        at the state of configuration q (kb its `ControlState.kb`, JT its model's joint
        table), decided in one kernel call (`kernel.collision_candidates`), which also
        stores the broad phase as `distances` does. The pairs and their geometries' world
        poses are left in the checker's buffers for `_coal`.

        The broad phase keeps, per geometry, the pairs whose bounding-sphere lower bound
        lb (the exact sphere-box distance for a box, bounding spheres otherwise) is within
        d_influence + broad_margin. With motion_g = sum_i levers[g, i] |(q (-) q_broad)_i|
        (an upper bound of the displacement of g's bounding-sphere centre, so its lower
        bound shrank by at most motion_g), the mask is reused while motion_g < the
        smallest margin lb - d_influence of g's skipped pairs (>= broad_margin when
        computed): no skipped pair can have come within d_influence (conservative, no
        false skip). Otherwise it is recomputed. A geometry whose kept pairs were all
        farther than d_influence + motion_g is still beyond d_influence: no narrow phase
        for it. Above the cap (or without one), only the pairs whose current bounding
        sphere is within d_influence remain (the cap's smallest bounds beyond it), and box
        pairs that a face plane of the box separates by more than d_influence are dropped
        (Coal would return them farther).
        """
        if not self.geoms or not self.obstacles:
            return 0
        Fc, Ic, near = self._packed
        n = kernel.collision_candidates(
            kb, JT, q, -1 if max_candidates is None else int(max_candidates),
            self._q_broad is not None and self._cache_ok, Fc, Ic, near,
        )  # fmt: skip
        self._q_broad = self._q_broad_buf  # (written in place by the kernel)
        return int(n)

    def _coal(self, n: int) -> Vec:
        """Coal's distances of the first n pairs of the candidate buffers, (n, 10): d, the
        robot's and the obstacle's witness points, Coal's normal (read in contact only;
        a pair beyond d_influence gets no row, its points give its next bound's axis). One
        transform, updated in place when the geometry changes (pairs come grouped by
        geometry); each pair's `coal.ComputeDistance`; the witness points collected and
        written into W at once."""
        W = np.empty((n, 10))
        R, p = self._pose_R, self._pose_p
        fns, obs_tf = self._distance_fns, self._obs_tf
        req, res = self._request, self._result
        tf = self._tf
        clear, point1, point2 = res.clear, res.getNearestPoint1, res.getNearestPoint2
        dist: list[float] = []
        p1: list[Vec] = []
        p2: list[Vec] = []
        g_prev = -1
        for t, (g, k) in enumerate(self._cand[:n].tolist()):
            if g != g_prev:
                tf.setRotation(R[t])
                tf.setTranslation(p[t])
                g_prev = g
            clear()
            d = fns[g][k](tf, obs_tf[k], req, res)
            dist.append(d)
            p1.append(point1())  # (copies: the next pair's call does not change them)
            p2.append(point2())
            if not d > 1e-9:  # `kernel.pair_row` takes Coal's normal in contact
                W[t, 7:10] = res.normal
        W[:, 0] = dist
        if n:
            W[:, 1:4] = p1
            W[:, 4:7] = p2
        return W

    def _pairs(self, kb: Vec, JT: Vec, n: int, d_influence: float) -> Pairs:
        """The narrow phase of the first n candidate pairs: Coal's distances (`_coal`), then
        in one kernel call (`kernel.collision_pairs`) the pairs within d_influence with
        their unit normals (obstacle -> robot) and rows n^T J_p (d_dot = n^T J_p v, J_p
        the world-aligned point Jacobian of the robot's witness point), sorted by
        distance."""
        W = self._coal(n)
        normals = np.empty((n, 3))
        rows = np.zeros((n, JT.shape[0] + 1))
        order = np.empty(n, dtype=np.int64)
        m = kernel.collision_pairs(
            kb, JT, self._geom_joint, self._cand, W, n, d_influence, normals, rows, order,
            self._axis,
        )  # fmt: skip
        return Pairs(W, normals, rows, order[:m], self._cand[:n].copy())

    def distance_list(self, pairs: Pairs, limit: int | None = None) -> list[Distance]:
        """`Distance` objects of the sorted pairs (the first `limit`)."""
        names = self._pair_names
        W, cand = pairs.W, pairs.cand
        out = []
        for t in pairs.order[:limit].tolist():
            d = Distance._new(
                names[cand[t, 0]][cand[t, 1]], float(W[t, 0]), W[t, 1:4], W[t, 4:7],
                pairs.normals[t], pairs.rows[t : t + 1],
            )  # fmt: skip
            out.append(d)
        return out

    def distances(
        self, state: ControlState, all_pairs: bool = False, max_candidates: int | None = None
    ) -> list[Distance]:
        """Pairs within `d_influence` (every pair with `all_pairs`), sorted by distance.

        `max_candidates` caps the narrow phase to the pairs with the smallest bounding-
        sphere lower bounds (for a caller that keeps only the closest few pairs); the
        broad phase and the prefilters are `candidates`'.

        Reads the joint placements of the state's forward kinematics (`ControlState.kb`):
        no extra forward-kinematics pass.
        """
        if not self.geoms or not self.obstacles:
            return []
        JT = state.model.JT
        if all_pairs:
            ng, no = len(self.geoms), len(self.obstacles)
            self._cand[:, 0] = np.repeat(np.arange(ng), no)
            self._cand[:, 1] = np.tile(np.arange(no), ng)
            kernel.geom_poses(
                state.kb, state.nv, self._geom_joint, self._placement, self._cand[:, 0],
                self._poses,
            )  # fmt: skip
            n, d_influence = ng * no, np.inf
        else:
            n = self.candidates(JT, state.kb, state.q, max_candidates)
            if not n:
                return []
            d_influence = self.d_influence
        return self.distance_list(self._pairs(state.kb, JT, n, d_influence))

    def min_distance(self, state: ControlState) -> float:
        """Smallest robot-obstacle distance [m] over every pair (inf without obstacles)."""
        ds = self.distances(state, all_pairs=True)
        return ds[0].distance if ds else float("inf")


class CollisionLimit(Limit):
    """Collision distance d >= d_safe by a velocity damper on the Coal distance.

    n^T J_p xi_dot >= -gain (d - d_safe) / dt, i.e. the row -n^T J_p xi_dot <= gain (d -
    d_safe) / dt, for the `max_pairs` closest pairs within the checker's influence
    distance; unused rows are padding (0 <= INACTIVE) so the row count is fixed.
    """

    name = "collision"
    kind = LimitKind.COLLISION

    def __init__(
        self,
        checker: CollisionChecker,
        d_safe: float,
        dt: float,
        gain: float = 0.5,
        max_pairs: int = 8,
        escape_speed: float = 0.05,
    ):
        self.checker = checker
        self.d_safe = _validate.in_range("d_safe", d_safe, 0.0, np.inf)
        if not self.d_safe < checker.d_influence:  # pairs beyond d_influence are no rows
            raise InvalidValue(
                f"d_safe = {self.d_safe:g} m must be < the checker's d_influence = "
                f"{checker.d_influence:g} m: pairs farther than d_influence are not rows, so "
                f"the distance d_safe would never be enforced"
            )
        self.dt = _validate.in_range("dt", dt, 0.0, 1.0)
        self.gain = _validate.in_range("collision gain", gain, 0.0, 1.0)
        if int(max_pairs) != max_pairs or max_pairs < 1:
            raise InvalidValue(f"max_pairs must be a positive integer, got {max_pairs}")
        self.max_pairs = int(max_pairs)
        self.escape_speed = _validate.in_range("escape_speed", escape_speed, 0.0, np.inf)
        self._last: Pairs | None = None  # the last tick's pairs (None: no pair near)
        self._idle: LimitRows | None = None  # all padding: the rows when no pair is near
        pad = f"{self.name}:-"
        self._pad_labels = (pad,) * self.max_pairs
        self._labels = [[f"{self.name}:{p}" for p in row] for row in checker._pair_names]

    @property
    def last_distances(self) -> list[Distance]:
        """The pairs of the last tick's rows, closest first (at most `max_pairs`)."""
        if self._last is None:
            return []
        return self.checker.distance_list(self._last, self.max_pairs)

    @property
    def last_min_distance(self) -> float | None:
        """[m] the smallest distance of the last tick's pairs (None: no pair near)."""
        p = self._last
        return None if p is None or not p.order.size else float(p.W[p.order[0], 0])

    def clear(self) -> None:
        """No pair near this tick (`last_distances` empty)."""
        self._last = None

    def idle_rows(self, n: int) -> LimitRows:
        """The constant (read-only) all-padding rows for n = nv + 1 columns."""
        if self._idle is None or self._idle.G.shape[1] != n:
            G = np.zeros((self.max_pairs, n))
            h = np.full(self.max_pairs, INACTIVE)
            G.flags.writeable = h.flags.writeable = False
            self._idle = LimitRows(G, h, self._pad_labels)
        return self._idle

    def fill(self, kb: Vec, JT: Vec, n: int, G: Vec, h: Vec) -> tuple[str, ...]:
        """The rows of the checker's n candidate pairs (after `CollisionChecker.candidates`)
        into G (max_pairs, nv + 1) and h (max_pairs,): the narrow phase, then
        `kernel.collision_limit_rows`; returns the rows' labels."""
        pairs = self.checker._pairs(kb, JT, n, self.checker.d_influence)
        m = min(pairs.order.size, self.max_pairs)
        kernel.collision_limit_rows(
            pairs.W, pairs.rows, pairs.order, m, self.gain / self.dt, self.d_safe,
            self.escape_speed, INACTIVE, G, h,
        )  # fmt: skip
        self._last = pairs
        if not m:
            return self._pad_labels
        names, cand = self._labels, pairs.cand
        used = [names[cand[t, 0]][cand[t, 1]] for t in pairs.order[:m].tolist()]
        return (*used, *self._pad_labels[m:])

    def rows(self, state: ControlState) -> LimitRows:
        # narrow phase on the 2 max_pairs pairs with the smallest sphere bounds, keep max_pairs
        n = self.checker.candidates(state.model.JT, state.kb, state.q, 2 * self.max_pairs)
        if not n:  # the common case far from every obstacle: constant (read-only) rows
            self._last = None
            return self.idle_rows(state.n)
        G = np.empty((self.max_pairs, state.n))
        h = np.empty(self.max_pairs)
        labels = self.fill(state.kb, state.model.JT, n, G, h)
        if labels is self._pad_labels:  # no pair within influence after all
            return self.idle_rows(state.n)
        return LimitRows(G, h, labels)
