"""The shipped checkpoint: small, loadable, and better than a centre box on unseen video."""

from __future__ import annotations

import numpy as np
import torch

from perception.baselines import CenterBoxBaseline
from perception.checkpoint import SHIPPED_CHECKPOINT, load_model, read_checkpoint
from perception.data.synthetic import SyntheticConfig, render_video
from perception.metrics import box_iou
from perception.tracker import SurgLATTracker


def test_shipped_checkpoint_is_small_and_documented():
    assert SHIPPED_CHECKPOINT.stat().st_size <= 10 * 1024 * 1024
    extra = read_checkpoint(SHIPPED_CHECKPOINT)["extra"]
    assert extra["train_time_s"] > 0 and extra["frames"] > 0
    assert extra["train_config"]["encoder"]["type"] == "cnn"


def test_shipped_checkpoint_tracks_unseen_video():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small model: one thread is fastest on the shared machine
    try:
        _track_unseen()
    finally:
        torch.set_num_threads(threads)


def _track_unseen():
    cfg = SyntheticConfig(frames_min=80, frames_max=80)
    video = render_video(987654321, cfg)  # a seed no generated split uses
    tracker = SurgLATTracker(load_model(SHIPPED_CHECKPOINT), color_order="bgr")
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
    assert iou_model > box_iou(base, gt).mean() + 0.2
    err = np.linalg.norm((pred[:, :2] + pred[:, 2:]) / 2 - (gt[:, :2] + gt[:, 2:]) / 2, axis=1)
    assert np.median(err) < 0.1 * np.hypot(w, h)
