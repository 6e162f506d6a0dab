"""Non-learned baselines for the evaluate command, with the tracker's step() interface."""

from __future__ import annotations

import cv2
import numpy as np

from perception.tracker import validate_frame


class CenterBoxBaseline:
    """A fixed box at the frame centre; size = a fixed fraction of the frame (w_frac, h_frac)."""

    def __init__(self, w_frac: float, h_frac: float):
        self.w_frac = float(w_frac)
        self.h_frac = float(h_frac)

    def reset(self, frame: np.ndarray, init_box_px: np.ndarray) -> None:
        del frame, init_box_px  # needs neither

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        h, w = validate_frame(frame).shape[:2]
        bw, bh = self.w_frac * w, self.h_frac * h
        return np.array([(w - bw) / 2, (h - bh) / 2, (w + bw) / 2, (h + bh) / 2]), 1.0


class MILBaseline:
    """OpenCV TrackerMIL initialised with the first ground-truth box.

    A failed update is a missing prediction (NaN box), which the metrics count as a failure.
    TrackerMIL reports no confidence: the score is 1 on success.
    """

    def __init__(self) -> None:
        self.tracker: cv2.Tracker | None = None

    def reset(self, frame: np.ndarray, init_box_px: np.ndarray) -> None:
        x0, y0, x1, y1 = (float(v) for v in init_box_px)
        self.tracker = cv2.TrackerMIL_create()
        self.tracker.init(
            validate_frame(frame),
            (
                round(x0),
                round(y0),
                max(1, round(x1 - x0)),
                max(1, round(y1 - y0)),
            ),
        )

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        if self.tracker is None:
            return np.full(4, np.nan), float("nan")
        ok, (x, y, w, h) = self.tracker.update(validate_frame(frame))
        if not ok:
            return np.full(4, np.nan), float("nan")
        return np.array([x, y, x + w, y + h], float), 1.0
