"""PlaCo peer: the virtual prismatic joint reproduces p_rcm, and it holds the RCM."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rcmctl import LaparoscopeController, Problem, Target
from rcmctl.control.references import References
from rcmctl.errors import InvalidShape, NonFiniteInput

placo = pytest.importorskip("placo")

from rcmctl.peers.placo_rcm import RCM_FRAME, SLIDE_JOINT, PlacoRcmSolver  # noqa: E402
from tests.conftest import make_kinematics  # noqa: E402


@pytest.fixture(scope="module", params=["panda", "xarm7"])
def setup(request):
    problem = Problem.load(request.param)
    kin = problem.kinematics()
    peer = PlacoRcmSolver(
        kin, problem.p_trocar, lambda_range=(problem.lambda_min, problem.lambda_max)
    )
    return problem, kin, peer


def test_virtual_slide_frame_is_p_rcm(setup):
    problem, kin, peer = setup
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = kin.robot.random_configuration(rng)
        lam = rng.uniform(problem.lambda_min, problem.lambda_max)
        for n, x in zip(kin.robot.joint_names, kin.robot.angles(q), strict=True):
            peer.placo_robot.set_joint(n, float(x))
        peer.placo_robot.set_joint("rcm_slide", lam * kin.scope.length)
        peer.placo_robot.update_kinematics()
        T = peer.placo_robot.get_T_world_frame(RCM_FRAME)
        np.testing.assert_allclose(T[:3, 3], kin.state(q).p_rcm(lam), atol=1e-9)
        Tc = peer.placo_robot.get_T_world_frame("scope_camera")
        np.testing.assert_allclose(Tc[:3, :3], kin.state(q).R_cam_world, atol=1e-9)


def test_placo_tracks_the_controller_references_with_the_rcm_held(setup):
    problem, kin, peer = setup
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    q = problem.q0_configuration(kin.robot)
    lam = kin.lambda_at(q, np.asarray(problem.p_trocar)).lam
    qp, lp = q.copy(), lam
    ctrl.track(Target(pixel=(400.0, 290.0), depth=0.1), q, lam)
    for _ in range(1500):
        cmd = ctrl.step(q, lam)
        q, lam = cmd.q_next, cmd.lam_next
        pc = peer.step(qp, lp, ctrl.references)
        qp, lp = pc.q_next, pc.lam_next
        assert pc.diagnostics.rcm_error < 1e-4 and np.all(np.isfinite(pc.q_next))
    assert pc.diagnostics.orientation_error < np.deg2rad(1.0)


def _step_by_name(peer: PlacoRcmSolver, q, lam: float, refs: References):
    """The adapter's previous tick, joint by joint by name (the reference of the lean one)."""
    robot, pr = peer.robot, peer.placo_robot
    theta = robot.angles(q)
    for n, x in zip(robot.joint_names, theta, strict=True):
        pr.set_joint(n, float(x))
    pr.set_joint(SLIDE_JOINT, lam * peer.length)
    pr.update_kinematics()
    peer.orientation_task.R_world_frame = refs.R_ref
    peer.insertion_task.set_joint(SLIDE_JOINT, refs.lambda_ref * peer.length)
    q_ref = robot.angles(refs.q_ref)
    peer.posture_task.set_joints(
        {n: float(x) for n, x in zip(robot.joint_names, q_ref, strict=True)}
    )
    peer.solver.solve(True)
    theta_next = np.array([pr.get_joint(n) for n in robot.joint_names])
    lam_next = pr.get_joint(SLIDE_JOINT) / peer.length
    return robot.configuration(theta_next), (theta_next - theta) / peer.dt, lam_next


@pytest.mark.parametrize("name", ["panda", "xarm7", "kinova"])
def test_lean_step_matches_the_joint_by_name_step(name):
    """The state vector written and read in one array operation gives the commands of the
    joint-by-joint adapter (kinova: continuous joints, (cos, sin) in both state vectors),
    on a closed loop whose posture reference sweeps the joints and the orientation turns."""
    kin = make_kinematics(name, angle_deg=30.0 if name == "kinova" else 0.0)
    robot = kin.robot
    # mid-range joints; continuous joints at 2 rad (the sweep stays clear of the wrap at pi,
    # where the by-name reference's angle difference jumps by 2 pi)
    mid = 0.5 * (np.nan_to_num(robot.lower) + np.nan_to_num(robot.upper))
    theta0 = np.where(robot.continuous, 2.0, mid)
    q0 = robot.configuration(theta0)
    lam0 = 0.6
    p_trocar = kin.state(q0).p_rcm(lam0)
    lean, by_name = (PlacoRcmSolver(kin, p_trocar) for _ in range(2))
    R0 = kin.state(q0).R_cam_world
    qa, la = q0.copy(), lam0
    for i in range(300):
        s = 0.5 * np.sin(i * 2e-2)
        w = np.array([0.2, -0.1, 0.3]) * s
        R_ref = pin.exp3(w) @ R0
        refs = References("track", R_ref, False, lam0 - 0.1 * s, robot.configuration(theta0 + s))
        cmd = lean.step(qa, la, refs)
        q_b, qdot_b, lam_b = _step_by_name(by_name, qa, la, refs)  # the same input
        np.testing.assert_allclose(cmd.q_next, q_b, rtol=0, atol=1e-12)
        if not robot.continuous.any():  # the same floating-point operations: bit for bit
            np.testing.assert_array_equal(cmd.qdot, qdot_b)
        # a continuous joint's angle difference is taken two ways (atan2 of each angle vs
        # atan2 of the relative rotation): their rounding (a few 1e-16 rad) over dt
        np.testing.assert_allclose(cmd.qdot, qdot_b, rtol=0, atol=1e-14 / lean.dt)
        assert abs(cmd.lam_next - lam_b) <= 1e-12
        qa, la = cmd.q_next, cmd.lam_next
    assert not cmd.diagnostics.stopped


def test_lean_step_rejects_bad_inputs_before_placo_sees_them(setup):
    problem, kin, peer = setup
    q = problem.q0_configuration(kin.robot)
    refs = References("hold", kin.state(q).R_cam_world, False, 0.6, q)
    with pytest.raises(InvalidShape, match="q"):
        peer.step(q[:-1], 0.6, refs)
    bad = q.copy()
    bad[0] = np.nan
    with pytest.raises(NonFiniteInput):
        peer.step(bad, 0.6, refs)


def test_lean_velocity_wraps_continuous_joints():
    """A continuous joint crossing pi moves by the short angle, not by -2 pi."""
    kin = make_kinematics("kinova", angle_deg=30.0)
    robot = kin.robot
    peer = PlacoRcmSolver(kin, np.zeros(3))
    theta = np.where(robot.continuous, np.pi - 1e-3, 0.1)
    theta_next = np.where(robot.continuous, -np.pi + 1e-3, 0.1)
    qdot = peer._velocity(robot.configuration(theta), robot.configuration(theta_next))
    np.testing.assert_allclose(qdot[robot.continuous], 2e-3 / peer.dt, rtol=1e-9)
    np.testing.assert_allclose(qdot[~robot.continuous], 0.0, atol=1e-12)
