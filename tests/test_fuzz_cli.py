"""Hostile and careless command lines: every bad value is exit 2 with a message, no output is
lost or half-written, Ctrl-C is exit 130 and keeps what was completed."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rcmctl.cli import EXIT_BAD_INPUT, EXIT_INTERRUPTED, build_parser, main

cv2 = pytest.importorskip("cv2", reason="perceive reads videos with OpenCV")
PANDA_TOML = str(Path(__file__).resolve().parent.parent / "problems" / "panda.toml")

# (command, flag, extra argv, the admissible range as a predicate on the parsed number)
NUMERIC_FLAGS = [
    ("bench", "--repeat", ["kinematics"], lambda x: x >= 1),
    ("solve-init", "--grid", [], lambda x: x >= 1),
    ("solve-init", "--scope-length", [], lambda x: x > 0),
    ("solve-init", "--radius", [], lambda x: x > 0),
    ("perceive", "--min-score", ["--video", "v.mp4", "--out", "o.jsonl"], lambda x: 0 <= x <= 1),
    ("perceive", "--max-frames", ["--video", "v.mp4", "--out", "o.jsonl"], lambda x: x >= 1),
    ("compare", "--duration", ["--out", "d"], lambda x: x > 0),
    ("compare", "--camera-rate", ["--out", "d"], lambda x: x > 0),
    ("compare", "--dropout-rate", ["--out", "d"], lambda x: 0 <= x <= 1),
    ("track", "--camera-rate", ["--video", "v.mp4"], lambda x: x > 0),
]

values = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "-5", "0", "1e999", "", "abc", "0x10", "1,5", "--"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**6), max_value=10**6).map(str),
    st.text(max_size=8),
).filter(lambda v: v != "--")  # argparse itself reads "--opt=--" as an empty list


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=st.sampled_from(NUMERIC_FLAGS), value=values)
def test_a_numeric_flag_is_parsed_in_range_or_refused_with_exit_2(case, value) -> None:
    command, flag, extra, admissible = case
    argv = [command, *extra, f"{flag}={value}"]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = build_parser().parse_args(argv)
    except SystemExit as exc:
        assert exc.code == EXIT_BAD_INPUT
        assert flag in err.getvalue()
        return
    parsed = getattr(args, flag.lstrip("-").replace("-", "_"))
    assert math.isfinite(parsed) and admissible(parsed), (argv, parsed)


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("clip") / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (96, 80))
    rng = np.random.default_rng(0)
    for _ in range(8):
        writer.write(rng.integers(0, 255, (80, 96, 3), dtype=np.uint8))
    writer.release()
    return path


def _perceive(*argv: str) -> int:
    return main(["perceive", *argv])


def test_outputs_that_collide_with_the_input_or_each_other_are_refused(
    clip: Path, tmp_path: Path, capsys
) -> None:
    original = clip.read_bytes()
    link = tmp_path / "link.mp4"
    link.symlink_to(clip)
    hard = tmp_path / "hard.mp4"
    os.link(clip, hard)
    for out in (clip, link, hard):
        assert _perceive("--video", str(clip), "--out", str(out)) == EXIT_BAD_INPUT
        assert "--video" in capsys.readouterr().err
    assert clip.read_bytes() == original
    out = tmp_path / "t.mp4"  # a video name, so that only the collision is wrong
    out.write_text("keep me\n")
    code = _perceive("--video", str(clip), "--out", str(out), "--annotate", str(out))
    assert code == EXIT_BAD_INPUT and "same file" in capsys.readouterr().err
    assert out.read_text() == "keep me\n"


@pytest.mark.parametrize("annotate", ["folder", "notes.txt"])
def test_annotate_to_a_folder_or_a_non_video_name_writes_nothing(
    clip: Path, tmp_path: Path, annotate: str, capsys
) -> None:
    target = tmp_path / annotate
    if annotate == "folder":
        target.mkdir()
    out = tmp_path / "t.jsonl"
    assert _perceive("--video", str(clip), "--out", str(out), "--annotate", str(target)) == 2
    assert "--annotate" in capsys.readouterr().err
    assert not out.exists()
    assert target.is_dir() if annotate == "folder" else not target.exists()


def test_a_video_without_frames_leaves_an_existing_output_untouched(tmp_path: Path, capsys) -> None:
    empty = tmp_path / "empty.mp4"
    writer = cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (64, 48))
    writer.release()
    if not empty.exists():  # some OpenCV builds write no file at all without frames
        empty.write_bytes(b"\x00" * 64)
    out = tmp_path / "t.jsonl"
    out.write_text("an earlier run\n")
    assert _perceive("--video", str(empty), "--out", str(out)) == EXIT_BAD_INPUT
    assert "empty.mp4" in capsys.readouterr().err
    assert out.read_text() == "an earlier run\n"


def test_ctrl_c_mid_stream_exits_130_and_keeps_every_complete_line(
    clip: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    from perception.tracker import SurgLATTracker

    real_step = SurgLATTracker.step
    calls = {"n": 0}

    def step(self, frame):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real_step(self, frame)

    monkeypatch.setattr(SurgLATTracker, "step", step)
    out = tmp_path / "t.jsonl"
    assert _perceive("--video", str(clip), "--out", str(out)) == EXIT_INTERRUPTED
    assert "after 3 frames" in capsys.readouterr().err
    lines = out.read_text().splitlines()
    assert [json.loads(x)["frame"] for x in lines] == [0, 1, 2]


def test_a_full_disk_leaves_the_previous_json_whole(tmp_path: Path, monkeypatch, capsys) -> None:
    import rcmctl._io as io_mod

    target = tmp_path / "r.json"
    target.write_text('{"previous": true}\n')

    def no_space(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(io_mod.os, "fsync", no_space)
    code = main(["solve-init", "--problem", "panda", "--grid", "3", "--json", str(target)])
    assert code == EXIT_BAD_INPUT
    assert "No space left" in capsys.readouterr().err
    assert target.read_text() == '{"previous": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no temporary left


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (
            ["solve-init", "--problem", "panda", "--q0", "1e300", "0", "0", "0", "0", "0", "0"],
            "--q0",
        ),
        (["solve-init", "--problem", "panda", "--grid", "10000"], "--force"),
        (["solve-init", "--problem", "panda", "--json", "."], "folder"),
        (
            ["solve-init", "--problem", "problems/panda.toml", "--json", "problems/panda.toml"],
            "same file",
        ),
        (["compare", "--out", __file__, "--duration", "0.1"], "existing file"),
        (["compare", "--out", "x", "--duration", "1e12"], "--force"),
        (["track", "--video", "v.mp4", "--log", "l.txt"], ".npz"),
        (["info", "--problem", "no_such_problem"], "no_such_problem"),
    ],
)
def test_bad_values_exit_2_naming_them(argv: list[str], fragment: str, capsys) -> None:
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err and err.count("\n") == 1


def test_scope_too_long_for_the_insertion_range_is_infeasible_exit_3(capsys) -> None:
    assert main(["solve-init", "--problem", "panda", "--scope-length", "3"]) == 3
    assert "insertion range" in capsys.readouterr().err


def test_an_internal_error_is_one_line_without_traceback(monkeypatch, capsys) -> None:
    import rcmctl.cli.info as info

    def boom(args):
        raise ZeroDivisionError("a defect")

    monkeypatch.setattr(info, "run", boom)
    monkeypatch.delenv("RCMCTL_DEBUG", raising=False)
    assert main(["info"]) == 1
    err = capsys.readouterr().err
    assert "internal error (ZeroDivisionError: a defect)" in err and "Traceback" not in err


def test_perception_bench_on_a_cuda_device_without_cuda_is_exit_2(capsys) -> None:
    import torch

    from perception.bench import main as bench_main

    if torch.cuda.is_available():
        pytest.skip("this torch build has CUDA")
    assert bench_main(["--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device 'cuda'" in err and "no CUDA" in err


def test_a_corrupt_depth_anything_file_is_a_typed_error(tmp_path: Path, capsys) -> None:
    from perception.depth import DepthAnythingEstimator
    from perception.errors import WeightsNotFound

    (tmp_path / "config.json").write_text(json.dumps({"model_type": "depth_anything"}))
    (tmp_path / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(WeightsNotFound, match=str(tmp_path)):
        DepthAnythingEstimator(tmp_path)


def test_evaluate_shows_progress_on_stderr(tmp_path: Path) -> None:
    import subprocess
    import sys

    data = tmp_path / "data"
    gen = ["generate", "--out", str(data), "--train-videos", "1", "--val-videos", "2"]
    gen += ["--frames-min", "8", "--frames-max", "8"]
    subprocess.run([sys.executable, "-m", "perception", *gen], check=True, capture_output=True)
    ev = ["evaluate", "--data", str(data), "--split", "val", "--baselines", "center"]
    proc = subprocess.run(
        [sys.executable, "-m", "perception", *ev],
        capture_output=True,
        text=True,
        check=True,
    )
    lines = [x for x in proc.stderr.splitlines() if x.startswith("evaluate: ")]
    assert [x.split(" (")[0] for x in lines] == [
        "evaluate: method 1/1 Fixed centre box: video 1/2",
        "evaluate: method 1/1 Fixed centre box: video 2/2",
    ]
    assert "Fixed centre box" in proc.stdout


def test_a_stream_on_a_really_full_disk_keeps_only_complete_lines(tmp_path: Path) -> None:
    """RLIMIT_FSIZE makes the kernel refuse bytes past 100 like a full disk would (the
    buffered file fails again when it is closed)."""
    import subprocess
    import sys

    path = tmp_path / "t.jsonl"
    code = f"""
import resource, signal
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (100, 100))
from rcmctl._io import JsonLinesSink
from rcmctl.errors import InvalidValue
sink = JsonLinesSink({str(path)!r})
try:
    for i in range(10):
        sink.write('{{"frame": %d, "pad": "xxxxxxxxxxxxxxxxxxxxxxxxx"}}' % i)
except InvalidValue as exc:
    print(exc)
sink.close()
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout
    lines = path.read_text().splitlines()
    assert f"{len(lines)} complete lines kept" in out
    assert lines and all(json.loads(x)["pad"] for x in lines)  # every line whole
