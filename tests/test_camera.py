"""Pinhole camera: project/backproject round trips, field of view, bad input."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmctl.errors import InvalidShape, InvalidValue, PointBehindCamera
from rcmctl.kinematics.camera import Intrinsics, backproject, pixel_ray, project

INTR = Intrinsics.from_fov(640, 480, 70.0)


def _pose(seed: int) -> pin.SE3:
    rng = np.random.default_rng(seed)
    return pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    u=st.floats(0.0, 640.0),
    v=st.floats(0.0, 480.0),
    depth=st.floats(0.01, 5.0),
)
def test_backproject_then_project_round_trip(seed: int, u: float, v: float, depth: float) -> None:
    T = _pose(seed)
    p_w = backproject([u, v], depth, T, INTR)
    pixel, z = project(p_w, T, INTR)
    np.testing.assert_allclose(pixel, [u, v], atol=1e-7)
    assert z == pytest.approx(depth, rel=1e-10)


def test_opencv_convention_axes() -> None:
    T = pin.SE3.Identity()
    # +x is right (u grows), +y is down (v grows), optical axis +z hits the principal point
    assert project([0, 0, 1.0], T, INTR)[0] == pytest.approx(INTR.center)
    assert project([0.1, 0, 1.0], T, INTR)[0][0] > INTR.cx
    assert project([0, 0.1, 1.0], T, INTR)[0][1] > INTR.cy
    M = T.homogeneous
    np.testing.assert_allclose(
        project([0.1, 0.2, 1.0], M, INTR)[0], project([0.1, 0.2, 1.0], T, INTR)[0]
    )


def test_from_fov_focal_length() -> None:
    intr = Intrinsics.from_fov(640, 480, 90.0)
    assert intr.fx == pytest.approx(320.0)
    # the image border is at 45 deg
    assert pixel_ray([640, 240], intr)[0] == pytest.approx(1.0)


def test_bad_inputs() -> None:
    with pytest.raises(PointBehindCamera, match="behind the camera"):
        project([0, 0, -1.0], pin.SE3.Identity(), INTR)
    with pytest.raises(InvalidValue, match="depth must be > 0.*-1"):
        backproject([1, 2], -1.0, pin.SE3.Identity(), INTR)
    with pytest.raises(InvalidShape, match="T_cam_world"):
        project([0, 0, 1.0], np.eye(3), INTR)
    with pytest.raises(InvalidShape, match="pixel"):
        backproject([1, 2, 3], 1.0, pin.SE3.Identity(), INTR)
    with pytest.raises(InvalidValue, match="fx must be > 0"):
        Intrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(InvalidValue, match="hfov_deg"):
        Intrinsics.from_fov(640, 480, 190.0)
