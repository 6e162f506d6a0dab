"""Example images of each appearance factor of generator version 2 (docs/perception.md).

`python -m perception generate --examples docs/images` writes one JPEG per factor: a frame
(or frames side by side) rendered with that factor forced on, the attention box drawn in
green. Each is a pure function of the factor's fixed seed, so the pictures in the docs are
re-made by the command.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from perception.data.synthetic import SyntheticConfig
from perception.data.synthetic_v2 import (
    DEFAULT_CONFIG,
    TRAIN_RANGES,
    UNSEEN_RANGES,
    FactorRanges,
    VideoV2,
    render_video_v2,
)

_PLAIN = replace(TRAIN_RANGES, borders=("none",), border_weights=(1.0,), cuts_per_100=0.0)


def _frame(video: VideoV2, t: int) -> np.ndarray:
    """Frame t with its attention box in green (BGR)."""
    img = video.frames[t].copy()
    h, w = img.shape[:2]
    cx, cy, bw, bh = video.boxes[t] * [w, h, w, h]
    cv2.rectangle(
        img,
        (round(cx - bw / 2), round(cy - bh / 2)),
        (round(cx + bw / 2) - 1, round(cy + bh / 2) - 1),
        (0, 230, 0),
        1,
        cv2.LINE_AA,
    )
    return img


def _fastest(video: VideoV2) -> int:
    """The frame where the active working point moves fastest (not a cut, a switch of the
    active instrument or the start or end of two tips working together)."""
    speed = np.hypot(*np.diff(video.work, axis=0).T)
    jump = (np.diff(video.active) != 0) | (np.diff(video.together.astype(int)) != 0)
    for c in video.cuts:
        jump[c - 1] = True
    speed[jump] = 0
    return int(np.argmax(speed)) + 1


# name -> (what it shows, [(seed, ranges, frame chooser)] rendered side by side)
_Pick = tuple[int, FactorRanges, str]
EXAMPLES: dict[str, tuple[str, list[_Pick]]] = {
    "instruments": (
        "shafts entering from the border, cylindrical shading and highlight stripes, black "
        "joint ring, steel wrist and jaws",
        [(3, replace(_PLAIN, tools=(2, 2), smoke_per_100=0.0, suture=0.0), "mid")],
    ),
    "suture": (
        "curved needle in the jaws, thread to the tissue",
        [(5, replace(_PLAIN, suture=1.0, smoke_per_100=0.0), "mid")],
    ),
    "together": (
        "two tips working together: the box spans both",
        [(8, replace(_PLAIN, tools=(2, 2), together_per_100=40.0), "together")],
    ),
    "pillarbox": (
        "black bars left and right",
        [
            (
                11,
                replace(
                    TRAIN_RANGES, borders=("pillarbox",), border_weights=(1.0,), cuts_per_100=0.0
                ),
                "mid",
            )
        ],
    ),
    "letterbox": (
        "black bars top and bottom",
        [
            (
                12,
                replace(
                    TRAIN_RANGES, borders=("letterbox",), border_weights=(1.0,), cuts_per_100=0.0
                ),
                "mid",
            )
        ],
    ),
    "circle": (
        "circular endoscope mask, inside the frame and cut by it",
        [
            (
                13,
                replace(TRAIN_RANGES, borders=("circle",), border_weights=(1.0,), cuts_per_100=0.0),
                "mid",
            ),
            (
                14,
                replace(
                    TRAIN_RANGES, borders=("circle_cut",), border_weights=(1.0,), cuts_per_100=0.0
                ),
                "mid",
            ),
        ],
    ),
    "motion_blur": (
        "directional blur of a fast instrument (the fastest frame of the video)",
        [(17, replace(_PLAIN, blur_speed=1.0, smoke_per_100=0.0), "fastest")],
    ),
    "smoke": ("soft low-frequency haze", [(16, replace(_PLAIN, smoke_per_100=60.0), "mid")]),
    "colour": (
        "colour and exposure jitter: three videos",
        [(17, _PLAIN, "mid"), (18, _PLAIN, "mid"), (19, _PLAIN, "mid")],
    ),
    "jpeg": (
        "JPEG round trip at quality 35 (the low end of the range) and 95",
        [
            (20, replace(_PLAIN, jpeg_quality=(35, 35)), "mid"),
            (20, replace(_PLAIN, jpeg_quality=(95, 95)), "mid"),
        ],
    ),
    "zoom": (
        "scale: zoom 0.75 and 1.4 (instruments, tissue and box scale together)",
        [
            (21, replace(_PLAIN, zoom=(0.75, 0.75)), "mid"),
            (21, replace(_PLAIN, zoom=(1.4, 1.4)), "mid"),
        ],
    ),
    "cut": (
        "a cut: the frames before and after an abrupt change of view",
        [
            (22, replace(_PLAIN, cuts_per_100=20.0), "before_cut"),
            (22, replace(_PLAIN, cuts_per_100=20.0), "cut"),
        ],
    ),
    "tissue": (
        "wet tissue: white specular spots, vessels, yellow fat",
        [(23, replace(_PLAIN, tools=(1, 1), fat=(0.55, 0.55), smoke_per_100=0.0), "mid")],
    ),
    "unseen": (
        "the held-out 'unseen' ranges: coloured wider shafts, short jaws, zoomed out, "
        "ellipse / rounded / octagon masks",
        [(24, UNSEEN_RANGES, "mid"), (25, UNSEEN_RANGES, "mid"), (26, UNSEEN_RANGES, "mid")],
    ),
}


def _pick(video: VideoV2, how: str) -> int:
    n = len(video.frames)
    if how == "fastest":
        return _fastest(video)
    if how == "together":
        idx = np.nonzero(video.together)[0]
        return int(idx[len(idx) // 2]) if len(idx) else n // 2
    if how in ("cut", "before_cut"):
        c = video.cuts[0] if video.cuts else n // 2
        return c if how == "cut" else max(c - 1, 0)
    return n // 2


def write_examples(out: str | Path, cfg: SyntheticConfig = DEFAULT_CONFIG) -> list[Path]:
    """Write `EXAMPLES` as `out/synth_v2_{name}.jpg`; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = replace(cfg, frames_min=min(cfg.frames_max, 90), frames_max=min(cfg.frames_max, 90))
    paths = []
    for name, (_, picks) in EXAMPLES.items():
        tiles = []
        for seed, ranges, how in picks:
            video = render_video_v2(seed, cfg, ranges)
            tiles.append(_frame(video, _pick(video, how)))
        gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
        row = [tiles[0]]
        for tile in tiles[1:]:
            row += [gap, tile]
        path = out / f"synth_v2_{name}.jpg"
        cv2.imwrite(str(path), np.hstack(row), [cv2.IMWRITE_JPEG_QUALITY, 85])
        paths.append(path)
    return paths
