"""Limits G xi_dot <= h: rows against finite differences and their damper semantics."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from rcmctl.control.limits import (
    CollisionLimit,
    InsertionLimit,
    JointPositionLimit,
    VelocityLimit,
    active_rows,
    stack_limits,
)
from rcmctl.control.limits.collision import CollisionChecker
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidValue
from rcmctl.problem import Obstacle, Problem

from .conftest import make_kinematics, random_configurations


@pytest.fixture(scope="module")
def panda():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    return problem, kin


def test_collision_rows_match_distance_finite_differences(panda):
    _, kin = panda
    rng = np.random.default_rng(0)
    obstacles = [
        Obstacle("ball", "sphere", (0.08,), (0.45, 0.1, 0.45)),
        Obstacle("slab", "box", (0.6, 0.6, 0.05), (0.4, 0.0, 0.2), (0.1, 0.2, 0.0)),
        Obstacle("rod", "capsule", (0.03, 0.3), (0.3, -0.2, 0.5)),
    ]
    checker = CollisionChecker(kin.robot, obstacles)
    eps = 1e-6
    checked = 0
    for q in random_configurations(kin, 6, seed=1):
        state = ControlState(kin, q, 0.7)
        for d in checker.distances(state, all_pairs=True):
            if d.distance < 0.01:  # witness points of penetrating pairs are not smooth
                continue
            v = rng.normal(size=kin.nv + 1)
            dist = {}
            for sign in (1, -1):
                s = ControlState(kin, kin.robot.integrate(q, v[:-1], sign * eps), 0.7)
                dist[sign] = {x.pair: x.distance for x in checker.distances(s, all_pairs=True)}
            fd = (dist[1][d.pair] - dist[-1][d.pair]) / (2 * eps)
            assert (d.jacobian @ v)[0] == pytest.approx(fd, abs=1e-4 * (1 + abs(fd)))
            checked += 1
    assert checked > 50


@pytest.mark.parametrize("name", ["panda", "xarm7"])
def test_hull_distances_are_conservative_against_the_meshes(name):
    """The checker's convex hulls never report more distance than the URDF meshes."""
    import coal
    import pinocchio as pin

    problem = Problem.load(name)
    kin = problem.kinematics()
    checker = CollisionChecker(kin.robot, problem.obstacles)
    meshes = {g.name: g for g in kin.robot.collision_model.geometryObjects}
    checked = 0
    for q in random_configurations(kin, 8, seed=3):
        state = ControlState(kin, q, 0.7)
        for d in checker.distances(state, all_pairs=True):
            geom_name, obs_name = d.pair.split("|")
            g = meshes[geom_name]
            if not isinstance(g.geometry, coal.BVHModelBase) or d.distance <= 0:
                continue
            o = next(o for o in problem.obstacles if o.name == obs_name)
            M = state.pinocchio_data().oMi[g.parentJoint] * g.placement
            mesh_d = coal.distance(
                g.geometry,
                coal.Transform3s(M.rotation, M.translation),
                checker._obs_shapes[problem.obstacles.index(o)],
                coal.Transform3s(pin.rpy.rpyToMatrix(*o.rpy), np.asarray(o.position)),
                coal.DistanceRequest(),
                coal.DistanceResult(),
            )
            assert d.distance <= mesh_d + 1e-5  # GJK's tolerance
            checked += 1
    assert checked > 20


def test_broad_phase_keeps_every_pair_within_influence(panda):
    problem, kin = panda
    tilted = Obstacle("tilted", "box", (0.3, 0.2, 0.1), (0.4, -0.1, 0.45), (0.3, -0.2, 0.5))
    rod = Obstacle("rod", "cylinder", (0.03, 0.4), (0.3, 0.2, 0.6), (1.0, 0.0, 0.0))
    checker = CollisionChecker(kin.robot, (*problem.obstacles, tilted, rod), d_influence=0.1)
    within = 0
    for q in random_configurations(kin, 20, seed=5):
        state = ControlState(kin, q, 0.7)
        near = {d.pair for d in checker.distances(state)}
        for d in checker.distances(state, all_pairs=True):
            if d.distance <= 0.1:
                assert d.pair in near
                within += 1
    assert within > 10


def test_cached_broad_phase_never_skips_a_pair_within_influence(panda):
    """Small consecutive motions reuse the broad phase; no pair within d_influence is lost."""
    problem, kin = panda
    rng = np.random.default_rng(7)
    ball = Obstacle("ball", "sphere", (0.05,), (0.45, 0.15, 0.45))
    checker = CollisionChecker(kin.robot, (*problem.obstacles, ball), d_influence=0.05)
    q = problem.q0_configuration(kin.robot)
    v = rng.normal(size=kin.nv)
    reused = within = 0
    for i in range(400):
        if i % 50 == 0:
            v = 0.3 * rng.normal(size=kin.nv)  # [rad/s], 1 ms ticks
        q = kin.robot.integrate(q, v, 1e-3)
        state = ControlState(kin, q, 0.7)
        q_before = None if checker._q_broad is None else checker._q_broad.copy()
        near = {d.pair for d in checker.distances(state)}
        reused += q_before is not None and np.array_equal(checker._q_broad, q_before)
        for d in checker.distances(state, all_pairs=True):
            if d.distance <= 0.05:
                assert d.pair in near
                within += 1
    assert reused > 100  # the cache is actually used
    assert within > 50  # and pairs within influence were there to be lost


@pytest.mark.parametrize("attr", ["d_influence", "broad_margin"])
def test_checker_settings_changed_after_construction_reach_the_kernel(panda, attr):
    """The kernels read d_influence and broad_margin from the checker's packed block: a
    value set after construction (the broad phase already stored for the old one) gives
    the pairs of a checker built with it, and a bad value is refused, naming it."""
    problem, kin = panda
    ball = Obstacle("ball", "sphere", (0.05,), (0.45, 0.15, 0.45))
    obstacles = (*problem.obstacles, ball)
    kw = {"d_influence": 0.05, "broad_margin": 0.02}
    changed = {"d_influence": 0.3, "broad_margin": 0.0}
    checker = CollisionChecker(kin.robot, obstacles, **kw)
    fresh = CollisionChecker(kin.robot, obstacles, **{**kw, attr: changed[attr]})
    rng = np.random.default_rng(3)
    q = problem.q0_configuration(kin.robot)
    checker.distances(ControlState(kin, q, 0.7))  # the broad phase stored for the old value
    setattr(checker, attr, changed[attr])
    assert getattr(checker, attr) == changed[attr]
    seen = 0
    for _ in range(50):
        q = kin.robot.integrate(q, 0.3 * rng.normal(size=kin.nv), 0.01)
        state = ControlState(kin, q, 0.7)
        a = [(d.pair, d.distance) for d in checker.distances(state)]
        assert a == [(d.pair, d.distance) for d in fresh.distances(state)]
        seen += len(a)
    assert seen > 0
    with pytest.raises(InvalidValue, match=attr):
        setattr(checker, attr, -1.0)


def test_collision_limit_row_is_the_velocity_damper(panda):
    _, kin = panda
    q = problem_q0(panda)
    state = ControlState(kin, q, 0.7)
    ball = Obstacle(
        "ball", "sphere", (0.05,), tuple(state.kinematics.p_ee + np.array([0.0, 0.0, 0.12]))
    )
    checker = CollisionChecker(kin.robot, [ball], d_influence=0.2)
    lim = CollisionLimit(checker, d_safe=0.02, dt=1e-3, gain=0.5, max_pairs=4)
    rows = lim.rows(state)
    assert rows.size == 4
    ds = checker.distances(state)
    for i, d in enumerate(ds[:4]):
        np.testing.assert_allclose(rows.G[i], -d.jacobian[0])
        assert rows.h[i] == pytest.approx(max(0.5 * (d.distance - 0.02) / 1e-3, -0.05))


def problem_q0(panda):
    problem, kin = panda
    return problem.q0_configuration(kin.robot)


def test_joint_position_damper_never_crosses_the_bound():
    kin = make_kinematics("panda")
    robot = kin.robot
    lim = JointPositionLimit(robot, dt=1e-3, gain=0.5)
    theta = robot.angles(robot.neutral())
    theta[3] = robot.upper[3] - 0.01
    q = robot.configuration(theta)
    for _ in range(200):  # push joint 3 up as hard as the rows allow
        rows = lim.rows(ControlState(kin, q, 0.5))
        i = rows.labels.index("joint_position:panda_joint4:upper")
        v = np.zeros(robot.nv)
        v[3] = rows.h[i]
        q = robot.integrate(q, v, 1e-3)
        assert robot.angles(q)[3] <= robot.upper[3]
    assert robot.angles(q)[3] > robot.upper[3] - 1e-6


def test_violated_bounds_stay_feasible():
    kin = make_kinematics("panda")
    robot = kin.robot
    theta = robot.angles(robot.neutral())
    theta[0] = robot.upper[0] + 0.1
    state = ControlState(kin, robot.configuration(theta), 0.1)
    rows = stack_limits(
        [JointPositionLimit(robot, 1e-3), InsertionLimit(0.3, 0.9, robot.nv, 1e-3)], state
    )
    assert np.all(rows.h >= 0.0)  # xi_dot = 0 is always feasible
    xi = np.zeros(robot.nv + 1)
    xi[0] = 1.0
    assert "joint_position:panda_joint1:upper" in active_rows(rows, xi)


def test_velocity_and_insertion_rows():
    kin = make_kinematics("xarm7")
    robot = kin.robot
    state = ControlState(kin, robot.neutral(), 0.8)
    rows = VelocityLimit(robot, scale=0.5, lambda_rate=0.2).rows(state)
    n = robot.nv + 1
    assert rows.G.shape == (2 * n, n)
    np.testing.assert_allclose(rows.h[:n], np.append(0.5 * robot.velocity_limit, 0.2))
    ins = InsertionLimit(0.3, 0.9, robot.nv, dt=1e-3, gain=0.5).rows(state)
    np.testing.assert_allclose(ins.h, [0.5 * 0.1 / 1e-3, 0.5 * 0.5 / 1e-3])


def test_bad_limit_settings_raise():
    kin = make_kinematics("panda")
    with pytest.raises(InvalidValue, match="dt"):
        JointPositionLimit(kin.robot, dt=0.0)
    with pytest.raises(InvalidValue, match="joint_margin"):
        JointPositionLimit(kin.robot, dt=1e-3, margin=5.0)
    with pytest.raises(InvalidValue, match="lambda_min < lambda_max"):
        InsertionLimit(0.9, 0.3, 7, 1e-3)
    for bad in (-1.0, 0.0, float("nan"), float("inf"), "0.05", None):
        with pytest.raises(InvalidValue, match="d_influence"):
            CollisionChecker(kin.robot, [], d_influence=bad)  # type: ignore[arg-type]
    for bad in (-0.01, float("nan"), "x"):
        with pytest.raises(InvalidValue, match="broad_margin"):
            CollisionChecker(kin.robot, [], broad_margin=bad)  # type: ignore[arg-type]
    with pytest.raises(InvalidValue, match="exclude"):
        CollisionChecker(kin.robot, [], exclude=["nope"])


@pytest.mark.parametrize("name", ["panda", "mixed"])
def test_bound_rows_are_the_jacobians_of_their_coordinates(name, mixed_urdf):
    """Each row of the joint-position and insertion limits is d(bounded value)/d xi_dot:
    +d theta_i (upper) or -d theta_i (lower), +-d lambda; checked by central differences."""
    kin = make_kinematics(name, mixed_urdf)
    robot = kin.robot
    rng = np.random.default_rng(11)
    jl = JointPositionLimit(robot, dt=1e-3)
    il = InsertionLimit(0.3, 0.9, robot.nv, dt=1e-3)
    eps = 1e-6
    for q in random_configurations(kin, 3, seed=12):
        lam = 0.6
        d = rng.normal(size=robot.nv + 1)
        th_p = robot.angles(robot.integrate(q, d[:-1], eps))
        th_m = robot.angles(robot.integrate(q, d[:-1], -eps))
        fd = (th_p - th_m) / (2 * eps)
        rows = jl.rows(ControlState(kin, q, lam))
        m = jl.v_idx.size
        np.testing.assert_allclose(rows.G[:m] @ d, fd[jl.v_idx], atol=1e-6)
        np.testing.assert_allclose(rows.G[m:] @ d, -fd[jl.v_idx], atol=1e-6)
        ins = il.rows(ControlState(kin, q, lam))
        np.testing.assert_allclose(ins.G @ d, [d[-1], -d[-1]])


@pytest.mark.parametrize("name", ["panda", "xarm7", "mixed"])
def test_geometry_levers_bound_the_motion_of_every_sphere_centre(name, mixed_urdf):
    """|c_g(q2) - c_g(q1)| <= levers_g . |q2 (-) q1| for any two configurations within the
    limits: the bound that lets the broad and narrow phases be skipped is conservative
    (revolute, continuous and prismatic joints, strokes included)."""
    import coal
    import pinocchio as pin

    from rcmctl.control.limits.collision import _Geom, _levers

    kin = make_kinematics(name, mixed_urdf)
    robot = kin.robot
    model = robot.model
    rng = np.random.default_rng(3)
    geoms = [  # one sphere per joint, its centre offset in the joint frame
        _Geom(f"g{j}", j, pin.SE3(np.eye(3), rng.normal(scale=0.1, size=3)), coal.Sphere(0.01))
        for j in range(1, model.njoints)
    ]
    levers = _levers(robot, geoms)
    assert np.all(np.isfinite(levers)) and np.all(levers >= 0)
    data = model.createData()

    def centres(q):
        pin.forwardKinematics(model, data, q)
        return np.array([data.oMi[g.joint].act(g.center_joint) for g in geoms])

    qs = random_configurations(kin, 40, seed=21)
    tight = 0.0
    for q1, q2 in itertools.pairwise(qs):
        for scale in (1.0, 1e-3):  # far apart and one control tick apart
            q_b = pin.integrate(model, q1, scale * pin.difference(model, q1, q2))
            moved = np.linalg.norm(centres(q_b) - centres(q1), axis=1)
            bound = levers @ np.abs(pin.difference(model, q1, q_b))
            assert np.all(moved <= bound + 1e-12), (moved - bound).max()
            tight = max(tight, float(np.max(moved / np.maximum(bound, 1e-15))))
    assert tight > 0.3  # the bound is not vacuous


def test_narrow_phase_is_skipped_only_when_no_pair_can_be_within_influence(panda):
    """Along a sweep toward an obstacle, the cached path (no sphere bounds, no Coal call)
    is taken while the robot is far, and every tick's pairs equal a from-scratch check."""
    problem, kin = panda
    ball = Obstacle("ball", "sphere", (0.05,), (0.3, 0.3, 0.5))
    checker = CollisionChecker(kin.robot, (*problem.obstacles, ball), d_influence=0.05)
    reference = CollisionChecker(kin.robot, (*problem.obstacles, ball), d_influence=0.05)
    cached = 0  # ticks decided by the cached broad phase alone
    q = problem.q0_configuration(kin.robot)
    v = np.zeros(kin.nv)
    v[0] = 0.8  # [rad/s]: joint 1 swings the arm into the ball
    ticks = empty = 0
    for _ in range(800):
        q = kin.robot.integrate(q, v, 1e-3)
        state = ControlState(kin, q, 0.7)
        cached += checker.idle(state)
        fast = checker.distances(state)
        reference._q_broad = None  # no cache: broad and narrow phase from scratch
        full = reference.distances(state)
        assert [d.pair for d in fast] == [d.pair for d in full]
        np.testing.assert_allclose([d.distance for d in fast], [d.distance for d in full])
        ticks += 1
        empty += not full
    assert 100 < empty < ticks - 100  # far ticks and ticks with pairs within influence
    assert cached > 100  # and far ticks were decided without any bound or Coal call


@pytest.mark.parametrize("max_candidates", [None, 2, 16])
def test_candidates_hand_coal_every_pair_within_influence(panda, max_candidates):
    """`CollisionChecker.candidates` (broad phase, reuse test, sphere prefilter, box face
    planes in one kernel call) on a random walk near a box, a tilted box, a sphere, a
    capsule and a cylinder: `distances` calls Coal exactly for the candidates and returns
    pairs within d_influence only (Coal from scratch on every pair); below the cap every
    pair within d_influence is a candidate and is returned (the cap ranks the pairs that
    the bounds leave); no candidate at all means no pair within d_influence."""
    problem, kin = panda
    s = 0.15  # [m] away from q0's arm: about half the ticks have no pair for Coal
    obstacles = (
        *problem.obstacles,
        Obstacle("slab", "box", (0.6, 0.6, 0.05), (0.45 + s, 0.0, 0.25), (0.1, 0.2, 0.0)),
        Obstacle("tilted", "box", (0.3, 0.2, 0.1), (0.5 + s, -0.2 - s, 0.5), (0.3, -0.2, 0.5)),
        Obstacle("ball", "sphere", (0.05,), (0.45 + s, 0.15 + s, 0.45)),
        Obstacle("rod", "capsule", (0.03, 0.3), (0.3 + s, -0.35 - s, 0.6)),
        Obstacle("bar", "cylinder", (0.03, 0.4), (0.3 + s, 0.25 + s, 0.6), (1.0, 0.0, 0.0)),
    )
    d_inf = 0.02
    checker = CollisionChecker(kin.robot, obstacles, d_influence=d_inf, broad_margin=0.05)
    truth = CollisionChecker(kin.robot, obstacles, d_influence=d_inf, broad_margin=0.05)
    calls = 0

    def counting(fn):  # one pair's Coal distance (`CollisionChecker._coal` calls these)
        def call(*args):
            nonlocal calls
            calls += 1
            return fn(*args)

        return call

    checker._distance_fns = [[counting(fn) for fn in row] for row in checker._distance_fns]
    rng = np.random.default_rng(11)
    q = problem.q0_configuration(kin.robot)
    outcomes = {True: 0, False: 0}
    beyond_reuse = within = 0  # idle ticks the cached broad phase alone does not decide
    for i in range(600):
        if i % 40 == 0:
            v = 0.6 * rng.normal(size=kin.nv)  # [rad/s], 1 ms ticks: reuse and recompute
        if i % 150 == 0:
            q = kin.robot.integrate(q, 0.3 * rng.normal(size=kin.nv), 1.0)  # a jump
        q = kin.robot.integrate(q, v, 1e-3)
        q = np.clip(q, kin.robot.lower, kin.robot.upper)
        state = ControlState(kin, q, 0.7)
        near = {d.pair for d in truth.distances(state, all_pairs=True) if d.distance <= d_inf}
        within += len(near)
        cached = checker.idle(state)
        # (it stores the broad phase it computes: `distances` then reuses it, same pairs)
        n = checker.candidates(state.model.JT, state.kb, state.q, max_candidates)
        cand = {checker._pair_names[g][k] for g, k in checker._cand[:n].tolist()}
        q_broad, near_mask = checker._q_broad.copy(), checker._near.copy()
        calls = 0
        ds = checker.distances(state, max_candidates=max_candidates)
        assert calls == n, i
        assert {d.pair for d in ds} <= cand
        assert {d.pair for d in ds} <= near, i
        if max_candidates is None or n < max_candidates:  # the cap cut no pair
            assert near <= cand, (i, near - cand)
            assert {d.pair for d in ds} == near, i
        if not n:
            assert ds == [] and not near
        beyond_reuse += not n and not cached
        outcomes[not n] += 1
        np.testing.assert_array_equal(q_broad, checker._q_broad)
        np.testing.assert_array_equal(near_mask, checker._near)
    assert outcomes[True] > 50 and outcomes[False] > 50, outcomes
    assert beyond_reuse > 100
    assert within > 20  # pairs within influence were there to be lost
