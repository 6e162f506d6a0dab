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


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the small shipped model: one thread is fastest on a busy machine
    yield
    torch.set_num_threads(threads)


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


def test_perceive_depth_reference_temporal(
    video, tmp_path: Path, tiny_depth_anything, capsys
) -> None:
    """--depth-reference temporal: D = rho - rho_set against the first frame (0 there: the
    reference distance, no motion yet), not the per-frame d_op - d_set of the default."""
    argv = ["perceive", "--video", str(video[0]), "--max-frames", "4"]
    argv += ["--depth-weights", str(tiny_depth_anything), "--min-score", "0"]
    runs = {}
    for ref in ("frame", "temporal"):
        out = tmp_path / f"{ref}.jsonl"
        assert main([*argv, "--out", str(out), "--depth-reference", ref]) == 0
        assert f"with depth (reference {ref})" in capsys.readouterr().out
        runs[ref] = [json.loads(x) for x in out.read_text().splitlines()]
    frame, temporal = runs["frame"], runs["temporal"]
    assert all(isinstance(x["D"], float) and np.isfinite(x["D"]) for x in temporal)
    assert temporal[0]["D"] == 0.0 and frame[0]["D"] != 0.0
    assert [x["x"] for x in temporal] == [x["x"] for x in frame]  # the same tracker
    default = tmp_path / "default.jsonl"
    assert main([*argv, "--out", str(default)]) == 0  # the default stays the paper's D
    assert [json.loads(x)["D"] for x in default.read_text().splitlines()] == [x["D"] for x in frame]
    capsys.readouterr()
    bad = ["perceive", "--video", str(video[0]), "--out", str(tmp_path / "b.jsonl")]
    assert main([*bad, "--depth-reference", "temporal"]) == EXIT_BAD_INPUT
    assert "--depth-reference temporal needs --depth-weights" in capsys.readouterr().err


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


def _write(path: Path, frames: list[np.ndarray], fps: float = 25.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def _pillarbox(frame: np.ndarray, pad: int) -> np.ndarray:
    out = np.zeros((frame.shape[0], frame.shape[1] + 2 * pad, 3), np.uint8)
    out[:, pad : pad + frame.shape[1]] = frame
    return out


@pytest.fixture(scope="module")
def pillarboxed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4:3-ish synthetic clip pillarboxed into a 16:9 frame (as real recordings come)."""
    from perception.data.synthetic import SyntheticConfig, render_video

    v = render_video(4243, SyntheticConfig(frames_min=12, frames_max=12))
    return _write(tmp_path_factory.mktemp("pb") / "pb.mp4", [_pillarbox(f, 68) for f in v.frames])


@pytest.mark.parametrize("model", ["surglat", "surglat-tips", "classical"])
def test_the_picture_inside_black_borders_is_found_and_results_stay_in_it(
    pillarboxed: Path, tmp_path: Path, model: str, capsys
) -> None:
    out = tmp_path / "t.jsonl"
    assert main(["perceive", "--video", str(pillarboxed), "--out", str(out), "--model", model]) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == 12
    for x in lines:
        assert x["picture"] == [68, 0, 388, 256] and x["picture_found"]
        assert x["picture_circle"] is None
        assert 68 <= x["x"] < 388 and 0 <= x["y"] < 256
        x0, y0, x1, y1 = x["box_px"]
        assert 68 <= x0 <= x1 <= 388 and 0 <= y0 <= y1 <= 256
    assert f"model {model}" in capsys.readouterr().out
    # --picture full: the tracker sees the whole frame, black bars included
    assert main(["perceive", "--video", str(pillarboxed), "--out", str(out), "--picture", "full",
                 "--model", model, "--max-frames", "2"]) == 0  # fmt: skip
    assert json.loads(out.read_text().splitlines()[0])["picture"] == [0, 0, 456, 256]


def test_a_fixed_picture_rectangle_and_one_outside_the_frame(
    pillarboxed: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "t.jsonl"
    argv = ["perceive", "--video", str(pillarboxed), "--out", str(out), "--max-frames", "2"]
    assert main([*argv, "--picture", "70,2,380,250"]) == 0
    assert json.loads(out.read_text().splitlines()[0])["picture"] == [70, 2, 380, 250]
    out.write_text("previous run\n")
    assert main([*argv, "--picture", "0,0,500,256"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "--picture 0,0,500,256" in err and "456 x 256" in err
    assert out.read_text() == "previous run\n"
    for bad in ("10,10,5,20", "1,2,3", "left"):
        with pytest.raises(SystemExit) as exc:
            main([*argv, "--picture", bad])
        assert exc.value.code == EXIT_BAD_INPUT and "--picture" in capsys.readouterr().err


def test_classical_model_takes_no_checkpoint(pillarboxed: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "t.jsonl"
    argv = ["perceive", "--video", str(pillarboxed), "--out", str(out), "--model", "classical"]
    assert main([*argv, "--checkpoint", str(tmp_path / "m.pt")]) == EXIT_BAD_INPUT
    assert "--checkpoint" in capsys.readouterr().err and not out.exists()


def test_an_all_black_video_warns_and_uses_the_full_frame(tmp_path: Path, capsys) -> None:
    video = _write(tmp_path / "black.mp4", [np.zeros((96, 128, 3), np.uint8)] * 4)
    out = tmp_path / "t.jsonl"
    assert main(["perceive", "--video", str(video), "--out", str(out)]) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert all(x["picture"] == [0, 0, 128, 96] and not x["picture_found"] for x in lines)
    err = capsys.readouterr().err
    assert "no picture area found" in err and "full frame" in err


def test_a_cut_restarts_the_tracker_on_the_new_picture(tmp_path: Path, capsys) -> None:
    from perception.data.synthetic import SyntheticConfig, render_video

    a = render_video(51, SyntheticConfig(frames_min=10, frames_max=10)).frames
    b = render_video(52, SyntheticConfig(frames_min=10, frames_max=10)).frames
    second = [cv2.resize(f, (456, 200), interpolation=cv2.INTER_AREA) for f in b]
    frames = [_pillarbox(f, 68) for f in a] + [
        np.pad(f, ((28, 28), (0, 0), (0, 0)))
        for f in second  # letterboxed
    ]
    out = tmp_path / "t.jsonl"
    assert main(["perceive", "--video", str(_write(tmp_path / "cut.mp4", frames)),
                 "--out", str(out)]) == 0  # fmt: skip
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert {tuple(x["picture"]) for x in lines[:10]} == {(68, 0, 388, 256)}
    assert {tuple(x["picture"]) for x in lines[10:]} == {(0, 28, 456, 228)}
    assert "1 restarts" in capsys.readouterr().out


@pytest.mark.parametrize("model", ["surglat", "surglat-tips", "classical"])
def test_a_video_too_small_to_track_is_exit_2_and_keeps_the_output(
    tmp_path: Path, capsys, model: str
) -> None:
    """A 1 x 1 pixel video gave 'valid' targets with a score of 0.21 and no warning."""
    path = tmp_path / "one.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (1, 1))
    for _ in range(5):
        writer.write(np.full((1, 1, 3), 128, np.uint8))
    writer.release()
    out = tmp_path / "t.jsonl"
    out.write_text("earlier\n")
    assert main(["perceive", "--video", str(path), "--out", str(out), "--model", model]) == 2
    assert "1 x 1 px; expected at least 16 x 16" in capsys.readouterr().err
    assert out.read_text() == "earlier\n"
