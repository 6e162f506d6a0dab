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
