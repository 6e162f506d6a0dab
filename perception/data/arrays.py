"""A split held in memory as letterboxed network inputs, with targets in input coordinates."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.data.surgatt import SurgAttDataset
from perception.geometry import Letterbox


@dataclass(frozen=True)
class VideoArrays:
    """One video ready for the network.

    images: (T, S, S, 3) uint8 RGB letterboxed.  centers, sizes: (T, 2) normalised to the
    input.  valid: (T,) bool.  boxes_px: (T, 4) GT (x0, y0, x1, y1) in frame pixels (NaN when
    invalid).  letterbox: the frame -> input mapping.  frame_indices: (T,) NNNN of each frame.
    """

    name: str
    images: np.ndarray
    centers: np.ndarray
    sizes: np.ndarray
    valid: np.ndarray
    boxes_px: np.ndarray
    letterbox: Letterbox
    frame_indices: np.ndarray

    def __len__(self) -> int:
        return int(self.images.shape[0])


def load_split(
    root: str | Path,
    split: str,
    input_size: int,
    max_videos: int | None = None,
    keep_frames: bool = False,
) -> tuple[list[VideoArrays], list[list[np.ndarray]]]:
    """Decode and letterbox a split. Corrupted frames are skipped with a warning.

    Returns the videos and, if keep_frames, the original BGR frames (for baselines that work
    in frame pixels), else empty lists.
    """
    ds = SurgAttDataset(root, split)
    videos, originals = [], []
    for record in ds.videos[: max_videos or None]:
        frames, record = ds.load_video(record)
        if not frames:
            continue
        h, w = frames[0].shape[:2]
        box = Letterbox(h, w, input_size)
        n = len(frames)
        images = np.empty((n, input_size, input_size, 3), np.uint8)
        centers = np.full((n, 2), 0.5)
        sizes = np.full((n, 2), 0.25)
        valid = np.zeros(n, bool)
        boxes_px = np.full((n, 4), np.nan)
        for t, (img, fr) in enumerate(zip(frames, record.frames, strict=True)):
            if img.shape[:2] != (h, w):
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            images[t] = box.apply(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            if fr.box is not None:
                cx, cy, bw, bh = fr.box
                centers[t] = box.frame_to_input(np.array([cx * w, cy * h]))
                sizes[t] = box.size_to_input(np.array([bw * w, bh * h]))
                boxes_px[t] = [
                    (cx - bw / 2) * w,
                    (cy - bh / 2) * h,
                    (cx + bw / 2) * w,
                    (cy + bh / 2) * h,
                ]
                valid[t] = True
        videos.append(
            VideoArrays(
                record.name,
                images,
                centers,
                sizes,
                valid,
                boxes_px,
                box,
                np.array([f.index for f in record.frames]),
            )
        )
        originals.append(frames if keep_frames else [])
    return videos, originals
