"""Depth branch: attention-weighted operative depth and motion-conditioned setpoint
(paper Sec. III-C), and the robot-agnostic `Target` that perception hands to control.

    D~_t   = percentile-normalised relative depth, oriented so that larger = farther
    d_op   = sum sigma(H) D~ / (sum sigma(H) + eps)
    m_t    = 1 / (K d_img) sum_{k=1..K} ||c_{t-k+1} - c_{t-k}||
    gamma  = clip((m_t - m_min) / (m_max - m_min + eps), 0, 1)
    d_set  = (1 - gamma) d_near + gamma d_far
    D      = e_d = d_op - d_set          (> 0: the view is too far from the operative surface)

Perception knows nothing of robots: `Target` is (x, y) in frame pixels, D, valid, stamp.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import torch

from perception.errors import InvalidConfig, InvalidShape, WeightsNotFound
from perception.geometry import Letterbox
from perception.picture import PictureArea
from perception.tracker import AttentionOutput, AttentionTracker, validate_frame

EPS = 1e-6


@dataclass(frozen=True)
class Target:
    """Attention target for the controller. x, y [px] in the frame; D = d_op - d_set
    (normalised relative depth, larger = farther); valid False means "do not move"."""

    x: float
    y: float
    D: float
    valid: bool
    stamp: float


def normalize_depth(
    depth: np.ndarray,
    inverse: bool,
    lo_pct: float = 2.0,
    hi_pct: float = 98.0,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Robust per-frame normalisation to [0, 1] with larger = farther.

    depth: (H, W). inverse=True for inverse-depth / disparity maps (Depth Anything), which are
    flipped. Percentiles are taken over `mask` (all pixels if None); values are clipped.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise InvalidShape("depth", "(H, W) non-empty", d.shape)
    if not 0.0 <= lo_pct < hi_pct <= 100.0:
        raise InvalidConfig("lo_pct/hi_pct", (lo_pct, hi_pct), "0 <= lo_pct < hi_pct <= 100")
    vals = d[mask] if mask is not None else d.ravel()
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return np.full(d.shape, 0.5)
    lo, hi = np.percentile(vals, [lo_pct, hi_pct])
    out = np.clip((d - lo) / max(hi - lo, EPS), 0.0, 1.0)
    out = np.where(np.isfinite(out), out, 0.5)
    return 1.0 - out if inverse else out


def operative_depth(attention: np.ndarray, depth_norm: np.ndarray, letterbox: Letterbox) -> float:
    """d_op = sum alpha D~ / (sum alpha + eps), alpha = sigma(H) on the letterboxed input grid.

    attention: (Hm, Hm) sigma(H_t) over the letterboxed square input (AttentionOutput.heatmap);
    depth_norm: (H, W) normalised depth of the frame. The depth map is letterboxed the same way
    and averaged into the heatmap cells; padding cells get zero weight.
    """
    a = np.asarray(attention, dtype=np.float64)
    if a.ndim != 2:
        raise InvalidShape("attention", "(Hm, Wm)", a.shape)
    if depth_norm.shape != (letterbox.height, letterbox.width):
        raise InvalidShape(
            "depth_norm", f"({letterbox.height}, {letterbox.width})", depth_norm.shape
        )
    size = letterbox.size
    new_w = max(1, round(letterbox.width * letterbox.scale))
    new_h = max(1, round(letterbox.height * letterbox.scale))
    x0, y0 = (size - new_w) // 2, (size - new_h) // 2  # the same placement as Letterbox.apply
    canvas_d = np.zeros((size, size), np.float32)
    canvas_m = np.zeros((size, size), np.float32)
    resized = cv2.resize(
        depth_norm.astype(np.float32), (new_w, new_h), interpolation=cv2.INTER_AREA
    )
    canvas_d[y0 : y0 + new_h, x0 : x0 + new_w] = resized
    canvas_m[y0 : y0 + new_h, x0 : x0 + new_w] = 1.0
    cells_d = cv2.resize(
        canvas_d * canvas_m, (a.shape[1], a.shape[0]), interpolation=cv2.INTER_AREA
    )
    cells_m = cv2.resize(canvas_m, (a.shape[1], a.shape[0]), interpolation=cv2.INTER_AREA)
    weight = a * cells_m
    mean_d = np.where(cells_m > EPS, cells_d / np.maximum(cells_m, EPS), 0.0)
    return float((weight * mean_d).sum() / (weight.sum() + EPS))


@dataclass(frozen=True)
class DepthEnvelope:
    """[d_near, d_far]: the valid relative-depth range, estimated from training data."""

    d_near: float
    d_far: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.d_near) and np.isfinite(self.d_far) and self.d_near <= self.d_far):
            raise InvalidConfig("envelope", (self.d_near, self.d_far), "finite d_near <= d_far")

    @classmethod
    def from_samples(
        cls, d_op: Sequence[float], lo_pct: float = 10.0, hi_pct: float = 90.0
    ) -> DepthEnvelope:
        """Percentiles of d_op over a training set."""
        vals = np.asarray(d_op, float)
        vals = vals[np.isfinite(vals)]
        if vals.size == 0:
            raise InvalidConfig("d_op samples", len(d_op), "at least one finite value")
        lo, hi = np.percentile(vals, [lo_pct, hi_pct])
        return cls(float(lo), float(hi))


class MotionSetpoint:
    """Streaming d_set from the last K center displacements (paper Eq. attention motion scale).

    Before K displacements exist the mean over those available is used (0 on the first frame).
    """

    def __init__(
        self, envelope: DepthEnvelope, window: int = 10, m_min: float = 0.002, m_max: float = 0.02
    ):
        if window < 1:
            raise InvalidConfig("window", window, "a positive integer K")
        if not 0.0 <= m_min < m_max:
            raise InvalidConfig("m_min/m_max", (m_min, m_max), "0 <= m_min < m_max")
        self.envelope = envelope
        self.window = window
        self.m_min = m_min
        self.m_max = m_max
        self._centers: deque[np.ndarray] = deque(maxlen=window + 1)

    def reset(self) -> None:
        self._centers.clear()

    def motion(self) -> float:
        if len(self._centers) < 2:
            return 0.0
        c = np.array(self._centers)
        return float(np.linalg.norm(np.diff(c, axis=0), axis=1).mean())

    def update(self, center_px: tuple[float, float], diagonal_px: float) -> float:
        """Push c_t; returns d_set. The displacement mean is divided by d_img."""
        self._centers.append(np.asarray(center_px, float))
        m = self.motion() / diagonal_px
        gamma = float(np.clip((m - self.m_min) / (self.m_max - self.m_min + EPS), 0.0, 1.0))
        return (1.0 - gamma) * self.envelope.d_near + gamma * self.envelope.d_far


class DepthEstimator(Protocol):
    """Monocular relative depth: frame (H, W, 3) uint8 BGR -> (H, W) with larger = farther."""

    def predict(self, frame: np.ndarray) -> np.ndarray: ...


class DepthAnythingEstimator:
    """Depth Anything (transformers `DepthAnythingForDepthEstimation`) from a local directory.

    It predicts relative inverse depth (larger = nearer); `predict` returns the normalised,
    re-oriented map (larger = farther) at the frame's resolution.
    """

    def __init__(
        self, weights_dir: str | os.PathLike[str], input_size: int = 518, device: str = "cpu"
    ):
        path = Path(weights_dir)
        config_file = path / "config.json"
        if not path.is_dir() or not config_file.is_file():
            raise WeightsNotFound(
                path, f"{config_file} and model.safetensors of a Depth Anything model"
            )
        from safetensors import SafetensorError
        from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation

        try:
            config = DepthAnythingConfig.from_pretrained(path, local_files_only=True)
            self.model = DepthAnythingForDepthEstimation.from_pretrained(
                path, local_files_only=True
            )
        except (OSError, ValueError, KeyError, SafetensorError) as exc:  # a corrupt file too
            raise WeightsNotFound(path, f"Depth Anything config and weights ({exc})") from exc
        self.model.to(device).eval()
        self.device = torch.device(device)
        self.patch = int(config.patch_size)
        self.input_size = input_size
        self.mean = torch.tensor([0.485, 0.456, 0.406], device=self.device).view(1, 3, 1, 1)
        self.std = torch.tensor([0.229, 0.224, 0.225], device=self.device).view(1, 3, 1, 1)

    @torch.inference_mode()
    def predict(self, frame: np.ndarray) -> np.ndarray:
        h, w = validate_frame(frame).shape[:2]
        scale = self.input_size / max(h, w)
        ih = max(self.patch, round(h * scale / self.patch) * self.patch)
        iw = max(self.patch, round(w * scale / self.patch) * self.patch)
        rgb = cv2.cvtColor(
            cv2.resize(frame, (iw, ih), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB
        )
        x = torch.from_numpy(rgb).to(self.device).permute(2, 0, 1)[None].float() / 255.0
        inv = self.model(pixel_values=(x - self.mean) / self.std).predicted_depth  # (1, ih, iw)
        inv = torch.nn.functional.interpolate(
            inv[:, None], size=(h, w), mode="bilinear", align_corners=False
        )[0, 0]
        return normalize_depth(inv.cpu().numpy(), inverse=True)


class AttentionTargetPipeline:
    """frame -> tracker -> depth -> Target(x, y, D = d_op - d_set, valid, stamp).

    tracker: a `SurgLATTracker` or `perception.baselines.ClassicalTracker`. picture: None
    keeps the tracker's own picture option; "full", "auto" or (x0, y0, x1, y1) sets it (as
    the tracker's `picture` argument; the API default is "full"). The depth model sees the
    same picture area as the tracker (the crop, letterboxed like the tracker's input), so
    black borders take no part in the depth normalisation nor in d_op.
    """

    def __init__(
        self,
        tracker: AttentionTracker,
        depth: DepthEstimator,
        setpoint: MotionSetpoint,
        min_score: float = 0.05,
        picture: object = None,
    ):
        self.tracker = tracker
        self.depth = depth
        self.setpoint = setpoint
        self.min_score = min_score
        if picture is not None:
            tracker.set_picture(picture)
        self.last: AttentionOutput | None = None

    def reset(self) -> None:
        self.tracker.reset()
        self.setpoint.reset()
        self.last = None
        self.last_depth: tuple[float, float] | None = None  # (d_op, d_set) of the last frame

    def step(self, frame: np.ndarray, stamp: float) -> Target:
        out = self.tracker.step(frame)
        self.last = out
        h, w = frame.shape[:2]
        area = out.picture if out.picture is not None else PictureArea.full(h, w)
        picture = area.crop(frame)
        d_op = operative_depth(
            out.heatmap,
            self.depth.predict(picture),
            Letterbox(area.height, area.width, self.tracker.input_size),
        )
        d_set = self.setpoint.update(out.center_px, float(np.hypot(area.width, area.height)))
        self.last_depth = (float(d_op), float(d_set))
        x, y = out.center_px
        valid = bool(
            out.score >= self.min_score and np.isfinite([x, y, d_op]).all() and area.contains(x, y)
        )
        return Target(x=x, y=y, D=d_op - d_set, valid=valid, stamp=float(stamp))
