"""Hierarchical solvers: the paper's formula, strict priorities, hard limits, infeasibility."""

from __future__ import annotations

import numpy as np
import pytest

from rcmctl.control.limits import LimitKind, LimitRows, VelocityLimit
from rcmctl.control.solvers import HierarchyProblem, HqpSolver, PinvSolver, build, make_solver
from rcmctl.control.state import ControlState
from rcmctl.control.tasks import InsertionTask, OrientationTask, PostureTask, RcmTask
from rcmctl.errors import InvalidValue

from .conftest import make_kinematics


def _problem(rng, sizes=(3, 2, 4), n=8, limits=None):
    Js = tuple(rng.normal(size=(m, n)) for m in sizes)
    vs = tuple(rng.normal(size=m) for m in sizes)
    rows = limits if limits is not None else LimitRows(np.zeros((0, n)), np.zeros(0), ())
    return HierarchyProblem(Js, vs, rows, n)


def _box(n, bound):
    G = np.vstack([np.eye(n), -np.eye(n)])
    labels = tuple(f"velocity:x{i}:upper" for i in range(n)) + tuple(
        f"velocity:x{i}:lower" for i in range(n)
    )
    return LimitRows(G, np.full(2 * n, bound), labels, (LimitKind.VELOCITY,) * (2 * n))


def test_pinv_two_levels_is_the_paper_formula():
    rng = np.random.default_rng(0)
    p = _problem(rng, sizes=(3, 4))
    J1, J2 = p.jacobians
    v1, v2 = p.velocities
    J1p = np.linalg.pinv(J1)
    N1 = np.eye(8) - J1p @ J1
    expected = J1p @ v1 + N1 @ np.linalg.pinv(J2 @ N1) @ (v2 - J2 @ J1p @ v1)
    sol = PinvSolver(damping=0.0).solve_problem(p)
    np.testing.assert_allclose(sol.xi_dot, expected, atol=1e-10)


@pytest.mark.parametrize("solver", [PinvSolver(damping=0.0), HqpSolver(regularization=1e-10)])
def test_strict_priorities_without_limits(solver):
    rng = np.random.default_rng(1)
    for _ in range(5):
        p = _problem(rng, sizes=(3, 3, 4))  # 10 rows on 8 variables: level 3 is not met
        sol = solver.solve_problem(p)
        assert sol.residuals[0] < 1e-6
        assert sol.residuals[1] < 1e-6
        assert sol.residuals[2] > 1e-3
        # level 3 is the best least-squares fit within the null space of levels 1-2
        J12 = np.vstack(p.jacobians[:2])
        Z = np.linalg.svd(J12)[2][6:].T
        J3, v3 = p.jacobians[2], p.velocities[2]
        best = np.linalg.lstsq(J3 @ Z, v3 - J3 @ sol.xi_dot, rcond=None)[0]
        assert np.linalg.norm(best) < 1e-5


def test_pinv_and_hqp_agree_when_no_limit_is_active():
    rng = np.random.default_rng(2)
    p = _problem(rng, sizes=(3, 1, 4), limits=_box(8, 1e3))
    a = PinvSolver(damping=0.0).solve_problem(p)
    b = HqpSolver(regularization=1e-10).solve_problem(p)
    np.testing.assert_allclose(a.xi_dot, b.xi_dot, atol=1e-5)
    assert b.active_limits == ()


def test_hqp_keeps_limits_hard_and_priorities_lexicographic():
    rng = np.random.default_rng(3)
    for _ in range(10):
        p = _problem(rng, sizes=(3, 2, 4), limits=_box(8, 0.3))
        # a fresh solver per (unrelated) problem: no warm start across them
        sol = HqpSolver(max_iter=1000).solve_problem(p)
        x = sol.xi_dot
        assert np.all(p.limits.G @ x <= p.limits.h + 1e-6)  # ProxQP's tolerance
        assert all(np.isfinite(sol.residuals))
        # level 1 is optimal among all limit-feasible points: no feasible point does better
        sol1 = HqpSolver(max_iter=1000).solve_problem(
            HierarchyProblem(p.jacobians[:1], p.velocities[:1], p.limits, 8)
        )
        assert sol.residuals[0] <= sol1.residuals[0] * (1 + 1e-4) + 1e-6
        assert sol.active_limits  # tight bounds: some are active


def test_pinv_scales_the_levels_top_down_to_the_velocity_limits():
    rng = np.random.default_rng(4)
    for _ in range(10):
        p = _problem(rng, sizes=(3, 2), limits=_box(8, 0.5))
        free = PinvSolver(limit_mode="none").solve_problem(p)
        sol = PinvSolver().solve_problem(p)
        assert np.all(np.abs(sol.xi_dot) <= 0.5 + 1e-12)
        if np.max(np.abs(free.xi_dot)) <= 0.5:
            np.testing.assert_allclose(sol.xi_dot, free.xi_dot)
            assert sol.scales == (1.0, 1.0)
        else:
            assert min(sol.scales) < 1.0
    tiny = _problem(rng, sizes=(3, 2), limits=_box(8, 1e-3))
    sol = PinvSolver().solve_problem(tiny)
    assert sol.scales[0] < 1.0 and sol.scales[1] == 0.0


def test_infeasible_level_reports_its_residual_and_stays_finite():
    rng = np.random.default_rng(5)
    n = 8
    J1 = rng.normal(size=(3, n))
    v1 = 100.0 * rng.normal(size=3)  # far beyond what |x| <= 0.05 allows
    p = HierarchyProblem((J1, np.eye(n)), (v1, np.zeros(n)), _box(n, 0.05), n)
    for solver in (HqpSolver(), PinvSolver()):
        sol = solver.solve_problem(p)
        assert np.all(np.isfinite(sol.xi_dot))
        assert sol.residuals[0] > 1.0
        assert np.all(np.abs(sol.xi_dot) <= 0.05 + 1e-6)


def test_conflicting_limits_give_a_finite_closest_feasible_point():
    n = 3
    G = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    rows = LimitRows(G, np.array([-1.0, -1.0]), ("a", "b"))  # x0 <= -1 and x0 >= 1
    p = HierarchyProblem((np.eye(n),), (np.ones(n),), rows, n)
    sol = HqpSolver().solve_problem(p)
    assert np.all(np.isfinite(sol.xi_dot))
    assert sol.status[0].split(":")[0] in (
        "closest_feasible",
        "primal_infeasible",
        "max_iter",
        "solved",
    )


def test_hqp_warm_starts_with_the_same_qp_objects():
    rng = np.random.default_rng(6)
    solver = HqpSolver()
    p = _problem(rng, sizes=(3, 2), limits=_box(8, 0.3))
    solver.solve_problem(p)
    qps = list(solver._qps)
    sol = solver.solve_problem(p)
    assert [id(q) for q in solver._qps] == [id(q) for q in qps]
    assert np.all(p.limits.G @ sol.xi_dot <= p.limits.h + 1e-6)
    solver.reset()
    assert solver._qps == []


def test_damped_pinv_is_finite_at_a_singularity():
    J = np.array([[1.0, 0.0], [1.0, 1e-12]])
    p = HierarchyProblem(
        (J,), (np.array([1.0, -1.0]),), LimitRows(np.zeros((0, 2)), np.zeros(0), ()), 2
    )
    sol = PinvSolver(damping=1e-2).solve_problem(p)
    assert np.all(np.isfinite(sol.xi_dot)) and np.linalg.norm(sol.xi_dot) < 10


def test_build_on_a_robot_state():
    kin = make_kinematics("panda")
    q = kin.robot.neutral()
    state = ControlState(kin, q, 0.7)
    p_t = state.p_rcm + np.array([2e-4, 0.0, -1e-4])
    levels = [
        [RcmTask(p_t), OrientationTask(state.kinematics.R_cam_world)],
        [InsertionTask(0.68)],
        [PostureTask(kin.robot.model, q)],
    ]
    prob = build(levels, [VelocityLimit(kin.robot)], state)
    assert [J.shape for J in prob.jacobians] == [(6, 8), (1, 8), (7, 8)]
    for name in ("pinv", "hqp"):
        sol = make_solver(name).solve(levels, [VelocityLimit(kin.robot)], state)
        assert sol.residuals[0] < 1e-6
    with pytest.raises(InvalidValue, match="hierarchy"):
        make_solver("lqr")
    with pytest.raises(InvalidValue, match="at least one level"):
        build([], [], state)
    with pytest.raises(InvalidValue, match="limit_mode"):
        PinvSolver(limit_mode="clip")


def test_hqp_uses_each_ticks_collision_row_even_with_one_nonzero_entry():
    """A collision row of geometry on the first joint has a single nonzero entry whose
    coefficient (n^T J) changes with q: it must not be frozen into a box bound."""
    n = 4
    labels = ("collision:link1_0-table",)  # the same tuple object on both ticks
    kinds = (LimitKind.COLLISION,)
    J = np.eye(n)
    solver = HqpSolver(max_iter=1000)
    first = LimitRows(np.array([[1.0, 0.0, 0.0, 0.0]]), np.array([0.1]), labels, kinds)
    sol = solver.solve_problem(HierarchyProblem((J,), (np.array([1.0, 0, 0, 0]),), first, n))
    assert sol.xi_dot[0] == pytest.approx(0.1, abs=1e-6)
    second = LimitRows(np.array([[-1.0, 0.0, 0.0, 0.0]]), np.array([0.1]), labels, kinds)
    sol = solver.solve_problem(HierarchyProblem((J,), (np.array([-1.0, 0, 0, 0]),), second, n))
    assert sol.xi_dot[0] == pytest.approx(-0.1, abs=1e-6)  # -x0 <= 0.1 holds on this tick


def _reference_qp(H, g, C, d, tol=1e-9):
    """The same small QP (r <= 2 variables) by brute-force active-set enumeration: the
    minimiser over every affine set of at most r rows held as equalities, the best
    feasible one (the optimum is one of them). Independent of the solver under test."""
    r, m = H.shape[0], C.shape[0]
    sets = [()] + [(i,) for i in range(m)]
    if r == 2:
        sets += [(i, j) for i in range(m) for j in range(i + 1, m)]
    best, f_best = None, np.inf
    for S in sets:
        A = C[list(S)]
        K = np.block([[H, A.T], [A, np.zeros((len(S), len(S)))]])
        if np.linalg.matrix_rank(K) < K.shape[0]:
            continue  # dependent rows: covered by a smaller set
        y = np.linalg.solve(K, np.concatenate([-g, d[list(S)]]))[:r]
        if np.all(C @ y <= d + tol * (1 + np.abs(d))):
            f = 0.5 * y @ H @ y + g @ y
            if f < f_best:
                best, f_best = y, f
    return best


@pytest.mark.parametrize("r", [1, 2])
def test_reduced_level_qps_are_exact(r):
    """The closed-form 1-D and the line-enumeration 2-D QPs of the reduced HQP levels give
    the optimum of an independent high-accuracy solve, with and without active rows."""
    from rcmctl.control.solvers.linalg import qp_1d, qp_2d

    solve = qp_1d if r == 1 else qp_2d
    rng = np.random.default_rng(40 + r)
    active = 0
    for trial in range(200):
        L = rng.normal(size=(r, r))
        H = L @ L.T + 1e-3 * np.eye(r)
        g = rng.normal(size=r) * 3.0
        m = int(rng.integers(0, 12))
        C = rng.normal(size=(m, r))
        d = np.abs(rng.normal(size=m))
        d[rng.random(m) < 0.3] = 0.0  # rows active at y = 0, as at a saturated level
        y = solve(H, g, C, d)
        assert np.all(C @ y <= d + 1e-9)
        ref = _reference_qp(H, g, C, d)
        f = 0.5 * y @ H @ y + g @ y
        f_ref = 0.5 * ref @ H @ ref + g @ ref
        assert f <= f_ref + 1e-8 * (1 + abs(f_ref)), (trial, f, f_ref)
        np.testing.assert_allclose(y, ref, atol=1e-5)
        active += bool(m) and bool(np.any(C @ y >= d - 1e-9))
    assert active > 50


def test_hqp_level_below_a_saturated_level_is_solved_exactly():
    """Level 1 infeasible under the bounds (its optimum sits on active bounds, whose normals
    then lie in the row space of J_1): level 2 is still solved, lexicographically. The
    former equality formulation hit ProxQP's iteration cap on exactly this."""
    rng = np.random.default_rng(12)
    n = 8
    checked = 0
    for _ in range(20):
        J1 = rng.normal(size=(6, n))
        v1 = 5.0 * rng.normal(size=6)  # far beyond |x| <= 0.3: saturated
        J2 = np.zeros((1, n))
        J2[0, -1] = 1.0  # an insertion-like row
        v2 = rng.normal(size=1)
        p = HierarchyProblem((J1, J2), (v1, v2), _box(n, 0.3), n)
        sol = HqpSolver().solve_problem(p)
        assert sol.status == ("solved", "solved")
        x = sol.xi_dot
        assert np.all(np.abs(x) <= 0.3 + 1e-12)
        # level 1 kept: the same J_1 x as level 1 alone
        x1 = HqpSolver().solve_problem(HierarchyProblem((J1,), (v1,), p.limits, n)).xi_dot
        np.testing.assert_allclose(J1 @ x, J1 @ x1, atol=1e-6)
        # level 2 optimal on {J_1 x = J_1 x1, |x| <= 0.3}: a high-accuracy reference
        Z = np.linalg.svd(J1)[2][6:].T
        c = 1.0 / max(1.0, float(np.max(np.sum(J2 * J2, axis=1))))
        H = c * (J2 @ Z).T @ (J2 @ Z) + 1e-9 * np.eye(2)
        g = -c * (J2 @ Z).T @ (v2 - J2 @ x1) + 1e-9 * Z.T @ x1
        G = p.limits.G
        y = _reference_qp(H, g, G @ Z, np.maximum(p.limits.h - G @ x1, 0.0))
        best = abs(float((J2 @ (x1 + Z @ y))[0] - v2[0]))
        assert sol.residuals[1] <= best + 1e-6
        checked += sol.residuals[0] > 1e-3
    assert checked == 20


def test_hqp_first_level_is_closed_form_when_no_limit_binds():
    """When the unconstrained least-squares minimiser meets every limit it is the QP's
    optimum: no ProxQP solve, and the same point as the regularised normal equations;
    when a limit binds, the exact active-set solver runs (still no ProxQP; without it,
    ProxQP) and the limit holds, both ways at the same point."""
    rng = np.random.default_rng(21)
    n = 8
    J1, v1 = rng.normal(size=(6, n)), rng.normal(size=6)
    reg = 1e-9
    loose = HierarchyProblem((J1,), (v1,), _box(n, 1e3), n)
    solver = HqpSolver(regularization=reg)
    sol = solver.solve_problem(loose)
    assert solver._qps == [] and sol.status == ("solved",)
    c = 1.0 / max(1.0, float(np.max(np.sum(J1 * J1, axis=1))))
    normal = np.linalg.solve(c * J1.T @ J1 + reg * np.eye(n), c * J1.T @ v1)
    np.testing.assert_allclose(sol.xi_dot, normal, rtol=1e-6, atol=1e-9)
    assert sol.residuals[0] < 1e-6
    tight = HierarchyProblem((J1,), (v1,), _box(n, 0.05), n)
    sol = solver.solve_problem(tight)
    assert solver._qps == [] and sol.status == ("solved",)
    assert np.all(np.abs(sol.xi_dot) <= 0.05 + 1e-12) and sol.active_limits
    old = HqpSolver(regularization=reg, active_set=False)
    ref = old.solve_problem(tight)
    assert len(old._qps) == 1
    assert np.all(np.abs(ref.xi_dot) <= 0.05 + 1e-12) and set(ref.active_limits) == set(
        sol.active_limits
    )
    np.testing.assert_allclose(sol.xi_dot, ref.xi_dot, atol=1e-6)


def test_hqp_non_finite_lower_level_keeps_the_level_above():
    """A non-finite task at a lower level (NaN in its Jacobian or velocity) does not reach
    xi_dot: that level reports "failed", keeps the point above and binds nothing below;
    the levels below still run, within the null space of the levels above it."""
    rng = np.random.default_rng(31)
    n = 8
    J1, v1 = rng.normal(size=(6, n)), rng.normal(size=6)
    x1 = HqpSolver().solve_problem(HierarchyProblem((J1,), (v1,), _box(n, 10.0), n)).xi_dot
    for bad_J in (True, False):
        J2, v2 = rng.normal(size=(1, n)), rng.normal(size=1)
        if bad_J:
            J2[0, 3] = np.nan
        else:
            v2[0] = np.inf
        J3, v3 = rng.normal(size=(7, n)), rng.normal(size=7)
        p = HierarchyProblem((J1, J2, J3), (v1, v2, v3), _box(n, 10.0), n)
        sol = HqpSolver().solve_problem(p)
        assert np.all(np.isfinite(sol.xi_dot))
        assert sol.status == ("solved", "failed", "solved")
        np.testing.assert_allclose(J1 @ sol.xi_dot, J1 @ x1, atol=1e-9)  # level 1 kept
        # level 3 is optimal within level 1's null space, as if level 2 were absent
        ref = HqpSolver().solve_problem(HierarchyProblem((J1, J3), (v1, v3), p.limits, n))
        np.testing.assert_allclose(sol.xi_dot, ref.xi_dot, atol=1e-9)


@pytest.mark.parametrize("h0", [0.0, -7.8e-16, -0.05])
def test_pinv_all_mode_moves_no_further_into_a_row_with_h_below_zero(h0):
    """limit_mode="all": a damper's h rounded just below 0 at its bound (or an escape row)
    leaves no room; the row used to be dropped from the scaling, and the level drove on
    at full speed (through an obstacle, in a review's closed loop)."""
    n = 3
    J, v = np.eye(n), np.ones(n)
    rows = LimitRows(np.array([[1.0, 0.0, 0.0]]), np.array([h0]), ("bound",), (LimitKind.BOX,))
    p = HierarchyProblem((J,), (v,), rows, n)
    xi = PinvSolver(limit_mode="all").solve_problem(p).xi_dot
    assert xi[0] <= max(h0, 0.0) + 1e-12  # no further into the row
    assert PinvSolver().solve_problem(p).xi_dot[0] == pytest.approx(1.0)  # default: not held
    # a level moving out of the row is not held back
    p_out = HierarchyProblem((J,), (-v,), rows, n)
    assert PinvSolver(limit_mode="all").solve_problem(p_out).xi_dot[0] == pytest.approx(-1.0)
