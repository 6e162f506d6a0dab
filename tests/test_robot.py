"""load_robot: bundled names, URDF paths, locked joints, limits, configuration checks, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rcmctl import BUNDLED, Laparoscope, load_robot
from rcmctl.errors import (
    FrameNotFound,
    InvalidShape,
    InvalidValue,
    JointNotFound,
    NonFiniteInput,
    UnknownRobot,
    UrdfError,
)
from rcmctl.kinematics.robot import example_robot_data_share

from .conftest import BUNDLED_NAMES


@pytest.mark.parametrize(
    ("name", "nq", "nv"), [("panda", 7, 7), ("xarm7", 7, 7), ("ur5", 6, 6), ("kinova", 9, 6)]
)
def test_bundled_robots_load_with_arm_joints_only(name: str, nq: int, nv: int) -> None:
    robot = load_robot(name)
    assert (robot.nq, robot.nv) == (nq, nv)
    assert len(robot.joint_names) == nv
    assert not any("finger" in j for j in robot.joint_names)
    assert robot.model.existFrame(robot.default_mount_frame)
    assert np.all(robot.velocity_limit > 0)


def test_every_robot_the_tests_use_is_bundled() -> None:
    assert set(BUNDLED_NAMES) <= set(BUNDLED)


def test_panda_limits_come_from_the_urdf() -> None:
    robot = load_robot("panda")
    i = robot.joint_index("panda_joint4")
    assert robot.lower[i] == pytest.approx(-3.0718)
    assert robot.upper[i] == pytest.approx(-0.0698)
    assert robot.velocity_limit[i] == pytest.approx(2.175)


def test_limit_and_velocity_overrides() -> None:
    robot = load_robot(
        "panda",
        position_limits={"panda_joint1": (-1.0, 1.5)},
        velocity_limits={"panda_joint7": 1.0},
    )
    assert (robot.lower[0], robot.upper[0]) == (-1.0, 1.5)
    assert robot.velocity_limit[6] == 1.0
    assert robot.model.upperPositionLimit[0] == 1.5  # kept in sync for pinocchio users
    with pytest.raises(JointNotFound, match="'nope'.*panda_joint1"):
        load_robot("panda", velocity_limits={"nope": 1.0})
    with pytest.raises(InvalidValue, match="lower < upper"):
        load_robot("panda", position_limits={"panda_joint1": (1.0, -1.0)})


def test_kinova_continuous_joints_have_no_position_limits() -> None:
    robot = load_robot("kinova")
    assert robot.continuous.tolist() == [True, False, False, True, False, True]
    assert np.all(np.isinf(robot.lower[robot.continuous]))
    angles = np.array([3.0, 2.0, 3.0, -3.1, 2.5, 0.4])
    q = robot.configuration(angles)
    assert q.shape == (9,)
    np.testing.assert_allclose(robot.angles(q), angles, atol=1e-12)
    assert robot.limit_violations(q) == []


def test_out_of_limit_q_is_reported_not_clipped() -> None:
    robot = load_robot("panda")
    angles = robot.angles(robot.neutral())
    angles[3] = 0.2  # above the upper limit -0.0698
    q = robot.configuration(angles)
    viol = robot.limit_violations(q)
    assert [v.joint for v in viol] == ["panda_joint4"]
    assert "panda_joint4 = 0.2 outside" in str(viol[0])
    assert robot.check_q(q)[3] == 0.2  # validated, unchanged


def test_check_q_copies_and_validates() -> None:
    robot = load_robot("panda")
    q = robot.neutral()
    out = robot.check_q(q)
    q[0] = 5.0
    assert out[0] != 5.0
    with pytest.raises(InvalidShape, match=r"expected shape \(7,\), got \(8,\)"):
        robot.check_q(np.zeros(8))
    with pytest.raises(NonFiniteInput, match="nan"):
        robot.check_q([0, 0, 0, np.nan, 0, 0, 0])
    kinova = load_robot("kinova")
    bad = kinova.neutral()
    bad[0] = 2.0  # (cos, sin) pair no longer unit
    with pytest.raises(InvalidValue, match=r"q\[0:2\].*unit \(cos, sin\)"):
        kinova.check_q(bad)


def test_integrate_stays_on_the_manifold_for_continuous_joints() -> None:
    robot = load_robot("kinova")
    q = robot.neutral()
    v = np.full(robot.nv, 0.3)
    q1 = robot.integrate(q, v, dt=2.0)
    np.testing.assert_allclose(robot.difference(q, q1), 0.6 * np.ones(robot.nv), atol=1e-12)
    np.testing.assert_allclose(np.hypot(q1[0], q1[1]), 1.0, atol=1e-15)


def test_urdf_path_and_package_uri(tmp_path: Path) -> None:
    share = example_robot_data_share()
    src = share / "example-robot-data/robots/panda_description/urdf/panda.urdf"
    copy = tmp_path / "my_panda.urdf"
    copy.write_text(src.read_text())
    robot = load_robot(copy, locked_joints=["panda_finger_joint1", "panda_finger_joint2"])
    assert robot.name == "my_panda" and robot.nv == 7
    # package://example-robot-data/... meshes resolve through the wheel's share dir
    assert robot.collision_model.ngeoms > 0


def test_locked_joint_positions() -> None:
    robot = load_robot(
        "panda",
        locked_joints=["panda_joint7", "panda_finger_joint1", "panda_finger_joint2"],
        locked_positions={"panda_joint7": 0.5},
    )
    assert robot.nv == 6 and "panda_joint7" not in robot.joint_names
    with pytest.raises(JointNotFound, match="'panda_joint9'.*available joints: panda_joint1"):
        load_robot("panda", locked_joints=["panda_joint9"])


def test_missing_urdf_path_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "robot.urdf"
    with pytest.raises(UrdfError, match="URDF file not found.*nowhere/robot.urdf"):
        load_robot(missing)


def test_malformed_urdf_names_the_file(tmp_path: Path) -> None:
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot>")
    with pytest.raises(UrdfError, match="broken.urdf"):
        load_robot(bad)


def test_unknown_bundled_name_lists_the_names() -> None:
    with pytest.raises(UnknownRobot, match="'pandaa'.*kinova, panda, ur5, xarm7"):
        load_robot("pandaa")


def test_unknown_frame_lists_available_frames() -> None:
    robot = load_robot("panda")
    with pytest.raises(FrameNotFound, match="'flange'.*panda_link8"):
        Laparoscope("flange", 0.3).attach(robot)


def test_scope_validation() -> None:
    with pytest.raises(InvalidValue, match="length must be > 0.*-0.1"):
        Laparoscope("panda_link8", -0.1)
    with pytest.raises(InvalidValue, match="angle"):
        Laparoscope("panda_link8", 0.3, angle=2.0)


SO100 = "example-robot-data/robots/so_arm_description/urdf/so100.urdf"


def test_a_link_and_a_joint_sharing_a_name_load_lock_and_resolve_to_the_link() -> None:
    """SO-100's link and joint are both called 'gripper': pinocchio's getFrameId and
    buildReducedModel refuse such a name ("Several frames match the filter"), which
    reached the CLI as an internal error. The link's frame is taken; names stay as they
    are, in the full model and in the reduced one."""
    import pinocchio as pin

    from rcmctl.control.state import ControlState
    from rcmctl.kinematics.rcm import RcmKinematics

    path = example_robot_data_share() / SO100
    robot = load_robot(path)
    fid = robot.frame_id("gripper")
    assert robot.model.frames[fid].type == pin.FrameType.BODY
    locked = load_robot(path, locked_joints=["gripper"])
    assert locked.nv == robot.nv - 1
    names = [f.name for f in locked.model.frames]
    assert "gripper" in names and not any("\x00" in n for n in names)
    assert locked.model.frames[locked.frame_id("gripper")].type == pin.FrameType.BODY
    # the clamp frame by that name, and a task's frame query at a state
    kin = RcmKinematics(robot, Laparoscope.from_xyz_rpy("gripper", 0.2))
    q = robot.neutral()
    pose = ControlState(kin, q, 0.5).frame_pose("gripper")
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    assert pose.isApprox(data.oMf[fid])


def test_solve_init_on_a_urdf_whose_link_and_joint_share_a_name(capsys) -> None:
    from rcmctl.cli import EXIT_BAD_INPUT, main

    path = str(example_robot_data_share() / SO100)
    assert main(["solve-init", "--urdf", path, "--mount-frame", "gripper"]) == 0
    capsys.readouterr()
    argv = ["solve-init", "--urdf", path, "--mount-frame", "wrist", "--locked-joint", "gripper"]
    assert main(argv) == EXIT_BAD_INPUT  # 5 joints left: too few, said plainly
    err = capsys.readouterr().err
    assert "has 5 joints" in err and "internal error" not in err
    assert main(["solve-init", "--urdf", path]) == EXIT_BAD_INPUT
    assert "--mount-frame" in capsys.readouterr().err
