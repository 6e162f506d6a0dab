"""Closed loop under MuJoCo dynamics: the controller's command goes through the servos.

RCM errors are recomputed from the logged (measured) joint positions through
`RcmKinematics`, not read from the controller's diagnostics.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from rcmctl.errors import SimError
from rcmctl.sim.compare import make_method
from rcmctl.sim.metrics import centering_error, rcm_errors
from rcmctl.sim.oracle import OraclePerception
from rcmctl.sim.runner import run_episode
from rcmctl.sim.scenarios import make_scenario
from rcmctl.sim.scene import Scene


@pytest.fixture(scope="module")
def panda() -> Scene:
    return Scene.from_problem("panda")


def _run(scene: Scene, scenario: str, method: str, duration: float, seed: int = 1):
    sc = make_scenario(scenario, scene.anatomy, seed=seed, duration=duration)
    oracle = OraclePerception(scene.intrinsics, seed=seed)
    return run_episode(
        scene, sc, make_method(method, scene.problem, 1e-3), oracle, method_name=method
    )


class _Hold:
    """Holds a configuration: exercises the runner without a controller."""

    def __init__(self, q: np.ndarray):
        self.q = q
        self.tracked = 0

    def track(self, target: object, q: np.ndarray, lam: float) -> None:
        self.tracked += 1

    def step(self, q: np.ndarray, lam: float) -> SimpleNamespace:
        diag = SimpleNamespace(rcm_error=0.0, step_time=1e-6, stopped=False, reason="")
        return SimpleNamespace(
            q_next=self.q, qdot=np.zeros(self.q.size), lam_next=lam, diagnostics=diag
        )


def test_runner_rates_and_log_shapes(panda: Scene) -> None:
    sc = make_scenario("trajectory_following", panda.anatomy, seed=0, duration=0.5)
    hold = _Hold(panda.q0)
    log = run_episode(
        panda, sc, hold, OraclePerception(panda.intrinsics), target_factory=lambda o: o
    )
    assert log.t.shape == (500,) and log.q.shape == (500, panda.robot.nq)
    assert log.frame_t.shape == (15,) and hold.tracked == 15  # 30 Hz
    np.testing.assert_allclose(np.diff(log.frame_t), 1 / 30, atol=1e-3)
    assert np.all(log.min_distance > 0.05)
    assert log.meta["scenario"] == "trajectory_following"
    with pytest.raises(SimError, match="camera_rate.*5000"):
        run_episode(panda, sc, hold, OraclePerception(panda.intrinsics), camera_rate=5000.0)


@pytest.mark.parametrize("problem", ["panda", "xarm7"])
def test_closed_loop_keeps_the_rcm_error_below_half_a_millimetre(problem: str) -> None:
    scene = Scene.from_problem(problem)
    log = _run(scene, "trajectory_following", "hqp", duration=1.5)
    rcm = rcm_errors(scene.kin, log.q, log.lam, scene.problem.p_trocar)
    assert rcm.max() <= 0.5e-3
    assert not log.stopped.any()
    # the controller saw the same error at the measured state
    np.testing.assert_allclose(log.rcm_error_ctrl, rcm, atol=1e-12)
    # the camera moved (it is tracking) and the command went through the dynamics:
    # the measured configuration lags the commanded one
    assert np.ptp(log.p_cam, axis=0).max() > 1e-3
    lag = np.abs(log.q[1:] - log.q_cmd[:-1]).max()
    assert lag > 1e-7


@pytest.mark.parametrize("method", ["hqp", "pinv"])
def test_target_reaching_reduces_the_centering_error_by_80_percent(
    panda: Scene, method: str
) -> None:
    log = _run(panda, "target_reaching", method, duration=2.0)  # first hold: 2.5 s
    e = centering_error(log.pixel_gt, panda.intrinsics)
    assert e[0] > 50.0  # the first target starts off-centre
    assert e[-1] <= 0.2 * e[0]
    rcm = rcm_errors(panda.kin, log.q, log.lam, panda.problem.p_trocar)
    assert rcm.max() <= 0.5e-3


def test_axial_regulation_keeps_the_working_distance_when_the_tissue_rises(
    panda: Scene,
) -> None:
    """depth_change lifts the tissue towards the camera (18.75 mm at t = 2 s); the
    oracle's depth error drives lambda so that the camera backs off."""
    log = _run(panda, "depth_change", "hqp", duration=2.05)
    wd = log.meta["working_distance"]
    k = int(np.argmin(np.abs(log.frame_t - 2.0)))
    # without regulation the target would be ~19 mm closer than the working distance
    assert abs(log.depth_gt[k] - wd) < 0.4 * 0.01875
    assert log.lam[-1] > log.lam[0] + 0.015  # shallower insertion: the camera retracted
    rcm = rcm_errors(panda.kin, log.q, log.lam, panda.problem.p_trocar)
    assert rcm.max() <= 0.5e-3
