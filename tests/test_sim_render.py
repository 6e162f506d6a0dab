"""Offscreen rendering from the laparoscope: the image and depth agree with rcmctl.camera.

Skipped, with the reason, only when no OpenGL context can be made.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from rcmctl.errors import RenderUnavailable, SimError
from rcmctl.kinematics.camera import project
from rcmctl.sim.render import LaparoscopeRenderer
from rcmctl.sim.scene import Scene


@pytest.fixture(scope="module")
def scene() -> Scene:
    return Scene.from_problem("panda")


@pytest.fixture(scope="module")
def renderer(scene: Scene) -> Iterator[LaparoscopeRenderer]:
    try:
        r = LaparoscopeRenderer(scene, 320, 240)
    except RenderUnavailable as exc:
        pytest.skip(f"no OpenGL context for offscreen rendering: {exc}")
    yield r
    r.close()


def _clear(scene: Scene) -> None:
    """Instruments out of the view, no bleeding."""
    scene.reset()
    for i in range(scene.config.n_instruments):
        scene.set_instrument(i, scene.anatomy.instrument_trocars[i] - [0.0, 0.0, 0.01])
    scene.set_bleeding(np.zeros((0, 3)))
    scene.forward_kinematics()


def test_rgb_shows_textured_tissue(scene: Scene, renderer: LaparoscopeRenderer) -> None:
    _clear(scene)
    img = renderer.rgb()
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    red, green = img[..., 0].astype(float), img[..., 1].astype(float)
    assert red.mean() > green.mean() + 20  # pink tissue, lit by the scope's light
    assert img.std() > 8.0  # texture, not a flat colour


def test_depth_equals_camera_frame_z_at_projected_pixels(
    scene: Scene, renderer: LaparoscopeRenderer
) -> None:
    """The tissue plane is seen obliquely, so depth varies across the image: a wrong
    intrinsic or a wrong camera rotation would put these pixels at other depths."""
    _clear(scene)
    depth = renderer.depth()
    assert depth.shape == (240, 320)
    T = scene.camera_pose()
    an = scene.anatomy
    K = renderer.intrinsics
    for a, b in [(0.0, 0.0), (0.03, 0.01), (-0.035, -0.02), (0.02, -0.025), (-0.01, 0.03)]:
        p = an.view_center + a * an.image_x + b * an.image_y
        pixel, z = project(p, T, K)
        u, v = int(pixel[0]), int(pixel[1])
        assert 0 <= u < 320 and 0 <= v < 240
        assert depth[v, u] == pytest.approx(z, abs=1.5e-3)
    assert depth.max() - depth.min() > 0.01


def test_bleeding_disc_appears_where_it_projects(
    scene: Scene, renderer: LaparoscopeRenderer
) -> None:
    _clear(scene)
    an = scene.anatomy
    center_world = an.view_center + 0.015 * an.image_x - 0.01 * an.image_y
    local = center_world[:2] - an.view_center[:2]
    before = renderer.rgb().astype(float)
    scene.set_bleeding([[local[0], local[1], 0.004]])
    scene.forward_kinematics()
    after = renderer.rgb().astype(float)
    changed = np.abs(after - before).sum(axis=2) > 60
    assert changed.sum() > 50
    vs, us = np.nonzero(changed)
    pixel, _ = project(center_world, scene.camera_pose(), renderer.intrinsics)
    assert np.mean(us) + 0.5 == pytest.approx(pixel[0], abs=1.5)
    assert np.mean(vs) + 0.5 == pytest.approx(pixel[1], abs=1.5)
    # the blood is dark red: it hides the texture
    assert after[vs, us, 1].mean() < 25
    scene.set_bleeding(np.zeros((0, 3)))


def test_render_size_must_fit_the_buffer(scene: Scene) -> None:
    with pytest.raises(SimError, match="5000x3750"):
        LaparoscopeRenderer(scene, 5000, 3750)
