"""Streaming SurgLAT tracker: one frame in, one attention estimate out, in frame pixels.

The model runs on the frame's picture area (`perception.picture`: the whole frame by
default, "auto" to find the endoscope picture inside black borders); its outputs are mapped
back to frame pixels, the centre is kept inside the picture and the box clipped to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import cv2
import numpy as np
import torch

from perception.errors import InvalidConfig, InvalidFrame
from perception.geometry import Letterbox
from perception.model import MemoryState, SurgLAT
from perception.picture import PictureArea, PictureSource


@dataclass(frozen=True)
class AttentionOutput:
    """One frame's attention estimate in the frame's own pixel coordinates.

    heatmap: (Hm, Hm) float32 sigmoid(H_t) over the letterboxed square input (the picture
    area, letterboxed). center_px: (x, y) [px], inside the picture. box_px: (x0, y0, x1, y1)
    [px], clipped to the picture rectangle. score: sigmoid(max H_t) in (0, 1).
    frame_index: 0 for the first frame after reset() or after the tracker restarted (a cut,
    a new picture area, a new frame size). picture: the area the model ran on.
    """

    heatmap: np.ndarray
    center_px: tuple[float, float]
    box_px: tuple[float, float, float, float]
    score: float
    frame_index: int
    picture: PictureArea | None = None


@dataclass
class TrackerState:
    """All state of a SurgLATTracker: the model's memory and the frame geometry (the
    picture area and its letterbox into the model's input)."""

    memory: MemoryState
    frame_index: int
    letterbox: Letterbox | None
    picture: PictureArea | None = None


class AttentionTracker(Protocol):
    """What the depth pipeline and `rcmctl perceive` need of a tracker (SurgLAT, classical)."""

    input_size: int  # side of the square letterboxed input its heatmaps cover

    def step(self, frame: np.ndarray) -> AttentionOutput: ...

    def reset(self) -> None: ...

    def set_picture(self, picture: object) -> None: ...


def validate_frame(frame: object) -> np.ndarray:
    """Frame must be a non-empty (H, W, 3) uint8 array."""
    if not isinstance(frame, np.ndarray):
        raise InvalidFrame("type", "numpy.ndarray (H, W, 3) uint8", type(frame).__name__)
    if frame.size == 0:
        raise InvalidFrame("size", "a non-empty (H, W, 3) image", f"shape {frame.shape}")
    if frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 1):
        raise InvalidFrame(
            "channels",
            "3 colour channels (convert grayscale with cv2.cvtColor)",
            f"shape {frame.shape}",
        )
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise InvalidFrame("shape", "(H, W, 3)", f"shape {frame.shape}")
    if frame.dtype != np.uint8:
        raise InvalidFrame("dtype", "uint8 in [0, 255]", f"dtype {frame.dtype}")
    return frame


class SurgLATTracker:
    """Causal streaming wrapper around a trained SurgLAT.

    `step(frame)` takes a (H, W, 3) uint8 frame in `color_order` ("bgr" by default, which is
    what cv2.VideoCapture and cv2.imread return; pass "rgb" for PIL / imageio frames).
    Any resolution and aspect ratio: the picture area is letterboxed into the model's square
    input and the outputs are mapped back to frame pixels.

    picture: "full" (default: the whole frame, as simulator renders need), "auto" (the
    endoscope picture inside black borders or a circular mask, detected at the start and
    after each cut; `perception.picture`) or a fixed (x0, y0, x1, y1) rectangle [px].
    A cut, a new picture area or a change of frame size restarts the memory (the geometry
    the memory was built on no longer holds). Per-frame cost is constant: the caches have
    fixed capacity.
    """

    def __init__(
        self,
        model: SurgLAT,
        color_order: Literal["bgr", "rgb"] = "bgr",
        device: str | torch.device = "cpu",
        picture: object = "full",
    ):
        if color_order not in ("bgr", "rgb"):
            raise InvalidConfig("color_order", color_order, "'bgr' or 'rgb'")
        self.model = model.to(device).eval()
        self.color_order = color_order
        self.device = torch.device(device)
        self.input_size = model.config.input_size
        self.picture = PictureSource(picture)
        self.state = self._fresh_state()

    def _fresh_state(self) -> TrackerState:
        return TrackerState(
            memory=self.model.init_state(1, self.device), frame_index=0, letterbox=None
        )

    def reset(self) -> None:
        """Forget everything: memory, caches, frame counter, geometry, picture area."""
        self.picture.reset()
        self.state = self._fresh_state()

    def set_picture(self, picture: object) -> None:
        """Change the picture option ("full", "auto", (x0, y0, x1, y1)); resets the tracker."""
        self.picture = PictureSource(picture)
        self.reset()

    def preprocess(self, frame: np.ndarray) -> tuple[torch.Tensor, Letterbox]:
        """frame (H, W, 3) uint8 -> image (1, 3, S, S) RGB float in [0, 1], its letterbox."""
        validate_frame(frame)
        box = Letterbox(frame.shape[0], frame.shape[1], self.input_size)
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if self.color_order == "bgr" else frame
        img = torch.from_numpy(np.ascontiguousarray(box.apply(rgb))).to(self.device)
        return img.permute(2, 0, 1).unsqueeze(0).float().div_(255.0), box

    @torch.inference_mode()
    def step(self, frame: np.ndarray) -> AttentionOutput:
        area, cut = self.picture.update(validate_frame(frame))
        image, box = self.preprocess(area.crop(frame))
        if cut or (self.state.picture is not None and self.state.picture != area):
            self.state = self._fresh_state()  # the picture source keeps its new area
        out, memory = self.model.step(image, self.state.memory)
        index = self.state.frame_index
        self.state = TrackerState(memory=memory, frame_index=index + 1, letterbox=box, picture=area)
        offset = np.array([area.x0, area.y0], np.float64)
        center = box.input_to_frame(out.center[0].cpu().numpy()) + offset
        size = box.size_to_frame(out.log_size[0].exp().cpu().numpy())
        cx, cy = area.clamp_point(float(center[0]), float(center[1]))
        x0, y0 = center - size / 2.0
        x1, y1 = center + size / 2.0
        return AttentionOutput(
            heatmap=torch.sigmoid(out.heatmap[0]).cpu().numpy().astype(np.float32),
            center_px=(cx, cy),
            box_px=area.clip_box((float(x0), float(y0), float(x1), float(y1))),
            score=float(out.score[0]),
            frame_index=index,
            picture=area,
        )
