"""The shipped checkpoints: small, loadable, and better than a centre box on unseen video."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from perception.baselines import CenterBoxBaseline
from perception.checkpoint import (
    SHIPPED_CHECKPOINT,
    SYNTH_V1_CHECKPOINT,
    Checkpoint,
    load_model,
    read_checkpoint,
    save_model,
)
from perception.config import EncoderSpec, SurgLATConfig
from perception.data.synthetic import SyntheticConfig, render
from perception.errors import InvalidConfig
from perception.metrics import box_iou
from perception.tracker import SurgLATTracker


def test_shipped_checkpoint_is_small_and_documented():
    assert SHIPPED_CHECKPOINT.stat().st_size <= 10 * 1024 * 1024
    checkpoints = SHIPPED_CHECKPOINT.parent.glob("*.pt")
    assert sum(p.stat().st_size for p in checkpoints) <= 20 * 1024 * 1024
    checkpoint = read_checkpoint(SHIPPED_CHECKPOINT)
    extra = checkpoint.metadata
    assert extra["train_time_s"] > 0 and extra["frames"] > 0
    assert checkpoint.train.encoder.kind == "cnn"


@pytest.mark.parametrize(
    ("path", "version", "margin", "median"),
    [(SYNTH_V1_CHECKPOINT, 1, 0.2, 0.1), (SHIPPED_CHECKPOINT, 2, 0.15, 0.12)],
)
def test_shipped_checkpoint_tracks_unseen_video(path, version, margin, median):
    """Each synthetic checkpoint on a video of its generator that no split uses (version 2
    is harder: larger boxes for the centre box, smaller margins for the model)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small model: one thread is fastest on the shared machine
    try:
        _track_unseen(path, version, margin, median)
    finally:
        torch.set_num_threads(threads)


def _track_unseen(path, version, margin, median):
    cfg = SyntheticConfig(frames_min=80, frames_max=80)
    video = render(987654321, cfg, version)  # a seed no generated split uses
    tracker = SurgLATTracker(load_model(path), color_order="bgr")
    w, h = cfg.width, cfg.height
    gt = np.array(
        [
            [(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h]
            for cx, cy, bw, bh in video.boxes
        ]
    )
    pred = np.array([tracker.step(f).box_px for f in video.frames])
    centre = CenterBoxBaseline(0.25, 0.25)
    base = np.array([centre.step(f)[0] for f in video.frames])
    iou_model = box_iou(pred, gt).mean()
    assert iou_model > box_iou(base, gt).mean() + margin
    err = np.linalg.norm((pred[:, :2] + pred[:, 2:]) / 2 - (gt[:, :2] + gt[:, 2:]) / 2, axis=1)
    assert np.median(err) < median * np.hypot(w, h)


def test_version_1_checkpoint_reads_as_a_typed_checkpoint():
    checkpoint = read_checkpoint(SYNTH_V1_CHECKPOINT)  # written in the format-1 layout
    assert checkpoint.encoder == EncoderSpec(
        kind="cnn", input_size=128, embed_dim=64, depth=3, width=16
    )
    assert checkpoint.model == replace(
        SurgLATConfig(), input_size=128, grid=16, embed_dim=64, hidden_dim=64, num_heads=4
    )
    train = checkpoint.train
    assert train.model == checkpoint.model and train.encoder == checkpoint.encoder
    assert (train.stage1.lr, train.stage2.lr, train.stage2.epochs, train.num_threads) == (
        1e-3,
        3e-4,
        3,
        1,
    )
    assert checkpoint.resume is None and "train_config" not in checkpoint.metadata
    assert checkpoint.metadata["global_steps"] == 465
    assert load_model(SYNTH_V1_CHECKPOINT).config == checkpoint.model


def test_shipped_checkpoint_has_the_v1_architecture_and_the_documented_run():
    checkpoint, v1 = read_checkpoint(SHIPPED_CHECKPOINT), read_checkpoint(SYNTH_V1_CHECKPOINT)
    assert (checkpoint.model, checkpoint.encoder) == (v1.model, v1.encoder)
    train = checkpoint.train
    assert (train.stage1.epochs, train.stage2.epochs, train.seed) == (4, 3, 0)
    assert (train.data_root, train.num_threads) == ("/tmp/surg/v2", 1)
    assert checkpoint.resume is None and checkpoint.metadata["global_steps"] == 646


def test_saved_checkpoint_round_trips(tmp_path):
    shipped = read_checkpoint(SHIPPED_CHECKPOINT)
    model = load_model(SHIPPED_CHECKPOINT)
    path = tmp_path / "copy.pt"
    save_model(path, model, shipped.train, {"note": "copy"})
    raw = torch.load(path, map_location="cpu", weights_only=False)
    assert raw["format"] == 2 and raw["resume"] is None
    again = read_checkpoint(path)
    assert (again.model, again.encoder, again.train) == (
        shipped.model,
        shipped.encoder,
        shipped.train,
    )
    assert again.metadata == {"note": "copy"} and again.resume is None
    assert again.state_dict.keys() == shipped.state_dict.keys()
    for k, v in shipped.state_dict.items():
        assert torch.equal(again.state_dict[k], v), k
    x = torch.rand(1, 3, 3, 128, 128)
    with torch.no_grad():
        torch.testing.assert_close(load_model(path)(x)[0].heatmap, model(x)[0].heatmap)


def test_checkpoint_refuses_a_train_config_of_another_model():
    shipped = read_checkpoint(SHIPPED_CHECKPOINT)
    with pytest.raises(InvalidConfig) as info:
        Checkpoint(replace(shipped.model, hidden_dim=32), shipped.encoder, {}, shipped.train)
    assert info.value.field == "train.model"
