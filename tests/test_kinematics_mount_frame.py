"""A frame name that is not a str (a robot loaded from a URDF path has
`default_mount_frame` None) is the project's `InvalidValue`, naming the value, from
`find_frame` and from the public constructors that reach it (`Laparoscope`,
`RcmKinematics`), never pinocchio's Boost.Python.ArgumentError."""

from __future__ import annotations

import pytest

from rcmctl import Laparoscope, RcmKinematics, load_robot
from rcmctl.errors import FrameNotFound, InvalidValue
from rcmctl.kinematics.robot import example_robot_data_share, find_frame

UR10 = "example-robot-data/robots/ur_description/urdf/ur10_robot.urdf"


@pytest.fixture(scope="module")
def ur10():
    return load_robot(example_robot_data_share() / UR10)


@pytest.mark.parametrize("name", [None, 3])
def test_find_frame_refuses_a_name_that_is_not_a_str(ur10, name) -> None:
    with pytest.raises(InvalidValue, match=rf"expected a str .*got {name!r}"):
        find_frame(ur10.model, name)
    with pytest.raises(InvalidValue, match=repr(name)):
        ur10.frame_id(name)


def test_find_frame_str_names_as_before(ur10) -> None:
    assert find_frame(ur10.model, "tool0") == ur10.model.getFrameId("tool0")
    assert find_frame(ur10.model, "no_such_frame") is None
    with pytest.raises(FrameNotFound):
        ur10.frame_id("no_such_frame")


def test_laparoscope_refuses_a_mount_frame_that_is_not_a_str(ur10) -> None:
    assert ur10.default_mount_frame is None  # not bundled: no default flange
    with pytest.raises(InvalidValue, match=r"mount_frame: expected a frame name .*got None"):
        Laparoscope(ur10.default_mount_frame, length=0.35)
    with pytest.raises(InvalidValue, match="got None"):
        Laparoscope.from_xyz_rpy(None, 0.35)


def test_rcm_kinematics_on_a_urdf_path_with_its_tip_link(ur10) -> None:
    kin = RcmKinematics(ur10, Laparoscope("tool0", length=0.35))
    assert kin.scope.mount_frame == "tool0"
