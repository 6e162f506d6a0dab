"""PlaCo peer: the virtual prismatic joint reproduces p_rcm, and it holds the RCM."""

from __future__ import annotations

import numpy as np
import pytest

from rcmctl import LaparoscopeController, Problem, Target

placo = pytest.importorskip("placo")

from rcmctl.peers.placo_rcm import RCM_FRAME, PlacoRcmSolver  # noqa: E402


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
