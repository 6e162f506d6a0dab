"""The compiled control kernel (rcmctl.control.kernel): its numbers against pinocchio and
independent formulas, the plain-Python fallback lockstep with the compiled path, and the
per-user compile cache."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from rcmctl.control import _jit, kernel
from rcmctl.control.command import Diagnostics
from rcmctl.control.controller import LaparoscopeController, Target
from rcmctl.control.references import References, SmoothedState
from rcmctl.control.state import ControlState, kernel_model
from rcmctl.problem import Problem

from .conftest import make_kinematics

ROOT = Path(__file__).resolve().parent.parent


def _random_q(robot, rng):
    lo = np.where(robot.continuous, -np.pi, robot.lower)
    hi = np.where(robot.continuous, np.pi, robot.upper)
    return robot.configuration(lo + rng.uniform(size=robot.nv) * (hi - lo))


@pytest.mark.parametrize("name", ["panda", "xarm7", "kinova"])
def test_fk_matches_pinocchio(name):
    """The kernel's FK and LOCAL_WORLD_ALIGNED Jacobians of the scope frames equal
    pinocchio's (revolute, prismatic and continuous joints: kinova has three)."""
    kin = make_kinematics(name)
    robot = kin.robot
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(30):
        q = _random_q(robot, rng)
        st = ControlState(kin, q, 0.6)
        ref = kin.state(q)
        ks = st.kinematics
        for a, b in [
            (ks.p_ee, ref.p_ee),
            (ks.p_cam, ref.p_cam),
            (ks.R_base_world, ref.R_base_world),
            (ks.R_cam_world, ref.R_cam_world),
            (ks.J_p_ee, ref.J_p_ee),
            (ks.J_p_cam, ref.J_p_cam),
            (ks.J_omega, ref.J_omega),
        ]:
            worst = max(worst, float(np.abs(a - b).max()))
        np.testing.assert_allclose(st.J_rcm, ref.jacobian(0.6), atol=1e-12)
    assert worst < 1e-12


@pytest.mark.parametrize("name", ["panda", "kinova"])
def test_difference_and_integrate_match_pinocchio(name):
    robot = make_kinematics(name).robot
    JT = kernel_model(make_kinematics(name)).JT
    rng = np.random.default_rng(1)
    for _ in range(20):
        q0, q1 = _random_q(robot, rng), _random_q(robot, rng)
        d = np.empty(robot.nv)
        kernel.difference(JT, q0, q1, d)
        np.testing.assert_allclose(d, pin.difference(robot.model, q0, q1), atol=1e-12)
        v = rng.normal(size=robot.nv)
        out = np.empty(robot.nq)
        kernel.integrate(JT, q0, v, 1e-3, out)
        np.testing.assert_allclose(out, pin.integrate(robot.model, q0, v * 1e-3), atol=1e-15)


def test_log3_and_jlog3_match_pinocchio_on_every_branch():
    """Nominal, small-angle (Taylor) and near-pi (singular) branches of pinocchio's log3,
    and Jlog3's Taylor branch."""
    rng = np.random.default_rng(2)
    w = np.empty(3)
    Jl = np.empty((3, 3))
    for angle in [1e-12, 1e-7, 1e-3, 0.5, 2.0, 3.0, np.pi - 1e-4, np.pi - 1e-7, np.pi]:
        for _ in range(20):
            axis = rng.normal(size=3)
            R = pin.exp3(axis / np.linalg.norm(axis) * angle)
            theta = kernel.log3(R, w)
            ref = pin.log3(R)
            # near pi the rotation vector is only defined up to its sign's rounding
            assert min(np.abs(w - ref).max(), np.abs(w + ref).max()) < 1e-7
            kernel.jlog3(theta, w, Jl)
            if angle < 3.0:
                np.testing.assert_allclose(Jl, pin.Jlog3(R), atol=1e-9)
    # the identity (theta = 0), in the plain-Python fallback too (no 0 / 0 there)
    for jlog3 in (kernel.jlog3, _jit.python_function(kernel.jlog3)):
        for theta in (0.0, kernel.log3(np.eye(3), w)):  # (log3 gives 2.2e-16 there)
            w[:] = 0.0
            jlog3(theta, w, Jl)
            np.testing.assert_allclose(Jl, np.eye(3), atol=1e-15)


def test_null_basis_spans_the_null_space_full_rank_or_not():
    """`kernel.null_basis` (the HQP cascade's step between levels): an orthonormal basis of
    the null space of B within span(Z), the projector of an SVD null space, whether B Z
    has full row rank (the QR path) or not (rank-deficient, wide, empty: the eigen path),
    in the plain-Python fallback too."""
    import scipy.linalg as sl

    rng = np.random.default_rng(4)
    for fn in (kernel.null_basis, _jit.python_function(kernel.null_basis)):
        for m, rank, use_Z in [(6, 6, False), (1, 1, True), (6, 5, False), (3, 2, True),
                               (9, 8, False), (2, 2, True), (0, 0, False)]:  # fmt: skip
            n = 8
            B = rng.normal(size=(m, rank)) @ rng.normal(size=(rank, n)) if m else np.zeros((0, n))
            Z = np.linalg.qr(rng.normal(size=(n, 4)))[0] if use_Z else np.zeros((n, 0))
            out = np.empty((n, n))
            r = fn(B, Z, use_Z, 1e-7, out)
            N = out[:, :r]
            ref = Z @ sl.null_space(B @ Z) if use_Z else sl.null_space(B) if m else np.eye(n)
            assert r == ref.shape[1], (m, rank, use_Z)
            np.testing.assert_allclose(N.T @ N, np.eye(r), atol=1e-12)
            np.testing.assert_allclose(N @ N.T, ref @ ref.T, atol=1e-10)


def _svd_damped_pinv(A, damping, thr, rtol):
    """The damped pseudo-inverse from the SVD (an independent formula)."""
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    if A.shape[0] == 1:
        keep = s > rtol
    else:
        keep = s**2 > rtol**2 * max(1.0, s.max() ** 2)
    mu2 = np.where(s < thr, damping**2 * (1 - (s / thr) ** 2), 0.0)
    f = np.where(keep, s / (s**2 + mu2), 0.0)
    V = Vt[keep].T
    return (Vt.T * f) @ U.T, V @ V.T


@pytest.mark.parametrize("kind", ["full rank", "damped", "rank deficient", "one row"])
def test_damped_pinv_matches_the_svd_formula(kind):
    """Both branches of the kernel's damped pinv (the Cholesky certificate of the
    undamped full-rank case, the eigen-decomposition otherwise)."""
    rng = np.random.default_rng(3)
    n = 8
    for _ in range(200):
        m = 1 if kind == "one row" else int(rng.integers(2, 8))
        s = np.exp(rng.uniform(np.log(0.1), np.log(50.0), m))
        if kind == "damped":
            s[rng.integers(m)] = rng.uniform(1e-3, 5e-3)
        elif kind == "rank deficient":
            s[rng.integers(m)] = 0.0
        U, _ = np.linalg.qr(rng.normal(size=(m, m)))
        V, _ = np.linalg.qr(rng.normal(size=(n, m)))
        A = np.ascontiguousarray((U * s) @ V.T)
        Ap, P = np.empty((n, m)), np.empty((n, n))
        kernel.damped_pinv(A, 1e-3, 1e-2, 1e-7, Ap, P, True)
        Ap_ref, P_ref = _svd_damped_pinv(A, 1e-3, 1e-2, 1e-7)
        # the damped band's Gram matrix A A^T has condition (s_max / s_min)^2 ~ 1e9 here:
        # its eigenvectors, and so A^# and the projector, carry eps times that
        tol = 1e-6 if kind == "damped" else 1e-9
        np.testing.assert_allclose(Ap, Ap_ref, atol=tol * max(1.0, np.abs(Ap_ref).max()))
        np.testing.assert_allclose(P, P_ref, atol=tol)


def test_diagnostics_of_the_fast_path_equal_the_constructor():
    """The tick's `Diagnostics._new` fills every field, on the checked tick (the first)
    and on the common tick (`_fast_step`): the object equals one built by the dataclass
    constructor from its fields, with the types the constructor's callers give."""
    problem = Problem.load("panda")
    ctrl = LaparoscopeController.from_problem(problem, hierarchy="pinv")
    q = problem.q0_configuration(ctrl.robot)
    lam = ctrl.kinematics.lambda_at(q, ctrl.p_trocar).lam
    ctrl.track(Target(pixel=(300.0, 260.0)), q, lam)
    for _ in range(3):
        cmd = ctrl.step(q, lam)
        d = cmd.diagnostics
        fields = dataclasses.asdict(d)
        assert set(fields) == {f.name for f in dataclasses.fields(Diagnostics)}
        assert Diagnostics(**fields) == d
        assert type(d.rcm_error) is float and type(d.orientation_error) is float
        assert type(cmd.lam_next) is float and type(cmd.lam_dot) is float
        assert len(d.residuals) == len(d.level_status) == 3
        assert all(type(r) is float for r in d.residuals)
        assert cmd.q_next.shape == (ctrl.robot.nq,) and cmd.qdot.shape == (ctrl.robot.nv,)
        with pytest.raises(dataclasses.FrozenInstanceError):
            d.mode = "x"  # type: ignore[misc]
        # the tick's references, built by `References._new`: every field
        assert set(vars(ctrl.references)) == {f.name for f in dataclasses.fields(References)}
        q, lam = cmd.q_next, cmd.lam_next
    assert ctrl._fast is not None and ctrl._fast.ticks == 2  # ticks 2 and 3 took it


def test_fast_tick_follows_a_change_of_the_pinv_settings():
    """A damping or limit mode changed on a running controller is used from the next tick
    on (the packed data is rebuilt), as the checked path reads it every tick."""
    problem = Problem.load("panda")
    ctrl = LaparoscopeController.from_problem(problem, hierarchy="pinv")
    q = problem.q0_configuration(ctrl.robot)
    lam = ctrl.kinematics.lambda_at(q, ctrl.p_trocar).lam
    for _ in range(3):
        cmd = ctrl.step(q, lam)
        q, lam = cmd.q_next, cmd.lam_next
    ctrl.solver.damping = 0.05
    ctrl.solver.limit_mode = "all"
    ctrl.step(q, lam)  # checked (repacks)
    ctrl.step(q, lam)  # fast again, with the new settings
    assert ctrl._fast is not None and ctrl._fast.ticks == 1
    assert ctrl._fast.damping == 0.05 and ctrl._fast.limit_mode == "all"


def test_reference_objects_of_the_tick_equal_the_constructor():
    """`References._new` and `SmoothedState._new` (the tick's path) give the objects the
    frozen dataclass constructors give: same fields, equality, immutability."""
    R, x, r = np.eye(3), np.zeros(7), np.ones(3)
    args = ("track", R, False, 0.5, x, r, 0.1, x)
    a, b = References._new(*args), References(*args)
    assert a == b and vars(a) == vars(b)
    s_args = (x, x, x, False, "Working")
    assert SmoothedState._new(*s_args) == SmoothedState(*s_args)
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.mode = "hold"  # type: ignore[misc]


def _closed_loop(ctrl, problem, ticks, faults=True):
    """Commands, active rows and stops of a closed loop driven into the joint, velocity
    and insertion limits, with a jump, a non-finite input and an RCM excursion, each on a
    tick with new targets and on one without (the common tick shapes its references
    before the admission and undoes them on a rejected input)."""
    q = problem.q0_configuration(ctrl.robot)
    lam = ctrl.kinematics.lambda_at(q, ctrl.p_trocar).lam
    out = []
    for i in range(ticks):
        if i % 25 == 0:
            pix = (320 + 150 * np.sin(0.3 * i), 240 + 100 * np.cos(0.2 * i))
            ctrl.track(Target(pixel=pix, depth_error=0.02 * np.sin(0.01 * i)), q, lam)
        qi, li = q, lam
        if faults and i in (100, 101, 262):
            qi = q.copy()
            qi[2] += 0.3
        if faults and i in (150, 312):
            qi = q.copy()
            qi[1] = np.nan
        if faults and i in (199, 361):
            lam_ok = lam
        if faults and i in (200, 362):
            li = lam + 0.05
        if faults and i in (205, 367):
            li = lam = lam_ok
        if faults and i in (105, 155, 205, 265, 315, 367):
            ctrl.safety.clear_latch()
        cmd = ctrl.step(qi, li)
        d = cmd.diagnostics
        out.append(
            (np.concatenate([cmd.q_next, cmd.qdot, [cmd.lam_next, cmd.lam_dot]]),
             d.active_limits, d.stopped, d.reason, d.residuals, d.level_status, d.rcm_error,
             d.orientation_error, d.min_distance)
        )  # fmt: skip
        q, lam = cmd.q_next, cmd.lam_next
    return out


@pytest.mark.parametrize("hierarchy", ["pinv", "hqp"])
@pytest.mark.parametrize("name", ["panda", "xarm7"])
def test_fast_tick_is_lockstep_with_the_checked_path(name, hierarchy, monkeypatch):
    """The common tick (`_fast_step`: the references, then one kernel call for pinv, two
    where collision rows are in play; for hqp the admission and the rows in one kernel
    call each, then the cascade) gives what the checked path
    (`SafetyMonitor.check_input`, the limit objects, `_solve`) gives on the same closed
    loop: the same commands bit for bit, active rows, stops and reasons, diagnostics."""
    from rcmctl.control.controller import ControllerConfig
    from rcmctl.sim.compare import with_position_limits

    lim = {"panda": ["panda_joint7=-2.8973,1.25"], "xarm7": ["joint7=-6.28,0.6"]}[name]
    problem = with_position_limits(Problem.load(name), lim)
    cfg = ControllerConfig(velocity_scale=0.1, track_posture=True)
    fast = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, config=cfg)
    a = _closed_loop(fast, problem, 600)
    assert fast._fast is not None and fast._fast.ticks > 500
    checked = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, config=cfg)
    monkeypatch.setattr(checked, "_make_fast", lambda: None)
    b = _closed_loop(checked, problem, 600)
    assert checked._fast is None
    assert sum(bool(x[1]) for x in a) > 30  # limit rows were active on many ticks
    assert sum(x[2] for x in a) >= 6  # the jumps, the non-finite inputs, the RCM stops
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]


def _near_obstacle_problem(margin: float, cfg):
    """panda with a tilted box placed `margin` [m] beyond d_influence of the arm at q0
    (negative: within it), moved along the closest pair's normal."""
    from rcmctl.control.limits.collision import CollisionChecker
    from rcmctl.problem import Obstacle

    base = Problem.load("panda")
    kin = base.kinematics()
    q0 = base.q0_configuration(kin.robot)
    probe = Obstacle("shelf", "box", (0.3, 0.3, 0.04), (0.3, 0.35, 0.5), (0.0, 0.0, 0.3))
    near = CollisionChecker(kin.robot, (probe,)).distances(
        ControlState(kin, q0, 0.7), all_pairs=True
    )[0]
    shift = (near.distance - (cfg.d_influence + margin)) * near.normal  # toward the arm
    shelf = dataclasses.replace(probe, position=tuple(np.add(probe.position, shift)))
    return dataclasses.replace(base, obstacles=(*base.obstacles, shelf))


def _counting_candidates(monkeypatch, ctrl) -> dict[bool, int]:
    """{True: fast ticks whose collision candidates (`kernel.collision_candidates`,
    inside `kernel.pinv_near_fast` or through `CollisionChecker.candidates`) found no
    pair for Coal, False: those that handed pairs to Coal}. The candidates ran when they
    wrote the checker's motion buffer (set to NaN before each tick); Coal ran when
    `CollisionLimit.fill` was called."""
    checker = ctrl.collision.checker
    decided = {True: 0, False: 0}
    fast_step, fill = ctrl._fast_step, ctrl.collision.fill
    coal = [False]

    def filling(*args):
        coal[0] = True
        return fill(*args)

    def counting(*args):
        checker._motion[:] = np.nan
        coal[0] = False
        cmd = fast_step(*args)
        if not np.isnan(checker._motion).all():
            decided[not coal[0]] += 1
        return cmd

    monkeypatch.setattr(ctrl.collision, "fill", filling)
    monkeypatch.setattr(ctrl, "_fast_step", counting)
    return decided


@pytest.mark.parametrize("hierarchy", ["pinv", "hqp"])
def test_fast_tick_with_an_obstacle_just_outside_influence_equals_the_checked_path(
    hierarchy, monkeypatch
):
    """A box 3 mm beyond d_influence of the arm at the start: its pairs are within the
    broad phase's margin, so the cached reuse test alone does not decide the ticks; the
    kernel's broad phase and box face-plane bound (`CollisionChecker.candidates`) find no
    pair for Coal and keep them on the common tick, with the checked path's commands bit
    for bit, active rows and diagnostics."""
    from rcmctl.control.controller import ControllerConfig

    cfg = ControllerConfig(velocity_scale=0.1)
    problem = _near_obstacle_problem(0.003, cfg)
    fast = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, config=cfg)
    decided = _counting_candidates(monkeypatch, fast)
    a = _closed_loop(fast, problem, 400, faults=False)
    checked = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, config=cfg)
    monkeypatch.setattr(checked, "_make_fast", lambda: None)
    b = _closed_loop(checked, problem, 400, faults=False)
    assert decided[True] > 20  # ticks the kernel's broad phase kept free of Coal
    assert fast._fast.ticks > 350
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]


@pytest.mark.parametrize(
    ("hierarchy", "limit_mode"), [("pinv", "velocity"), ("pinv", "all"), ("hqp", None)]
)
def test_fast_tick_with_collision_rows_equals_the_checked_path(hierarchy, limit_mode, monkeypatch):
    """A box 3 mm beyond d_influence of the arm at the start, d_safe 45 mm (d_influence 50
    mm), with faults: the arm comes within influence and leaves it, and Coal's narrow
    phase runs on the common tick, its collision rows joining the solve there
    (`CollisionLimit.fill` into the limit set's buffers, back to padding when the pairs
    leave), with the checked path's commands bit for bit, active rows (collision pairs
    among them), minimum distances and stops. pinv's limit_mode="all" (every row scaled
    to, collision rows included) stays on the common tick too."""
    from rcmctl.control.controller import ControllerConfig

    cfg = ControllerConfig(velocity_scale=0.1)
    problem = _near_obstacle_problem(0.003, cfg)
    problem = dataclasses.replace(problem, limits={**problem.limits, "d_safe": 0.045})
    fast = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, config=cfg)
    if limit_mode is not None:
        fast.solver.limit_mode = limit_mode
    rows_on_fast = 0
    fast_step = fast._fast_step

    def counting(*args):
        nonlocal rows_on_fast
        cmd = fast_step(*args)
        rows_on_fast += cmd is not None and cmd.diagnostics.min_distance is not None
        return cmd

    monkeypatch.setattr(fast, "_fast_step", counting)
    a = _closed_loop(fast, problem, 500)
    checked = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, config=cfg)
    if limit_mode is not None:
        checked.solver.limit_mode = limit_mode
    monkeypatch.setattr(checked, "_make_fast", lambda: None)
    b = _closed_loop(checked, problem, 500)
    live = np.array([x[8] is not None for x in a])
    assert 100 < live.sum() < 450 and np.abs(np.diff(live.astype(int))).sum() >= 3  # in, out
    if limit_mode == "all":  # scaled to: the pairs stay at d_safe (45 mm), never active
        assert min(x[8] for x in a if x[8] is not None) >= 0.045
    else:
        assert sum(any(r.endswith("|shelf") for r in x[1]) for x in a) > 100  # active pair rows
    assert rows_on_fast > 300  # collision rows solved on the common tick
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]


def test_an_exception_in_the_narrow_phase_leaves_the_tick_not_taken(monkeypatch):
    """The common tick shapes its references before the admission: when the collision
    narrow phase raises (here Coal's call, once), the references are undone, so the
    controller goes on bit for bit as one that skipped that tick."""
    from rcmctl.control.controller import ControllerConfig

    cfg = ControllerConfig(velocity_scale=0.1)
    problem = _near_obstacle_problem(-0.01, cfg)
    raising, plain = (
        LaparoscopeController.from_problem(problem, hierarchy="pinv", config=cfg) for _ in range(2)
    )
    fill = raising.collision.fill
    calls = {"n": 0}

    def failing_once(*args):
        calls["n"] += 1
        if calls["n"] == 20:
            raise RuntimeError("Coal failed")
        return fill(*args)

    monkeypatch.setattr(raising.collision, "fill", failing_once)
    q = problem.q0_configuration(raising.robot)
    lam = raising.kinematics.lambda_at(q, raising.p_trocar).lam
    raised = compared = 0
    for i in range(150):
        if i % 25 == 0:
            for ctrl in (raising, plain):
                ctrl.track(Target(pixel=(320.0 + 2 * i, 240.0), depth_error=0.01), q, lam)
        try:
            a = raising.step(q, lam)
        except RuntimeError:
            raised += 1
            continue  # not taken: the plain controller skips it
        b = plain.step(q, lam)
        np.testing.assert_array_equal(a.q_next, b.q_next)
        assert (a.lam_next, a.diagnostics.min_distance) == (b.lam_next, b.diagnostics.min_distance)
        assert raising.references.q_ref.tobytes() == plain.references.q_ref.tobytes()
        compared += calls["n"] > 20
        q, lam = a.q_next, a.lam_next
    assert raised == 1 and compared > 50
    assert raising._fast is not None and raising._fast.ticks > 100  # on the common tick


_LOOP = """
import json, math, sys
import numpy as np
from rcmctl.control import _jit
from rcmctl.control.controller import ControllerConfig, LaparoscopeController, Target
from rcmctl.problem import Problem
from rcmctl.sim.compare import with_position_limits

hierarchy, ticks = sys.argv[1], int(sys.argv[2])
problem = with_position_limits(Problem.load("panda"), ["panda_joint7=-2.8973,1.25"])
kin = problem.kinematics()
ctrl = LaparoscopeController.from_problem(
    problem, hierarchy=hierarchy, kinematics=kin,
    config=ControllerConfig(velocity_scale=0.1, track_posture=True))
q = problem.q0_configuration(kin.robot)
lam = kin.lambda_at(q, np.asarray(problem.p_trocar)).lam
rng = np.random.default_rng(5)
out = []
for i in range(ticks):
    if i % 25 == 0:
        pix = (320 + 150 * math.sin(0.3 * i), 240 + 100 * math.cos(0.2 * i))
        ctrl.track(Target(pixel=pix, depth_error=0.02 * math.sin(0.01 * i), stamp=i * 1e-3), q, lam)
    cmd = ctrl.step(q, lam)
    out.append([*cmd.qdot.tolist(), cmd.lam_dot, len(cmd.diagnostics.active_limits)])
    q, lam = cmd.q_next, cmd.lam_next
print(json.dumps({"jit": _jit.ENABLED, "rows": out}))
"""


def _run_loop(hierarchy: str, ticks: int, no_jit: bool) -> dict:
    env = dict(os.environ)
    env["RCMCTL_NO_JIT"] = "1" if no_jit else "0"
    res = subprocess.run(
        [sys.executable, "-c", _LOOP, hierarchy, str(ticks)],
        capture_output=True, text=True, env=env, cwd=ROOT, check=True,
    )  # fmt: skip
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("hierarchy", ["pinv", "hqp"])
def test_plain_python_fallback_is_lockstep_with_the_compiled_kernel(hierarchy):
    """RCMCTL_NO_JIT=1 runs the same kernel functions as plain Python: a closed loop with
    the joint, velocity and insertion rows active gives the same commands as the compiled
    kernel. Tolerance 1e-8: the compiled code fuses and reorders floating-point operations
    (LLVM), and the eigensolver's (and ProxQP's) response to a last-bit change of its input
    reaches ~1e-9 on rare ticks (docs/benchmarks.md, the probe's yardstick)."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available: only the plain-Python path exists")
    ticks = 300
    fast = _run_loop(hierarchy, ticks, no_jit=False)
    slow = _run_loop(hierarchy, ticks, no_jit=True)
    assert fast["jit"] and not slow["jit"]
    a, b = np.array(fast["rows"]), np.array(slow["rows"])
    assert a[:, -1].sum() > 50  # limit rows were active on many ticks
    np.testing.assert_allclose(a[:, :-1], b[:, :-1], rtol=0, atol=1e-8)
    assert np.array_equal(a[:, -1], b[:, -1])


def test_cache_directory_is_per_user(tmp_path):
    """Without NUMBA_CACHE_DIR the compiled kernels go to $XDG_CACHE_HOME/rcmctl/numba,
    and numba's own setting (for the host's other functions) is left as it was."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    env["RCMCTL_NO_JIT"] = "0"
    code = (
        "import os, numba; from rcmctl.control import kernel; "
        "print(kernel.fk._cache._cache_path); print(repr(numba.config.CACHE_DIR)); "
        "print('NUMBA_CACHE_DIR' in os.environ)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    path, numba_dir, env_set = res.stdout.split()
    assert Path(path).parent == tmp_path / "xdg" / "rcmctl" / "numba"
    assert numba_dir == "''" and env_set == "False"


def test_an_unwritable_cache_directory_falls_back_to_a_per_user_temporary_one(tmp_path):
    """A read-only home: numba's own locators would then cache in the package's
    __pycache__, stamped with each function's file only (the stale-kernel bug, found by
    review); rcmctl's kernels go to a per-user folder of the temporary directory, with
    the kernel stamp. With numba's locators replaced (NUMBA_CACHE_LOCATOR_CLASSES) they
    are not cached at all."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME="/dev/null/cache", TMPDIR=str(tmp_path), RCMCTL_NO_JIT="0")
    code = (
        "from rcmctl.control import kernel; c = kernel.fk._cache; "
        "print(c._cache_path, type(c._impl.locator).__name__)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    path, locator = res.stdout.split()
    assert Path(path).parent.parent == tmp_path and locator == "_KernelCacheLocator"
    assert Path(path).parent.name.startswith("rcmctl-numba-")
    env["NUMBA_CACHE_LOCATOR_CLASSES"] = "UserWideCacheLocator"
    code = "from rcmctl.control import kernel; print(type(kernel.fk._cache).__name__)"
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert res.stdout.strip() == "NullCache"


def test_kernel_sources_lists_every_module_with_njit_functions():
    """Every cached function's stamp covers `_jit.KERNEL_SOURCES`: a module with njit
    functions missing from it could change without recompiling its callers."""
    root = Path(_jit.__file__).resolve().parent.parent
    found = sorted(
        str(p.relative_to(root))
        for p in root.rglob("*.py")
        if "\n@njit" in p.read_text() or p.name == "_jit.py"
    )
    assert found == sorted(_jit.KERNEL_SOURCES)


def test_a_change_to_any_kernel_module_changes_every_cached_functions_stamp(tmp_path, monkeypatch):
    """numba stamps a cached function with its own file only: `active_set`'s functions,
    which compile `kernel`'s in, kept running the old kernel after kernel.py changed (a
    review's reproduction: an edited `level_residuals` called directly gave the new result,
    through `active_set.cascade` the old one). The stamp here covers every kernel module,
    and numba recompiles a function whose stored stamp differs."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available")
    from rcmctl.control.solvers import active_set

    for rel in _jit.KERNEL_SOURCES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes((_jit._PACKAGE / rel).read_bytes())
    monkeypatch.setattr(_jit, "_PACKAGE", tmp_path)
    locator = active_set.cascade._cache._impl.locator
    own, before = locator.get_source_stamp()
    with open(tmp_path / "control" / "kernel.py", "a") as f:
        f.write("# changed\n")
    own_after, after = locator.get_source_stamp()
    assert own_after == own and after != before
    assert type(locator).__name__ == "_KernelCacheLocator"


def test_other_numba_functions_keep_numba_s_own_cache_locators():
    if not _jit.ENABLED:
        pytest.skip("numba is not available")
    import numba

    def plain(x):
        return x + 1.0

    d = numba.njit(cache=True)(plain)  # not compiled: only its cache's locator is read
    assert type(d._cache._impl.locator).__name__ != "_KernelCacheLocator"


def test_two_processes_compiling_at_once_both_succeed(tmp_path):
    """Two processes compile the same cached function into an empty cache directory at
    the same time (numba writes each cache file under a temporary name and renames it):
    both succeed, and a third process loads the result from the cache."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available")
    mod = tmp_path / "kmod.py"
    mod.write_text(
        textwrap.dedent(
            """
            from rcmctl.control._jit import njit

            @njit
            def f(x):
                s = 0.0
                for i in range(x.shape[0]):
                    s += x[i] * x[i]
                return s
            """
        )
    )
    code = (
        "import sys, numpy as np; sys.path.insert(0, sys.argv[1]); import kmod; "
        "print(kmod.f(np.arange(4.0)), len(kmod.f.stats.cache_hits))"
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), RCMCTL_NO_JIT="0")
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, env=env, text=True
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert all(o.split()[0] == "14.0" for o in outs)
    third = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)],
        capture_output=True, text=True, env=env, check=True,
    )  # fmt: skip
    assert third.stdout.split() == ["14.0", "1"]  # loaded from the cache
    assert list((tmp_path / "cache").rglob("*.nbi"))


def test_no_jit_switch_runs_plain_python():
    env = dict(os.environ, RCMCTL_NO_JIT="1")
    code = "from rcmctl.control import _jit, kernel; print(_jit.ENABLED, type(kernel.fk).__name__)"
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert res.stdout.split() == ["False", "function"]


def test_a_tick_with_a_user_task_keeps_the_builtin_rows():
    """With an extra task in a built-in level, the built-in rows of the kernel are those
    of the protocol objects (`Task.jacobian` / `velocity` through `stack`)."""
    from rcmctl.control.solvers import build
    from rcmctl.control.tasks import PostureTask

    problem = Problem.load("panda")
    kin = problem.kinematics()
    extra = PostureTask(kin.robot.model, kin.robot.neutral(), gain=1.0)
    extra.weight = 0.01
    ctrl = LaparoscopeController.from_problem(
        problem, hierarchy="pinv", kinematics=kin, extra_tasks=[(extra, 1, ("track",))]
    )
    q = problem.q0_configuration(kin.robot)
    lam = kin.lambda_at(q, ctrl.p_trocar).lam
    ctrl.track(Target(pixel=(300.0, 260.0)), q, lam)
    cmd = ctrl.step(q, lam)
    state = ControlState(kin, q, lam)
    levels = ctrl.apply_references(ctrl.references)
    ref = ctrl.solver.solve_problem(build(levels, ctrl._limit_set, state))
    np.testing.assert_allclose(cmd.qdot, ref.xi_dot[:-1], atol=1e-12)
    assert len(levels[1]) == 2


def test_preload_loads_cached_functions_before_their_first_call(tmp_path):
    """A kernel function some earlier process compiled is loaded by `_jit.preload` (which
    `LaparoscopeController` calls when it is built), not at its first call: a code path
    first taken mid-loop (the checked tick, a rare branch) would otherwise stall that
    tick for 20-40 ms while numba loads it."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available")
    mod = tmp_path / "kmod2.py"
    mod.write_text(
        textwrap.dedent(
            """
            from rcmctl.control._jit import njit

            @njit
            def g(x):
                return x[0] + 1.0
            """
        )
    )
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"), RCMCTL_NO_JIT="0")
    head = "import sys, numpy as np; sys.path.insert(0, sys.argv[1]); import kmod2; "
    from_rcmctl = "from rcmctl.control import _jit; "
    subprocess.run(  # the first process compiles g into the cache
        [sys.executable, "-c", head + "kmod2.g(np.zeros(2))", str(tmp_path)],
        env=env, check=True,
    )  # fmt: skip
    probe = (
        head + from_rcmctl + "before = len(kmod2.g.overloads); n = _jit.preload(); "
        "print(before, len(kmod2.g.overloads), n, len(kmod2.g.stats.cache_hits), "
        "_jit.preload())"
    )
    res = subprocess.run(
        [sys.executable, "-c", probe, str(tmp_path)],
        capture_output=True, text=True, env=env, check=True,
    )  # fmt: skip
    before, after, n, hits, again = map(int, res.stdout.split())
    assert before == 0 and after == 1  # loaded without being called
    assert n >= 1 and hits == 1  # from the cache, not compiled
    assert again == 0  # once per process


def test_controller_construction_preloads_the_checked_path():
    """In a fresh process, building a controller loads every kernel function this user's
    cache holds, e.g. the checked tick's `pair_row` (taken only when a collision pair
    comes within d_influence), before any step."""
    if not _jit.ENABLED:
        pytest.skip("numba is not available")
    code = (
        "from rcmctl.problem import Problem, resolve_problem_path; "
        "from rcmctl.control import LaparoscopeController, _jit, kernel; "
        "p = Problem.load(resolve_problem_path('panda')); "
        "before = len(kernel.pair_row.overloads); "
        "c = LaparoscopeController.from_problem(p, hierarchy='pinv'); "
        "cached = [d for d in _jit._DISPATCHERS if d._cache._cache_file._load_index()]; "
        "print(before, len(cached), sum(1 for d in cached if not d.overloads), "
        "bool(kernel.pair_row.overloads) or not kernel.pair_row._cache._cache_file._load_index())"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True,
        env=dict(os.environ, RCMCTL_NO_JIT="0"),
    )  # fmt: skip
    before, n_cached, n_missing, pair_row_ready = res.stdout.split()
    assert before == "0"  # importing the kernel loads nothing
    assert int(n_cached) > 10  # the earlier tests of this module compiled the kernel
    assert int(n_missing) == 0
    assert pair_row_ready == "True"
