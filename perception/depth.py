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
DEPTH_REFERENCES = ("frame", "temporal")
MAX_SCALE_STEP = 1.25  # a registration whose scale jumps more than this in a frame is lost
PERCENTILE_SAMPLES = 40_000  # normalize_depth's percentiles from at most about this many pixels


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
    flipped. Percentiles are taken over `mask` (all pixels if None), on a regular subsample
    of at most about PERCENTILE_SAMPLES pixels for large maps; values are clipped.
    """
    d = np.asarray(depth)
    if d.dtype not in (np.float32, np.float64):  # float32 maps stay float32
        d = d.astype(np.float64)
    if d.ndim != 2 or d.size == 0:
        raise InvalidShape("depth", "(H, W) non-empty", d.shape)
    if not 0.0 <= lo_pct < hi_pct <= 100.0:
        raise InvalidConfig("lo_pct/hi_pct", (lo_pct, hi_pct), "0 <= lo_pct < hi_pct <= 100")
    step = max(1, int(np.sqrt(d.size / PERCENTILE_SAMPLES)))  # a regular subsample
    sub = d[::step, ::step]
    vals = sub[np.asarray(mask, bool)[::step, ::step]] if mask is not None else sub.ravel()
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return np.full(d.shape, 0.5)
    lo, hi = np.percentile(vals, [lo_pct, hi_pct])
    out = d - d.dtype.type(lo)
    out *= d.dtype.type(1.0 / max(hi - lo, EPS))
    np.clip(out, 0.0, 1.0, out=out)
    if inverse:
        np.subtract(1.0, out, out=out)
    if vals.size < sub.size or not np.isfinite(out).all():  # NaN stays NaN through clip
        out[~np.isfinite(out)] = 0.5
    return out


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
        """Push c_t; returns d_set. The displacement mean is divided by d_img. A centre
        that is not finite is not pushed (it would make d_set NaN for the next K frames)."""
        c = np.asarray(center_px, float)
        if np.isfinite(c).all():
            self._centers.append(c)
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


FIT_QUANTILES = tuple(float(q) for q in np.linspace(10.0, 90.0, 17))


def depth_quantiles(
    depth: np.ndarray,
    mask: np.ndarray | None = None,
    quantiles: Sequence[float] = FIT_QUANTILES,
    max_samples: int = 20_000,
) -> np.ndarray | None:
    """The `quantiles` [%] of a (H, W) map's finite values over `mask`, from a regular
    subsample of at most `max_samples` pixels; None if fewer than two values."""
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise InvalidShape("depth", "(H, W)", d.shape)
    qs = np.asarray(quantiles, dtype=np.float64)
    if qs.size < 2 or not np.all((qs >= 0) & (qs <= 100)):
        raise InvalidConfig("quantiles", tuple(qs), "at least two percentiles in [0, 100]")
    step = max(1, int(np.sqrt(d.size / max_samples)))  # the same stride in both axes
    sub = d[::step, ::step]
    vals = sub[np.asarray(mask, bool)[::step, ::step]] if mask is not None else sub.ravel()
    vals = vals[np.isfinite(vals)]
    return np.percentile(vals, qs) if vals.size >= 2 else None


def fit_scale_shift(
    src: np.ndarray,
    dst: np.ndarray,
    src_mask: np.ndarray | None = None,
    dst_mask: np.ndarray | None = None,
    quantiles: Sequence[float] = FIT_QUANTILES,
) -> tuple[float, float]:
    """(a, b) such that a src + b matches dst in distribution: the least-squares line
    through the pairs of their `quantiles` [%] (`depth_quantiles`, over each map's mask).

    Quantiles, not pixel pairs: the two maps need not show the same scene at the same
    pixels (the camera moves between them), and the trimmed quantile range ignores the
    extremes (specular spots, instruments at the edge). Exactly invariant to a scale and
    shift of src: aligning each frame's relative depth onto a reference frame's cancels
    a monocular network's unknown per-frame scale and shift. (1, 0) when either map has
    fewer than two values.
    """
    qx = depth_quantiles(src, src_mask, quantiles)
    qy = depth_quantiles(dst, dst_mask, quantiles)
    return _fit_quantiles(qx, qy)


def _fit_quantiles(qx: np.ndarray | None, qy: np.ndarray | None) -> tuple[float, float]:
    if qx is None or qy is None:
        return 1.0, 0.0
    if np.ptp(qx) <= EPS:
        return 1.0, float(np.median(qy) - np.median(qx))
    a, b = np.polyfit(qx, qy, 1)
    return float(a), float(b)


class TemporalDepthReference:
    """Temporal normalisation of relative depth and the operative distance change.

    Per-frame normalisation (`normalize_depth`) compares the attention region with the
    depth range of the same frame: it says whether the attended surface is nearer or
    farther than the rest of the view, not whether the camera came nearer. This class keeps
    a reference frame (the first after `reset`, re-taken at a cut) and gives two signals
    that are consistent over time:

    - `align`: the frame's relative depth mapped onto the reference's by the scale and
      shift that best map its tissue region (outside the attention box) onto the
      reference's, matched in distribution (`fit_scale_shift`, so the camera may move
      between the two): a monocular network's unknown per-frame scale and shift cancel,
      and a change of the attended region against the tissue around it shows in d_op.
      It cannot show a change of distance that moves the whole view alike (the tissue
      under the box comes nearer with the rest): for relative inverse depth, such a change
      is itself a change of scale, which the alignment cancels with the network's.
    - `update`: the operative distance relative to the reference, rho = z_t / z_ref, from
      the image scale change (looming) of the attended surface: the reference patch
      around the attention centre is registered onto the frame by an affine ECC
      (`cv2.findTransformECC`), rho = 1 / sqrt(det A). Pixels nearer than the attended
      surface (instruments in front of it, by the aligned relative depth) are masked out
      of the registration. When the registration fails, its correlation falls below
      `min_correlation`, or the attention leaves the registered patch, the reference is
      re-taken there and the ratio chained, so rho keeps its meaning; so is a registration
      whose scale jumps by more than MAX_SCALE_STEP from one frame to the next (no camera
      comes 20 % nearer in one frame).

    Args:
        patch_fraction: side of the reference patch as a fraction of the picture's shorter side.
        min_correlation: ECC correlation below which the reference is re-taken.
        near_band: pixels whose aligned depth is more than this below d_op are masked out.
        iterations: at most this many ECC iterations per frame.
        work_size: the registration runs on the picture downscaled to at most this side [px].
    """

    def __init__(
        self,
        patch_fraction: float = 0.3,
        min_correlation: float = 0.8,
        near_band: float = 0.15,
        iterations: int = 50,
        work_size: int = 320,
    ):
        if not 0.05 <= patch_fraction <= 1.0:
            raise InvalidConfig("patch_fraction", patch_fraction, "in [0.05, 1]")
        if not 0.0 < min_correlation < 1.0:
            raise InvalidConfig("min_correlation", min_correlation, "in (0, 1)")
        if not near_band > 0:
            raise InvalidConfig("near_band", near_band, "> 0")
        if not (isinstance(iterations, int) and iterations >= 1):
            raise InvalidConfig("iterations", iterations, "an integer >= 1")
        if not (isinstance(work_size, int) and work_size >= 32):
            raise InvalidConfig("work_size", work_size, "an integer >= 32 [px]")
        self.patch_fraction = float(patch_fraction)
        self.min_correlation = float(min_correlation)
        self.near_band = float(near_band)
        self.iterations = int(iterations)
        self.work_size = int(work_size)
        self.reset()

    def reset(self) -> None:
        self.ref_depth: np.ndarray | None = None  # (H, W) reference relative depth
        self._ref_q: np.ndarray | None = None  # its quantiles outside the attention box
        self._patch: np.ndarray | None = None  # reference grey patch
        self._warp: np.ndarray | None = None  # (2, 3) ref patch -> frame
        self._base = 1.0  # rho at the current reference patch
        self.rho = 1.0
        self.correlation = float("nan")
        self.rereferenced = 0

    def align(self, depth_norm: np.ndarray, box_px: Sequence[float]) -> np.ndarray:
        """The frame's relative depth in the reference's scale (the first call sets it)."""
        d = np.asarray(depth_norm, dtype=np.float64)
        if self.ref_depth is None or self.ref_depth.shape != d.shape:
            self.ref_depth = d.copy()
            self._ref_q = depth_quantiles(d, self._tissue(d.shape, box_px))
            return d
        a, b = _fit_quantiles(depth_quantiles(d, self._tissue(d.shape, box_px)), self._ref_q)
        return a * d + b

    @staticmethod
    def _tissue(shape: tuple[int, ...], box_px: Sequence[float]) -> np.ndarray:
        """The picture outside the attention box (all of it if the box covers it, or if
        the box is not finite: a tracker's NaN output must not stop the stream)."""
        mask = np.ones(shape[:2], bool)
        box = np.asarray(box_px, dtype=np.float64)
        if box.shape != (4,) or not np.isfinite(box).all():
            return mask
        x0, y0, x1, y1 = (round(float(v)) for v in box)
        mask[max(0, y0) : max(0, y1), max(0, x0) : max(0, x1)] = False
        if mask.sum() < 16:
            mask[:] = True
        return mask

    def _take_reference(self, gray: np.ndarray, center: tuple[float, float]) -> None:
        h, w = gray.shape
        side = max(16, int(self.patch_fraction * min(h, w)))
        x0 = int(np.clip(round(center[0] - side / 2), 0, max(0, w - side)))
        y0 = int(np.clip(round(center[1] - side / 2), 0, max(0, h - side)))
        self._patch = gray[y0 : y0 + side, x0 : x0 + side].copy()
        self._warp = np.array([[1.0, 0.0, x0], [0.0, 1.0, y0]], np.float32)

    def update(
        self, gray: np.ndarray, center: tuple[float, float], depth: np.ndarray, d_op: float
    ) -> float:
        """rho = z_t / z_ref of the attended surface for this frame. gray: (H, W) picture;
        center: attention centre [px] in it; depth: aligned relative depth (larger =
        farther), d_op its operative depth."""
        g = np.asarray(gray, dtype=np.float32)
        depth = np.asarray(depth)
        f = min(1.0, self.work_size / max(g.shape))  # register at most work_size wide
        if f < 1.0:
            size = (max(1, round(g.shape[1] * f)), max(1, round(g.shape[0] * f)))
            g = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
            center = (center[0] * f, center[1] * f)
        if self._patch is None:
            self._take_reference(g, center)
            self.rho = self._base
            return self.rho
        warp = np.array(self._warp, np.float32)
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, self.iterations, 1e-5)
        # the frame's pixels nearer than the attended surface take no part
        mask = (depth >= d_op - self.near_band).astype(np.uint8)
        if mask.shape != g.shape or mask.mean() < 0.3:
            mask = None
        try:
            cc, warp = cv2.findTransformECC(
                self._patch, g, warp, cv2.MOTION_AFFINE, criteria, mask, 5
            )
        except cv2.error:
            cc = float("nan")
        det = float(np.linalg.det(warp[:, :2].astype(np.float64)))
        side = self._patch.shape[0]
        mid = warp.astype(np.float64) @ np.array([side / 2, side / 2, 1.0])
        scale = np.sqrt(abs(det)) if det > 0 else float("nan")
        previous = self._base / self.rho  # the scale at the last frame
        lost = not (
            np.isfinite(cc)
            and cc >= self.min_correlation
            and np.isfinite(scale)
            and abs(np.log(scale / previous)) <= np.log(MAX_SCALE_STEP)
        )
        if not lost:
            self._warp = warp
            self.rho = self._base / scale
            self.correlation = float(cc)
            # the attention left the registered patch: re-take the reference there
            lost = bool(np.abs(np.asarray(center) - mid[:2]).max() > 0.35 * side * scale)
        if lost:
            self._base = self.rho
            self.rereferenced += 1
            self._take_reference(g, center)
        return self.rho


class AttentionTargetPipeline:
    """frame -> tracker -> depth -> Target(x, y, D = d_op - d_set, valid, stamp).

    tracker: a `SurgLATTracker` or `perception.baselines.ClassicalTracker`. picture: None
    keeps the tracker's own picture option; "full", "auto" or (x0, y0, x1, y1) sets it (as
    the tracker's `picture` argument; the API default is "full"). The depth model sees the
    same picture area as the tracker (the crop, letterboxed like the tracker's input), so
    black borders take no part in the depth normalisation nor in d_op.

    depth_reference: "frame" (the paper's D = d_op - d_set, each frame normalised on
    its own) or "temporal": the depth map aligned onto a reference frame's
    (`TemporalDepthReference.align`; d_op in that common scale) and
    D = rho - rho_set, where rho = z_t / z_ref is the operative distance relative to the
    reference frame's (`TemporalDepthReference.update`) and rho_set = 1 + (d_set - d_near):
    the reference distance at rest, up to 1 + (d_far - d_near) times it when the
    attention moves fast. D then has the oracle's convention (relative distance error,
    larger = farther). The reference is the first frame after `reset`, re-taken at a cut
    (the tracker's frame_index 0).
    """

    def __init__(
        self,
        tracker: AttentionTracker,
        depth: DepthEstimator,
        setpoint: MotionSetpoint,
        min_score: float = 0.05,
        picture: object = None,
        depth_reference: str = "frame",
        reference: TemporalDepthReference | None = None,
    ):
        if depth_reference not in DEPTH_REFERENCES:
            raise InvalidConfig("depth_reference", depth_reference, f"one of {DEPTH_REFERENCES}")
        self.tracker = tracker
        self.depth = depth
        self.setpoint = setpoint
        self.min_score = min_score
        self.depth_reference = depth_reference
        self.reference = None
        if depth_reference == "temporal":
            self.reference = reference or TemporalDepthReference()
        if picture is not None:
            tracker.set_picture(picture)
        self.last: AttentionOutput | None = None

    def reset(self) -> None:
        self.tracker.reset()
        self.setpoint.reset()
        self.last = None
        self.last_depth: tuple[float, float] | None = None  # (d_op, d_set) of the last frame
        self.last_rho: float | None = None  # z_t / z_ref of the last frame ("temporal")
        if self.reference is not None:
            self.reference.reset()

    def step(self, frame: np.ndarray, stamp: float) -> Target:
        out = self.tracker.step(frame)
        self.last = out
        h, w = frame.shape[:2]
        area = out.picture if out.picture is not None else PictureArea.full(h, w)
        picture = area.crop(frame)
        depth_map = self.depth.predict(picture)
        x, y = out.center_px
        local = (x - area.x0, y - area.y0)  # the attention centre and box in the picture
        box = np.asarray(out.box_px, dtype=np.float64) - [area.x0, area.y0, area.x0, area.y0]
        ref = self.reference
        if ref is not None:
            if out.frame_index == 0:  # the tracker restarted: a cut, a new picture
                ref.reset()
            depth_map = ref.align(depth_map, box)
        d_op = operative_depth(
            out.heatmap, depth_map, Letterbox(area.height, area.width, self.tracker.input_size)
        )
        d_set = self.setpoint.update(out.center_px, float(np.hypot(area.width, area.height)))
        self.last_depth = (float(d_op), float(d_set))
        valid = bool(
            out.score >= self.min_score and np.isfinite([x, y, d_op]).all() and area.contains(x, y)
        )
        D = d_op - d_set
        if ref is not None:
            if valid:  # a low-score centre would re-take the reference on noise
                gray = cv2.cvtColor(picture, cv2.COLOR_BGR2GRAY)
                ref.update(gray, local, depth_map, d_op)
            self.last_rho = ref.rho
            D = ref.rho - (1.0 + d_set - self.setpoint.envelope.d_near)
        valid = valid and bool(np.isfinite(D))  # nothing non-finite reaches the controller
        return Target(x=x, y=y, D=float(D), valid=valid, stamp=float(stamp))
