"""A split as letterboxed network inputs, with targets in input coordinates: held in memory
(`load_split`) or read from disk batch by batch (`stream_split`)."""

from __future__ import annotations

import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.data.surgatt import (
    CorruptedFrameWarning,
    SurgAttDataset,
    VideoRecord,
    read_image,
)
from perception.errors import CorruptedImage
from perception.geometry import Letterbox


@dataclass(frozen=True)
class VideoArrays:
    """One video ready for the network.

    images: (T, S, S, 3) uint8 RGB letterboxed (`load_split`), or a `StreamedFrames` that
    reads them from disk when indexed (`stream_split`).  centers, sizes: (T, 2) normalised to the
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


def _network_input(img: np.ndarray, h: int, w: int, box: Letterbox) -> np.ndarray:
    """A BGR frame -> the letterboxed RGB network input (resized to the video's first
    frame size (h, w) first if it differs)."""
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return box.apply(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def _video_arrays(
    record: VideoRecord, images: np.ndarray | StreamedFrames, h: int, w: int, box: Letterbox
) -> VideoArrays:
    """The targets of `record`'s frames in input coordinates, with their images."""
    n = len(record.frames)
    centers = np.full((n, 2), 0.5)
    sizes = np.full((n, 2), 0.25)
    valid = np.zeros(n, bool)
    boxes_px = np.full((n, 4), np.nan)
    for t, fr in enumerate(record.frames):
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
    video = VideoArrays(
        record.name,
        images,  # type: ignore[arg-type]
        centers,
        sizes,
        valid,
        boxes_px,
        box,
        np.array([f.index for f in record.frames]),
    )
    if isinstance(images, StreamedFrames):
        images.targets = video  # a frame that cannot be decoded later loses its label
    return video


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
        images = np.empty((len(frames), input_size, input_size, 3), np.uint8)
        for t, img in enumerate(frames):
            images[t] = _network_input(img, h, w, box)
        videos.append(_video_arrays(record, images, h, w, box))
        originals.append(frames if keep_frames else [])
    return videos, originals


class StreamedFrames:
    """A video's letterboxed network inputs read from disk when indexed (`stream_split`):
    `frames[j]` (an int, a slice or an index array, as numpy indexes the first axis) is
    what `load_split`'s (T, S, S, 3) uint8 RGB array would give; each distinct frame of a
    request is decoded once. A frame that cannot be decoded is black, warned once
    (`CorruptedFrameWarning`), and its label is dropped (`_video_arrays`' targets of that
    frame become those of an unlabelled frame)."""

    def __init__(self, paths: list[Path], h: int, w: int, box: Letterbox, threads: int = 1):
        self.paths = paths
        self.h, self.w, self.box = h, w, box
        self.threads = threads  # frames of one request decoded side by side
        self.shape = (len(paths), box.size, box.size, 3)
        self.targets: VideoArrays | None = None  # the video's labels (`_video_arrays`)
        self._bad: set[int] = set()

    def __len__(self) -> int:
        return self.shape[0]

    def _decode(self, t: int) -> np.ndarray | CorruptedImage | None:
        """Frame t's network input, the error that kept it from being read, or None (a
        frame already known to be bad). Runs in the decoding threads: touches no state."""
        if t in self._bad:
            return None
        try:
            img = read_image(self.paths[t])
        except CorruptedImage as exc:
            return exc
        return _network_input(img, self.h, self.w, self.box)

    def __getitem__(self, index: int | slice | np.ndarray) -> np.ndarray:
        idx = np.arange(self.shape[0])[index]  # numpy's indexing rules and IndexError
        frames, inverse = np.unique(idx, return_inverse=True)
        out = np.zeros((frames.size, *self.shape[1:]), np.uint8)
        todo = frames.tolist()
        if self.threads > 1 and len(todo) > 1:  # OpenCV's decoding releases the GIL
            with ThreadPoolExecutor(min(self.threads, len(todo))) as pool:
                decoded = list(pool.map(self._decode, todo))
        else:
            decoded = [self._decode(t) for t in todo]
        for k, (t, img) in enumerate(zip(todo, decoded, strict=True)):  # frame order
            if isinstance(img, CorruptedImage):
                warnings.warn(f"black frame: {img}", CorruptedFrameWarning, stacklevel=2)
                self._bad.add(t)
                self._drop_label(t)
            elif img is not None:
                out[k] = img
        return out[inverse.reshape(np.shape(idx))]

    def _drop_label(self, t: int) -> None:
        v = self.targets
        if v is not None:
            v.valid[t] = False
            v.centers[t], v.sizes[t], v.boxes_px[t] = 0.5, 0.25, np.nan


def stream_split(
    root: str | Path,
    split: str,
    input_size: int,
    max_videos: int | None = None,
    threads: int = 1,
) -> list[VideoArrays]:
    """`load_split`'s videos with `StreamedFrames` as images: only the labels and one
    frame per video (its size) are read here, each batch's frames when it is gathered,
    `threads` of them side by side. With every frame decodable the images and targets are
    the same as `load_split`'s, for any number of threads."""
    ds = SurgAttDataset(root, split)
    videos = []
    for record in ds.videos[: max_videos or None]:
        first = None
        for t, fr in enumerate(record.frames):  # the frame size: the first decodable frame
            try:
                first = read_image(fr.image_path)
            except CorruptedImage as exc:
                warnings.warn(f"skipping frame: {exc}", CorruptedFrameWarning, stacklevel=2)
                continue
            record = VideoRecord(record.name, record.frames[t:])
            break
        if first is None:
            continue
        h, w = first.shape[:2]
        box = Letterbox(h, w, input_size)
        frames = StreamedFrames([fr.image_path for fr in record.frames], h, w, box, threads)
        videos.append(_video_arrays(record, frames, h, w, box))
    return videos
