"""LaparoscopeController in kinematic closed loop (dt = 1 ms, q integrated, no MuJoCo)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rcmctl import Problem
from rcmctl.control.controller import ControllerConfig, LaparoscopeController, Target
from rcmctl.control.limits.collision import CollisionChecker
from rcmctl.control.state import ControlState
from rcmctl.control.tasks import InsertionTask, OrientationTask, RcmTask
from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput
from rcmctl.kinematics.camera import project
from rcmctl.kinematics.rcm import RcmKinematics
from rcmctl.kinematics.robot import load_robot
from rcmctl.problem import Obstacle

ROBOTS = ["panda", "xarm7"]


@pytest.fixture(scope="module", params=ROBOTS)
def problem(request):
    return Problem.load(request.param)


def _start(problem, kin):
    q = problem.q0_configuration(kin.robot)
    lam = kin.lambda_at(q, np.asarray(problem.p_trocar)).lam
    return q, lam


def self_motion(kin, p_trocar, q0, lam0, direction, steps, h=0.01):
    """Walk the self-motion manifold that keeps the RCM, the optical axis and lambda."""
    state = ControlState(kin, q0, lam0)
    tasks = [
        RcmTask(p_trocar),
        OrientationTask(state.kinematics.R_cam_world, axis_only=True, max_speed=None),
        InsertionTask(lam0),
    ]
    q, lam = q0.copy(), lam0
    for _ in range(steps):
        s = ControlState(kin, q, lam)
        J = np.vstack([t.jacobian(s) for t in tasks])
        e = np.concatenate([t.error(s) for t in tasks])
        Jp = np.linalg.pinv(J)
        N = np.eye(J.shape[1]) - Jp @ J
        n = N @ direction
        n /= np.linalg.norm(n)
        xi = h * n + Jp @ e
        q = kin.robot.integrate(q, xi[:-1])
        lam = lam + xi[-1]
    for _ in range(20):  # polish onto the manifold
        s = ControlState(kin, q, lam)
        J = np.vstack([t.jacobian(s) for t in tasks])
        e = np.concatenate([t.error(s) for t in tasks])
        xi = np.linalg.pinv(J) @ e
        q = kin.robot.integrate(q, xi[:-1])
        lam = lam + xi[-1]
    return q, lam


def run(ctrl, q, lam, ticks, track=None, every=33):
    """Closed loop; returns final (q, lam), the per-tick diagnostics and configurations."""
    diags, qs = [], []
    for i in range(ticks):
        if track is not None and i % every == 0:
            tgt = track(i)
            if tgt is not None:
                ctrl.track(tgt, q, lam)
        cmd = ctrl.step(q, lam)
        assert np.all(np.isfinite(cmd.q_next)) and np.isfinite(cmd.lam_next)
        q, lam = cmd.q_next, cmd.lam_next
        diags.append(cmd.diagnostics)
        qs.append(q)
    return q, lam, diags, qs


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
def test_tracking_a_target_sequence_keeps_the_rcm_and_centres_each_target(problem, hierarchy):
    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, kinematics=kin)
    intr = problem.intrinsics()
    q, lam = _start(problem, kin)
    rcm_max = 0.0
    for pixel, depth in [((430.0, 300.0), 0.1), ((220.0, 170.0), None), ((360.0, 150.0), 0.12)]:
        r_w = None
        for i in range(1800):
            if i % 33 == 0:
                if r_w is None:
                    target = Target(pixel=pixel, depth=depth, stamp=0.0)
                else:  # camera-rate re-detection of the same world point, where it is now
                    px, z = project(r_w, kin.state(q).T_cam_world, intr)
                    target = Target(pixel=px, depth=z, stamp=i * 1e-3)
                res = ctrl.track(target, q, lam)
                if r_w is None:
                    r_w = res.r_world
            cmd = ctrl.step(q, lam)
            q, lam = cmd.q_next, cmd.lam_next
            assert not cmd.diagnostics.stopped, cmd.diagnostics.reason
            rcm_max = max(rcm_max, cmd.diagnostics.rcm_error)
            if hierarchy == "hqp":  # the QP keeps the joint limits at every tick
                assert kin.robot.limit_violations(q, tol=1e-9) == []
        d = cmd.diagnostics
        assert d.orientation_error < np.deg2rad(0.5)
        px, _ = project(r_w, kin.state(q).T_cam_world, intr)
        assert np.linalg.norm(px - intr.center) < 1.0
        assert kin.robot.limit_violations(q) == []
    assert rcm_max <= 1e-4


def _self_motion_target(problem, steps):
    """(kin, q0, lam0, p_trocar, q*): q* reached from q0 along the scope pose's self-motion."""
    kin = problem.kinematics()
    q0, lam0 = _start(problem, kin)
    p_t = np.asarray(problem.p_trocar)
    direction = np.zeros(kin.nv + 1)
    direction[0] = 1.0
    q_star, _ = self_motion(kin, p_t, q0, lam0, direction, steps=steps)
    return kin, q0, lam0, p_t, q_star


def test_initialize_reaches_q_star_with_the_scope_held(problem):
    kin, q0, lam0, _, q_star = _self_motion_target(problem, steps=40)
    assert kin.robot.limit_violations(q_star) == []
    assert np.linalg.norm(kin.robot.difference(q0, q_star)) > 0.2
    axis0 = kin.state(q0).optical_axis.copy()
    for hierarchy in ("hqp", "pinv"):
        ctrl = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, kinematics=kin)
        ctrl.initialize(q_star)
        q, lam, diags, qs = run(ctrl, q0, lam0, 2500)
        assert max(d.rcm_error for d in diags) <= 1e-4
        axis_change = max(
            np.arccos(np.clip(kin.state(x).optical_axis @ axis0, -1, 1)) for x in qs[::25]
        )
        assert axis_change <= np.deg2rad(0.1)
        assert np.linalg.norm(kin.robot.difference(q, q_star)) < 1e-3
        assert abs(lam - lam0) < 1e-6


def _limited_kinematics(problem, joint, bound):
    lo_hi = dict(problem.robot_spec["position_limits"])
    base = load_robot(problem.robot_spec["name"])
    i = base.joint_index(joint)
    lo, hi = base.lower[i], base.upper[i]
    lo_hi[joint] = (max(lo, bound[0]), min(hi, bound[1]))
    robot = load_robot(problem.robot_spec["name"], position_limits=lo_hi)
    return RcmKinematics(robot, problem.scope(robot))


def test_hqp_keeps_joint_limits_where_pinv_violates_them(problem):
    kin, q0, lam0, _, q_star = _self_motion_target(problem, steps=40)
    delta = kin.robot.angles(q_star) - kin.robot.angles(q0)
    j = int(np.argmax(np.abs(delta)))
    name = kin.robot.joint_names[j]
    mid = kin.robot.angles(q0)[j] + 0.5 * delta[j]
    bound = (-np.inf, mid) if delta[j] > 0 else (mid, np.inf)
    kin_lim = _limited_kinematics(problem, name, bound)
    robot = kin_lim.robot
    worst = {}
    for hierarchy in ("hqp", "pinv"):
        ctrl = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, kinematics=kin_lim)
        ctrl.initialize(q_star)
        _, _, diags, qs = run(ctrl, q0, lam0, 1500)
        worst[hierarchy] = max(
            max((robot.angles(x)[j] - robot.upper[j], robot.lower[j] - robot.angles(x)[j]))
            for x in qs
        )
        assert max(d.rcm_error for d in diags) <= 1e-4
    assert worst["hqp"] <= 1e-9  # never beyond the limit
    assert worst["pinv"] > 0.05  # the projection drives straight through it


def test_hqp_keeps_the_collision_distance_where_pinv_does_not(problem):
    kin, q0, lam0, p_t, q_star = _self_motion_target(problem, steps=80)
    # a ball just beyond where the elbow ends up at q*: the self-motion runs into it
    robot = kin.robot
    data = robot.model.createData()
    elbow = robot.model.getJointId(robot.joint_names[3])
    pin.forwardKinematics(robot.model, data, q0)
    p_start = data.oMi[elbow].translation.copy()
    pin.forwardKinematics(robot.model, data, q_star)
    p_end = data.oMi[elbow].translation.copy()
    ball = Obstacle("ball", "sphere", (0.04,), tuple(p_end + 0.3 * (p_end - p_start)))
    obstacles = (*problem.obstacles, ball)
    checker = CollisionChecker(robot, obstacles)
    d_safe = problem.limits["d_safe"]
    assert checker.min_distance(ControlState(kin, q0, lam0)) > d_safe + 0.005
    assert checker.min_distance(ControlState(kin, q_star, lam0)) < 0.0
    d_min = {}
    for hierarchy in ("hqp", "pinv"):
        ctrl = LaparoscopeController(
            kin,
            p_t,
            hierarchy=hierarchy,
            intrinsics=problem.intrinsics(),
            config=ControllerConfig(d_safe=d_safe),
            obstacles=obstacles,
            lambda_range=(problem.lambda_min, problem.lambda_max),
        )
        ctrl.initialize(q_star)
        _, _, diags, qs = run(ctrl, q0, lam0, 2000)
        d_min[hierarchy] = min(checker.min_distance(ControlState(kin, x, lam0)) for x in qs)
        assert max(d.rcm_error for d in diags) <= 1e-4
    assert d_min["hqp"] >= d_safe - 1e-6  # every tick
    assert d_min["pinv"] < d_safe  # the projection has no collision rows


def test_axial_regulation_moves_the_camera_toward_a_too_far_target():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    intr = problem.intrinsics()
    q, lam = _start(problem, kin)
    T = kin.state(q).T_cam_world
    target_w = T.act(np.array([0.0, 0.0, 0.12]))  # on the optical axis, 12 cm ahead
    dist0 = np.linalg.norm(target_w - kin.state(q).p_cam)

    def camera(i):
        px, z = project(target_w, kin.state(q_now[0]).T_cam_world, intr)
        return Target(pixel=px, depth=z, depth_error=0.5, stamp=i * 1e-3)  # "too far"

    q_now = [q]
    lam_start = lam
    for i in range(1500):
        if i % 33 == 0:
            ctrl.track(camera(i), q, lam)
        cmd = ctrl.step(q, lam)
        q, lam = cmd.q_next, cmd.lam_next
        q_now[0] = q
        assert cmd.diagnostics.rcm_error <= 1e-4
    dist1 = np.linalg.norm(target_w - kin.state(q).p_cam)
    assert lam < lam_start - 0.05  # deeper (smaller lambda)
    assert dist1 < dist0 - 0.01  # the camera came closer to the target


def test_bad_inputs_give_typed_errors_or_flagged_stops():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    q, lam = _start(problem, kin)
    with pytest.raises(NonFiniteInput):
        ctrl.step(np.full(kin.robot.nq, np.nan), lam)  # nothing finite seen yet
    with pytest.raises(InvalidShape, match="q"):
        ctrl.step(q[:-1], lam)
    with pytest.raises(InvalidShape, match="lam"):
        ctrl.step(q, np.array([lam, lam]))
    cmd = ctrl.step(q, lam)
    assert not cmd.diagnostics.stopped
    with pytest.raises(NonFiniteInput, match="target.pixel"):
        ctrl.track(Target(pixel=(np.nan, 10.0)), q, lam)
    with pytest.raises(InvalidShape, match="target.pixel"):
        ctrl.track(Target(pixel=(1.0, 2.0, 3.0)), q, lam)
    with pytest.raises(InvalidValue, match="target.depth"):
        ctrl.track(Target(pixel=(1.0, 2.0), depth=-1.0), q, lam)
    assert ctrl.mode == "hold"  # a rejected target changes nothing
    bad = q.copy()
    bad[2] = np.nan
    cmd = ctrl.step(bad, lam)
    assert cmd.diagnostics.stopped and "non-finite" in cmd.diagnostics.reason
    assert np.all(np.isfinite(cmd.q_next)) and np.all(cmd.qdot == 0.0)
    assert np.isfinite(cmd.diagnostics.rcm_error)
    cmd = ctrl.step(q, lam)  # latched
    assert cmd.diagnostics.stopped
    ctrl.reset()
    assert not ctrl.step(q, lam).diagnostics.stopped
    # trocar far from the shaft
    far = LaparoscopeController(kin, np.asarray(problem.p_trocar) + np.array([0.0, 0.05, 0.0]))
    cmd = far.step(q, lam)
    assert cmd.diagnostics.stopped and "RCM error" in cmd.diagnostics.reason
    assert np.all(np.isfinite(cmd.q_next)) and np.all(cmd.qdot == 0.0) and cmd.lam_dot == 0.0
    with pytest.raises(InvalidValue, match="hierarchy"):
        LaparoscopeController(kin, problem.p_trocar, hierarchy="ik")
    with pytest.raises(InvalidValue, match="intrinsics"):
        LaparoscopeController(kin, problem.p_trocar).track(Target(pixel=(1.0, 1.0)), q, lam)
    with pytest.raises(InvalidValue, match="lambda_range"):
        LaparoscopeController(kin, problem.p_trocar, lambda_range=(0.9, 0.2))
    with pytest.raises(InvalidValue, match="lam must be a number.*'abc'"):
        ctrl.step(q, "abc")
    with pytest.raises(InvalidValue, match="lam must be a number, got None"):
        ctrl.step(q, None)
    for stop in (np.nan, np.inf, 0.0):
        with pytest.raises(InvalidValue, match="rcm_stop"):
            LaparoscopeController(kin, problem.p_trocar, config=ControllerConfig(rcm_stop=stop))


def test_hold_mode_stays_put():
    problem = Problem.load("xarm7")
    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, hierarchy="hqp", kinematics=kin)
    q0, lam0 = _start(problem, kin)
    q, _, diags, _ = run(ctrl, q0, lam0, 300)
    assert np.linalg.norm(kin.robot.difference(q0, q)) < 1e-5  # only the 0.4 um RCM offset of q0
    assert diags[-1].mode == "hold" and diags[-1].residuals[0] < 1e-5
    assert ctrl.references is not None and ctrl.references.mode == "hold"


def test_reanchoring_the_orientation_reference_keeps_it_continuous():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    q, lam = _start(problem, kin)
    ctrl.track(Target(pixel=(420.0, 300.0), depth=0.1, stamp=0.0), q, lam)
    for _ in range(150):  # the reference is moving
        cmd = ctrl.step(q, lam)
        q, lam = cmd.q_next, cmd.lam_next
    gen = ctrl.reference_generator
    R_before = gen.R_anchor.copy()
    target_before = np.asarray(pin.exp3(gen.r_target)) @ gen.R_anchor
    state = gen.smoother.state
    ref_before = np.asarray(pin.exp3(state.position[-3:])) @ gen.R_anchor
    gen.reanchor_orientation()
    state_after = gen.smoother.state
    np.testing.assert_allclose(state_after.position[-3:], 0.0)
    np.testing.assert_allclose(state_after.velocity, state.velocity)
    np.testing.assert_allclose(gen.R_anchor, ref_before, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(pin.exp3(gen.r_target)) @ gen.R_anchor, target_before, atol=1e-12
    )
    assert not np.allclose(gen.R_anchor, R_before)
    for _ in range(600):  # and the loop goes on converging
        cmd = ctrl.step(q, lam)
        q, lam = cmd.q_next, cmd.lam_next
        assert cmd.diagnostics.rcm_error <= 1e-4
    assert cmd.diagnostics.orientation_error < np.deg2rad(0.5)


def test_bench_control_reports_ticks_without_the_reference_shaping():
    """`rcmctl bench control`: every solver gets a tick line (state update + tasks + limits
    + solve) and a whole-step line; the tick excludes exactly the reference shaping the
    controller timed, which PlaCo is given by the reference controller."""
    from rcmctl.bench.control import bench_control

    problem = Problem.load("panda")
    ctrl = LaparoscopeController.from_problem(problem, hierarchy="pinv")
    kin = ctrl.kinematics
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, np.asarray(problem.p_trocar)).lam
    ctrl.track(Target(pixel=(300.0, 200.0)), q0, lam0)
    d = ctrl.step(q0, lam0).diagnostics
    assert 0.0 < d.reference_time < d.step_time
    from rcmctl.bench.control import RATIO_GOALS, SCHEDULES

    lines = bench_control(problem, ticks=300)
    heads = [i for i, line in enumerate(lines) if line.startswith("schedule: ")]
    assert [lines[i][len("schedule: ") :] for i in heads] == list(SCHEDULES)
    names = ["pinv 2 levels", "pinv 3 levels", "hqp 2 levels", "hqp 3 levels"]
    for a, b in zip(heads, [*heads[1:], len(lines)], strict=True):  # each schedule's run
        part = lines[a + 1 : b]
        for name in names:  # tick, whole step, free vs limit-active
            assert sum(line.lstrip().startswith(name) for line in part) == 3, name
        assert sum(line.lstrip().startswith("PlaCo (hard RCM task)") for line in part) == 2
        assert sum(line.startswith("goal ") for line in part) == len(RATIO_GOALS) + len(names)


def test_safety_monitor_latches_and_holds_the_state():
    """Measurement faults (non-finite, jump) hold the last command while latched; state
    faults (RCM error, non-finite velocity) hold the measured state."""
    from rcmctl.control.safety import NON_FINITE_INPUT, SafetyMonitor, Stop

    problem = Problem.load("panda")
    kin = problem.kinematics()
    q, lam = _start(problem, kin)
    mon = SafetyMonitor(kin, problem.p_trocar, rcm_stop=2e-3)
    bad = q.copy()
    bad[0] = np.inf
    with pytest.raises(NonFiniteInput):
        mon.check_input(bad, lam)  # no finite input seen yet: nothing to hold
    state = mon.check_input(q, lam)
    assert isinstance(state, ControlState) and mon.rcm_error < 1e-3
    stop = mon.check_input(bad, lam)
    assert isinstance(stop, Stop) and stop.reason == NON_FINITE_INPUT
    np.testing.assert_array_equal(stop.q, q)  # nothing commanded yet: the last finite input
    q2 = kin.robot.integrate(q, np.full(kin.nv, 1e-4))
    held = mon.check_input(q2, lam)  # latched: a finite input is held, not admitted
    assert isinstance(held, Stop) and held.reason == NON_FINITE_INPUT
    np.testing.assert_array_equal(held.q, q)  # still what the stop held
    mon.clear_latch()
    assert isinstance(mon.check_input(q2, lam), ControlState)
    q_cmd = kin.robot.integrate(q2, np.full(kin.nv, 2e-4))
    mon.commanded(q_cmd, lam + 1e-4)
    stop = mon.check_input(bad, lam)
    np.testing.assert_array_equal(stop.q, q_cmd)  # the last command
    assert stop.lam == lam + 1e-4
    mon.reset()
    far = kin.robot.integrate(q, np.full(kin.nv, 0.01))
    stop = mon.check_input(far, lam)  # the first tick after reset: no jump check
    assert isinstance(stop, Stop) and "rcm_stop 2.000 mm" in stop.reason
    assert stop.rcm_error == pytest.approx(kin.rcm_error_norm(far, lam, problem.p_trocar))
    np.testing.assert_array_equal(stop.q, far)  # a state fault holds the measured state
    mon.reset()
    state = mon.check_input(q, lam)
    assert mon.check_velocity(state, np.zeros(kin.nv + 1)) is None
    stop = mon.check_velocity(state, np.full(kin.nv + 1, np.nan))
    assert isinstance(stop, Stop) and "non-finite velocity" in stop.reason
    assert mon.latched == stop.reason
    for bad_stop in (np.nan, -1.0):
        with pytest.raises(InvalidValue, match="rcm_stop"):
            SafetyMonitor(kin, problem.p_trocar, bad_stop)
    with pytest.raises(InvalidValue, match="jump_factor"):
        SafetyMonitor(kin, problem.p_trocar, 2e-3, jump_factor=0.0)


def test_a_jump_during_a_latched_state_fault_holds_the_last_command_not_the_glitch():
    """A latched RCM stop holds the measured state; a measurement that then jumps must
    not become what the stop holds (review finding)."""
    from rcmctl.control.safety import SafetyMonitor, Stop

    problem = Problem.load("panda")
    kin = problem.kinematics()
    q, lam = _start(problem, kin)
    mon = SafetyMonitor(kin, problem.p_trocar, rcm_stop=1e-6)  # any error latches
    far = kin.robot.integrate(q, np.full(kin.nv, 1e-4))
    mon.check_input(q, lam)
    q_cmd = kin.robot.integrate(q, np.full(kin.nv, 1e-5))
    mon.commanded(q_cmd, lam)
    stop = mon.check_input(far, lam)
    assert isinstance(stop, Stop) and "rcm_stop" in stop.reason
    glitch = far.copy()
    glitch[0] += 0.5  # far beyond 3 x the velocity limit in one tick
    held = mon.check_input(glitch, lam)
    assert isinstance(held, Stop) and "jump" in held.reason
    assert not np.array_equal(held.q, glitch)
    np.testing.assert_array_equal(held.q, q_cmd)
    q_cmd[0] += 1.0  # the caller changing its array later changes nothing held
    np.testing.assert_array_equal(mon.check_input(glitch, lam).q, held.q)


def test_a_jump_in_the_measurement_is_a_latched_stop_holding_the_last_command():
    """A measured q that moved further in one tick than jump_factor x the URDF velocity
    limits allow stops, naming the joint; the command is the last commanded configuration
    with zero velocity (not the glitched measurement); it stays latched, even when the
    measurement comes back, until initialize or reset; the first tick after reset is
    exempt."""
    problem = Problem.load("panda")
    kin = problem.kinematics()
    robot = kin.robot
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    q, lam = _start(problem, kin)
    for _ in range(5):
        cmd = ctrl.step(q, lam)
        q, lam = cmd.q_next, cmd.lam_next
    last = cmd
    limit = 3.0 * robot.velocity_limit[3] * ctrl.dt
    glitch = q.copy()
    glitch[3] += 1.5 * limit  # joint 4 only, beyond 3 x its velocity limit in one tick
    stop = ctrl.step(glitch, lam)
    d = stop.diagnostics
    assert d.stopped and "jumped" in d.reason and "panda_joint4" in d.reason
    np.testing.assert_array_equal(stop.q_next, last.q_next)  # the last command, not glitch
    assert stop.lam_next == last.lam_next and not stop.qdot.any() and stop.lam_dot == 0.0
    again = ctrl.step(q, lam)  # the measurement is back: still latched, still holding
    assert again.diagnostics.stopped and again.diagnostics.reason == d.reason
    np.testing.assert_array_equal(again.q_next, last.q_next)
    ctrl.initialize(q)  # leaving it: initialize (or reset)
    assert not ctrl.step(q, lam).diagnostics.stopped
    # just below the bound is motion, not a jump (joint 7 turns the scope about its own
    # axis, leaving the RCM point nearly in place)
    v7 = 3.0 * robot.velocity_limit[6] * ctrl.dt
    ok = q.copy()
    ok[6] += 0.9 * v7
    assert not ctrl.step(ok, lam).diagnostics.stopped
    ctrl.reset()  # the first tick after reset is exempt
    far = ok.copy()
    far[6] += 2.0 * v7
    assert not ctrl.step(far, lam).diagnostics.stopped
    # a non-finite tick in between: the next measurement may have moved two ticks' worth
    nan = far.copy()
    nan[0] = np.nan
    assert ctrl.step(nan, lam).diagnostics.stopped
    ctrl.initialize(far)
    two = far.copy()
    two[6] += 1.5 * v7
    assert not ctrl.step(two, lam).diagnostics.stopped
    two[6] += 1.5 * v7
    assert "jumped" in ctrl.step(two, lam).diagnostics.reason


def test_jump_factor_is_configurable():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    q, lam = _start(problem, kin)
    ctrl = LaparoscopeController.from_problem(
        problem, kinematics=kin, config=ControllerConfig(jump_factor=10.0)
    )
    ctrl.step(q, lam)
    moved = q.copy()
    moved[6] += 5.0 * kin.robot.velocity_limit[6] * ctrl.dt
    assert not ctrl.step(moved, lam).diagnostics.stopped
    with pytest.raises(InvalidValue, match="jump_factor"):
        LaparoscopeController.from_problem(
            problem, kinematics=kin, config=ControllerConfig(jump_factor=-1.0)
        )


def test_stop_command_holds_the_state_with_zero_velocity():
    from rcmctl.control.command import Command
    from rcmctl.control.safety import stop_command

    robot = load_robot("kinova")  # continuous joints: nq != nv
    q = robot.neutral()
    cmd = stop_command(
        q,
        0.4,
        robot.nv,
        mode="track",
        reason="why",
        rcm_error=1e-3,
        step_time=2e-6,
        lambda_target=0.5,
    )
    assert isinstance(cmd, Command) and cmd.q_next is not q
    np.testing.assert_array_equal(cmd.q_next, q)
    assert cmd.qdot.shape == (robot.nv,) and not cmd.qdot.any()
    assert (cmd.lam_next, cmd.lam_dot) == (0.4, 0.0)
    d = cmd.diagnostics
    assert d.stopped and d.reason == "why" and d.step_time == 2e-6 and d.mode == "track"
    assert d.lambda_target == 0.5 and d.rcm_error == 1e-3 and d.min_distance is None


def test_reference_generator_anchors_holds_and_streams_target_velocities():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    gen = ctrl.reference_generator
    q, lam = _start(problem, kin)
    assert gen.pending
    state = ControlState(kin, q, lam)
    gen.anchor(state, q)
    assert not gen.pending and gen.lambda_target == lam
    refs, fallback = gen.advance("hold")
    assert not fallback and refs.mode == "hold" and not refs.axis_only
    np.testing.assert_array_equal(refs.R_ref, state.kinematics.R_cam_world)
    assert refs.lambda_ref == lam and not refs.omega_ff.any()
    np.testing.assert_allclose(kin.robot.difference(q, refs.q_ref), 0.0, atol=1e-15)
    assert gen.advance("initialize")[0].axis_only  # initialize holds only the optical axis
    # two frames 0.1 s apart: lambda_target moves by k_d e_d, streamed with that rate
    gen.set_targets(0.0, None, 0.5)
    lt1 = gen.lambda_target
    assert lt1 == pytest.approx(lam + ctrl.config.k_d * 0.5)
    gen.set_targets(0.1, None, 0.5)
    assert gen._x_target_vel[-1] == pytest.approx((gen.lambda_target - lt1) / 0.1)
    gen.set_targets(None, None, 0.5)  # no stamp: no rate
    assert gen._x_target_vel[-1] == 0.0
    # a rotation target beyond REANCHOR_ANGLE from the anchor re-anchors first
    from rcmctl.control.references import REANCHOR_ANGLE

    R0 = gen.R_anchor.copy()
    gen.set_targets(0.2, np.asarray(pin.exp3(np.array([0.0, 0.0, 1.5]))) @ R0, None)
    np.testing.assert_allclose(gen.R_anchor, R0)  # |r| = 1.5 < REANCHOR_ANGLE: no re-anchor
    for _ in range(3000):  # the shaped r moves toward the target
        refs, _ = gen.advance("track")
    R_far = np.asarray(pin.exp3(np.array([0.0, 0.0, 2.5]))) @ R0
    gen.set_targets(0.3, R_far, None)  # |log(R_far R_anchor^T)| = 2.5 > REANCHOR_ANGLE
    np.testing.assert_allclose(gen.R_anchor, refs.R_ref, atol=1e-12)  # anchor = current R_ref
    assert np.linalg.norm(gen.r_target) < REANCHOR_ANGLE
    np.testing.assert_allclose(np.asarray(pin.exp3(gen.r_target)) @ gen.R_anchor, R_far, atol=1e-12)
    gen.request_anchor()
    assert gen.pending


def levels_task(ctrl, name):
    return next(
        t for level in ctrl.apply_references(ctrl.references) for t in level if t.name == name
    )


def test_apply_references_sets_the_tasks_and_returns_the_levels_of_the_mode():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    q, lam = _start(problem, kin)
    ctrl.step(q, lam)
    refs = ctrl.references
    names = [[t.name for t in level] for level in ctrl.apply_references(refs)]
    assert names == [["rcm", "orientation"], ["insertion"], ["posture"]]
    assert levels_task(ctrl, "insertion").lambda_target == refs.lambda_ref
    from dataclasses import replace as dc_replace

    init = ctrl.apply_references(dc_replace(refs, mode="initialize", axis_only=True))
    assert [[t.name for t in level] for level in init] == [
        ["rcm", "orientation", "insertion"],
        ["posture"],
    ]
    assert init[0][1].axis_only and init[0][1].n_rows == 2
    no_posture = LaparoscopeController.from_problem(
        problem, kinematics=kin, config=ControllerConfig(track_posture=False)
    )
    levels = no_posture.apply_references(dc_replace(refs, mode="track"))
    assert [[t.name for t in level] for level in levels] == [["rcm", "orientation"], ["insertion"]]
