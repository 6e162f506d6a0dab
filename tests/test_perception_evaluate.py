"""Evaluate command: baselines, a checkpoint, the failure rule and the table."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from perception.backbones import CNNEncoder
from perception.baselines import CenterBoxBaseline, MILBaseline
from perception.checkpoint import load_model, save_model
from perception.cli import main
from perception.config import SurgLATConfig
from perception.data.surgatt import SurgAttDataset
from perception.data.synthetic import SyntheticConfig, write_split
from perception.errors import InvalidConfig, WeightsNotFound
from perception.evaluate import evaluate_split, format_table
from perception.metrics import box_iou
from perception.model import SurgLAT


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    cfg = SyntheticConfig(width=64, height=48, frames_min=10, frames_max=12)
    write_split(root, "train", 1, seed=1, cfg=cfg)
    write_split(root, "val", 2, seed=1, cfg=cfg)
    torch.manual_seed(0)
    model = SurgLAT(
        CNNEncoder(32, 16, depth=2, width=8),
        SurgLATConfig(
            input_size=32, grid=8, embed_dim=16, hidden_dim=16, num_heads=2, heatmap_size=8
        ),
    )
    ckpt = root / "tiny.pt"
    save_model(ckpt, model)
    return root, ckpt


def test_checkpoint_round_trip(setup):
    _, ckpt = setup
    model = load_model(ckpt)
    again = load_model(ckpt)
    x = torch.rand(1, 2, 3, 32, 32)
    with torch.no_grad():
        torch.testing.assert_close(model(x)[0].heatmap, again(x)[0].heatmap)


def test_bad_checkpoint_paths(tmp_path):
    with pytest.raises(WeightsNotFound, match="nothing.pt"):
        load_model(tmp_path / "nothing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(WeightsNotFound, match="readable torch checkpoint"):
        load_model(bad)


def test_evaluate_split_metrics(setup):
    root, ckpt = setup
    res = evaluate_split(root, "val", {"tiny": str(ckpt)}, ["center", "mil"], threads=1)
    assert res["_meta"]["resolution"] == "64x48" and res["_meta"]["videos"] == 2
    names = [k for k in res if k != "_meta"]
    assert names == ["Fixed centre box", "OpenCV TrackerMIL (GT init)", "tiny"]
    # the centre box's IoU recomputed by hand over the scored frames (all but the first)
    ds = SurgAttDataset(root, "val")
    train = SurgAttDataset(root, "train")
    mw = np.mean([f.box[2] for f in train.videos[0].frames])
    mh = np.mean([f.box[3] for f in train.videos[0].frames])
    ious = []
    for v in ds.videos:
        for f in v.frames[1:]:
            cx, cy, w, h = f.box
            gt = np.array(
                [[(cx - w / 2) * 64, (cy - h / 2) * 48, (cx + w / 2) * 64, (cy + h / 2) * 48]]
            )
            pred = np.array([[(1 - mw) * 32, (1 - mh) * 24, (1 + mw) * 32, (1 + mh) * 24]])
            ious.append(box_iou(pred, gt)[0])
    assert res["Fixed centre box"]["iou"] == pytest.approx(np.mean(ious))
    assert res["Fixed centre box"]["frames"] == len(ious)
    for r in names:
        m = res[r]
        assert 0 <= m["iou"] <= 1 and m["mce_px"] >= 0 and 0 <= m["map50_95"] <= m["map50"] <= 1
        assert len(m["nce_curve"]) == 10 and m["fps"] > 0
    table = format_table(res, root, "val")
    assert "MCE in pixels at 64x48" in table and "tiny" in table


def test_mil_failure_is_a_missing_prediction():
    mil = MILBaseline()
    box, score = mil.step(np.zeros((20, 20, 3), np.uint8))  # never initialised
    assert np.isnan(box).all() and np.isnan(score)


def test_center_box_baseline():
    box, score = CenterBoxBaseline(0.5, 0.25).step(np.zeros((40, 100, 3), np.uint8))
    np.testing.assert_allclose(box, [25, 15, 75, 25])
    assert score == 1.0


def test_tips_rows_run_each_checkpoint_refined_onto_tips(setup, tmp_path):
    """`evaluate --tips`: a "NAME + tips" row per checkpoint, from a TipRefinedTracker (its
    centres differ from the model's only where a tip was taken)."""
    root, ckpt = setup
    res = evaluate_split(root, "val", {"tiny": str(ckpt)}, [], threads=1, tips=True)
    assert [k for k in res if k != "_meta"] == ["tiny", "tiny + tips"]
    assert res["tiny + tips"]["frames"] == res["tiny"]["frames"]
    assert main(["evaluate", "--data", str(root), "--checkpoint", f"mine={ckpt}", "--baselines",
                 "", "--tips", "--json", str(tmp_path / "r.json")]) == 0  # fmt: skip
    assert "mine + tips" in json.loads((tmp_path / "r.json").read_text())


def test_unknown_baseline(setup):
    with pytest.raises(InvalidConfig, match="kcf"):
        evaluate_split(setup[0], "val", {}, ["kcf"])


def test_cli_evaluate_and_generate(setup, tmp_path, capsys):
    root, ckpt = setup
    assert (
        main(
            [
                "evaluate",
                "--data",
                str(root),
                "--checkpoint",
                f"mine={ckpt}",
                "--baselines",
                "center",
                "--threads",
                "1",
                "--json",
                str(tmp_path / "r.json"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "mine" in out and "Fixed centre box" in out and (tmp_path / "r.json").is_file()
    assert (
        main(
            [
                "generate",
                "--out",
                str(tmp_path / "g"),
                "--train-videos",
                "1",
                "--val-videos",
                "0",
                "--width",
                "40",
                "--height",
                "32",
                "--frames-min",
                "3",
                "--frames-max",
                "3",
            ]
        )
        == 0
    )
    assert len(list((tmp_path / "g" / "images" / "train" / "synth_train_000").glob("*.jpg"))) == 3


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--max-videos", "-1"], "--max-videos"),  # was a Python slice: 1 of 2 videos scored
        (["--threads", "-3"], "--threads"),  # torch's RuntimeError
        (["--baselines", ""], "--checkpoint/--baselines"),  # nothing to run: StopIteration
        (["--baselines", ",,", "--tips"], "--checkpoint/--baselines"),
        (["--tips"], "--tips"),  # silently ignored without a checkpoint
        (["--checkpoint", "a="], "--checkpoint"),  # "no usable weights at '.'"
        (["--checkpoint", "x=CKPT", "--checkpoint", "x=CKPT"], "given twice"),
        (["--checkpoint", "CKPT", "--checkpoint", "CKPT"], "given twice"),  # both stems
        (["--json", "NOFOLDER/r.json"], "--json"),  # failed after the whole run
        (["--json", "TMP"], "--json"),  # a directory
    ],
)
def test_evaluate_flags_that_cannot_work_are_exit_2_before_the_run(
    setup, tmp_path, capsys, extra, named
):
    root, ckpt = setup
    argv = [a.replace("CKPT", str(ckpt)).replace("NOFOLDER", str(tmp_path / "none"))
            for a in extra]  # fmt: skip
    argv = [str(tmp_path) if a == "TMP" else a for a in argv]
    base = ["evaluate", "--data", str(root), "--split", "val"]
    if "--baselines" not in argv:
        base += ["--baselines", "center"]
    assert main([*base, *argv]) == 2
    out, err = capsys.readouterr()
    assert named in err and "Model" not in out  # refused before any method ran


def test_evaluate_on_a_split_without_labels_is_a_dataset_error(setup, tmp_path, capsys):
    import shutil

    root, _ = setup
    bare = tmp_path / "bare"
    shutil.copytree(root / "images", bare / "images")
    (bare / "labels").mkdir()
    assert main(["evaluate", "--data", str(bare), "--split", "val", "--baselines", "center"]) == 2
    assert "two labelled frames" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--train-videos", "0", "--val-videos", "0"], "at least one video"),  # a silent no-op
        (["--jpeg-quality", "101"], "jpeg_quality"),  # OpenCV fell back to 100 with a warning
        (["--jpeg-quality", "-5"], "jpeg_quality"),
        (["--seed", "-1"], "--seed"),  # numpy's ValueError
        (["--width", "100000", "--height", "100000"], "width/height"),  # a 30 GiB allocation
        (["--frames-max", "99999999999999"], "frames_min/max"),
    ],
)
def test_generate_values_out_of_range_are_exit_2(tmp_path, capsys, extra, named):
    argv = ["generate", "--out", str(tmp_path / "g"), "--train-videos", "1",
            "--val-videos", "0", "--width", "40", "--height", "32", "--frames-min", "3",
            "--frames-max", "3"]  # fmt: skip
    for i in range(0, len(extra), 2):  # the case's values replace the defaults above
        if extra[i] in argv:
            argv[argv.index(extra[i]) + 1] = extra[i + 1]
        else:
            argv += extra[i : i + 2]
    assert main(argv) == 2
    assert named in capsys.readouterr().err
    assert not (tmp_path / "g" / "images").exists()


@pytest.mark.parametrize(
    "argv",
    [["--long-frames", "40"], ["--threads", "-1"], ["--shipped-frames", "0"],
     ["--paper-e2e", "--paper-frames", "0"], ["--decode", "--decode-rounds", "-1"]],
)  # fmt: skip
def test_bench_flags_too_small_for_their_statistic_are_exit_2_up_front(capsys, argv):
    from perception.bench import main as bench_main

    assert bench_main(argv) == 2  # before the heads benchmark ran (which takes minutes)
    out, err = capsys.readouterr()
    assert argv[-2] in err and "expected an integer >=" in err and "heads" not in out


def test_replace_file_leaves_the_old_file_when_writing_fails(tmp_path):
    """Result files and checkpoints are written whole or not at all (perception._files)."""
    from perception._files import replace_file

    path = tmp_path / "r.json"
    path.write_text("old")

    def half(tmp):
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replace_file(path, half)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
    replace_file(path, lambda tmp: tmp.write_text("new"))
    assert path.read_text() == "new" and len(list(tmp_path.iterdir())) == 1
