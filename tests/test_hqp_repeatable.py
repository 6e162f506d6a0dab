"""hqp results are bit-repeatable: a fresh HqpSolver (hence a fresh ProxQP object, whose
buffers land wherever the heap puts them) returns the same bits every time, and a MuJoCo
hqp episode with an active joint limit gives the same log when run twice.

Before the fix in rcmctl.control.solvers._proxqp (proxsuite's SIMD builds under-align the
LDL^T storage), the first test saw two different answers within 60 solvers."""

from __future__ import annotations

import numpy as np
import pytest

from rcmctl import Problem
from rcmctl.control.limits import VelocityLimit
from rcmctl.control.solvers import HqpSolver
from rcmctl.control.state import ControlState
from rcmctl.control.tasks import OrientationTask, RcmTask


def test_fresh_hqp_solvers_agree_bit_for_bit_whatever_the_heap_layout() -> None:
    problem = Problem.load("panda")
    kin = problem.kinematics()
    q = problem.q0_configuration(kin.robot)
    lam = kin.lambda_at(q, problem.p_trocar).lam
    state = ControlState(kin, q, lam)
    R = state.kinematics.R_cam_world
    c, s = np.cos(0.6), np.sin(0.6)
    R_goal = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R  # far: limits bind
    levels = [[RcmTask(problem.p_trocar), OrientationTask(R_goal, gain=5.0)]]
    limits = [VelocityLimit(kin.robot, scale=0.02, lambda_rate=0.01)]
    rng = np.random.default_rng(0)
    results, keep = set(), []
    for _ in range(60):
        keep = [*keep[-20:], bytearray(int(rng.integers(1, 5000)))]  # vary the heap layout
        sol = HqpSolver().solve(levels, limits, state)
        assert sol.active_limits, "the velocity limit must bind (ProxQP path, not closed form)"
        results.add(sol.xi_dot.tobytes())
    assert len(results) == 1


def test_an_hqp_episode_with_an_active_position_limit_repeats_exactly() -> None:
    from rcmctl.errors import SimError
    from rcmctl.sim.compare import make_method, with_position_limits
    from rcmctl.sim.oracle import OraclePerception
    from rcmctl.sim.runner import run_episode
    from rcmctl.sim.scenarios import make_scenario
    from rcmctl.sim.scene import Scene

    problem = with_position_limits(Problem.load("panda"), ["panda_joint7=-2.8973,1.25"])
    try:
        scene = Scene(problem)
    except SimError as exc:  # pragma: no cover - MuJoCo is a core test dependency here
        pytest.skip(str(exc))
    dt = float(scene.model.opt.timestep)
    logs = []
    for _ in range(2):
        scenario = make_scenario("trajectory_following", scene.anatomy, seed=0, duration=0.6)
        oracle = OraclePerception(scene.intrinsics, seed=0)
        logs.append(run_episode(scene, scenario, make_method("hqp", problem, dt), oracle))
    a, b = logs
    assert a.q[:, 6].max() > 1.25 - 1e-3  # the position limit is reached: it is active
    assert np.array_equal(a.q_cmd, b.q_cmd) and np.array_equal(a.lam_cmd, b.lam_cmd)
    assert np.array_equal(a.pixel_obs, b.pixel_obs, equal_nan=True)
