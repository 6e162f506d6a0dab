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
    TemporalDepthReference,
    fit_scale_shift,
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


def _textured(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A grey tissue-like texture (blurred noise at two scales)."""
    import cv2

    rng = np.random.default_rng(seed)
    a = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    b = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 8.0)
    img = a / a.max() + 2.0 * b / b.max()
    return (255 * img / img.max()).astype(np.uint8)


def _zoom(img: np.ndarray, m: float, shift=(0.0, 0.0)) -> np.ndarray:
    """The view magnified m times about the image centre (the camera m times nearer)."""
    import cv2

    h, w = img.shape[:2]
    A = cv2.getRotationMatrix2D((w / 2, h / 2), 0.0, m)
    A[:, 2] += shift
    return cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def test_fit_scale_shift_cancels_an_unknown_scale_and_shift():
    d = np.random.default_rng(0).random((60, 80))
    for a, b in ((2.0, -0.3), (0.5, 0.1), (1.0, 0.0)):
        fa, fb = fit_scale_shift(a * d + b, d)
        assert fa * a == pytest.approx(1.0, abs=1e-9) and fa * b + fb == pytest.approx(
            0.0, abs=1e-9
        )
    with pytest.raises(InvalidConfig, match="quantiles"):
        fit_scale_shift(d, d, quantiles=(50.0,))


def test_temporal_alignment_is_scale_shift_invariant_and_keeps_a_real_change():
    h, w = 60, 80
    y, x = np.mgrid[0:h, 0:w]
    tissue = 0.2 + 0.6 * x / w + 0.05 * np.sin(y / 5.0)  # larger = farther
    box = (30, 20, 50, 40)  # the attention box
    att = np.zeros((8, 8))
    att[3:5, 3:5] = 1.0  # attention on the box
    lb = Letterbox(h, w, 32)
    ref = TemporalDepthReference()
    d0 = operative_depth(att, ref.align(tissue, box), lb)  # the reference frame
    # the same view with another scale and shift (a monocular network's): the same d_op
    d1 = operative_depth(att, ref.align(1.7 * tissue - 0.4, box), lb)
    assert d1 == pytest.approx(d0, abs=1e-9)
    # per-frame normalisation would not see the attended region come 0.2 nearer against
    # the tissue when the frame's range is set by the box; the alignment on the tissue does
    raised = tissue.copy()
    raised[20:40, 30:50] -= 0.2
    d2 = operative_depth(att, ref.align(0.8 * raised + 0.1, box), lb)
    assert d2 == pytest.approx(d0 - 0.2, abs=0.02)


@pytest.mark.parametrize("m", [1.25, 1.1, 0.85])
def test_temporal_reference_measures_the_distance_ratio_from_the_image_scale(m: float):
    img = _textured()
    depth = np.full(img.shape, 0.5)
    ref = TemporalDepthReference()
    assert ref.update(img, (160.0, 120.0), depth, 0.5) == 1.0  # the reference frame
    # approach in steps (a frame at a time), with the view drifting sideways
    for k in range(1, 6):
        f = 1.0 + (m - 1.0) * k / 5
        rho = ref.update(_zoom(img, f, (2.0 * k, -1.0 * k)), (160.0 + 2 * k, 120.0 - k), depth, 0.5)
    assert rho == pytest.approx(1.0 / m, rel=0.02)  # m times nearer: z_t / z_ref = 1 / m
    assert ref.correlation > 0.9
    ref.reset()
    assert ref.update(_zoom(img, m), (160.0, 120.0), depth, 0.5) == 1.0  # a new reference


def test_temporal_reference_chains_the_ratio_when_it_retakes_the_reference():
    img = _textured(seed=3)
    depth = np.full(img.shape, 0.5)
    ref = TemporalDepthReference(patch_fraction=0.2)
    ref.update(img, (160.0, 120.0), depth, 0.5)
    rho = ref.update(_zoom(img, 1.1), (160.0, 120.0), depth, 0.5)
    # the attention jumps far from the registered patch: the reference is re-taken there
    ref.update(_zoom(img, 1.1), (60.0, 60.0), depth, 0.5)
    assert ref.rereferenced == 1
    for f in (1.15, 1.2, 1.25):  # on towards 1.25, the attention on the same tissue point
        c = np.array([160.0, 120.0]) + f / 1.1 * (np.array([60.0, 60.0]) - [160.0, 120.0])
        after = ref.update(_zoom(img, f), (float(c[0]), float(c[1])), depth, 0.5)
    assert ref.rereferenced == 1
    assert rho == pytest.approx(1 / 1.1, rel=0.02)
    assert after == pytest.approx(1 / 1.25, rel=0.03)  # still relative to the first reference


def test_temporal_reference_rejects_bad_options():
    with pytest.raises(InvalidConfig, match="patch_fraction"):
        TemporalDepthReference(patch_fraction=2.0)
    with pytest.raises(InvalidConfig, match="min_correlation"):
        TemporalDepthReference(min_correlation=1.5)
    # a 0 px working size or no ECC iteration would silently hold rho at 1 for ever
    with pytest.raises(InvalidConfig, match="work_size"):
        TemporalDepthReference(work_size=0)
    with pytest.raises(InvalidConfig, match="iterations"):
        TemporalDepthReference(iterations=0)


class _Flat:
    def predict(self, frame: np.ndarray) -> np.ndarray:
        return np.full(frame.shape[:2], 0.5)  # a fronto-parallel surface


def test_pipeline_with_the_temporal_reference_reports_the_relative_distance_error():
    import cv2

    from perception.backbones import CNNEncoder
    from perception.config import SurgLATConfig
    from perception.model import SurgLAT
    from perception.tracker import SurgLATTracker

    torch.manual_seed(0)
    cfg = SurgLATConfig(
        input_size=32, grid=8, embed_dim=12, hidden_dim=16, num_heads=2, heatmap_size=8
    )
    tracker = SurgLATTracker(SurgLAT(CNNEncoder(32, 12, depth=2, width=8), cfg))
    # m_min = 1: the centre's motion never raises d_set above d_near
    setpoint = MotionSetpoint(DepthEnvelope(0.2, 0.6), m_min=1.0, m_max=2.0)
    pipe = AttentionTargetPipeline(
        tracker, _Flat(), setpoint, min_score=0.0, depth_reference="temporal"
    )
    frame = cv2.cvtColor(_textured(), cv2.COLOR_GRAY2BGR)
    first = pipe.step(frame, stamp=0.0)
    assert first.D == pytest.approx(0.0) and pipe.last_rho == 1.0  # the reference distance
    for k in range(1, 5):
        t = pipe.step(_zoom(frame, 1.0 + 0.05 * k), stamp=k / 30)
    assert pipe.last_rho == pytest.approx(1 / 1.2, rel=0.03)
    assert t.D == pytest.approx(pipe.last_rho - 1.0)  # < 0: nearer than the reference
    with pytest.raises(InvalidConfig, match="depth_reference"):
        AttentionTargetPipeline(tracker, _FarRight(), setpoint, depth_reference="window")


class _NaNOnceTracker:
    """A tracker whose second frame is all NaN (e.g. a numerically broken step)."""

    input_size = 32

    def __init__(self) -> None:
        self.index = 0

    def reset(self) -> None:
        self.index = 0

    def set_picture(self, picture: object) -> None:
        pass

    def step(self, frame: np.ndarray):
        from perception.picture import PictureArea
        from perception.tracker import AttentionOutput

        h, w = frame.shape[:2]
        bad = self.index == 1
        nan = float("nan")
        heat = np.full((8, 8), nan if bad else 0.5, np.float32)
        out = AttentionOutput(
            heatmap=heat,
            center_px=(nan, nan) if bad else (w / 2, h / 2),
            box_px=(nan,) * 4 if bad else (w / 4, h / 4, 3 * w / 4, 3 * h / 4),
            score=nan if bad else 0.9,
            frame_index=self.index,
            picture=PictureArea.full(h, w),
        )
        self.index += 1
        return out


@pytest.mark.parametrize("reference", ["frame", "temporal"])
def test_a_non_finite_tracker_output_is_invalid_and_does_not_poison_later_frames(reference):
    """A NaN centre and box neither raise (the temporal reference's tissue mask) nor reach
    the motion setpoint: the frame is invalid and the next valid frames have a finite D."""
    import cv2

    pipe = AttentionTargetPipeline(
        _NaNOnceTracker(),
        _Flat(),
        MotionSetpoint(DepthEnvelope(0.2, 0.6)),
        min_score=0.05,
        depth_reference=reference,
    )
    frame = cv2.cvtColor(_textured(), cv2.COLOR_GRAY2BGR)
    targets = [pipe.step(frame, stamp=k / 30) for k in range(4)]
    assert [t.valid for t in targets] == [True, False, True, True]
    for t in (targets[0], *targets[2:]):
        assert np.isfinite([t.x, t.y, t.D]).all()
