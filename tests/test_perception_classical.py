"""The zero-weights classical baseline: instruments segmented from tissue by colour, tips
farthest from the border contact, the attention at the active tip or between two working
tips, exponential smoothing, the picture area respected."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.baselines import (
    BOX_MIN,
    SMOOTH_ALPHA,
    WORK_SIDE,
    ClassicalBaseline,
    ClassicalTracker,
    find_tips,
)
from perception.depth import AttentionTargetPipeline, DepthEnvelope, MotionSetpoint

H, W = 360, 480


def tissue(seed: int = 0) -> np.ndarray:
    """Glossy red-pink tissue (BGR) with a fat patch, a vessel and white specular spots."""
    rng = np.random.default_rng(seed)
    n = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 6)
    n = (n - n.min()) / (n.max() - n.min())
    img = np.stack([60 + 50 * n, 50 + 60 * n, 150 + 90 * n], axis=-1)
    cv2.ellipse(img, (W // 4, H // 4), (W // 8, H // 10), 10, 0, 360, (110, 200, 235), -1)
    cv2.line(img, (0, H // 2), (W, H // 3), (40, 30, 120), 3)
    for _ in range(30):
        centre = (int(rng.uniform(0, W)), int(rng.uniform(0, H)))
        cv2.ellipse(img, centre, (3, 2), 30, 0, 360, (255, 255, 255), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def instrument(img: np.ndarray, entry, tip, width: int) -> np.ndarray:
    """A dark shaft from `entry` with polished steel jaws ending at `tip` and a highlight."""
    e, t = np.asarray(entry, float), np.asarray(tip, float)
    d = (t - e) / np.linalg.norm(t - e)
    wrist = t - d * 1.5 * width
    cv2.line(img, tuple(e.astype(int)), tuple(wrist.astype(int)), (38, 38, 40), width)
    cv2.line(img, tuple(wrist.astype(int)), tuple(t.astype(int)), (175, 178, 182), width // 2)
    spot = wrist + d * 0.4 * width
    cv2.circle(img, tuple(spot.astype(int)), max(2, width // 8), (250, 250, 250), -1)
    return img


def _tips(img: np.ndarray) -> list[np.ndarray]:
    scale = WORK_SIDE / max(img.shape[:2])
    small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    tips = find_tips(small, np.ones(small.shape[:2], bool))
    assert tips is not None
    return [tip / scale for tip, _ in tips]


def test_the_tip_is_the_instrument_end_away_from_the_border() -> None:
    img = instrument(tissue(), (-20, 300), (240, 180), 60)  # a shaft 1/8 of the width
    (tip,) = _tips(img)
    # the jaws' round end lies width/4 beyond the drawn end point, along the instrument
    end = np.array([240, 180]) + 15 * np.array([260, -120]) / np.hypot(260, 120)
    assert np.linalg.norm(tip - end) < 0.03 * np.hypot(H, W)


def test_tissue_fat_vessels_and_specular_spots_are_no_instrument() -> None:
    assert _tips(tissue()) == []
    tracker = ClassicalTracker()
    for _ in range(5):
        out = tracker.step(tissue())
    assert out.score == 0.0 and out.center_px == pytest.approx((W / 2, H / 2))


def test_two_tips_working_together_share_the_attention() -> None:
    img = instrument(tissue(), (-20, 300), (220, 190), 60)
    instrument(img, (W + 20, 320), (270, 170), 50)
    tips = _tips(img)
    assert len(tips) == 2
    tracker = ClassicalTracker()
    for _ in range(30):
        out = tracker.step(img)
    np.testing.assert_allclose(out.center_px, np.mean(tips, axis=0), atol=1.0)
    x0, y0, x1, y1 = out.box_px
    assert all(x0 <= t[0] <= x1 and y0 <= t[1] <= y1 for t in tips)


def test_the_moving_instrument_has_the_attention_and_the_centre_is_smoothed() -> None:
    # the resting instrument is nearer the picture's centre and found first (raster order):
    # only its motion gives the moving one the attention
    def scene(tip) -> np.ndarray:
        img = instrument(tissue(), (-20, 340), tip, 50)
        return instrument(img, (W + 20, 250), (300, 120), 50)

    tracker = ClassicalTracker()
    for t in range(25):
        img = scene((150 - 3 * t, 260 - t))
        out = tracker.step(img)
    moving = min(_tips(img), key=lambda t: t[0])
    assert np.linalg.norm(np.subtract(out.center_px, moving)) < 0.05 * np.hypot(H, W)
    # one more frame with the tip moved: the centre moves SMOOTH_ALPHA of the way to it
    before = np.array(out.center_px)
    img = scene((60, 230))
    target = min(_tips(img), key=lambda t: t[0])
    after = np.array(tracker.step(img).center_px)
    np.testing.assert_allclose(after, before + SMOOTH_ALPHA * (target - before), atol=1e-6)


def test_smoke_over_the_picture_holds_the_attention() -> None:
    tracker = ClassicalTracker()
    img = instrument(tissue(), (-20, 300), (240, 180), 60)
    for _ in range(10):
        held = tracker.step(img)
    smoke = (0.2 * img + 0.8 * 200).astype(np.uint8)  # a grey veil over everything
    out = tracker.step(smoke)
    assert out.center_px == pytest.approx(held.center_px) and out.score < held.score


def test_the_picture_area_is_respected() -> None:
    # a 4:3 picture pillarboxed into 16:9; the instrument enters from the picture's edge
    img = instrument(tissue(), (-20, 300), (240, 180), 60)
    frame = np.zeros((H, H * 16 // 9, 3), np.uint8)
    pad = (frame.shape[1] - W) // 2
    frame[:, pad : pad + W] = img
    auto = ClassicalTracker(picture="auto")
    for _ in range(5):
        out = auto.step(frame)
    assert out.picture.rect == (pad, 0, pad + W, H)
    (tip,) = _tips(img)
    assert np.linalg.norm(np.subtract(out.center_px, tip + np.array([pad, 0]))) < 0.03 * np.hypot(
        H, W
    )
    x0, _, x1, _ = out.box_px
    assert pad <= x0 < x1 <= pad + W
    # behind a circular mask the instrument enters from the circle's edge, not the frame's
    masked = np.zeros_like(img)
    cv2.circle(masked, (W // 2, H // 2), H // 2 - 4, (1, 1, 1), -1)
    masked *= instrument(tissue(), (40, 250), (240, 180), 60)
    auto.reset()
    for _ in range(5):
        out = auto.step(masked)
    assert out.picture.circle is not None and out.picture.contains(*out.center_px)
    end = np.array([240, 180]) + 15 * np.array([200, -70]) / np.hypot(200, 70)
    assert np.linalg.norm(np.subtract(out.center_px, end)) < 0.03 * np.hypot(H, W)
    # on the full frame the mask's black (grey) corners and the shaft make one blob, too
    # large for an instrument: no tip at all
    full = ClassicalTracker(picture="full")
    for _ in range(5):
        miss = full.step(masked)
    assert miss.score == 0.0


def test_box_size_and_heatmap_feed_the_depth_branch() -> None:
    class Flat:
        def predict(self, frame: np.ndarray) -> np.ndarray:
            return np.full(frame.shape[:2], 0.4)

    img = instrument(tissue(), (-20, 300), (240, 180), 60)
    pipe = AttentionTargetPipeline(
        ClassicalTracker(), Flat(), MotionSetpoint(DepthEnvelope(0.3, 0.7)), min_score=0.1
    )
    targets = [pipe.step(img, t / 30) for t in range(5)]
    assert targets[-1].valid and targets[-1].D == pytest.approx(0.4 - 0.3, abs=1e-6)
    out = pipe.last
    assert out.heatmap.shape == (32, 32) and out.heatmap.max() == pytest.approx(out.score, 0.05)
    x0, y0, x1, y1 = out.box_px
    assert min(x1 - x0, y1 - y0) >= BOX_MIN * H - 1e-6


def test_evaluate_interface_needs_no_initial_box() -> None:
    base = ClassicalBaseline()
    img = instrument(tissue(), (-20, 300), (240, 180), 60)
    base.reset(img, np.array([np.nan] * 4))
    box, score = base.step(img)
    assert np.isfinite(box).all() and 0 < score <= 1
