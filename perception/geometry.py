"""Letterboxing and box conversions between frame pixels and network coordinates.

Network coordinates are normalised to the square letterboxed input: (0, 0) is
the top-left corner of the input, (1, 1) the bottom-right. Frame coordinates
are pixels of the original frame, (0, 0) at its top-left corner.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Letterbox:
    """Maps a frame of size (height, width) into a square input of side `size`.

    The frame is scaled by `scale = size / max(height, width)` and centred; the
    borders are filled with zeros. `pad_x`, `pad_y` are the offsets [input px].
    """

    height: int
    width: int
    size: int

    @property
    def scale(self) -> float:
        return self.size / max(self.height, self.width)

    @property
    def pad_x(self) -> float:
        return (self.size - self.width * self.scale) / 2.0

    @property
    def pad_y(self) -> float:
        return (self.size - self.height * self.scale) / 2.0

    def apply(self, image: np.ndarray) -> np.ndarray:
        """image: (height, width, 3) uint8 -> (size, size, 3) uint8."""
        new_w = max(1, round(self.width * self.scale))
        new_h = max(1, round(self.height * self.scale))
        resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
        out = np.zeros((self.size, self.size, 3), dtype=np.uint8)
        x0 = (self.size - new_w) // 2
        y0 = (self.size - new_h) // 2
        out[y0 : y0 + new_h, x0 : x0 + new_w] = resized
        return out

    def frame_to_input(self, xy_px: np.ndarray) -> np.ndarray:
        """Frame pixels (..., 2) -> normalised input coordinates (..., 2)."""
        xy = np.asarray(xy_px, dtype=np.float64)
        x = (xy[..., 0] * self.scale + self.pad_x) / self.size
        y = (xy[..., 1] * self.scale + self.pad_y) / self.size
        return np.stack([x, y], axis=-1)

    def input_to_frame(self, xy_norm: np.ndarray) -> np.ndarray:
        """Normalised input coordinates (..., 2) -> frame pixels (..., 2)."""
        xy = np.asarray(xy_norm, dtype=np.float64)
        x = (xy[..., 0] * self.size - self.pad_x) / self.scale
        y = (xy[..., 1] * self.size - self.pad_y) / self.scale
        return np.stack([x, y], axis=-1)

    def size_to_frame(self, wh_norm: np.ndarray) -> np.ndarray:
        """Normalised input extents (..., 2) -> frame pixels (..., 2)."""
        return np.asarray(wh_norm, dtype=np.float64) * self.size / self.scale

    def size_to_input(self, wh_px: np.ndarray) -> np.ndarray:
        """Frame pixel extents (..., 2) -> normalised input extents (..., 2)."""
        return np.asarray(wh_px, dtype=np.float64) * self.scale / self.size


def cxcywh_to_xyxy(box: np.ndarray) -> np.ndarray:
    """(..., 4) centre-size boxes -> (..., 4) corner boxes [x0, y0, x1, y1]."""
    b = np.asarray(box, dtype=np.float64)
    half = b[..., 2:4] / 2.0
    return np.concatenate([b[..., 0:2] - half, b[..., 0:2] + half], axis=-1)


def xyxy_to_cxcywh(box: np.ndarray) -> np.ndarray:
    """(..., 4) corner boxes -> (..., 4) centre-size boxes."""
    b = np.asarray(box, dtype=np.float64)
    return np.concatenate([(b[..., 0:2] + b[..., 2:4]) / 2.0, b[..., 2:4] - b[..., 0:2]], axis=-1)
