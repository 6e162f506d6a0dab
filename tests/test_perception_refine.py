"""SurgLAT with its centre placed on an instrument tip (`perception.refine`): the tip the
heatmap ranks highest is taken when the heatmap there reaches the fraction of its peak,
otherwise the model's output stands; the picture area's offset and circle are respected."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.backbones import CNNEncoder
from perception.config import SurgLATConfig
from perception.errors import InvalidConfig
from perception.geometry import Letterbox
from perception.model import SurgLAT
from perception.picture import PictureArea
from perception.refine import REFINE_FRACTION, TipRefinedTracker, tip_candidates
from perception.tracker import AttentionOutput
from tests.test_perception_classical import H, W, instrument, tissue

N = 32  # heatmap cells of the fake model output


def small_model() -> SurgLAT:
    torch.manual_seed(0)
    return SurgLAT(
        CNNEncoder(32, 16, depth=2, width=8),
        SurgLATConfig(
            input_size=32, grid=8, embed_dim=16, hidden_dim=16, num_heads=2, heatmap_size=8
        ),
    )


class FakeModelTracker:
    """Stands in for SurgLATTracker: returns a heatmap with a Gaussian peak at a chosen
    frame pixel (over the letterboxed picture, as the model's), centre at that pixel."""

    input_size = 128

    def __init__(self, area: PictureArea, peak_px, peak: float = 0.6):
        self.area, self.peak_px, self.peak = area, np.asarray(peak_px, float), peak

    def step(self, frame: np.ndarray) -> AttentionOutput:
        a = self.area
        box = Letterbox(a.height, a.width, self.input_size)
        c = box.frame_to_input(self.peak_px - [a.x0, a.y0])
        g = (np.arange(N) + 0.5) / N
        heat = np.exp(-0.5 * ((g[None, :] - c[0]) ** 2 + (g[:, None] - c[1]) ** 2) / 0.08**2)
        heat = (self.peak * heat).astype(np.float32)
        x, y = self.peak_px
        return AttentionOutput(heat, (x, y), (x - 40, y - 30, x + 40, y + 30), 0.6, 3, a)

    def reset(self) -> None:
        """Stateless: nothing to forget."""

    def set_picture(self, picture: object) -> None:
        """The area is fixed at construction."""


def refined(
    frame: np.ndarray, area: PictureArea, peak_px
) -> tuple[TipRefinedTracker, AttentionOutput]:
    t = TipRefinedTracker(small_model())
    t.tracker = FakeModelTracker(area, peak_px)  # type: ignore[assignment]
    return t, t.step(frame)


def test_the_centre_moves_onto_the_tip_the_heatmap_ranks_highest() -> None:
    img = instrument(tissue(), (-20, 300), (240, 180), 60)
    area = PictureArea.full(H, W)
    (tip,) = tip_candidates(img, area)
    t, out = refined(img, area, tip + np.array([25, 15]))  # the model's peak near the tip
    assert t.last_refined
    assert out.center_px == pytest.approx(tuple(tip))
    x0, y0, x1, y1 = out.box_px  # the model's box size, centred on the tip
    assert (x1 - x0, y1 - y0) == pytest.approx((80, 60))
    assert ((x0 + x1) / 2, (y0 + y1) / 2) == pytest.approx(tuple(tip))
    assert out.score == 0.6 and out.frame_index == 3  # the model's


def test_a_tip_the_model_does_not_believe_in_leaves_its_output() -> None:
    img = instrument(tissue(), (-20, 300), (240, 180), 60)
    area = PictureArea.full(H, W)
    t, out = refined(img, area, (420, 60))  # the peak far from the only tip
    assert not t.last_refined
    assert out.center_px == (420, 60) and out.box_px == (380, 30, 460, 90)
    t, out = refined(tissue(), area, (200, 150))  # no instrument at all
    assert not t.last_refined and out.center_px == (200, 150)


def test_two_tips_working_together_offer_their_midpoint() -> None:
    img = instrument(tissue(), (-20, 300), (220, 190), 60)
    instrument(img, (W + 20, 320), (270, 170), 50)
    area = PictureArea.full(H, W)
    points = tip_candidates(img, area)
    assert len(points) == 3  # two tips and their midpoint
    np.testing.assert_allclose(points[2], (points[0] + points[1]) / 2)
    t, out = refined(img, area, points[2])
    assert t.last_refined and out.center_px == pytest.approx(tuple(points[2]))


def test_candidates_and_centre_follow_the_picture_area() -> None:
    """A pillarboxed frame: the tips are found in the picture and mapped to frame pixels;
    a centre snapped onto them stays inside the picture."""
    pic = instrument(tissue(), (-20, 300), (240, 180), 60)
    frame = np.zeros((H, W + 200, 3), np.uint8)
    frame[:, 100 : 100 + W] = pic
    area = PictureArea(100, 0, 100 + W, H)
    (tip_full,) = tip_candidates(pic, PictureArea.full(H, W))
    (tip,) = tip_candidates(frame, area)
    np.testing.assert_allclose(tip, tip_full + np.array([100, 0]), atol=1e-9)
    t, out = refined(frame, area, tip + np.array([10, 10]))
    assert t.last_refined and area.contains(*out.center_px)
    assert area.x0 <= out.box_px[0] and out.box_px[2] <= area.x1


class FixedHeatTracker(FakeModelTracker):
    """Returns the heatmap it is given (centre fixed), for checks of the cell lookup that
    do not go through Letterbox."""

    def __init__(self, area: PictureArea, heat: np.ndarray, centre):
        super().__init__(area, centre)
        self.heat = heat

    def step(self, frame: np.ndarray) -> AttentionOutput:
        out = super().step(frame)
        return AttentionOutput(self.heat, out.center_px, out.box_px, 0.6, 3, self.area)


def test_the_heatmap_is_read_in_the_cell_under_the_tip() -> None:
    """The full 480 x 360 frame letterboxed into 128 px: scale 128 / 480, 16 px of padding
    above, so frame pixel (x, y) lies in heatmap cell (row, col) = (floor(y / 15 + 4),
    floor(x / 15)) of 32 x 32 (worked out by hand here, not with Letterbox)."""
    img = instrument(tissue(), (-20, 300), (240, 180), 60)
    area = PictureArea.full(H, W)
    ((x, y),) = tip_candidates(img, area)
    row, col = int(np.floor(y / 15 + 4)), int(np.floor(x / 15))
    for cell, taken in (((row, col), True), ((row, col + 2), False), ((row - 2, col), False)):
        heat = np.zeros((N, N), np.float32)
        heat[cell] = 0.6
        t = TipRefinedTracker(small_model())
        t.tracker = FixedHeatTracker(area, heat, (100, 100))  # type: ignore[assignment]
        out = t.step(img)
        assert t.last_refined == taken, cell
        assert out.center_px == (pytest.approx((x, y)) if taken else (100, 100))


def test_a_circular_picture_gives_tips_inside_the_circle() -> None:
    """Behind a circular mask the instrument enters from the circle's edge; its tip is
    found, and the centre snapped onto it lies inside the circle."""
    frame = np.zeros((H, W, 3), np.uint8)
    cx, cy, r = 240.0, 180.0, 170.0
    yy, xx = np.mgrid[0:H, 0:W]
    inside = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r
    scene = instrument(tissue(), (40, 230), (250, 170), 50)
    frame[inside] = scene[inside]
    area = PictureArea(70, 10, 410, 350, (cx, cy, r))
    (tip,) = tip_candidates(frame, area)
    assert area.contains(*tip) and np.linalg.norm(tip - [250, 170]) < 0.05 * np.hypot(H, W)
    t, out = refined(frame, area, tip + np.array([8, -6]))
    assert t.last_refined and out.center_px == pytest.approx(tuple(tip))
    assert area.contains(*out.center_px)


def test_fraction_is_checked() -> None:
    model = small_model()
    for bad in (0.0, -0.5, 1.5, float("nan"), "0.5", True, None):
        with pytest.raises(InvalidConfig, match="fraction"):
            TipRefinedTracker(model, fraction=bad)  # type: ignore[arg-type]
    assert TipRefinedTracker(model).fraction == REFINE_FRACTION


def test_with_a_real_model_outputs_stay_on_the_picture() -> None:
    """The wrapper around a real (small, untrained) SurgLAT, on a pillarboxed clip with
    the picture detected: the model's heatmap, score and memory are passed through, and
    every centre lies inside the picture."""
    pic = instrument(tissue(), (-20, 300), (240, 180), 60)
    frame = np.zeros((H, W + 200, 3), np.uint8)
    frame[:, 100 : 100 + W] = pic
    t = TipRefinedTracker(small_model(), picture="auto")
    for i in range(4):
        out = t.step(frame)
        assert out.frame_index == i
        assert out.picture is not None and out.picture.x0 == 100 and out.picture.x1 == 100 + W
        assert out.picture.contains(*out.center_px)
        assert np.isfinite(out.heatmap).all() and 0.0 < out.score < 1.0
    t.reset()
    assert t.step(frame).frame_index == 0
