"""Rotation alignment: NaN-free gradient at omega = 0, exp map, centring the target."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from rcmctl.control.alignment import RotationAligner, exp_so3
from rcmctl.errors import InvalidValue
from rcmctl.kinematics.camera import Intrinsics, project

INTR = Intrinsics.from_fov(640, 480, 70.0)


def _camera(rng=None):
    R = np.asarray(
        pin.exp3(np.array([np.pi, 0.0, 0.0]) + (0 if rng is None else 0.1 * rng.normal(size=3)))
    )
    return pin.SE3(R, np.array([0.5, 0.05, 0.15]))


def test_exp_map_matches_pinocchio_and_has_finite_derivatives_at_zero():
    w = ca.SX.sym("w", 3)
    R = exp_so3(w)
    f = ca.Function("R", [w], [R])
    J = ca.Function("J", [w], [ca.jacobian(ca.vec(R), w)])
    H = ca.Function("H", [w], [ca.hessian(ca.sumsqr(R - ca.DM.eye(3)), w)[0]])
    rng = np.random.default_rng(0)
    for v in [
        np.zeros(3),
        1e-9 * rng.normal(size=3),
        5e-3 * rng.normal(size=3),
        rng.normal(size=3),
    ]:
        np.testing.assert_allclose(np.asarray(f(v)), pin.exp3(v), atol=1e-12)
        assert np.all(np.isfinite(np.asarray(J(v))))
        assert np.all(np.isfinite(np.asarray(H(v))))
    # the derivative at 0 is the skew generator: d(R e_x)/dw = [0 0 0; 0 0 1; 0 -1 0]^T...
    Jz = np.asarray(J(np.zeros(3)))
    np.testing.assert_allclose(Jz[0:3, :], -np.asarray(pin.skew(np.array([1.0, 0, 0]))), atol=1e-12)


def test_objective_gradient_is_finite_at_zero():
    al = RotationAligner(INTR)
    T = _camera()
    r_w = al.target_point((400.0, 300.0), 0.1, T)
    par = np.concatenate([T.rotation[:, 2], r_w, np.array([0.5, 0.05, 0.25]), T.translation])
    g = np.asarray(al.gradient(np.zeros(3), par)).ravel()
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    # and for a target already centred (b' parallel to a'): zero, finite
    r_c = al.target_point(INTR.center, 0.1, T)
    par[3:6] = r_c
    g0 = np.asarray(al.gradient(np.zeros(3), par)).ravel()
    assert np.all(np.isfinite(g0)) and np.linalg.norm(g0) < 1e-9


@pytest.mark.parametrize("pixel", [(400.0, 300.0), (100.0, 60.0), (320.0, 240.0)])
def test_rigid_rotation_about_the_rcm_point_centres_the_target(pixel):
    """Apply R_delta* about p_w to the camera: the target projects to the image centre."""
    al = RotationAligner(INTR)
    rng = np.random.default_rng(1)
    T = _camera(rng)
    p_w = T.translation - 0.1 * T.rotation[:, 2]  # RCM 10 cm behind the optics
    res = al.align(pixel, 0.12, T, p_w)
    assert res.success, res.status
    R_delta = np.asarray(pin.exp3(res.omega))
    T_new = pin.SE3(R_delta @ T.rotation, p_w + R_delta @ (T.translation - p_w))
    px, _ = project(res.r_world, T_new, INTR)
    assert np.linalg.norm(px - INTR.center) < 1e-3
    np.testing.assert_allclose(res.R_des, T_new.rotation, atol=1e-12)
    assert res.misalignment < 1e-6


def test_warm_start_uses_the_previous_solution():
    al = RotationAligner(INTR)
    T = _camera()
    p_w = T.translation - 0.1 * T.rotation[:, 2]
    first = al.align((450.0, 330.0), None, T, p_w)
    again = al.align((450.0, 330.0), None, T, p_w)
    assert again.iterations <= 1 < first.iterations
    np.testing.assert_allclose(again.omega, first.omega, atol=1e-8)
    al.reset()
    assert al.align((450.0, 330.0), None, T, p_w).iterations > 1


def test_bad_inputs():
    with pytest.raises(InvalidValue, match="working_distance"):
        RotationAligner(INTR, working_distance=0.0)
    with pytest.raises(InvalidValue, match="intrinsics"):
        RotationAligner("K")  # type: ignore[arg-type]
    al = RotationAligner(INTR)
    with pytest.raises(InvalidValue, match="depth"):
        al.align((1.0, 2.0), -0.1, _camera(), np.zeros(3))
