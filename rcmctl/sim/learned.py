"""Learned perception in the closed loop: rendered frame -> SurgLAT + depth branch -> target.

`LearnedPerception` stands where `OraclePerception` stands in `run_episode` (same
`observe` / `reset` / `intrinsics` / `working_distance`): at each camera frame it renders
the laparoscope view (RGB and metric depth, with the problem camera's intrinsics, scaled
when `render_size` is smaller), streams it through perception's
`AttentionTargetPipeline` (`SurgLATTracker` + a depth provider + the motion setpoint) and
reports the perceived target in the problem camera's pixels.

Honest latency (`DelayedTracking`): the target of a frame reaches the controller only
after the perception time it took (model plus depth provider, measured, or fixed by
`latency_ms`), counted in simulated time; a frame that arrives while perception is still
busy is dropped, as a real pipeline drops it. The render is not counted: it stands for
the camera.

Depth providers (perception's `DepthEstimator` protocol, larger = farther):
- `SimulatedMonoDepth`: what a monocular network such as Depth Anything delivers, made
  from the render: relative inverse depth with an unknown scale (log-uniform in
  [0.5, 2]) and shift (up to 20 % of the range) per frame, a Gaussian blur (sigma 2 px at
  320 px width) and 2 % noise, made at 320 px width and interpolated to the frame's (as a
  network's output is); the pipeline's percentile normalisation, operative depth,
  envelope and motion setpoint then run as on a real video, with perception's temporal
  depth reference (`depth_reference="temporal"`: the maps aligned onto a reference
  frame's, D = rho - rho_set from the looming of the attended surface,
  `perception.depth.TemporalDepthReference`), and no metric depth reaches the controller;
- `TrueDepth`: the render's metric depth, normalised (an upper bound); with it the metric
  depth at the target also reaches the controller as `Target.depth`, and D is the same
  relative distance error from metric depth: rho = z_op / z_op(reference frame), z_op the
  attention-weighted metric depth;
- a Depth Anything model from a local folder (`perception.depth.DepthAnythingEstimator`),
  with the temporal reference as for mono;
- none: D is not used and axial regulation is off.

As with the oracle, D reaches the controller only in scenarios that regulate depth
(`WorldState.depth_regulation`, depth_change): in the others the axial regulation is off
for every perception, so the comparison with the oracle is on the same control.

This module imports torch and OpenCV (through perception) only when it is used: it
belongs to the sim glue, behind the `perception` extra; the control core never imports it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rcmctl.errors import InvalidValue, SimError
from rcmctl.sim.oracle import Observation
from rcmctl.sim.scene import Scene

Vec = NDArray[np.float64]
DEPTH_MODES = ("mono", "true", "none", "model")
NET_WIDTH = 320  # [px] the simulated monocular network's output width (then interpolated)


@dataclass(frozen=True)
class MonoDepthConfig:
    """The corruption that turns a metric depth map into a monocular network's output."""

    scale_range: tuple[float, float] = (0.5, 2.0)  # unknown scale, log-uniform per frame
    shift_fraction: float = 0.2  # unknown shift, uniform in +-fraction of the map's range
    blur_sigma_at_320: float = 2.0  # [px] Gaussian blur at 320 px width (scaled with it)
    noise: float = 0.02  # Gaussian noise, std as a fraction of the map's range


class RenderedDepth:
    """The metric depth of the frame being perceived (set by `LearnedPerception`)."""

    def __init__(self) -> None:
        self.metric: NDArray[np.float32] | None = None

    def get(self) -> NDArray[np.float32]:
        if self.metric is None:
            raise SimError("no rendered depth for this frame")
        return self.metric


class SimulatedMonoDepth:
    """Relative inverse depth with per-frame unknown scale and shift, blur and noise
    (`MonoDepthConfig`), normalised by perception's `normalize_depth` (larger = farther)."""

    def __init__(self, source: RenderedDepth, seed: int = 0, config: MonoDepthConfig | None = None):
        self.source = source
        self.config = config or MonoDepthConfig()
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    def relative_inverse_depth(self, metric: np.ndarray) -> np.ndarray:
        """s / z + b, blurred, with noise: the un-normalised network output. Like a
        network's, it is made at most `NET_WIDTH` px wide and interpolated (bilinear) to
        the frame's size."""
        import cv2

        cfg = self.config
        z = np.maximum(np.asarray(metric, dtype=np.float32), np.float32(1e-4))
        h, w = z.shape
        if w > NET_WIDTH:  # the network's resolution
            size = (NET_WIDTH, max(1, round(h * NET_WIDTH / w)))
            z = cv2.resize(z, size, interpolation=cv2.INTER_AREA)
        inv = np.float32(1.0) / z  # float32 throughout: a network's output, and cheap
        lo, hi = np.log(cfg.scale_range[0]), np.log(cfg.scale_range[1])
        s = math.exp(self.rng.uniform(lo, hi))
        span = float(inv.max() - inv.min()) or 1.0
        b = self.rng.uniform(-cfg.shift_fraction, cfg.shift_fraction) * s * span
        rel = np.float32(s) * inv + np.float32(b)
        sigma = cfg.blur_sigma_at_320 * rel.shape[1] / 320.0
        if sigma > 0:
            rel = cv2.GaussianBlur(rel, (0, 0), sigmaX=sigma, sigmaY=sigma)
        noise = self.rng.standard_normal(rel.shape, dtype=np.float32)
        rel += np.float32(cfg.noise * s * span) * noise
        if rel.shape != (h, w):
            rel = cv2.resize(rel, (w, h), interpolation=cv2.INTER_LINEAR)
        return rel

    def predict(self, frame: np.ndarray) -> np.ndarray:
        from perception.depth import normalize_depth

        return normalize_depth(self.relative_inverse_depth(self.source.get()), inverse=True)


class TrueDepth:
    """The render's metric depth, normalised (larger = farther): the upper bound."""

    def __init__(self, source: RenderedDepth):
        self.source = source

    def predict(self, frame: np.ndarray) -> np.ndarray:
        from perception.depth import normalize_depth

        return normalize_depth(self.source.get().astype(np.float64), inverse=False)


@dataclass(frozen=True)
class PendingTarget:
    """A perceived target and the simulated time at which perception delivers it."""

    target: Any  # rcmctl.Target
    ready_at: float  # [s]


class DelayedTracking:
    """Wraps a closed-loop method so that `track` takes effect when perception is done.

    The runner calls `track(pending, q, lam)` at the frame's tick with a `PendingTarget`;
    it is handed to the wrapped method's `track` at the first tick whose time is at or
    after `ready_at`, with that tick's (q, lam). `step` is forwarded unchanged.
    """

    def __init__(self, method: Any, dt: float):
        self.method = method
        self.dt = float(dt)
        self._tick = 0
        self._pending: list[PendingTarget] = []
        self.delivered: list[Any] = []  # the targets the wrapped method received, in order

    def track(self, pending: PendingTarget | None, q: Vec, lam: float) -> None:
        if pending is not None:
            self._pending.append(pending)

    def step(self, q: Vec, lam: float) -> Any:
        t = self._tick * self.dt
        while self._pending and self._pending[0].ready_at <= t + 1e-9:
            target = self._pending.pop(0).target
            self.method.track(target, q, lam)
            self.delivered.append(target)
        self._tick += 1
        return self.method.step(q, lam)


class LearnedPerception:
    """Perception by the trained model on rendered frames (see module doc).

    Args:
        scene: the MuJoCo scene (its renderer is made here).
        tracker: a `perception.tracker.SurgLATTracker` (or any tracker with `step`/`reset`).
        depth: one of DEPTH_MODES; "model" needs `depth_weights`.
        render_size: (width, height) of the rendered frame; the problem camera's by default.
        latency_ms: a fixed perception latency [ms] instead of the measured one.
        min_score: heatmap peak below which the target is invalid (the pipeline's).
        seed: seed of the simulated monocular depth's scale, shift and noise.
        depth_weights: local Depth Anything folder for depth="model".
        d_near, d_far: the depth envelope of the motion setpoint (perceive's defaults).
    """

    def __init__(
        self,
        scene: Scene,
        tracker: Any,
        *,
        depth: str = "none",
        render_size: tuple[int, int] | None = None,
        latency_ms: float | None = None,
        min_score: float = 0.05,
        seed: int = 0,
        depth_weights: str | Path | None = None,
        d_near: float = 0.3,
        d_far: float = 0.7,
    ):
        from perception.depth import AttentionTargetPipeline, DepthEnvelope, MotionSetpoint
        from rcmctl.sim.render import LaparoscopeRenderer

        if depth not in DEPTH_MODES:
            raise InvalidValue(f"depth must be one of {DEPTH_MODES}, got {depth!r}")
        if (depth == "model") != (depth_weights is not None):
            raise InvalidValue("depth 'model' and depth_weights go together")
        if latency_ms is not None and not (math.isfinite(latency_ms) and latency_ms >= 0):
            raise InvalidValue(f"latency_ms must be a number >= 0, got {latency_ms}")
        self.scene = scene
        self.intrinsics = scene.intrinsics  # the problem camera: what the controller uses
        self.working_distance = scene.config.working_distance
        self.depth_mode = depth
        self.latency_ms = latency_ms
        self._rendered = RenderedDepth()
        provider: Any = None
        if depth == "mono":
            provider = SimulatedMonoDepth(self._rendered, seed=seed)
        elif depth == "true":
            provider = TrueDepth(self._rendered)
        elif depth == "model":
            from perception.depth import DepthAnythingEstimator

            provider = DepthAnythingEstimator(depth_weights)
        self.tracker = tracker
        self.provider = provider
        # the renderer last: nothing above can fail after it holds a GL context
        w, h = render_size or (self.intrinsics.width, self.intrinsics.height)
        self.renderer = LaparoscopeRenderer(scene, int(w), int(h))
        # render px -> problem px, per axis (a render of another aspect ratio is allowed)
        K, r = self.intrinsics, self.renderer
        self.scale = np.array([K.width / r.width, K.height / r.height])
        self.pipeline = None
        if provider is not None:
            self.pipeline = AttentionTargetPipeline(
                tracker,
                provider,
                MotionSetpoint(DepthEnvelope(d_near, d_far)),
                min_score=min_score,
                depth_reference="frame" if depth == "true" else "temporal",
            )
        self.min_score = float(min_score)
        self.reset()

    # -- the OraclePerception interface ------------------------------------------------------
    def reset(self) -> None:
        if self.pipeline is not None:
            self.pipeline.reset()
        else:
            self.tracker.reset()
        if hasattr(self.provider, "reset"):
            self.provider.reset()
        self._busy_until = -math.inf
        self._last_pixel = np.array([self.intrinsics.cx, self.intrinsics.cy])
        self.perception_ms: list[float] = []
        self.latencies_ms: list[float] = []
        self.dropped = 0
        # (t, d_op, d_set, rho, D) per perceived frame; rho = perceived z_t / z_ref
        self.depth_trace: list[tuple[float, float, float, float, float]] = []
        self._z_ref: float | None = None  # "true": the reference frame's metric z_op
        self._last_rho = 1.0
        self.outputs: list[tuple[float, float, float | None, bool, float]] = []
        # ^ per perceived frame: the pipeline's (x, y, D, valid, score) in render pixels
        self.last_box: Vec | None = None  # (x0, y0, x1, y1) [problem px] of the last frame

    def observe(
        self, t: float, target: Vec, T_cam: Any, *, depth_regulation: bool = False, **_: object
    ) -> Observation:
        """Render the frame at time t, perceive it; the ground truth is not used.
        `depth_regulation`: the scenario regulates depth (D is reported, as by the oracle)."""
        if t < self._busy_until - 1e-9:
            self.dropped += 1
            return Observation(t, self._last_pixel.copy(), None, None, False, "dropped")
        rgb = self.renderer.rgb()
        self._rendered.metric = self.renderer.depth()
        frame = np.ascontiguousarray(rgb[:, :, ::-1])  # the pipeline takes BGR, as OpenCV
        t0 = time.perf_counter()
        if self.pipeline is not None:
            out = self.pipeline.step(frame, t)
            x, y, D, valid = out.x, out.y, out.D, out.valid
            res = self.pipeline.last
            d_op, d_set = self.pipeline.last_depth
            rho = self.pipeline.last_rho
            if self.depth_mode == "true":
                rho = self._metric_rho(res, valid)
                D = rho - (1.0 + d_set - self.pipeline.setpoint.envelope.d_near)
            self.depth_trace.append((t, d_op, d_set, float(rho), float(D)))
        else:
            res = self.tracker.step(frame)
            x, y = res.center_px
            D = None
            valid = bool(res.score >= self.min_score)
        score = float(res.score)
        took_ms = 1e3 * (time.perf_counter() - t0)
        self.perception_ms.append(took_ms)
        latency_ms = took_ms if self.latency_ms is None else self.latency_ms
        self.latencies_ms.append(latency_ms)
        self._busy_until = t + 1e-3 * latency_ms
        self.outputs.append(
            (float(x), float(y), None if D is None else float(D), bool(valid), score)
        )
        if not depth_regulation:
            D = None  # the scenario does not regulate depth: axial regulation off
        self.last_box = np.asarray(res.box_px, dtype=float) * np.tile(self.scale, 2)
        pixel = np.array([x, y], dtype=float) * self.scale
        h, w = self.intrinsics.height, self.intrinsics.width
        inside = bool(np.all(np.isfinite(pixel)) and 0 <= pixel[0] < w and 0 <= pixel[1] < h)
        valid = bool(valid) and inside
        depth = None
        if valid and self.depth_mode == "true":
            depth = self._metric_at(pixel / self.scale)
        if valid:
            self._last_pixel = pixel
        reason = "ok" if valid else ("outside" if not inside else "low_score")
        return Observation(
            t,
            pixel if valid else self._last_pixel.copy(),
            depth,
            None if (D is None or not valid) else float(D),
            valid,
            reason,
        )

    def _metric_rho(self, res: Any, valid: bool) -> float:
        """--depth true: z_op / z_op(reference frame), z_op the attention-weighted metric
        depth (the reference: the first valid frame after reset or a cut)."""
        from perception.depth import operative_depth
        from perception.geometry import Letterbox

        z = self._rendered.get().astype(np.float64)
        if res.picture is not None:
            z = res.picture.crop(z[..., None])[..., 0]
        z_op = operative_depth(
            res.heatmap, z, Letterbox(z.shape[0], z.shape[1], self.tracker.input_size)
        )
        if res.frame_index == 0:
            self._z_ref = None
        if valid and math.isfinite(z_op) and z_op > 0:
            if self._z_ref is None:
                self._z_ref = z_op
            self._last_rho = z_op / self._z_ref
        return self._last_rho

    def _metric_at(self, pixel: Vec) -> float | None:
        z = self._rendered.get()
        u, v = round(float(pixel[0])), round(float(pixel[1]))
        patch = z[max(0, v - 2) : v + 3, max(0, u - 2) : u + 3]
        value = float(np.median(patch)) if patch.size else math.nan
        return value if math.isfinite(value) and value > 0 else None

    def target_factory(self) -> Callable[[Observation], PendingTarget | None]:
        """Observation -> PendingTarget for `DelayedTracking` (None for a dropped frame)."""
        from rcmctl.control.controller import Target

        def make(obs: Observation) -> PendingTarget | None:
            if obs.reason == "dropped":
                return None
            target = Target(
                pixel=(float(obs.pixel[0]), float(obs.pixel[1])),
                depth=obs.depth,
                depth_error=obs.depth_error,
                valid=obs.valid,
                stamp=obs.stamp,
            )
            return PendingTarget(target, obs.stamp + 1e-3 * self.latencies_ms[-1])

        return make

    def summary(self) -> dict[str, float | int | str | None]:
        ms = np.asarray(self.perception_ms)
        return {
            "perception": "surglat",
            "depth": self.depth_mode,
            "perception_ms_median": float(np.median(ms)) if ms.size else math.nan,
            "perception_ms_p99": float(np.percentile(ms, 99)) if ms.size else math.nan,
            "latency_ms": self.latency_ms if self.latency_ms is not None else "measured",
            "frames_perceived": int(ms.size),
            "frames_dropped": int(self.dropped),
        }

    def draw_overlay(self, img: np.ndarray, scale: float) -> None:
        """Draw the perceived attention box (magenta) on a video frame; `scale`: problem
        pixels -> video pixels (`rcmctl.sim.video.VideoRecorder`'s annotate hook)."""
        import cv2

        if self.last_box is None:
            return
        x0, y0, x1, y1 = (round(float(v) * scale) for v in self.last_box)
        cv2.rectangle(img, (x0, y0), (x1, y1), (255, 0, 255), 1)

    def close(self) -> None:
        self.renderer.close()


def build_learned_perception(
    scene: Scene,
    checkpoint: str | Path | None = None,
    **options: Any,
) -> LearnedPerception:
    """`LearnedPerception` with the SurgLAT model of `checkpoint` (default: perception's
    simulator checkpoint, trained on this testbed's rendered views). A file that is not a
    loadable SurgLAT checkpoint is an `InvalidValue` naming it and what was found;
    `options` go to `LearnedPerception`. torch's thread count is the caller's (the
    commands set one thread, so the loop's perception time is that of one core)."""
    try:
        from perception.checkpoint import SIM_CHECKPOINT, load_model
        from perception.errors import PerceptionError
        from perception.runtime import keep_freed_memory
        from perception.tracker import SurgLATTracker
    except ImportError as exc:
        raise InvalidValue(
            f"--perception surglat needs the perception extra (torch, opencv): {exc}; "
            "pip install 'rcmctl[perception]'"
        ) from exc
    path = Path(checkpoint) if checkpoint is not None else SIM_CHECKPOINT
    if not path.is_file():
        raise InvalidValue(f"--checkpoint: no such file {str(path)!r}")
    try:
        model = load_model(path)
    except (PerceptionError, RuntimeError, OSError, ValueError, KeyError) as exc:
        raise InvalidValue(
            f"--checkpoint {str(path)!r} is not a SurgLAT checkpoint: {exc}"
        ) from exc
    keep_freed_memory()  # a streaming process (perception.runtime)
    try:
        return LearnedPerception(scene, SurgLATTracker(model, color_order="bgr"), **options)
    except PerceptionError as exc:
        where = options.get("depth_weights")
        raise InvalidValue(f"--depth-weights {str(where)!r}: {exc}" if where else str(exc)) from exc
