"""Tasks on xi = [q; lambda]: Jacobians against central finite differences, error signs."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rcmctl import _validate
from rcmctl.control.state import ControlState
from rcmctl.control.tasks import (
    InsertionTask,
    OrientationTask,
    PostureTask,
    RcmTask,
    stack,
)
from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput

from .conftest import random_configurations


def _shift(kin, q, lam, d, eps):
    return ControlState(kin, kin.robot.integrate(q, d[:-1], eps), lam + eps * d[-1])


def fd_check(kin, task, q, lam, rng, eps=1e-6, tol=1e-6):
    """e_dot = -J xi_dot: compare (e(xi + eps d) - e(xi - eps d)) / 2 eps with -J d."""
    state = ControlState(kin, q, lam)
    J = task.jacobian(state)
    for _ in range(3):
        d = rng.normal(size=kin.nv + 1)
        e_p = task.error(_shift(kin, q, lam, d, eps))
        e_m = task.error(_shift(kin, q, lam, d, -eps))
        fd = (e_p - e_m) / (2 * eps)
        np.testing.assert_allclose(-J @ d, fd, atol=tol * (1 + np.linalg.norm(fd)))


def _random_rotation(rng):
    return np.asarray(pin.exp3(rng.normal(size=3)))


def test_task_jacobians_match_finite_differences(kin):
    rng = np.random.default_rng(1)
    p_t = np.array([0.4, 0.1, 0.3])
    for q in random_configurations(kin, 4, seed=2):
        lam = rng.uniform(0.2, 0.9)
        R_des = _random_rotation(rng)
        tasks = [
            RcmTask(p_t),
            OrientationTask(R_des, max_speed=None),
            OrientationTask(R_des, axis_only=True, max_speed=None),
            InsertionTask(0.5),
            PostureTask(kin.robot.model, kin.robot.random_configuration(rng)),
        ]
        for task in tasks:
            fd_check(kin, task, q, lam, rng)


def test_orientation_error_is_zero_at_target_and_has_the_right_angle(kin):
    rng = np.random.default_rng(3)
    q = random_configurations(kin, 1, seed=4)[0]
    state = ControlState(kin, q, 0.7)
    R = state.kinematics.R_cam_world
    task = OrientationTask(R)
    assert np.linalg.norm(task.error(state)) < 1e-12
    w = 0.3 * rng.normal(size=3)
    task.set_target(pin.exp3(w) @ R)
    np.testing.assert_allclose(task.error(state), w, atol=1e-12)
    assert task.angle(state) == pytest.approx(np.linalg.norm(w))
    assert task.n_rows == 3 and OrientationTask(R, axis_only=True).n_rows == 2
    assert task.jacobian(state).shape == (task.n_rows, kin.nv + 1)


def test_velocity_is_saturated():
    task = InsertionTask(0.9, gain=10.0)
    task.max_speed = 0.5
    from .conftest import make_kinematics

    kin = make_kinematics("panda")
    state = ControlState(kin, kin.robot.neutral(), 0.1)
    np.testing.assert_allclose(task.velocity(state), [0.5])


def test_stack_concatenates_rows():
    from .conftest import make_kinematics

    kin = make_kinematics("panda")
    state = ControlState(kin, kin.robot.neutral(), 0.6)
    J, v = stack([RcmTask([0.4, 0.0, 0.3]), InsertionTask(0.5)], state)
    assert J.shape == (4, kin.nv + 1) and v.shape == (4,)
    with pytest.raises(InvalidValue, match="at least one task"):
        stack([], state)


def test_bad_inputs_raise_typed_errors():
    with pytest.raises(InvalidShape, match="p_trocar"):
        RcmTask([0.0, 1.0])
    with pytest.raises(NonFiniteInput, match="p_trocar"):
        RcmTask([0.0, np.nan, 1.0])
    with pytest.raises(InvalidValue, match="gain"):
        RcmTask([0.0, 0.0, 1.0], gain=-1.0)
    with pytest.raises(InvalidValue, match="rotation matrix"):
        _validate.rotation_matrix("R_des", np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(InvalidShape, match="R_des"):
        OrientationTask(np.eye(2))
    with pytest.raises(NonFiniteInput, match="lambda_target"):
        InsertionTask(np.inf)
