"""Depth branch: normalisation orientation, d_op, motion setpoint, Depth Anything offline."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.depth import (
    AttentionTargetPipeline,
    DepthAnythingEstimator,
    DepthEnvelope,
    MotionSetpoint,
    Target,
    normalize_depth,
    operative_depth,
)
from perception.errors import InvalidConfig, InvalidShape, WeightsNotFound
from perception.geometry import Letterbox


def test_normalize_orients_inverse_depth_larger_is_farther():
    metric = np.linspace(1.0, 5.0, 100).reshape(10, 10)  # metres: larger = farther
    inv = 1.0 / metric
    a = normalize_depth(metric, inverse=False)
    b = normalize_depth(inv, inverse=True)
    assert a.min() == 0.0 and a.max() == 1.0
    # both orientations agree on the ordering: farther pixels get larger values
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9
    assert b[-1, -1] > b[0, 0]
    with pytest.raises(InvalidShape):
        normalize_depth(np.zeros((2, 2, 2)), inverse=False)


def test_operative_depth_is_attention_weighted_mean():
    depth = np.zeros((40, 80))
    depth[:, 40:] = 1.0  # right half far
    box = Letterbox(40, 80, 32)
    att = np.zeros((8, 8))
    att[3:5, 6] = 1.0  # on the right half
    assert operative_depth(att, depth, box) == pytest.approx(1.0, abs=1e-3)
    att[:] = 0.0
    att[3:5, 1] = 1.0
    assert operative_depth(att, depth, box) == pytest.approx(0.0, abs=1e-3)
    att[:] = 0.0
    att[0, :] = 1.0  # padding row only (the frame fills rows 2..5 of 8): no evidence
    assert operative_depth(att, depth, box) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(InvalidShape, match=r"\(40, 80\)"):
        operative_depth(att, np.zeros((10, 10)), box)


def test_motion_setpoint_moves_from_near_to_far():
    env = DepthEnvelope(0.3, 0.7)
    sp = MotionSetpoint(env, window=4, m_min=0.0, m_max=0.05)
    diag = 100.0
    assert sp.update((50, 50), diag) == pytest.approx(0.3)  # no motion yet -> d_near
    for _ in range(5):
        d = sp.update((50, 50), diag)
    assert d == pytest.approx(0.3)
    for k in range(5):
        d = sp.update((50 + 10 * (k + 1), 50), diag)  # 10 px per frame = 0.1 of the diagonal
    assert d == pytest.approx(0.7)
    sp.reset()
    assert sp.motion() == 0.0
    with pytest.raises(InvalidConfig):
        MotionSetpoint(env, m_min=0.1, m_max=0.05)
    with pytest.raises(InvalidConfig):
        DepthEnvelope(0.8, 0.2)
    e = DepthEnvelope.from_samples(np.linspace(0, 1, 101))
    assert (e.d_near, e.d_far) == pytest.approx((0.1, 0.9))


def test_depth_anything_offline(tiny_depth_anything, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    est = DepthAnythingEstimator(tiny_depth_anything, input_size=56)
    frame = np.random.default_rng(0).integers(0, 255, (30, 50, 3), dtype=np.uint8)
    d = est.predict(frame)
    assert d.shape == (30, 50) and d.min() >= 0.0 and d.max() <= 1.0
    with pytest.raises(WeightsNotFound, match="config.json"):
        DepthAnythingEstimator(tiny_depth_anything / "nope")


class _FarRight:
    def predict(self, frame):
        d = np.zeros(frame.shape[:2])
        d[:, frame.shape[1] // 2 :] = 1.0
        return d


def test_pipeline_outputs_target():
    from perception.backbones import CNNEncoder
    from perception.config import SurgLATConfig
    from perception.model import SurgLAT
    from perception.tracker import SurgLATTracker

    torch.manual_seed(0)
    cfg = SurgLATConfig(
        input_size=32, grid=8, embed_dim=12, hidden_dim=16, num_heads=2, heatmap_size=8
    )
    tracker = SurgLATTracker(SurgLAT(CNNEncoder(32, 12, depth=2, width=8), cfg))
    pipe = AttentionTargetPipeline(
        tracker, _FarRight(), MotionSetpoint(DepthEnvelope(0.2, 0.6)), min_score=0.0
    )
    frame = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    t = pipe.step(frame, stamp=1.5)
    assert isinstance(t, Target) and t.stamp == 1.5 and t.valid
    d_op = operative_depth(pipe.last.heatmap, _FarRight().predict(frame), Letterbox(48, 64, 32))
    assert t.D == pytest.approx(d_op - 0.2)  # first frame: no motion -> d_set = d_near
    assert (t.x, t.y) == pytest.approx(pipe.last.center_px)
