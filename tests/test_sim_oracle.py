"""Oracle perception: exact projection without noise, the configured noise and dropout
statistics, occlusion, latency, depth error sign; metrics and episode logs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from rcmctl.errors import InvalidShape, SimError
from rcmctl.kinematics.camera import Intrinsics, project
from rcmctl.sim.log import EpisodeLog
from rcmctl.sim.metrics import (
    center_reference_iou,
    centering_error,
    joint_limit_excess,
    second_differences,
    smoothness,
)
from rcmctl.sim.oracle import OracleConfig, OraclePerception

K = Intrinsics.from_fov(640, 480, 70.0)
T = pin.SE3(np.eye(3), np.zeros(3))  # camera at the origin looking along +z
P = np.array([0.01, -0.005, 0.08])


def _oracle(**kw: float) -> OraclePerception:
    cfg = dict(pixel_std=0.0, dropout_rate=0.0, depth_std=0.0)
    cfg.update(kw)
    return OraclePerception(K, OracleConfig(**cfg), seed=3, working_distance=0.08)


def test_noise_free_oracle_is_the_projection() -> None:
    obs = _oracle().observe(0.1, P, T)
    pixel, z = project(P, T, K)
    assert obs.valid and obs.reason == "ok"
    np.testing.assert_allclose(obs.pixel, pixel)
    assert obs.depth == pytest.approx(z)
    assert obs.depth_error is None  # no axial regulation asked for
    assert obs.stamp == 0.1


def test_pixel_noise_has_the_configured_std_and_scales() -> None:
    o = _oracle(pixel_std=2.0)
    pixel, _ = project(P, T, K)
    err = np.array([o.observe(0.0, P, T).pixel - pixel for _ in range(4000)])
    assert np.std(err) == pytest.approx(2.0, rel=0.06)
    assert abs(np.mean(err)) < 0.1
    o = _oracle(pixel_std=2.0)
    err3 = np.array([o.observe(0.0, P, T, noise_scale=3.0).pixel - pixel for _ in range(4000)])
    assert np.std(err3) == pytest.approx(6.0, rel=0.06)


def test_dropout_bursts_have_the_configured_rate_and_length() -> None:
    rate, length = 0.05, 4.0
    o = _oracle(dropout_rate=rate, dropout_length=length)
    valid = np.array([o.observe(0.0, P, T).valid for _ in range(20000)])
    # stationary probability of the two-state chain
    expected = rate / (rate + 1.0 / length)
    assert np.mean(~valid) == pytest.approx(expected, rel=0.15)
    edges = np.flatnonzero(np.diff(valid.astype(int)) != 0)
    runs = np.diff(edges)[(~valid)[edges[:-1] + 1]]
    assert np.mean(runs) == pytest.approx(length, rel=0.15)


def test_same_seed_same_stream_regardless_of_visibility() -> None:
    a, b = _oracle(pixel_std=1.0), _oracle(pixel_std=1.0)
    seq_a = [a.observe(0.0, P, T, visible=(i % 3 != 0)) for i in range(30)]
    seq_b = [b.observe(0.0, P, T) for _ in range(30)]
    for x, y in zip(seq_a, seq_b, strict=True):
        if x.valid:
            np.testing.assert_array_equal(x.pixel, y.pixel)


def test_occluded_outside_and_behind_are_invalid_and_keep_the_last_pixel() -> None:
    o = _oracle()
    good = o.observe(0.0, P, T)
    occ = o.observe(0.1, P, T, visible=False)
    assert (occ.valid, occ.reason) == (False, "occluded")
    np.testing.assert_array_equal(occ.pixel, good.pixel)
    assert occ.depth is None
    assert o.observe(0.2, np.array([1.0, 0.0, 0.08]), T).reason == "outside"
    assert o.observe(0.3, np.array([0.0, 0.0, -0.08]), T).reason == "behind"


def test_latency_delays_observations_by_whole_frames() -> None:
    o = _oracle(latency_frames=2)
    pts = [P + np.array([0.001 * i, 0.0, 0.0]) for i in range(5)]
    out = [o.observe(0.1 * i, p, T) for i, p in enumerate(pts)]
    assert not out[0].valid and not out[1].valid
    assert out[2].stamp == pytest.approx(0.0)
    np.testing.assert_allclose(out[4].pixel, project(pts[2], T, K)[0])


def test_depth_error_is_positive_when_the_target_is_too_far() -> None:
    o = _oracle()
    far = o.observe(0.0, np.array([0.0, 0.0, 0.12]), T, depth_regulation=True)
    near = o.observe(0.0, np.array([0.0, 0.0, 0.05]), T, depth_regulation=True)
    assert far.depth_error == pytest.approx((0.12 - 0.08) / 0.08)
    assert near.depth_error is not None and near.depth_error < 0


def test_bad_oracle_settings_name_the_value() -> None:
    with pytest.raises(SimError, match="dropout_rate.*1.5"):
        OracleConfig(dropout_rate=1.5)
    with pytest.raises(SimError, match="latency_frames.*-1"):
        OracleConfig(latency_frames=-1)
    with pytest.raises(SimError, match="working_distance.*0"):
        OraclePerception(K, working_distance=0.0)


def test_center_reference_iou_values() -> None:
    c = K.center
    w, h = K.width / 3.0, K.height / 3.0
    offsets = np.array([[0.0, 0.0], [w / 2, 0.0], [w, 0.0], [0.0, -h / 2], [w / 2, h / 2]])
    iou = center_reference_iou(c + offsets, K)
    # half overlap in one axis: I = wh/2, IoU = (wh/2) / (2wh - wh/2) = 1/3
    # half in both: I = wh/4, IoU = (1/4) / (7/4) = 1/7
    np.testing.assert_allclose(iou, [1.0, 1 / 3, 0.0, 1 / 3, 1 / 7])
    np.testing.assert_allclose(centering_error(c + np.array([[3.0, 4.0]]), K), [5.0])
    with pytest.raises(InvalidShape):
        center_reference_iou(np.zeros((3, 3)), K)


def test_smoothness_is_the_mean_second_difference() -> None:
    t = np.arange(10.0)[:, None]
    assert smoothness(np.hstack([t, 2 * t, -t])) == pytest.approx(0.0)  # constant velocity
    assert smoothness(np.hstack([t**2, 0 * t])) == pytest.approx(2.0)  # a_t = 2
    np.testing.assert_allclose(second_differences(t**3)[:, 0], 6 * t[1:-1, 0])
    with pytest.raises(InvalidShape):
        smoothness(np.zeros((2, 3)))


def test_joint_limit_excess() -> None:
    from rcmctl import load_robot

    robot = load_robot("panda")
    q_in = robot.neutral()
    theta = robot.angles(q_in)
    theta[1] = robot.upper[1] + 0.02
    theta[3] = robot.lower[3] - 0.05
    excess = joint_limit_excess(robot, np.array([q_in, robot.configuration(theta)]))
    np.testing.assert_allclose(excess, [0.0, 0.05])


def test_episode_log_round_trip(tmp_path: Path) -> None:
    log = EpisodeLog.allocate({"scenario": "x", "p_trocar": [1.0, 2.0, 3.0]}, 5, 2, 7, 7)
    log.q[:] = np.arange(35.0).reshape(5, 7)
    log.obs_valid[1] = True
    log.stop_reasons.append("t=0.001s: rcm")
    path = log.save(tmp_path / "sub" / "ep.npz")
    back = EpisodeLog.load(path)
    np.testing.assert_array_equal(back.q, log.q)
    np.testing.assert_array_equal(back.obs_valid, log.obs_valid)
    assert back.meta == log.meta and back.stop_reasons == log.stop_reasons
    with pytest.raises(SimError, match="missing.npz"):
        EpisodeLog.load(tmp_path / "missing.npz")
