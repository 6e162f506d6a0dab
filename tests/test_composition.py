"""The public composition protocol: user tasks and limits in the controller's hierarchy.

A user task (keep a given tool-tip point in view, on the camera frame's pose and
Jacobian from `ControlState`) and user limits of each kind join the hierarchies through
`extra_tasks` / `extra_limits`; hqp holds every kind, pinv scales to the velocity kind
and does not hold the others (docs/embedding.md). The HQP's box bounds follow a row's
structure (its column), not its label.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from rcmctl import LaparoscopeController, Problem
from rcmctl.control import ControllerConfig, ControlState, Limit, LimitKind, LimitRows, Task
from rcmctl.control.limits import LimitSet, VelocityLimit, stack_limits
from rcmctl.control.solvers import HierarchyProblem, HqpSolver, PinvSolver
from rcmctl.control.tasks import InsertionTask
from rcmctl.errors import FrameNotFound, InvalidShape, InvalidValue

from .conftest import make_kinematics

CAMERA = "scope_camera"


def _example():
    """examples/04_custom_task.py: its user task and limit have one implementation, tested
    here (the task's Jacobian against finite differences) and shown there."""
    path = Path(__file__).resolve().parent.parent / "examples" / "04_custom_task.py"
    spec = importlib.util.spec_from_file_location("example_04_custom_task", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_EXAMPLE = _example()
PointInViewTask: type[Task] = _EXAMPLE.PointInViewTask
CameraAngularSpeedLimit: type[Limit] = _EXAMPLE.CameraAngularSpeedLimit


class CameraPlaneLimit(Limit):
    """n^T (p_cam - p_0) <= c by a velocity damper (general kind): the row
    n^T J_o xi_dot <= gain (c - n^T (p_cam - p_0)) / dt, clamped at 0."""

    name = "camera_plane"
    kind = LimitKind.GENERAL

    def __init__(self, normal, p_0, c: float, dt: float, gain: float = 0.05):
        self.n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
        self.p_0, self.c, self.k = np.asarray(p_0, dtype=float), c, gain / dt

    def distance(self, p_cam) -> float:
        return float(self.c - self.n @ (p_cam - self.p_0))

    def rows(self, state: ControlState) -> LimitRows:
        T = state.frame_pose(CAMERA)
        G = (self.n @ state.frame_jacobian(CAMERA)[:3])[None, :]
        h = np.array([max(self.k * self.distance(T.translation), 0.0)])
        return LimitRows(G, h, (self.name,))


@pytest.fixture(scope="module")
def panda():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, problem.p_trocar).lam
    st = kin.state(q0)
    # a tool tip 17 deg off the optical axis, 8 cm ahead
    d = np.array([0.3, -0.2, 1.0])
    point = st.p_cam + 0.08 * st.R_cam_world @ (d / np.linalg.norm(d))
    return problem, kin, q0, lam0, point


def _run(ctrl, kin, q, lam, ticks, check=None):
    """Kinematic closed loop; returns the final (q, lam) and the largest RCM error at the
    inputs after the first tick."""
    rcm = 0.0
    for i in range(ticks):
        cmd = ctrl.step(q, lam)
        assert not cmd.diagnostics.stopped, cmd.diagnostics.reason
        if i:
            rcm = max(rcm, cmd.diagnostics.rcm_error)
        if check is not None:
            check(q, cmd)
        q, lam = cmd.q_next, cmd.lam_next
    return q, lam, rcm


# -- the state's frames ------------------------------------------------------------------
@pytest.mark.parametrize("name", ["panda", "kinova"])
def test_frame_pose_and_jacobian_against_finite_differences(name):
    kin = make_kinematics(name, angle_deg=30.0 if name == "kinova" else 0.0)
    robot = kin.robot
    rng = np.random.default_rng(3)
    frames = [
        robot.model.frames[-4].name,
        CAMERA,
        robot.model.frames[robot.model.nframes // 2].name,
    ]
    for _ in range(2):
        q = robot.random_configuration(rng)
        state = ControlState(kin, q, 0.4)
        np.testing.assert_allclose(state.frame_pose(CAMERA).rotation, state.kinematics.R_cam_world)
        np.testing.assert_allclose(state.frame_pose(CAMERA).translation, state.kinematics.p_cam)
        for frame in frames:
            T0 = state.frame_pose(frame)
            J = state.frame_jacobian(frame)
            assert J.shape == (6, robot.nv + 1) and not J[:, -1].any()
            eps = 1e-6
            for i in range(robot.nv):
                dv = np.zeros(robot.nv)
                dv[i] = eps
                Tp = ControlState(kin, pin.integrate(robot.model, q, dv), 0.4).frame_pose(frame)
                dv[i] = -eps
                Tm = ControlState(kin, pin.integrate(robot.model, q, dv), 0.4).frame_pose(frame)
                lin = (Tp.translation - Tm.translation) / (2 * eps)
                ang = pin.log3(Tp.rotation @ Tm.rotation.T) / (2 * eps)
                np.testing.assert_allclose(J[:3, i], lin, atol=1e-7)
                np.testing.assert_allclose(J[3:, i], ang, atol=1e-7)
            # the cached pose is this state's even after other states used the robot's data
            np.testing.assert_array_equal(state.frame_pose(frame).translation, T0.translation)


def test_unknown_frame_lists_the_frames(panda):
    _, kin, q0, lam0, _ = panda
    state = ControlState(kin, q0, lam0)
    with pytest.raises(FrameNotFound, match="panda_link4"):
        state.frame_pose("no_such_frame")
    with pytest.raises(FrameNotFound):
        state.frame_jacobian(10_000)


def test_point_in_view_jacobian_against_finite_differences(panda):
    _, kin, q0, lam0, point = panda
    robot = kin.robot
    task = PointInViewTask(point)
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = robot.integrate(q0, rng.normal(scale=0.05, size=robot.nv))
        state = ControlState(kin, q, lam0)
        J = task.jacobian(state)
        xi = rng.normal(size=robot.nv + 1)
        eps = 1e-6
        qp = ControlState(kin, robot.integrate(q, eps * xi[:-1]), lam0 + eps * xi[-1])
        qm = ControlState(kin, robot.integrate(q, -eps * xi[:-1]), lam0 - eps * xi[-1])
        e_dot = (task.error(qp) - task.error(qm)) / (2 * eps)
        np.testing.assert_allclose(e_dot, -J @ xi, atol=1e-6)


# -- composition --------------------------------------------------------------------------
def test_extra_tasks_join_the_levels_of_their_modes(panda):
    problem, kin, q0, lam0, point = panda
    view, low, lower = PointInViewTask(point), PointInViewTask(point), PointInViewTask(point)
    ctrl = LaparoscopeController.from_problem(
        problem,
        kinematics=kin,
        extra_tasks=[(view, 0, ("hold",)), (lower, 7), (low, 3, "track")],
    )
    ctrl.step(q0, lam0)  # hold: anchors the references
    levels = ctrl.apply_references(ctrl.references)
    assert [len(lv) for lv in levels] == [3, 1, 1, 1]  # [RCM, orientation, view] ... [lower]
    assert levels[0][2] is view and levels[3] == [lower]
    refs = ctrl.references
    track = type(refs)("track", refs.R_ref, False, refs.lambda_ref, refs.q_ref)
    levels = ctrl.apply_references(track)
    # track has 3 levels (track_posture): level 3 and level 7 become two new levels, in order
    assert [lv[-1] for lv in levels[3:]] == [low, lower] and view not in levels[0]


def test_bad_extras_raise_typed_errors(panda):
    problem, kin, _, _, point = panda
    make = LaparoscopeController.from_problem

    class NoKind(Limit):
        def rows(self, state):
            return LimitRows(np.zeros((1, state.n)), np.ones(1), ("x",))

    with pytest.raises(InvalidValue, match="NoKind|limit.*kind"):
        make(problem, kinematics=kin, extra_limits=[NoKind()])
    with pytest.raises(InvalidValue, match="rows"):
        make(problem, kinematics=kin, extra_limits=[object()])
    with pytest.raises(InvalidValue, match="Task"):
        make(problem, kinematics=kin, extra_tasks=[("rcm", 0)])
    with pytest.raises(InvalidValue, match="level"):
        make(problem, kinematics=kin, extra_tasks=[(PointInViewTask(point), -1)])
    with pytest.raises(InvalidValue, match="flying"):
        make(problem, kinematics=kin, extra_tasks=[(PointInViewTask(point), 0, ("flying",))])
    with pytest.raises(InvalidValue, match="entries"):
        make(problem, kinematics=kin, extra_tasks=[PointInViewTask(point)])
    # the B rule applies to user gains too: K dt <= 1
    with pytest.raises(InvalidValue, match=r"point_in_view.*dt <= 1 / K = 0.0005"):
        make(problem, kinematics=kin, extra_tasks=[(PointInViewTask(point, gain=2000.0), 0)])


def test_the_limit_tuple_cannot_be_appended_to(panda):
    problem, kin, _, _, _ = panda
    ctrl = LaparoscopeController.from_problem(problem, kinematics=kin)
    assert isinstance(ctrl.limits, tuple)
    with pytest.raises(AttributeError):
        ctrl.limits.append(CameraAngularSpeedLimit(0.1))  # type: ignore[attr-defined]


def test_limit_rows_filled_in_place_are_read_every_tick(panda):
    """A user limit that writes its G into the same (writeable) array every tick is copied
    every tick; a read-only G returned again is copied once."""
    _, kin, q0, lam0, _ = panda
    n = kin.nv + 1

    class InPlace(Limit):
        name, kind = "in_place", LimitKind.GENERAL

        def __init__(self):
            self.G = np.zeros((1, n))
            self.col = 0

        def rows(self, state):
            self.G[:] = 0.0
            self.G[0, self.col] = 1.0
            return LimitRows(self.G, np.ones(1), ("in_place",))

    lim = InPlace()
    ls = LimitSet([VelocityLimit(kin.robot), lim])
    state = ControlState(kin, q0, lam0)
    assert ls.rows(state).G[-1, 0] == 1.0
    lim.col = 3
    rows = ls.rows(state)
    assert rows.G[-1, 3] == 1.0 and rows.G[-1, 0] == 0.0
    assert rows.kinds == (LimitKind.VELOCITY,) * (2 * n) + (LimitKind.GENERAL,)
    with pytest.raises(InvalidShape, match="in_place"):
        lim.G = np.zeros((2, n))  # a limit's row count is fixed
        ls.rows(state)


def test_user_view_task_and_velocity_limit_in_hold_hqp_and_pinv(panda):
    """hold, level 0: [RCM, orientation held, point in view, insertion held] (the user's
    insertion task keeps the scope from pulling out to centre the point); the camera's
    angular speed limited to 0.2 rad/s (velocity kind). Both solvers hold that limit
    (hqp exactly, pinv by scaling), centre the point and keep the RCM."""
    problem, kin, q0, lam0, point = panda
    for hierarchy in ("hqp", "pinv"):
        view = PointInViewTask(point)
        hold_lam = InsertionTask(lam0, gain=5.0)
        hold_lam.weight = 10.0
        ctrl = LaparoscopeController.from_problem(
            problem,
            hierarchy=hierarchy,
            kinematics=kin,
            extra_tasks=[(view, 0, ("hold",)), (hold_lam, 0, ("hold",))],
            extra_limits=[CameraAngularSpeedLimit(0.2)],
        )
        w_max = []

        def check(q, cmd, w_max=w_max):
            w_max.append(np.abs(kin.state(q).J_omega @ cmd.qdot).max())

        q, lam, rcm = _run(ctrl, kin, q0.copy(), lam0, 3000, check)
        assert max(w_max) <= 0.2 + 1e-6, hierarchy  # the user limit held at every tick
        assert max(w_max) > 0.19  # and it did bind
        offset = np.linalg.norm(view.error(ControlState(kin, q, lam)))
        # from 0.36 (17 deg) to about a pixel; the held axis in the same level is deadbeat
        # (K = 1 / dt), so the weighted compromise leaves 3.1e-3 (2.0e-3 with K = 5 /s)
        assert offset < 4e-3, hierarchy
        assert rcm < 1e-5, hierarchy  # deadbeat RCM (with k_rcm = 100/s: 65 um)


def test_general_user_limit_hqp_holds_pinv_does_not_unless_all(panda):
    """A plane the camera must stay behind (general kind) across the path the view task
    takes: hqp holds it; pinv (limit_mode="velocity") crosses it and reports the row in
    active_limits; pinv with limit_mode="all" scales to it and holds it."""
    problem, kin, q0, lam0, point = panda
    p_cam0 = kin.state(q0).p_cam
    # the path without the plane, to put the plane half-way across it
    view = PointInViewTask(point)
    hold_lam = InsertionTask(lam0, gain=5.0)
    hold_lam.weight = 10.0
    extras = [(view, 0, ("hold",)), (hold_lam, 0, ("hold",))]
    free = LaparoscopeController.from_problem(problem, kinematics=kin, extra_tasks=extras)
    q_end, _, _ = _run(free, kin, q0.copy(), lam0, 1500)
    travel = kin.state(q_end).p_cam - p_cam0
    c = 0.5 * np.linalg.norm(travel)
    results = {}
    for hierarchy, mode in (("hqp", "velocity"), ("pinv", "velocity"), ("pinv", "all")):
        plane = CameraPlaneLimit(travel, p_cam0, c, dt=1e-3)
        ctrl = LaparoscopeController.from_problem(
            problem,
            hierarchy=hierarchy,
            config=ControllerConfig(pinv_limit_mode=mode),
            kinematics=kin,
            extra_tasks=[(PointInViewTask(point), 0, ("hold",)), (hold_lam, 0, ("hold",))],
            extra_limits=[plane],
        )
        dist, active = [], []

        def check(q, cmd, plane=plane, dist=dist, active=active):
            dist.append(plane.distance(kin.state(cmd.q_next).p_cam))
            active.append("camera_plane" in cmd.diagnostics.active_limits)

        _run(ctrl, kin, q0.copy(), lam0, 1500, check)
        results[(hierarchy, mode)] = (min(dist), any(active))
    assert results[("hqp", "velocity")][0] >= -1e-7  # held (to the damper's first order)
    assert results[("hqp", "velocity")][1]  # and it bound
    assert results[("pinv", "velocity")][0] < -0.1 * c  # crossed: pinv does not hold it
    assert results[("pinv", "velocity")][1]  # and says so
    assert results[("pinv", "all")][0] >= -1e-7  # scaled to it


# -- the HQP's box bounds follow the row's structure -------------------------------------
@pytest.mark.parametrize("active_set", [True, False], ids=["active_set", "proxqp"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_hqp_box_row_moving_between_columns(sign, active_set):
    """A user box row with one non-zero entry that moves between columns from tick to tick
    (same labels, same kinds) bounds the variable where it is on each tick. The box-bound
    cache (`HqpSolver._split`, keyed on the row's structure) is on the ProxQP path only
    (active_set=False): the active-set cascade takes every row as a general row."""
    n = 4
    labels, kinds = ("user:moving",), (LimitKind.BOX,)
    solver = HqpSolver(active_set=active_set)
    J = np.eye(n)
    v = -sign * np.ones(n)  # the unconstrained optimum breaks the row: the QP path
    for col in [1, 2, 0, 3, 2, 2, 1]:
        G = np.zeros((1, n))
        G[0, col] = -sign
        rows = LimitRows(G, np.array([0.1]), labels, kinds)
        sol = solver.solve_problem(HierarchyProblem((J,), (v,), rows, n))
        expect = v.copy()
        expect[col] = -sign * 0.1
        assert sol.status == ("solved",)
        np.testing.assert_allclose(sol.xi_dot, expect, atol=1e-6)


def test_hqp_box_row_gaining_a_second_entry_is_a_general_row():
    n = 3
    labels, kinds = ("user:a",), (LimitKind.BOX,)
    solver = HqpSolver()
    J, v = np.eye(n), np.ones(n)
    G = np.array([[1.0, 0.0, 0.0]])
    sol = solver.solve_problem(
        HierarchyProblem((J,), (v,), LimitRows(G, np.array([0.2]), labels, kinds), n)
    )
    np.testing.assert_allclose(sol.xi_dot, [0.2, 1.0, 1.0], atol=1e-6)
    G = np.array([[1.0, 1.0, 0.0]])  # x0 + x1 <= 0.2
    sol = solver.solve_problem(
        HierarchyProblem((J,), (v,), LimitRows(G, np.array([0.2]), labels, kinds), n)
    )
    np.testing.assert_allclose(sol.xi_dot, [0.1, 0.1, 1.0], atol=1e-5)


def test_every_kind_is_held_by_hqp_and_pinv_scales_only_velocity_rows():
    """The same row x0 <= 0.1 under each kind: hqp holds it whatever the kind; pinv (default
    limit_mode) only when its kind is velocity."""
    n = 3
    J, v = np.eye(n), np.ones(n)
    G = np.array([[1.0, 0.0, 0.0]])
    for kind in LimitKind:
        rows = LimitRows(G, np.array([0.1]), ("row",), (kind,))
        p = HierarchyProblem((J,), (v,), rows, n)
        assert HqpSolver().solve_problem(p).xi_dot[0] == pytest.approx(0.1, abs=1e-6)
        x_pinv = PinvSolver().solve_problem(p).xi_dot[0]
        if kind is LimitKind.VELOCITY:
            assert x_pinv == pytest.approx(0.1, abs=1e-9)
        else:
            assert x_pinv == pytest.approx(1.0, abs=1e-3)
            assert PinvSolver(limit_mode="all").solve_problem(p).xi_dot[0] <= 0.1 + 1e-9


def test_stack_limits_carries_the_kinds(panda):
    _, kin, q0, lam0, _ = panda
    state = ControlState(kin, q0, lam0)
    rows = stack_limits([CameraAngularSpeedLimit(0.3), VelocityLimit(kin.robot)], state)
    assert rows.kinds[:6] == (LimitKind.VELOCITY,) * 6 and len(rows.kinds) == rows.size
