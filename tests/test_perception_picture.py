"""Picture area: detection inside each kind of black border (pillarbox, letterbox, circular
mask, none), robust to dark shafts and dark tissue on the border; cuts; the trackers and the
depth branch running on the picture only, with results mapped back to frame pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.backbones import CNNEncoder
from perception.config import SurgLATConfig
from perception.data.synthetic import SyntheticConfig, render_video
from perception.depth import AttentionTargetPipeline, DepthEnvelope, MotionSetpoint
from perception.errors import InvalidConfig
from perception.model import SurgLAT
from perception.picture import (
    PICTURE_FRAMES,
    PictureArea,
    PictureSource,
    detect_picture,
    fit_circle,
    parse_picture,
)
from perception.tracker import SurgLATTracker

W, H = 320, 256  # the synthetic frames


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: one thread is fastest on the shared machine
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def clips() -> tuple[np.ndarray, np.ndarray]:
    a = render_video(11, SyntheticConfig(frames_min=30, frames_max=30)).frames
    b = render_video(12, SyntheticConfig(frames_min=30, frames_max=30)).frames
    return a, b


def pillarbox(frame: np.ndarray, pad: int = 80) -> np.ndarray:
    out = np.zeros((frame.shape[0], frame.shape[1] + 2 * pad, 3), np.uint8)
    out[:, pad : pad + frame.shape[1]] = frame
    return out


def letterbox(frame: np.ndarray, pad: int = 60) -> np.ndarray:
    out = np.zeros((frame.shape[0] + 2 * pad, frame.shape[1], 3), np.uint8)
    out[pad : pad + frame.shape[0]] = frame
    return out


def circle_mask(frame: np.ndarray, r: int) -> np.ndarray:
    m = np.zeros(frame.shape[:2], np.uint8)
    cv2.circle(m, (frame.shape[1] // 2, frame.shape[0] // 2), r, 1, -1)
    return frame * m[..., None]


BORDERS = {
    # name: (make the frame, expected rect, expected circle (cx, cy, r) or None)
    "none": (lambda f: f, (0, 0, W, H), None),
    "pillarbox": (pillarbox, (80, 0, 80 + W, H), None),
    "letterbox": (letterbox, (0, 60, W, 60 + H), None),
    "circle": (lambda f: circle_mask(f, 120), (40, 8, 281, 249), (160.5, 128.5, 120.0)),
    # a circle larger than the frame height: the frame cuts it at the top and bottom
    "clipped circle": (lambda f: circle_mask(f, 150), (10, 0, 311, H), (160.5, 128.5, 150.0)),
}


def _assert_area(area: PictureArea, rect, circle, tol: float = 2.0) -> None:
    assert area.found
    np.testing.assert_allclose(area.rect, rect, atol=tol)
    if circle is None:
        assert area.circle is None
    else:
        assert area.circle is not None
        np.testing.assert_allclose(area.circle, circle, atol=tol)


@pytest.mark.parametrize("kind", list(BORDERS))
def test_each_kind_of_border_is_found(clips, kind: str) -> None:
    make, rect, circle = BORDERS[kind]
    for t in (0, 15, 29):
        _assert_area(detect_picture(make(clips[0][t]).max(axis=2)), rect, circle)


def test_dark_shafts_and_dark_tissue_on_the_border_do_not_move_it(clips) -> None:
    f = clips[0][0].copy()
    cv2.line(f, (0, 60), (140, 120), (5, 5, 5), 50)  # a black shaft entering from the left
    cv2.line(f, (200, H), (260, 150), (3, 3, 3), 45)  # another from the bottom
    f[-40:] = (f[-40:] * 0.25).astype(np.uint8)  # a dark stretch of tissue along the bottom
    _assert_area(detect_picture(pillarbox(f).max(axis=2)), (80, 0, 80 + W, H), None, tol=0)
    _assert_area(detect_picture(letterbox(f).max(axis=2)), (0, 60, W, 60 + H), None, tol=0)
    g = circle_mask(clips[0][0], 120).copy()
    cv2.line(g, (20, 200), (120, 130), (8, 8, 8), 40)  # crosses the mask's edge
    _assert_area(detect_picture(g.max(axis=2)), *BORDERS["circle"][1:])


@pytest.mark.parametrize("mask", ["pillarbox", "circle"])
def test_full_hd_frames_are_detected_exactly_from_sparse_pixels(clips, mask: str) -> None:
    # 1920 x 1080, as the recording of the issue: detection runs on every 3rd pixel and
    # the rectangle's edges are then placed with the full-resolution rows and columns
    picture = cv2.resize(clips[0][0], (1440, 1080), interpolation=cv2.INTER_LINEAR)
    cv2.line(picture, (0, 300), (500, 600), (4, 4, 4), 300)  # a black shaft on the edge
    frame = np.zeros((1080, 1920, 3), np.uint8)
    frame[:, 240:1680] = picture
    if mask == "circle":
        frame = circle_mask(frame, 600)
    src = PictureSource("auto")
    for _ in range(PICTURE_FRAMES):
        area, _ = src.update(frame)
    if mask == "pillarbox":
        _assert_area(area, (240, 0, 1680, 1080), None, tol=0)
    else:
        _assert_area(area, (360, 0, 1561, 1080), (960.5, 540.5, 600.0), tol=1.0)


def test_text_in_a_border_and_thin_dark_edges_are_not_picture(clips) -> None:
    f = letterbox(clips[0][0], pad=50)
    cv2.putText(f, "ICG 12:34 cam 1", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255,) * 3, 1)
    _assert_area(detect_picture(f.max(axis=2)), (0, 50, W, 50 + H), None, tol=0)
    g = clips[0][0].copy()
    g[:, :2] = 0  # two black columns of encoder junk: no border
    _assert_area(detect_picture(g.max(axis=2)), (0, 0, W, H), None, tol=0)


def test_an_all_black_frame_has_no_picture() -> None:
    area = detect_picture(np.full((90, 160), 10, np.uint8))  # black with some level
    assert not area.found and area.rect == (0, 0, 160, 90)


def test_circle_fit_recovers_a_circle_with_outliers() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 200)
    pts = np.column_stack([50 + 40 * np.cos(a), 30 + 40 * np.sin(a)])
    pts[:60] = pts[:60] * 0.8 + np.array([50, 30]) * 0.2  # pulled inwards (a shaft)
    cx, cy, r, inliers = fit_circle(pts)
    np.testing.assert_allclose([cx, cy, r], [50, 30, 40], atol=1e-6)
    assert inliers == pytest.approx(140 / 200)


def test_a_cut_restarts_detection_and_only_a_cut(clips) -> None:
    a, b = clips
    wide = [cv2.resize(f, (W + 160, 200), interpolation=cv2.INTER_AREA) for f in b[:20]]
    frames = [pillarbox(f) for f in a[:20]] + [letterbox(f, 28) for f in wide]
    src = PictureSource("auto")
    out = [src.update(f) for f in frames]
    assert [t for t, (_, cut) in enumerate(out) if cut] == [20]
    assert {o[0].rect for o in out[:20]} == {(80, 0, 80 + W, H)}
    assert {o[0].rect for o in out[20:]} == {(0, 28, W + 160, 228)}


def test_a_fade_through_black_to_another_layout_is_a_cut(clips) -> None:
    a, b = clips
    black = np.zeros((H, W + 160, 3), np.uint8)
    wide = [cv2.resize(f, (W + 160, 200), interpolation=cv2.INTER_AREA) for f in b[:8]]
    fade = [(pillarbox(a[9]) * k).astype(np.uint8) for k in (0.6, 0.3, 0.1)]
    frames = [pillarbox(f) for f in a[:10]] + fade + [black] * 3 + [letterbox(f, 28) for f in wide]
    src = PictureSource("auto")
    out = [src.update(f) for f in frames]
    assert out[-1][0].rect == (0, 28, W + 160, 228)
    assert not any(area.found for area, _ in out[13:16])  # the black frames: no picture
    assert out[16][1]  # the picture after the black is a cut


def test_no_cut_within_moving_synthetic_videos() -> None:
    for seed in (3, 4):
        frames = render_video(seed, SyntheticConfig(frames_min=120, frames_max=120)).frames
        src = PictureSource("auto")
        assert not any(src.update(f)[1] for f in frames)


def test_a_fade_in_from_black_is_detected_once_the_picture_appears(clips) -> None:
    src = PictureSource("auto")
    black = np.zeros((H, W + 160, 3), np.uint8)
    assert not any(src.update(black)[0].found for _ in range(3))
    areas = [src.update(pillarbox(f))[0] for f in clips[0][: PICTURE_FRAMES + 2]]
    assert all(a.found and a.rect == (80, 0, 80 + W, H) for a in areas)


def test_fixed_and_bad_picture_options() -> None:
    assert parse_picture("10,20,30,40") == (10, 20, 30, 40)
    for bad in ("10,20,5,40", "1,2,3", "a,b,c,d", "", (0, 0, 1.5, 2), "-1,0,4,4", "half"):
        with pytest.raises(InvalidConfig, match="picture"):
            parse_picture(bad)
    src = PictureSource((0, 0, 400, 100))
    with pytest.raises(InvalidConfig, match=r"\(0, 0, 400, 100\).*320 x 256"):
        src.update(np.zeros((H, W, 3), np.uint8))
    assert PictureSource((5, 6, 100, 90)).update(np.zeros((H, W, 3), np.uint8))[0].rect == (
        5,
        6,
        100,
        90,
    )


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-500, 900),
    y=st.floats(-500, 900),
    box=st.lists(st.floats(-500, 900), min_size=4, max_size=4),
    circle=st.booleans(),
)
def test_clamped_points_and_clipped_boxes_lie_in_the_picture(x, y, box, circle) -> None:
    area = PictureArea(40, 8, 281, 249, (160.5, 128.5, 120.0) if circle else None)
    cx, cy = area.clamp_point(x, y)
    assert area.contains(cx, cy)
    if area.contains(x, y):
        assert (cx, cy) == (x, y)
    bx0, by0, bx1, by1 = area.clip_box(tuple(box))
    assert 40 <= min(bx0, bx1) and max(bx0, bx1) <= 281
    assert 8 <= min(by0, by1) and max(by0, by1) <= 249


def _tiny_model() -> SurgLAT:
    torch.manual_seed(0)
    cfg = SurgLATConfig(
        input_size=32, grid=8, embed_dim=12, hidden_dim=16, num_heads=2, heatmap_size=8
    )
    return SurgLAT(CNNEncoder(32, 12, depth=2, width=8), cfg)


@pytest.mark.parametrize("kind", ["pillarbox", "letterbox"])
def test_the_model_sees_only_the_picture_and_reports_frame_pixels(clips, kind) -> None:
    make, rect, _ = BORDERS[kind]
    bare = SurgLATTracker(_tiny_model())  # picture="full": the API default
    boxed = SurgLATTracker(_tiny_model(), picture="auto")
    dx, dy = rect[:2]
    for f in clips[0][:8]:
        a, b = bare.step(f), boxed.step(make(f))
        assert b.picture.rect == rect
        np.testing.assert_allclose(b.heatmap, a.heatmap, atol=1e-6)
        np.testing.assert_allclose(b.center_px, np.add(a.center_px, (dx, dy)), atol=1e-3)
        np.testing.assert_allclose(b.box_px, np.add(a.box_px, (dx, dy, dx, dy)), atol=1e-3)
        assert b.picture.contains(*b.center_px)


def test_results_lie_inside_the_picture_whatever_the_model_says(clips) -> None:
    tracker = SurgLATTracker(_tiny_model(), picture="auto")
    for f in clips[0][:6]:
        for frame in (circle_mask(f, 120), pillarbox(f, 120)):
            tracker.reset()
            out = tracker.step(frame)
            assert out.picture.found and out.picture.contains(*out.center_px)
            x0, y0, x1, y1 = out.box_px
            px0, py0, px1, py1 = out.picture.rect
            assert px0 <= x0 <= x1 <= px1 and py0 <= y0 <= y1 <= py1


def test_the_tracker_memory_restarts_at_a_cut(clips) -> None:
    a, b = clips
    tracker = SurgLATTracker(_tiny_model(), picture="auto")
    index = [tracker.step(pillarbox(f)).frame_index for f in list(a[:10]) + list(b[:5])]
    assert index == list(range(10)) + list(range(5))  # same picture area, a cut
    full = SurgLATTracker(_tiny_model())  # "full" has no cut test: simulator renders
    index = [full.step(f).frame_index for f in list(a[:10]) + list(b[:5])]
    assert index == list(range(15))


class _GreyDepth:
    """Depth = the image's grey level, percentile-normalised over what it is given (as
    Depth Anything's output is): black borders given to it would change every value."""

    def predict(self, frame: np.ndarray) -> np.ndarray:
        from perception.depth import normalize_depth

        return normalize_depth(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(float), False)


def test_the_depth_branch_follows_the_picture_crop(clips) -> None:
    def pipeline(picture: object) -> AttentionTargetPipeline:
        setpoint = MotionSetpoint(DepthEnvelope(0.3, 0.7))
        tracker = SurgLATTracker(_tiny_model())
        return AttentionTargetPipeline(tracker, _GreyDepth(), setpoint, 0.0, picture=picture)

    bare, boxed = pipeline(None), pipeline("auto")
    for t, f in enumerate(clips[0][:6]):
        a, b = bare.step(f, t / 25), boxed.step(pillarbox(f), t / 25)
        assert b.D == pytest.approx(a.D, abs=1e-9) and b.x == pytest.approx(a.x + 80)
    # without the crop the borders enter the depth normalisation and d_op differs
    unboxed = pipeline("full")
    c = unboxed.step(pillarbox(clips[0][0]), 0.0)
    assert abs(c.D - pipeline(None).step(clips[0][0], 0.0).D) > 1e-3
