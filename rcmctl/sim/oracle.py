"""Oracle perception: the ground-truth target projected into the laparoscope image, degraded.

It isolates the controller from perception: the target pixel is the exact
projection of the scenario's ground truth through the simulated camera, plus

- Gaussian pixel noise (std `pixel_std`, scaled by the scenario's perception
  scale, e.g. inside a bleeding),
- dropouts in bursts (a two-state Markov chain: a burst starts with probability
  `dropout_rate` per frame and lasts `dropout_length` frames on average),
- occlusion: no detection when the line of sight is blocked (ray cast in the
  scene) or the target falls outside the image or behind the camera,
- an optional latency of whole frames,
- a metric depth with relative noise `depth_std`, and, when the scenario asks
  for axial regulation, the depth error e_d = (z - d_set) / d_set (normalized,
  larger = farther, the sign convention of rcmctl.control.axial).

All random draws happen every frame whatever the outcome, so two control
methods that see the same frames see the same noise.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from rcmctl.errors import PointBehindCamera, SimError
from rcmctl.kinematics.camera import Intrinsics, project

Vec = NDArray[np.float64]

# appended only: logs store the index. "dropped": learned perception was still busy with an
# earlier frame; "low_score": its heatmap peak was below min_score (rcmctl.sim.learned)
REASONS = ("ok", "dropout", "occluded", "outside", "behind", "dropped", "low_score")


@dataclass(frozen=True)
class OracleConfig:
    """Noise and dropout model of the oracle perception."""

    pixel_std: float = 1.5  # [px] at the problem's camera resolution
    dropout_rate: float = 0.02  # probability per frame that a dropout burst starts
    dropout_length: float = 3.0  # mean burst length [frames]
    depth_std: float = 0.01  # relative std of the metric depth
    latency_frames: int = 0  # observations arrive this many frames late

    def __post_init__(self) -> None:
        for name in ("pixel_std", "depth_std"):
            if not getattr(self, name) >= 0:
                raise SimError(f"OracleConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise SimError(f"OracleConfig.dropout_rate must be in [0, 1), got {self.dropout_rate}")
        if not self.dropout_length >= 1.0:
            raise SimError(
                f"OracleConfig.dropout_length must be >= 1 frame, got {self.dropout_length}"
            )
        if int(self.latency_frames) != self.latency_frames or self.latency_frames < 0:
            raise SimError(
                f"OracleConfig.latency_frames must be an integer >= 0, got {self.latency_frames}"
            )


@dataclass(frozen=True)
class Observation:
    """What perception reports for one frame."""

    stamp: float  # [s] time of the frame it was computed from
    pixel: Vec  # (2,) [px]; the last valid pixel when not valid
    depth: float | None  # [m] camera-frame depth of the target, None when not valid
    depth_error: float | None  # e_d, only when the scenario regulates depth and valid
    valid: bool
    reason: str  # one of REASONS


class OraclePerception:
    """Streaming oracle: call `observe` once per camera frame; `reset()` restarts it."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        config: OracleConfig | None = None,
        *,
        seed: int = 0,
        working_distance: float = 0.08,
    ):
        if not working_distance > 0:
            raise SimError(f"working_distance must be > 0 [m], got {working_distance}")
        self.intrinsics = intrinsics
        self.config = config or OracleConfig()
        self.seed = int(seed)
        self.working_distance = float(working_distance)  # d_set [m]
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng([self.seed, 0x0AC1E])
        self._in_dropout = False
        self._last_pixel = self.intrinsics.center.copy()
        self._queue: deque[Observation] = deque()

    def observe(
        self,
        stamp: float,
        target_world: Vec,
        T_cam_world: pin.SE3,
        *,
        visible: bool = True,
        noise_scale: float = 1.0,
        depth_regulation: bool = False,
    ) -> Observation:
        """The (possibly delayed) observation of `target_world` seen from `T_cam_world`."""
        cfg, K = self.config, self.intrinsics
        # draws first, unconditionally (same stream for every method)
        pixel_noise = self._rng.normal(0.0, 1.0, size=2) * cfg.pixel_std * noise_scale
        depth_noise = self._rng.normal(0.0, 1.0) * cfg.depth_std * noise_scale
        u = self._rng.uniform()
        if self._in_dropout:
            self._in_dropout = u >= 1.0 / cfg.dropout_length
        else:
            self._in_dropout = u < cfg.dropout_rate

        reason = "ok"
        pixel, depth = self._last_pixel, None
        try:
            true_pixel, z = project(target_world, T_cam_world, K)
        except PointBehindCamera:
            reason = "behind"
        else:
            inside = 0.0 <= true_pixel[0] < K.width and 0.0 <= true_pixel[1] < K.height
            if not inside:
                reason = "outside"
            elif not visible:
                reason = "occluded"
            elif self._in_dropout:
                reason = "dropout"
            else:
                pixel = true_pixel + pixel_noise
                depth = z * (1.0 + depth_noise)
        valid = reason == "ok"
        if valid:
            self._last_pixel = pixel
        depth_error = None
        if valid and depth_regulation and depth is not None:
            depth_error = (depth - self.working_distance) / self.working_distance
        obs = Observation(
            float(stamp), np.array(pixel, dtype=float), depth, depth_error, valid, reason
        )
        self._queue.append(obs)
        if len(self._queue) > cfg.latency_frames:
            return self._queue.popleft()
        # nothing has arrived yet (latency): report a dropout at the image centre
        return Observation(
            float(stamp), self.intrinsics.center.copy(), None, None, False, "dropout"
        )
