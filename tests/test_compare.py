"""`rcmctl compare` and `rcmctl track`: all files, all three methods, and metrics that an
independent recomputation from the logged trajectories reproduces."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rcmctl.cli import EXIT_BAD_INPUT, main
from rcmctl.errors import JointNotFound, SimError
from rcmctl.problem import Problem
from rcmctl.sim.compare import (
    METHODS,
    CompareSettings,
    run_compare,
    summary_table,
    with_position_limits,
)
from rcmctl.sim.log import EpisodeLog

SCENARIO = "tissue_manipulation"


@pytest.fixture(scope="module")
def compare_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("compare")
    settings = CompareSettings(scenarios=(SCENARIO,), methods=METHODS, seed=7, duration=0.6)
    run_compare(Problem.load("panda"), settings, out, command="test")
    return out


def test_compare_writes_every_file_for_all_three_methods(compare_dir: Path) -> None:
    summary = json.loads((compare_dir / "summary.json").read_text())
    assert summary["methods"] == ["pinv", "hqp", "placo"]
    assert set(summary["results"][SCENARIO]) == {"pinv", "hqp", "placo"}
    for name in (f"errors_{SCENARIO}.png", f"joints_{SCENARIO}.png", "tick_times.png"):
        data = (compare_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
        assert name in summary["plots"]
    md = (compare_dir / "summary.md").read_text()
    for method in METHODS:
        assert f"| {SCENARIO} | {method} |" in md
        rel = summary["trajectories"][SCENARIO][method]
        log = EpisodeLog.load(compare_dir / rel)
        assert log.meta["method"] == method and log.t.size == 600
        r = summary["results"][SCENARIO][method]
        for key in ("rcm_mean_mm", "rcm_max_mm", "center_mean_px", "center_final_px"):
            assert np.isfinite(r[key])
        for key in ("iou_mean", "smoothness_mm", "min_distance_mm", "tick_median_us"):
            assert np.isfinite(r[key])
        assert r["rcm_max_mm"] <= 0.5
    assert "RCM max [mm]" in summary_table(summary)


def test_rcm_error_recomputed_from_the_joint_logs_matches_the_summary(compare_dir: Path) -> None:
    """Independent of rcmctl.sim.metrics: a fresh RcmKinematics from the logged problem,
    one rcm_error call per logged (q, lambda)."""
    summary = json.loads((compare_dir / "summary.json").read_text())
    for method, rel in summary["trajectories"][SCENARIO].items():
        with np.load(compare_dir / rel) as z:
            meta = json.loads(str(z["meta"]))
            q, lam = z["q"], z["lam"]
            pixel = z["pixel_gt"]
        kin = Problem.load(meta["problem"]).kinematics()
        p_t = np.array(meta["p_trocar"])
        err = np.array(
            [np.linalg.norm(kin.rcm_error(qk, lk, p_t)) for qk, lk in zip(q, lam, strict=True)]
        )
        r = summary["results"][SCENARIO][method]
        assert 1e3 * err.mean() == pytest.approx(r["rcm_mean_mm"], rel=1e-9, abs=1e-12)
        assert 1e3 * err.max() == pytest.approx(r["rcm_max_mm"], rel=1e-9, abs=1e-12)
        cx, cy = meta["intrinsics"][2:4]
        center = np.hypot(pixel[:, 0] - cx, pixel[:, 1] - cy)
        assert center.mean() == pytest.approx(r["center_mean_px"], rel=1e-9)
        assert center[-1] == pytest.approx(r["center_final_px"], rel=1e-9)
        # center-reference IoU (W/3 x H/3 boxes) and smoothness, from the logs alone
        W, H = meta["intrinsics"][4:6]
        w, h = W / 3.0, H / 3.0
        dx, dy = np.abs(pixel[:, 0] - cx), np.abs(pixel[:, 1] - cy)
        inter = np.maximum(0.0, w - dx) * np.maximum(0.0, h - dy)
        iou = np.nan_to_num(inter / (2 * w * h - inter), nan=0.0)
        assert iou.mean() == pytest.approx(r["iou_mean"], rel=1e-9)
        with np.load(compare_dir / rel) as z:
            p = z["p_cam"]
        a_t = p[2:] - 2 * p[1:-1] + p[:-2]
        assert 1e3 * np.linalg.norm(a_t, axis=1).mean() == pytest.approx(
            r["smoothness_mm"], rel=1e-9
        )


def test_summary_is_strict_json_and_a_too_short_run_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "short"
    argv = ["compare", "--problem", "panda", "--scenario", "target_reaching", "--methods", "hqp"]
    assert main([*argv, "--duration", "0.04", "--out", str(out)]) == 0  # < 3 camera frames

    def refuse(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    summary = json.loads((out / "summary.json").read_text(), parse_constant=refuse)
    assert summary["results"]["target_reaching"]["hqp"]["smoothness_mm"] is None
    assert main([*argv, "--duration", "0.0001", "--out", str(out)]) == EXIT_BAD_INPUT


def test_cli_compare_and_its_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cmp"
    argv = ["compare", "--problem", "panda", "--scenario", "depth_change", "--methods", "hqp"]
    assert main([*argv, "--duration", "0.3", "--seed", "3", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seed"] == 3 and summary["duration_s"] == 0.3
    assert "--seed 3" in summary["command"]
    assert main(["compare", "--scenario", "no_such", "--out", str(out)]) == EXIT_BAD_INPUT
    assert "no_such" in capsys.readouterr().err
    assert main(["compare", "--methods", "ik", "--out", str(out)]) == EXIT_BAD_INPUT
    assert "'ik'" in capsys.readouterr().err


def test_cli_track_records_a_video(tmp_path: Path) -> None:
    cv2 = pytest.importorskip("cv2", reason="opencv-python-headless writes the video")
    from rcmctl.errors import RenderUnavailable
    from rcmctl.sim.render import LaparoscopeRenderer
    from rcmctl.sim.scene import Scene

    try:
        LaparoscopeRenderer(Scene.from_problem("panda"), 32, 24).close()
    except RenderUnavailable as exc:
        pytest.skip(f"no OpenGL context for offscreen rendering: {exc}")
    video = tmp_path / "view.mp4"
    argv = ["track", "--scenario", "bleeding", "--video", str(video), "--duration", "0.3"]
    assert main([*argv, "--log", str(tmp_path / "log.npz")]) == 0
    cap = cv2.VideoCapture(str(video))
    frames = 0
    ok, img = cap.read()
    while ok:
        frames += 1
        assert img.shape == (240, 320, 3)
        ok, img = cap.read()
    cap.release()
    assert frames == 9  # 0.3 s at 30 Hz
    assert EpisodeLog.load(tmp_path / "log.npz").frame_t.size == 9


@pytest.mark.slow
def test_every_scenario_on_xarm7_keeps_the_trocar_and_recenters(tmp_path: Path) -> None:
    """End to end (~1 min): all scenarios, all methods, on the second robot."""
    from rcmctl.sim.scenarios import SCENARIOS

    settings = CompareSettings(scenarios=tuple(SCENARIOS), seed=11, duration=4.0)
    summary = run_compare(Problem.load("xarm7"), settings, tmp_path)
    for scenario, per in summary["results"].items():
        for method, r in per.items():
            assert r["rcm_max_mm"] <= 0.5, (scenario, method)
            assert r["stopped_ticks"] == 0, (scenario, method)
            if method == "hqp":
                assert r["limit_violations"] == 0, scenario
        if scenario == "target_reaching":
            assert all(r["center_final_px"] < 20.0 for r in per.values())


def test_hqp_keeps_a_joint_limit_under_dynamics_that_pinv_crosses(tmp_path: Path) -> None:
    """panda_joint7 restricted to <= 1.25 rad (q0: 1.2); the figure eight needs ~1.33."""
    problem = with_position_limits(Problem.load("panda"), ["panda_joint7=-2.8973,1.25"])
    assert problem.robot().upper[6] == 1.25
    settings = CompareSettings(
        scenarios=("trajectory_following",), methods=("pinv", "hqp"), seed=0, duration=1.0
    )
    r = run_compare(problem, settings, tmp_path)["results"]["trajectory_following"]
    assert r["pinv"]["limit_excess_mrad"] > 10.0 and r["pinv"]["limit_violations"] > 100
    assert r["hqp"]["limit_excess_mrad"] < 1.0
    # the measured joint (not just the command) stays on the limit
    log = EpisodeLog.load(tmp_path / "trajectories" / "trajectory_following__hqp.npz")
    assert log.q[:, 6].max() <= 1.25 + 1e-3
    assert log.q[:, 6].max() >= 1.25 - 1e-3  # it did reach the limit


def test_position_limit_overrides_are_validated() -> None:
    panda = Problem.load("panda")
    for bad in ("panda_joint7", "panda_joint7=1.0", "panda_joint7=2,1", "panda_joint7=a,b"):
        with pytest.raises(SimError, match="position-limit"):
            with_position_limits(panda, [bad])
    with pytest.raises(JointNotFound, match="no_joint.*panda_joint1"):
        with_position_limits(panda, ["no_joint=-1,1"])


def test_a_failing_peer_becomes_a_recorded_stop_not_a_crash() -> None:
    from rcmctl.sim.compare import PeerMethod, make_method
    from rcmctl.sim.oracle import OraclePerception
    from rcmctl.sim.runner import run_episode
    from rcmctl.sim.scenarios import make_scenario
    from rcmctl.sim.scene import Scene

    class Failing:
        def __init__(self, after: int):
            self.calls, self.after = 0, after

        def step(self, q: np.ndarray, lam: float, references: object) -> object:
            self.calls += 1
            if self.calls > self.after:
                raise RuntimeError("QPError: infeasible")
            return reference.step(q, lam)

    scene = Scene.from_problem("panda")
    reference = make_method("pinv", scene.problem, 1e-3)
    ctrl = make_method("pinv", scene.problem, 1e-3)
    peer = Failing(after=50)
    method = PeerMethod(ctrl, peer)
    sc = make_scenario("target_reaching", scene.anatomy, duration=0.2)
    log = run_episode(scene, sc, method, OraclePerception(scene.intrinsics), method_name="x")
    assert peer.calls == 51  # latched after the failure: the peer is not called again
    assert not log.stopped[:50].any() and log.stopped[50:].all()
    assert log.stop_reasons == ["t=0.050s: peer Failing failed: QPError: infeasible"]
    # a stop holds the measured state with zero velocity
    np.testing.assert_array_equal(log.q_cmd[60], log.q[60])
    assert np.all(log.qdot_cmd[50:] == 0.0)
    # the controller's own stop command (rcmctl.control.safety.stop_command)
    from rcmctl.control.command import Command

    cmd = method.step(log.q[-1], float(log.lam[-1]))
    assert (
        isinstance(cmd, Command) and cmd.diagnostics.stopped and cmd.diagnostics.mode == ctrl.mode
    )
    assert cmd.diagnostics.rcm_error == pytest.approx(
        scene.kin.rcm_error_norm(log.q[-1], float(log.lam[-1]), scene.problem.p_trocar)
    )
