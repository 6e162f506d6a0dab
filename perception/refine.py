"""SurgLAT's attention placed on an instrument tip: the model chooses, the tips place.

`TipRefinedTracker` runs `SurgLATTracker` and, on the same picture, the classical
baseline's instrument-tip finder (`perception.baselines.find_tips`, its fixed colour rules).
The candidates are the tips and the midpoints of two tips that work together (closer than
`TOGETHER` of the picture's diagonal, the classical tracker's rule). The candidate where the
model's heatmap is highest is taken when the heatmap there reaches `REFINE_FRACTION` of its
peak: the centre moves onto it and the model's box, its size unchanged, is centred there
(clipped to the picture). Otherwise (no tip found, or none the model believes in) the
model's output stands as it is. The heatmap, score and memory are the model's.

Why: on frames like its training data the model places the attention better than the tips
do, but on a kind of image it never saw (the MuJoCo testbed's renders) its centre is little
better than the image centre while the tip finder's is nearly always right, and the model's
heatmap still ranks the right tip first (docs/perception.md, "Tip refinement").
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from perception.baselines import TOGETHER, find_tips, work_picture
from perception.errors import InvalidConfig
from perception.geometry import Letterbox
from perception.model import SurgLAT
from perception.picture import PictureArea
from perception.tracker import AttentionOutput, SurgLATTracker

REFINE_FRACTION = 0.5  # a tip is taken where the heatmap reaches half its peak (the one
#                        value set before any measurement; 0.3 and 0.7 are in the docs)


def tip_candidates(
    frame: np.ndarray, area: PictureArea, color_order: Literal["bgr", "rgb"] = "bgr"
) -> np.ndarray:
    """(K, 2) [frame px]: the instrument tips `find_tips` finds in the picture, then the
    midpoints of the pairs closer than TOGETHER of the diagonal; (0, 2) when none (or
    when the picture is mostly grey, where `find_tips` makes no decision)."""
    small, inside = work_picture(frame, area, color_order)
    wh, ww = inside.shape
    tips = [tip for tip, _ in find_tips(small, inside) or []]
    near = TOGETHER * float(np.hypot(ww, wh))
    pairs = [
        (a + b) / 2.0
        for i, a in enumerate(tips)
        for b in tips[i + 1 :]
        if float(np.linalg.norm(a - b)) < near
    ]
    points = np.array(tips + pairs, np.float64).reshape(-1, 2)
    return points * [area.width / ww, area.height / wh] + [area.x0, area.y0]


class TipRefinedTracker:
    """`SurgLATTracker` whose centre snaps to the instrument tip its heatmap ranks highest
    (module docstring). Same interface and outputs as `SurgLATTracker`: `step(frame)`,
    `reset()`, `set_picture(picture)`, `input_size`; `last_refined` says whether the last
    step's centre moved onto a tip."""

    def __init__(
        self,
        model: SurgLAT,
        color_order: Literal["bgr", "rgb"] = "bgr",
        device: str | torch.device = "cpu",
        picture: object = "full",
        fraction: float = REFINE_FRACTION,
    ):
        ok = isinstance(fraction, (int, float)) and not isinstance(fraction, bool)
        if not (ok and 0.0 < fraction <= 1.0):
            raise InvalidConfig("fraction", fraction, "a number in (0, 1]")
        self.tracker = SurgLATTracker(model, color_order, device, picture)
        self.color_order = color_order
        self.fraction = float(fraction)
        self.input_size = self.tracker.input_size
        self.last_refined = False

    def reset(self) -> None:
        """Forget everything (the model's memory, the picture area)."""
        self.tracker.reset()
        self.last_refined = False

    def set_picture(self, picture: object) -> None:
        """Change the picture option ("full", "auto", (x0, y0, x1, y1)); resets the tracker."""
        self.tracker.set_picture(picture)
        self.last_refined = False

    def step(self, frame: np.ndarray) -> AttentionOutput:
        out = self.tracker.step(frame)  # (validates the frame)
        self.last_refined = False
        area = out.picture
        assert area is not None  # SurgLATTracker always reports its picture area
        points = tip_candidates(frame, area, self.color_order)
        heat = out.heatmap
        peak = float(heat.max())
        if len(points) == 0 or not peak > 0.0:
            return out
        box = Letterbox(area.height, area.width, self.input_size)
        uv = box.frame_to_input(points - [area.x0, area.y0])  # normalised input coordinates
        n = heat.shape[0]
        cells = np.clip(np.floor(uv * n).astype(np.int64), 0, n - 1)
        values = heat[cells[:, 1], cells[:, 0]]
        k = int(np.argmax(values))
        if float(values[k]) < self.fraction * peak:
            return out
        cx, cy = area.clamp_point(float(points[k, 0]), float(points[k, 1]))
        x0, y0, x1, y1 = out.box_px
        hw, hh = (x1 - x0) / 2.0, (y1 - y0) / 2.0
        self.last_refined = True
        return AttentionOutput(
            heatmap=heat,
            center_px=(cx, cy),
            box_px=area.clip_box((cx - hw, cy - hh, cx + hw, cy + hh)),
            score=out.score,
            frame_index=out.frame_index,
            picture=area,
        )
