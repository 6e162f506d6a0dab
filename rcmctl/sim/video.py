"""Recording the laparoscope view of a closed-loop run (OpenCV, mp4v).

`VideoRecorder` is an `on_frame` callback for `run_episode`: each camera frame
it renders the view and draws the image centre (white cross), the ground-truth
target (green circle) with its ROI box and the centre-reference box, the
perceived target (yellow cross; red when perception reports no detection) and a
status line (time, centering error, trocar-to-shaft distance).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rcmctl._io import atomic_output
from rcmctl.errors import PointBehindCamera, SimError
from rcmctl.kinematics.camera import project
from rcmctl.sim.metrics import ROI_FRACTION
from rcmctl.sim.oracle import Observation
from rcmctl.sim.render import LaparoscopeRenderer
from rcmctl.sim.scenarios import WorldState
from rcmctl.sim.scene import Scene


def _pt(x: float, y: float) -> tuple[int, int]:
    """OpenCV drawing coordinates (nearest integer pixel)."""
    return int(np.rint(x)), int(np.rint(y))


class VideoRecorder:
    """Renders and writes one video frame per camera frame; `close()` finalizes the file."""

    def __init__(
        self,
        scene: Scene,
        path: str | Path,
        *,
        fps: float = 30.0,
        width: int = 320,
        height: int = 240,
        label: str = "",
        annotate: Callable[[np.ndarray, float], None] | None = None,
    ):
        try:
            import cv2
        except ImportError as exc:
            raise SimError(
                "recording a video needs OpenCV: pip install opencv-python-headless "
                "(the rcmctl[perception] extra)"
            ) from exc
        self._cv2 = cv2
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.renderer = LaparoscopeRenderer(scene, width, height)
        self.scale = width / scene.intrinsics.width  # problem pixels -> video pixels
        self.label = label
        self.annotate = annotate  # draws extra overlays: (BGR image, problem px -> video px)
        self._writer: Any = cv2.VideoWriter(
            str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height)
        )
        if not self._writer.isOpened():
            self.renderer.close()
            raise SimError(f"cannot open {str(self.path)!r} for writing an mp4v video")
        self.frames = 0
        self.last_frame: np.ndarray | None = None  # (h, w, 3) BGR, as written

    def __call__(self, scene: Scene, world: WorldState, obs: Observation, frame: int) -> None:
        cv2 = self._cv2
        img = np.ascontiguousarray(self.renderer.rgb()[:, :, ::-1])  # RGB -> BGR
        K = self.renderer.intrinsics
        h, w = img.shape[:2]
        c = _pt(K.cx, K.cy)
        bw, bh = ROI_FRACTION * w, ROI_FRACTION * h
        white, green, yellow, red = (255, 255, 255), (60, 220, 60), (0, 230, 255), (0, 0, 255)
        cv2.rectangle(
            img,
            (int(K.cx - bw / 2), int(K.cy - bh / 2)),
            (int(K.cx + bw / 2), int(K.cy + bh / 2)),
            white,
            1,
        )
        cv2.drawMarker(img, c, white, cv2.MARKER_CROSS, 14, 1)
        status = "behind camera"
        try:
            gt, _ = project(world.target, scene.camera_pose(), K)
        except PointBehindCamera:
            gt = None
        if gt is not None:
            g = _pt(gt[0], gt[1])
            cv2.circle(img, g, 6, green, 2)
            cv2.rectangle(
                img,
                (int(gt[0] - bw / 2), int(gt[1] - bh / 2)),
                (int(gt[0] + bw / 2), int(gt[1] + bh / 2)),
                green,
                1,
            )
            err = float(np.hypot(gt[0] - K.cx, gt[1] - K.cy)) / self.scale
            status = f"center err {err:5.1f} px"
        if self.annotate is not None:
            self.annotate(img, self.scale)
        o = _pt(obs.pixel[0] * self.scale, obs.pixel[1] * self.scale)
        cv2.drawMarker(img, o, yellow if obs.valid else red, cv2.MARKER_TILTED_CROSS, 10, 2)
        p_t = np.asarray(scene.problem.p_trocar, dtype=float)
        shaft = scene.kin.lambda_at(scene.q(), p_t).distance
        text = f"{self.label} t={world.t:5.2f}s {status} RCM {1e3 * shaft:.2f} mm"
        if not obs.valid:
            text += f" [{obs.reason}]"
        cv2.putText(img, text, (4, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.33, white, 1, cv2.LINE_AA)
        self._writer.write(img)
        self.last_frame = img
        self.frames += 1

    def save_last_frame(self, path: str | Path) -> None:
        """Write the last frame as an image (PNG, JPEG, ... by suffix): to a temporary name
        beside `path`, then renamed, so an existing file is replaced only by a whole one."""
        if self.last_frame is None:
            raise SimError("no frame was recorded: nothing to save")
        with atomic_output(path, "snapshot") as tmp:
            if not self._cv2.imwrite(str(tmp), self.last_frame):
                raise SimError(f"cannot write an image to {str(path)!r} (suffix {path.suffix!r})")

    def close(self) -> None:
        self._writer.release()
        self.renderer.close()

    def __enter__(self) -> VideoRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
