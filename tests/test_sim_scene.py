"""The MuJoCo scene: built from the problem file, consistent with rcmctl's kinematics,
servo-driven dynamics, line of sight, distances and bad settings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rcmctl.errors import SimError, UrdfError
from rcmctl.sim._mujoco import mujoco
from rcmctl.sim.scene import Scene, SceneConfig, ServoConfig
from rcmctl.sim.urdf import mujoco_urdf


@pytest.fixture(scope="module", params=["panda", "xarm7"])
def scene(request: pytest.FixtureRequest) -> Scene:
    return Scene.from_problem(request.param)


def test_scene_has_the_arm_joints_servos_scope_and_world(scene: Scene) -> None:
    m = scene.model
    names = [m.joint(int(j)).name for j in scene.joint_ids]
    assert names == scene.robot.joint_names
    # locked joints (panda fingers) are welded: only arm joints and their 2 servos each
    assert m.njnt == scene.robot.nv
    assert m.nu == 2 * scene.robot.nv
    assert m.opt.timestep == pytest.approx(1e-3)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "laparoscope") >= 0
    for site in ("trocar", "scope_base", "scope_camera"):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site) >= 0
    assert set(scene.obstacle_names) == {"table", "patient"}
    assert scene.robot_geoms.size > 0
    # the trocar marker sits at the problem's trocar
    np.testing.assert_allclose(scene.site_position("trocar"), scene.problem.p_trocar)


def test_scope_sites_and_camera_match_rcm_kinematics(scene: Scene) -> None:
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = scene.robot.random_configuration(rng)
        scene.set_q(q)
        state = scene.kin.state(q)
        np.testing.assert_allclose(scene.site_position("scope_base"), state.p_ee, atol=1e-9)
        np.testing.assert_allclose(scene.site_position("scope_camera"), state.p_cam, atol=1e-9)
        T = scene.camera_pose()
        np.testing.assert_allclose(T.rotation, state.R_cam_world, atol=1e-9)
        np.testing.assert_allclose(T.translation, state.p_cam, atol=1e-9)
        np.testing.assert_allclose(
            scene.robot.difference(q, scene.q()), np.zeros(scene.nv), atol=1e-12
        )
    scene.reset()


def test_anatomy_puts_tissue_at_the_working_distance(scene: Scene) -> None:
    an = scene.anatomy
    state = scene.kin.state(scene.q0)
    np.testing.assert_allclose(an.view_center, state.p_cam + 0.08 * state.optical_axis)
    assert an.tissue_z == pytest.approx(an.view_center[2])
    assert an.tissue_z < scene.problem.p_trocar[2]
    # image axes on the tissue: horizontal, orthonormal, aligned with the camera's x and y
    assert abs(an.image_x[2]) < 1e-12 and abs(an.image_y[2]) < 1e-12
    assert np.dot(an.image_x, an.image_y) == pytest.approx(0.0, abs=1e-12)
    assert np.dot(an.image_x, state.R_cam_world[:, 0]) > 0.5
    assert np.dot(an.image_y, state.R_cam_world[:, 1]) > 0.5


def test_servos_hold_q0_against_gravity(scene: Scene) -> None:
    scene.reset()
    for _ in range(1000):
        scene.step()
    assert np.max(np.abs(scene.robot.difference(scene.q0, scene.q()))) < 1e-6


def test_command_is_followed_by_the_dynamics_not_written(scene: Scene) -> None:
    """A 0.05 rad step on the 4th joint: not reached after one tick, reached within 0.3 s."""
    scene.reset()
    theta = scene.robot.angles(scene.q0)
    target = theta.copy()
    target[3] += 0.05
    scene.command(scene.robot.configuration(target), np.zeros(scene.nv))
    scene.step()
    first = scene.robot.angles(scene.q())[3] - theta[3]
    assert 0.0 <= first < 0.01 * 0.05
    for _ in range(299):
        scene.step()
    reached = scene.robot.angles(scene.q())[3] - theta[3]
    assert reached == pytest.approx(0.05, rel=0.03)
    scene.reset()


def test_servo_torque_is_clipped_to_the_urdf_effort(scene: Scene) -> None:
    scene.reset()
    theta = scene.robot.angles(scene.q0)
    target = theta + 0.5
    scene.command(scene.robot.configuration(target), np.zeros(scene.nv))
    scene.step()
    effort = np.asarray(scene.robot.model.effortLimit)
    torque = scene.data.qfrc_actuator[scene.dof_adr]
    assert np.all(np.abs(torque) <= effort + 1e-9)
    assert np.any(np.abs(torque) >= effort - 1e-6)  # saturated
    scene.reset()


def test_gains_follow_the_bandwidth_and_damping_ratio() -> None:
    fast = Scene.from_problem("panda", SceneConfig(servo=ServoConfig(bandwidth_hz=20.0)))
    slow = Scene.from_problem("panda", SceneConfig(servo=ServoConfig(bandwidth_hz=10.0)))
    np.testing.assert_allclose(fast.kp, 4.0 * slow.kp)
    np.testing.assert_allclose(fast.kv, 2.0 * slow.kv)
    # critically damped: kv^2 = 4 kp M_ii
    m_ii = fast.kp / (2 * np.pi * 20.0) ** 2
    np.testing.assert_allclose(fast.kv**2, 4.0 * fast.kp * m_ii)


def test_line_of_sight_is_blocked_by_an_instrument(scene: Scene) -> None:
    scene.reset()
    an = scene.anatomy
    target = an.view_center + 0.01 * an.image_x
    scene.set_instrument(0, target)
    scene.set_instrument(1, an.view_center - 0.028 * an.image_x + 0.03 * an.image_y)
    scene.forward_kinematics()
    own = int(scene.instrument_bodies[0])
    assert scene.line_of_sight(target, ignore_body=own)
    # instrument 1 halfway between the camera and the target
    eye = scene.camera_pose().translation
    scene.set_instrument(1, 0.5 * (eye + target))
    scene.forward_kinematics()
    assert not scene.line_of_sight(target, ignore_body=own)
    scene.reset()


def test_min_collision_distance_moves_with_the_obstacle(scene: Scene) -> None:
    scene.reset()
    d0, pair = scene.min_collision_distance()
    assert 0.0 < d0 < 1.0
    assert pair.endswith(("table", "patient"))
    g = scene.obstacle_geoms[scene.obstacle_names.index(pair.rsplit("-", 1)[1])]
    scene.model.geom_pos[g, 2] += 0.01  # raise the closest obstacle by 1 cm
    scene.forward_kinematics()
    d1, _ = scene.min_collision_distance()
    scene.model.geom_pos[g, 2] -= 0.01
    scene.forward_kinematics()
    assert d1 < d0 - 0.002
    assert d1 >= d0 - 0.01 - 1e-6


def test_bleeding_discs_show_and_hide(scene: Scene) -> None:
    scene.set_bleeding([[0.0, 0.0, 0.01], [0.01, 0.0, 0.005]])
    g = scene.blood_geoms
    assert scene.model.geom_size[g[0], 0] == pytest.approx(0.01)
    assert scene.model.geom_rgba[g[0], 3] == 1.0
    assert scene.model.geom_rgba[g[2], 3] == 0.0
    scene.set_bleeding(np.zeros((0, 3)))
    assert np.all(scene.model.geom_rgba[g, 3] == 0.0)


def test_bad_settings_raise_typed_errors_naming_the_value(scene: Scene) -> None:
    with pytest.raises(SimError, match="timestep.*0.5"):
        SceneConfig(timestep=0.5)
    with pytest.raises(SimError, match="bandwidth_hz.*-1"):
        ServoConfig(bandwidth_hz=-1.0)
    with pytest.raises(SimError, match="instrument index 5"):
        scene.set_instrument(5, [0.0, 0.0, 0.0])
    with pytest.raises(SimError, match="20 bleeding discs"):
        scene.set_bleeding(np.zeros((20, 3)))
    with pytest.raises(SimError, match="aspect ratio"):
        scene.render_intrinsics(320, 100)


def test_collision_mesh_mujoco_cannot_read_is_reported(tmp_path: Path) -> None:
    (tmp_path / "link.dae").write_text("<COLLADA/>")
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(
        '<robot name="a"><link name="base"><collision><geometry>'
        '<mesh filename="link.dae"/></geometry></collision></link></robot>'
    )
    with pytest.raises(SimError, match=r"link\.dae.*\.dae"):
        mujoco_urdf(urdf, [])
    urdf.write_text(
        '<robot name="a"><link name="base"><collision><geometry>'
        '<mesh filename="package://nowhere/x.stl"/></geometry></collision></link></robot>'
    )
    with pytest.raises(UrdfError, match="nowhere/x.stl"):
        mujoco_urdf(urdf, [tmp_path])
