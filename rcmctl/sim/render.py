"""Offscreen RGB and depth rendering from the laparoscope camera.

Set MUJOCO_GL=egl (the Makefile does) to render without a display; on this
project's CPU machines EGL runs on Mesa (~50 ms per 320 x 240 frame). Depth is
the camera-frame z [m] (OpenCV convention), the quantity `rcmctl.kinematics.camera`
calls depth, not the Euclidean range.
"""

from __future__ import annotations

import os

import numpy as np
from numpy.typing import NDArray

from rcmctl.errors import RenderUnavailable, SimError
from rcmctl.kinematics.camera import Intrinsics
from rcmctl.sim._mujoco import mujoco
from rcmctl.sim.scene import Scene


class LaparoscopeRenderer:
    """Renders the laparoscope view of a `Scene` at width x height pixels.

    Raises `RenderUnavailable` when no OpenGL context can be made.
    Call `close()` (or use it as a context manager) to free the context.
    """

    def __init__(self, scene: Scene, width: int = 320, height: int = 240):
        max_w, max_h = scene.config.max_render_size
        if not (0 < width <= max_w and 0 < height <= max_h):
            raise SimError(
                f"render size {width}x{height} must be within the offscreen buffer {max_w}x{max_h}"
            )
        self.scene = scene
        self.intrinsics: Intrinsics = scene.render_intrinsics(width, height)
        # near plane a few millimetres in front of the lens: the tissue is centimetres away
        scene.model.vis.map.znear = 0.002 / scene.model.stat.extent
        scene.model.vis.map.zfar = 2.0 / scene.model.stat.extent
        backend = os.environ.get("MUJOCO_GL", "glfw").lower()
        if backend == "glfw" and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            # GLFW without a display can abort the whole process instead of raising
            raise RenderUnavailable(
                "cannot create an OpenGL context for offscreen rendering: MuJoCo's default "
                "GLFW backend needs a display and none is set (DISPLAY); "
                "set MUJOCO_GL=egl (or osmesa) to render offscreen"
            )
        try:
            self._renderer = mujoco.Renderer(scene.model, height=height, width=width)
        except Exception as exc:  # mujoco raises RuntimeError or a GL-specific error
            raise RenderUnavailable(
                f"cannot create an OpenGL context for offscreen rendering "
                f"(MUJOCO_GL={os.environ.get('MUJOCO_GL', '<unset>')!r}): {exc}; "
                "set MUJOCO_GL=egl (or osmesa) and install the Mesa EGL libraries"
            ) from exc
        self._option = mujoco.MjvOption()
        self.width, self.height = int(width), int(height)

    def rgb(self) -> NDArray[np.uint8]:
        """The current view (height, width, 3), uint8. Call scene.forward_kinematics() first."""
        r = self._renderer
        r.disable_depth_rendering()
        r.update_scene(self.scene.data, camera=self.scene.camera_id, scene_option=self._option)
        return r.render().copy()

    def depth(self) -> NDArray[np.float32]:
        """Camera-frame depth z [m] per pixel (height, width)."""
        r = self._renderer
        r.enable_depth_rendering()
        r.update_scene(self.scene.data, camera=self.scene.camera_id, scene_option=self._option)
        out = r.render().copy()
        r.disable_depth_rendering()
        return out

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> LaparoscopeRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
