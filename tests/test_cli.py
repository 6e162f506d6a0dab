"""The rcmctl command line: exit codes and the kinematic summary."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rcmctl.cli import EXIT_BAD_INPUT, main


def test_info_prints_the_kinematic_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", "--problem", "panda"]) == 0
    out = capsys.readouterr().out
    assert "lambda       0.714" in out
    assert "J_rcm        3 x 8, rank 3" in out


def test_bad_problem_gives_exit_code_2_naming_it(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", "--problem", "no_such_problem"]) == EXIT_BAD_INPUT
    assert "no_such_problem" in capsys.readouterr().err


def test_console_entry_point_runs_without_torch() -> None:
    code = "import sys, rcmctl.cli; rcmctl.cli.main(['info']); assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


def test_track_snapshot_is_the_last_video_frame(tmp_path) -> None:
    cv2 = pytest.importorskip("cv2", reason="opencv-python-headless writes the video")
    from rcmctl.errors import RenderUnavailable
    from rcmctl.sim.render import LaparoscopeRenderer
    from rcmctl.sim.scene import Scene

    try:
        LaparoscopeRenderer(Scene.from_problem("panda"), 32, 24).close()
    except RenderUnavailable as exc:
        pytest.skip(f"no OpenGL context for offscreen rendering: {exc}")
    video, png = tmp_path / "view.mp4", tmp_path / "view.png"
    png.write_bytes(b"an older picture")
    argv = ["track", "--scenario", "target_reaching", "--duration", "0.2"]
    assert main([*argv, "--video", str(video), "--snapshot", str(png)]) == 0
    snap = cv2.imread(str(png))
    assert snap is not None and snap.shape == (240, 320, 3)
    cap = cv2.VideoCapture(str(video))
    last = None
    ok, img = cap.read()
    while ok:
        last = img
        ok, img = cap.read()
    cap.release()
    # the video is mp4v-compressed, the PNG lossless: equal up to the codec's error
    assert last is not None and np.abs(last.astype(int) - snap.astype(int)).mean() < 6.0
    assert not list(tmp_path.glob(".*tmp*")), "the temporary file was left behind"
