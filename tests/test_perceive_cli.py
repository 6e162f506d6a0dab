"""`rcmctl perceive`: a video through the shipped SurgLAT checkpoint into target lines that
the controller accepts; bad inputs exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rcmctl import Target
from rcmctl.cli import EXIT_BAD_INPUT, main

cv2 = pytest.importorskip("cv2", reason="the perception extra reads the video")


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    from perception.data.synthetic import SyntheticConfig, render_video

    v = render_video(4242, SyntheticConfig(frames_min=24, frames_max=24))
    path = tmp_path_factory.mktemp("video") / "in.mp4"
    h, w = v.frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (w, h))
    for frame in v.frames:
        writer.write(frame)
    writer.release()
    return path, v.boxes


def test_perceive_writes_one_target_per_frame(video, tmp_path: Path, capsys) -> None:
    path, boxes = video
    out, ann = tmp_path / "targets.jsonl", tmp_path / "annotated.mp4"
    assert main(["perceive", "--video", str(path), "--out", str(out), "--annotate", str(ann)]) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["frame"] for x in lines] == list(range(len(boxes)))
    assert lines[1]["stamp"] == pytest.approx(1 / 25.0)
    assert all(x["D"] is None for x in lines)  # no depth model given
    # the targets follow the attention box: mean centre error well under the image size
    w, h = 320, 256
    gt = boxes[:, :2] * [w, h]
    err = np.hypot(*(np.array([[x["x"], x["y"]] for x in lines]) - gt).T)
    assert np.median(err) < 0.25 * np.hypot(w, h)
    # every line is a controller target
    t = Target.from_perception(lines[3])
    assert t.pixel == (lines[3]["x"], lines[3]["y"]) and t.depth_error is None
    cap = cv2.VideoCapture(str(ann))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == len(boxes)
    assert "24 frames at 25 fps" in capsys.readouterr().out


def test_perceive_with_a_depth_model_reports_D(video, tmp_path: Path, tiny_depth_anything) -> None:
    weights = tiny_depth_anything
    out = tmp_path / "t.jsonl"
    argv = ["perceive", "--video", str(video[0]), "--out", str(out), "--max-frames", "5"]
    assert main([*argv, "--depth-weights", str(weights)]) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == 5
    assert all(isinstance(x["D"], float) and np.isfinite(x["D"]) for x in lines)
    assert Target.from_perception(lines[0]).depth_error == lines[0]["D"]


def test_bad_inputs_exit_2(tmp_path: Path, capsys) -> None:
    out = str(tmp_path / "t.jsonl")
    assert main(["perceive", "--video", str(tmp_path / "none.mp4"), "--out", out]) == EXIT_BAD_INPUT
    assert "none.mp4" in capsys.readouterr().err
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video")
    assert main(["perceive", "--video", str(junk), "--out", out]) == EXIT_BAD_INPUT
    assert "junk.mp4" in capsys.readouterr().err
    missing = tmp_path / "nope"
    args = ["perceive", "--video", str(junk), "--out", out, "--depth-weights", str(missing)]
    assert main(args) == EXIT_BAD_INPUT


def test_from_perception_accepts_objects_and_rejects_missing_pixels() -> None:
    class T:
        x, y, D, valid, stamp = 10.0, 20.0, 0.1, False, 0.5

    t = Target.from_perception(T())
    assert t.pixel == (10.0, 20.0) and t.depth_error == 0.1 and not t.valid and t.stamp == 0.5
    from rcmctl.errors import InvalidValue

    with pytest.raises(InvalidValue, match="needs x and y"):
        Target.from_perception({"y": 3.0})
