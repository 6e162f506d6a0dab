"""Reader for the SurgAtt-1.16M layout (the public SurgAtt-Tracker code's format).

    root/images/{split}/{video}/<anything>_frame_NNNN.jpg
    root/labels/{split}/{video}/<same stem>.txt      "cls cx cy w h" (YOLO-normalised; first line)

Frames are ordered by NNNN. A frame whose label file is missing or empty has no box
(`valid` False). An image that cannot be decoded is skipped with a `CorruptedFrameWarning`
(it is removed from its video, so clips never contain it); this is the documented behaviour.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from perception.errors import CorruptedImage, DatasetError, InvalidConfig

FRAME_RE = re.compile(r"_frame_(\d+)$")
IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class CorruptedFrameWarning(UserWarning):
    """An image file of a data set could not be decoded and was skipped."""


@dataclass(frozen=True)
class FrameRecord:
    """One annotated frame. box: (cx, cy, w, h) normalised to the frame, or None."""

    image_path: Path
    label_path: Path
    index: int
    box: tuple[float, float, float, float] | None

    @property
    def valid(self) -> bool:
        return self.box is not None


@dataclass(frozen=True)
class VideoRecord:
    """The frames of one video, ordered by frame number."""

    name: str
    frames: tuple[FrameRecord, ...]

    def __len__(self) -> int:
        return len(self.frames)


def read_label(path: Path) -> tuple[float, float, float, float] | None:
    """First line "cls cx cy w h" -> (cx, cy, w, h); None when missing or empty."""
    if not path.is_file():
        return None
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        return None
    parts = lines[0].split()
    if len(parts) < 5:
        raise DatasetError(f"label {str(path)!r}: expected 'cls cx cy w h', got {lines[0]!r}")
    try:
        cx, cy, w, h = (float(v) for v in parts[1:5])
    except ValueError as exc:
        raise DatasetError(f"label {str(path)!r}: non-numeric box in {lines[0]!r}") from exc
    if not all(np.isfinite([cx, cy, w, h])) or w <= 0 or h <= 0:
        raise DatasetError(
            f"label {str(path)!r}: expected finite box with w, h > 0, got {lines[0]!r}"
        )
    return (cx, cy, w, h)


def read_image(path: Path) -> np.ndarray:
    """Decode an image file to (H, W, 3) uint8 BGR; CorruptedImage if it cannot be decoded."""
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else np.empty(0, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise CorruptedImage(path)
    return image


class SurgAttDataset:
    """Index of one split of a SurgAtt-format data set."""

    def __init__(self, root: str | Path, split: str, check_images: bool = False):
        self.root = Path(root)
        self.split = split
        image_dir = self.root / "images" / split
        if not image_dir.is_dir():
            have = (
                sorted(p.name for p in (self.root / "images").iterdir())
                if (self.root / "images").is_dir()
                else []
            )
            raise DatasetError(
                f"no split {split!r} under {str(self.root / 'images')!r}: expected "
                f"images/{{split}}/{{video}}/..._frame_NNNN.jpg; splits found: {have}"
            )
        videos = []
        for vdir in sorted(p for p in image_dir.iterdir() if p.is_dir()):
            frames = []
            for img in vdir.iterdir():
                m = FRAME_RE.search(img.stem)
                if img.suffix.lower() not in IMAGE_EXTS or m is None:
                    continue
                if check_images and not self._decodes(img):
                    continue
                label = self.root / "labels" / split / vdir.name / (img.stem + ".txt")
                frames.append(FrameRecord(img, label, int(m.group(1)), read_label(label)))
            frames.sort(key=lambda f: f.index)
            if frames:
                videos.append(VideoRecord(vdir.name, tuple(frames)))
        if not videos:
            raise DatasetError(f"no frames matching '*_frame_NNNN.jpg' under {str(image_dir)!r}")
        self.videos: tuple[VideoRecord, ...] = tuple(videos)

    @staticmethod
    def _decodes(path: Path) -> bool:
        try:
            read_image(path)
        except CorruptedImage as exc:
            warnings.warn(f"skipping frame: {exc}", CorruptedFrameWarning, stacklevel=3)
            return False
        return True

    def __len__(self) -> int:
        return sum(len(v) for v in self.videos)

    def load_video(self, video: VideoRecord) -> tuple[list[np.ndarray], VideoRecord]:
        """Decode every frame of a video (BGR); corrupted frames are skipped with a warning.

        Returns the images and the video record restricted to the decoded frames.
        """
        images, kept = [], []
        for frame in video.frames:
            try:
                images.append(read_image(frame.image_path))
            except CorruptedImage as exc:
                warnings.warn(f"skipping frame: {exc}", CorruptedFrameWarning, stacklevel=2)
                continue
            kept.append(frame)
        return images, VideoRecord(video.name, tuple(kept))


def clip_starts(length: int, clip_len: int, stride: int) -> list[int]:
    """Start indices of the clips of `clip_len` frames, every `stride` frames (last one flush)."""
    if clip_len < 1 or stride < 1:
        raise InvalidConfig("clip_len/stride", (clip_len, stride), "positive integers")
    if length < clip_len:
        return []
    starts = list(range(0, length - clip_len + 1, stride))
    if starts[-1] != length - clip_len:
        starts.append(length - clip_len)
    return starts


def streaming_segments(length: int, seg_len: int) -> list[tuple[int, int]]:
    """Consecutive, non-overlapping (start, stop) segments covering a video in temporal order."""
    if seg_len < 1:
        raise InvalidConfig("seg_len", seg_len, "a positive integer")
    return [(s, min(s + seg_len, length)) for s in range(0, length, seg_len)]


def iter_segments(videos: Sequence[VideoRecord], seg_len: int) -> Iterator[tuple[int, int, int]]:
    """(video index, start, stop) for every streaming segment, videos in order."""
    for vi, v in enumerate(videos):
        for start, stop in streaming_segments(len(v), seg_len):
            yield vi, start, stop
