"""Streaming tracker: frame-pixel outputs, letterbox geometry, reset, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.backbones import CNNEncoder
from perception.config import SurgLATConfig
from perception.errors import InvalidConfig, InvalidFrame
from perception.geometry import Letterbox
from perception.model import SurgLAT
from perception.tracker import SurgLATTracker


def _tracker(**kw) -> SurgLATTracker:
    torch.manual_seed(0)
    cfg = SurgLATConfig(
        input_size=32,
        grid=8,
        embed_dim=12,
        hidden_dim=16,
        num_heads=2,
        num_evidence_tokens=4,
        num_state_tokens=2,
        short_cache=3,
        long_cache=5,
        num_prototypes=2,
        heatmap_size=8,
    )
    return SurgLATTracker(SurgLAT(CNNEncoder(32, 12, depth=2, width=8), cfg), **kw)


@settings(max_examples=50, deadline=None)
@given(h=st.integers(1, 2000), w=st.integers(1, 2000), x=st.floats(0, 1), y=st.floats(0, 1))
def test_letterbox_round_trip(h, w, x, y):
    box = Letterbox(h, w, 512)
    px = np.array([x * w, y * h])
    norm = box.frame_to_input(px)
    assert np.all(norm >= -1e-9) and np.all(norm <= 1 + 1e-9)
    np.testing.assert_allclose(box.input_to_frame(norm), px, atol=1e-6 * max(h, w))
    np.testing.assert_allclose(box.size_to_frame(box.size_to_input(px)), px, atol=1e-6 * max(h, w))


def test_letterbox_pads_the_short_side():
    box = Letterbox(100, 200, 64)
    img = np.full((100, 200, 3), 255, np.uint8)
    out = box.apply(img)
    assert out.shape == (64, 64, 3)
    assert box.pad_y == pytest.approx(16.0) and box.pad_x == 0.0
    assert out[:16].max() == 0 and out[48:].max() == 0 and out[16:48].min() == 255


@pytest.mark.parametrize("shape", [(48, 80, 3), (90, 30, 3)])
def test_outputs_in_frame_pixels(shape):
    tracker = _tracker()
    frame = np.random.default_rng(0).integers(0, 255, shape, dtype=np.uint8)
    out = tracker.step(frame)
    box = Letterbox(shape[0], shape[1], 32)
    # recompute the same mapping from the raw network output
    image, _ = tracker.preprocess(frame)
    tracker.reset()
    with torch.no_grad():
        raw, _ = tracker.model.step(image, tracker.model.init_state(1))
    np.testing.assert_allclose(out.center_px, box.input_to_frame(raw.center[0].numpy()), rtol=1e-5)
    x0, y0, x1, y1 = out.box_px
    assert x0 < out.center_px[0] < x1 and y0 < out.center_px[1] < y1
    assert out.heatmap.shape == (8, 8) and 0 < out.score < 1 and out.frame_index == 0


def test_reset_clears_state():
    tracker = _tracker()
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (40, 40, 3), dtype=np.uint8) for _ in range(6)]
    first = tracker.step(frames[0])
    for f in frames[1:]:
        tracker.step(f)
    assert tracker.state.frame_index == 6 and tracker.state.memory.short_len == 3
    tracker.reset()
    assert tracker.state.frame_index == 0 and tracker.state.memory.short_len == 0
    assert tracker.state.memory.long_len == 0
    again = tracker.step(frames[0])
    assert again.center_px == pytest.approx(first.center_px)
    np.testing.assert_allclose(again.heatmap, first.heatmap, rtol=1e-6)


def test_color_order():
    rgb = _tracker(color_order="rgb")
    bgr = _tracker(color_order="bgr")
    frame = np.random.default_rng(2).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    a = rgb.step(frame[:, :, ::-1].copy())
    b = bgr.step(frame)
    assert a.center_px == pytest.approx(b.center_px)
    with pytest.raises(InvalidConfig, match="color_order"):
        _tracker(color_order="hsv")


@pytest.mark.parametrize(
    ("frame", "match"),
    [
        (np.zeros((0, 10, 3), np.uint8), "non-empty"),
        (np.zeros((10, 10), np.uint8), "grayscale"),
        (np.zeros((10, 10, 1), np.uint8), "grayscale"),
        (np.zeros((10, 10, 4), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((10, 10, 3), np.float32), "dtype float32"),
        ([[0, 0, 0]], "numpy.ndarray"),
    ],
)
def test_bad_frames_raise_typed_errors(frame, match):
    tracker = _tracker()
    with pytest.raises(InvalidFrame, match=match):
        tracker.step(frame)
    assert tracker.state.frame_index == 0  # a rejected frame changes nothing
