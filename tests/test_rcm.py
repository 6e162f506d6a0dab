"""RcmKinematics: the virtual-axis RCM point, its Jacobian and the shaft axis, against
central finite differences and by construction."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rcmctl import RcmKinematics
from rcmctl.errors import InvalidShape, NonFiniteInput

from .conftest import make_kinematics, random_configurations

EPS = 1e-6


def fd_jacobian(kin: RcmKinematics, f, q: np.ndarray) -> np.ndarray:
    """Central differences of f(q) along each tangent direction (q integrated on the manifold)."""
    cols = []
    for i in range(kin.nv):
        dv = np.zeros(kin.nv)
        dv[i] = EPS
        cols.append((f(kin.robot.integrate(q, dv)) - f(kin.robot.integrate(q, -dv))) / (2 * EPS))
    return np.stack(cols, axis=1)


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b))))


def test_rcm_jacobian_matches_finite_differences(kin: RcmKinematics) -> None:
    rng = np.random.default_rng(1)
    for q in random_configurations(kin, 8, seed=2):
        lam = float(rng.uniform(-0.2, 1.2))
        J = kin.jacobian(q, lam)
        assert J.shape == (3, kin.nv + 1)
        J_fd = np.empty_like(J)
        J_fd[:, :-1] = fd_jacobian(kin, lambda x, lam=lam: kin.p_rcm(x, lam), q)
        J_fd[:, -1] = (kin.p_rcm(q, lam + EPS) - kin.p_rcm(q, lam - EPS)) / (2 * EPS)
        assert rel_err(J, J_fd) <= 1e-6


def test_axis_jacobian_matches_finite_differences(kin: RcmKinematics) -> None:
    for q in random_configurations(kin, 8, seed=3):
        J_u = kin.axis_jacobian(q)
        assert J_u.shape == (3, kin.nv)
        assert rel_err(J_u, fd_jacobian(kin, kin.axis, q)) <= 1e-6


def test_axis_is_unit_and_along_the_shaft(kin: RcmKinematics) -> None:
    for q in random_configurations(kin, 4, seed=4):
        s = kin.state(q)
        assert np.linalg.norm(s.u) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(s.p_cam - s.p_ee, kin.scope.length * s.u, atol=1e-12)


def test_camera_frame_tilted_by_scope_angle(kin: RcmKinematics) -> None:
    q = random_configurations(kin, 1, seed=5)[0]
    s = kin.state(q)
    cos_angle = float(s.optical_axis @ s.u)
    assert cos_angle == pytest.approx(np.cos(kin.scope.angle), abs=1e-12)
    np.testing.assert_allclose(s.R_cam_world.T @ s.R_cam_world, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(kin.camera_pose(q).translation, s.p_cam, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), lam=st.floats(-0.5, 1.5))
def test_lambda_at_recovers_lambda_of_shaft_point(seed: int, lam: float) -> None:
    kin = _panda()
    q = random_configurations(kin, 1, seed)[0]
    point = kin.p_rcm(q, lam)
    at = kin.lambda_at(q, point)
    assert at.lam == pytest.approx(lam, abs=1e-9)
    assert at.distance == pytest.approx(0.0, abs=1e-9)
    assert at.insertion_depth == pytest.approx((1 - lam) * kin.scope.length, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_p_rcm_endpoints_are_shaft_base_and_optical_centre(seed: int) -> None:
    kin = _panda()
    q = random_configurations(kin, 1, seed)[0]
    np.testing.assert_allclose(kin.p_rcm(q, 0.0), kin.p_ee(q), atol=1e-15)
    np.testing.assert_allclose(kin.p_rcm(q, 1.0), kin.p_cam(q), atol=1e-15)


def test_lambda_at_reports_distance_of_an_off_axis_trocar() -> None:
    kin = _panda()
    q = kin.robot.neutral()
    s = kin.state(q)
    normal = np.cross(s.u, [1.0, 0.0, 0.0])
    normal /= np.linalg.norm(normal)
    at = kin.lambda_at(q, s.p_rcm(0.6) + 0.004 * normal)
    assert at.lam == pytest.approx(0.6, abs=1e-12)
    assert at.distance == pytest.approx(0.004, abs=1e-12)
    err = kin.rcm_error(q, 0.6, s.p_rcm(0.6) + 0.004 * normal)
    np.testing.assert_allclose(err, 0.004 * normal, atol=1e-12)


def test_bad_q_and_lambda_raise_typed_errors() -> None:
    kin = _panda()
    with pytest.raises(InvalidShape, match=r"q: expected shape \(7,\), got \(6,\)"):
        kin.jacobian(np.zeros(6), 0.5)
    q = kin.robot.neutral()
    q[2] = np.nan
    with pytest.raises(NonFiniteInput, match="q must be finite"):
        kin.p_rcm(q, 0.5)
    with pytest.raises(NonFiniteInput, match="lam"):
        kin.jacobian(kin.robot.neutral(), float("inf"))
    with pytest.raises(InvalidShape, match="p_trocar"):
        kin.lambda_at(kin.robot.neutral(), [0.0, 1.0])


_PANDA: list[RcmKinematics] = []


def _panda() -> RcmKinematics:
    if not _PANDA:
        _PANDA.append(make_kinematics("panda"))
    return _PANDA[0]


def test_rcm_error_norm_is_the_norm_of_the_rcm_error() -> None:
    from rcmctl.kinematics.rcm import rcm_error_norm

    kin = make_kinematics("panda")
    for q in random_configurations(kin, 3, seed=11):
        p_t = np.array([0.4, 0.1, 0.3])
        e = kin.rcm_error(q, 0.6, p_t)
        assert kin.rcm_error_norm(q, 0.6, p_t) == pytest.approx(np.linalg.norm(e), rel=1e-15)
        assert rcm_error_norm(p_t, kin.p_rcm(q, 0.6)) == kin.rcm_error_norm(q, 0.6, p_t)
    with pytest.raises(InvalidShape, match="p_trocar"):
        kin.rcm_error_norm(q, 0.6, [0.0, 0.0])


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    st.floats(1e-9, 3.0),
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
)
def test_rotation_angle_is_the_angle_of_the_relative_rotation(axis, angle, base) -> None:
    import pinocchio as pin

    from rcmctl.kinematics.rotation import axis_angle, orientation_angle, rotation_angle

    a = np.asarray(axis)
    if np.linalg.norm(a) < 1e-3:
        a = np.array([0.0, 0.0, 1.0])
    w = angle * a / np.linalg.norm(a)
    R = np.asarray(pin.exp3(np.asarray(base)))
    R_goal = np.asarray(pin.exp3(w)) @ R  # world-frame rotation by w takes R to R_goal
    assert rotation_angle(R, R_goal) == pytest.approx(angle, rel=1e-9, abs=1e-15)
    assert orientation_angle(R, R_goal) == rotation_angle(R, R_goal)
    assert orientation_angle(R, R_goal, axis_only=True) == axis_angle(R[:, 2], R_goal[:, 2])
    assert 0.0 <= axis_angle(R[:, 2], R_goal[:, 2]) <= rotation_angle(R, R_goal) + 1e-12


def test_rotation_angles_keep_their_digits_near_zero() -> None:
    """The arccos forms read a 1e-8 rad rotation as 0; the rotation vector and atan2 do not."""
    import pinocchio as pin

    from rcmctl.kinematics.rotation import axis_angle, rotation_angle

    w = np.array([1e-8, 0.0, 0.0])
    R_goal = np.asarray(pin.exp3(w))
    trace = float(np.arccos(np.clip((np.trace(R_goal) - 1) / 2, -1, 1)))
    dot = float(np.arccos(np.clip(R_goal[:, 2] @ np.array([0.0, 0.0, 1.0]), -1, 1)))
    assert trace == 0.0 and dot == 0.0
    assert rotation_angle(np.eye(3), R_goal) == pytest.approx(1e-8, rel=1e-9)
    assert axis_angle(np.array([0.0, 0.0, 1.0]), R_goal[:, 2]) == pytest.approx(1e-8, rel=1e-9)


def test_numerical_rank_counts_singular_values_above_the_relative_cutoff() -> None:
    from rcmctl.kinematics.tolerances import GRAM_RANK_RTOL, numerical_rank

    assert numerical_rank(np.array([2.0, 1.0, 1e-15]), GRAM_RANK_RTOL) == 2
    # relative to max(1, s_max): tiny matrices are not declared full rank on noise
    assert numerical_rank(np.array([1e-8, 1e-9]), GRAM_RANK_RTOL) == 0
    assert numerical_rank(np.array([1e3, 1e-5]), GRAM_RANK_RTOL) == 1
    assert numerical_rank(np.zeros(0), GRAM_RANK_RTOL) == 0
