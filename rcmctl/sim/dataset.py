"""Training data from the simulator's own views, written in the SurgAtt layout.

Each video is one closed-loop episode of a scenario (the robot moving the laparoscope about
the trocar under the hqp controller with oracle perception, so the camera moves as it does
in the loop) in a randomised scene, rendered at every camera frame:

    root/images/{split}/{video}/{video}_frame_NNNN.jpg
    root/labels/{split}/{video}/{video}_frame_NNNN.txt   "0 cx cy w h" (YOLO-normalised)

The label box is centred on the scenario's target point (the tip of the instrument that
works) and sized by that target's projected footprint: a sphere of `TARGET_RADIUS` around
the tip (the jaws' length: the tip-tissue interaction), projected at its depth, so the box
grows as the camera approaches. A frame whose target is behind the camera, outside the
image or hidden from the camera has an empty label file (no box), as in SurgAtt.

Randomised per video (all from the video's seed, so a video is a pure function of it):
scenario, tissue texture (its own seed range, `TEXTURE_SEED_OFFSET`), tissue tint, light
intensity, number (1-2) and colour of the instruments, the instruments' motion (the
scenario's seed), camera motion (the closed loop), bleeding (the bleeding scenario), smoke,
blur, sensor noise, exposure and JPEG quality. Seeds: training videos use seeds >= 1000
(`TRAIN_SEED_START`); the compare scenarios and tests use seeds below 1000 and the default
texture, so they are never in the training data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from rcmctl.errors import InvalidValue, PointBehindCamera, SimError
from rcmctl.kinematics.camera import project

TARGET_RADIUS = 0.012  # [m] footprint of the working tip: the jaws are 12 mm long
TEXTURE_SEED_OFFSET = 100_000  # texture seed = offset + video seed (compare uses 0)
OFF_CENTRE = 0.35  # the controller is aimed up to this fraction of the image off the tip
TRAIN_SEED_START = 1000  # training videos use seeds from here on; episodes below it
PAPER_SCENARIOS = (
    "trajectory_following",
    "target_reaching",
    "tissue_manipulation",
    "bleeding",
    "depth_change",
)


@dataclass(frozen=True)
class Appearance:
    """The image-level randomisation of one video (drawn by `Appearance.draw`)."""

    tint: tuple[float, float, float]  # multiplies the tissue material's colour
    light: float  # scales the scope light's diffuse intensity
    instrument_rgb: tuple[float, float, float]  # shaft colour (dark grey, black, metal)
    blur_sigma: float  # [px] Gaussian blur at 320 px width
    noise_std: float  # sensor noise, grey levels
    exposure: float  # multiplies the image
    smoke: float  # opacity of a smooth white haze (0: none)
    jpeg_quality: int

    @staticmethod
    def draw(rng: np.random.Generator) -> Appearance:
        grey = rng.uniform(0.08, 0.45)
        return Appearance(
            tint=tuple(rng.uniform([0.8, 0.7, 0.7], [1.15, 1.05, 1.05]).tolist()),
            light=float(rng.uniform(0.6, 1.4)),
            instrument_rgb=(grey, grey, min(1.0, grey * rng.uniform(1.0, 1.15))),
            blur_sigma=float(rng.choice([0.0, rng.uniform(0.3, 1.5)])),
            noise_std=float(rng.uniform(0.0, 5.0)),
            exposure=float(rng.uniform(0.8, 1.2)),
            smoke=float(rng.choice([0.0, 0.0, rng.uniform(0.1, 0.4)])),
            jpeg_quality=int(rng.integers(60, 96)),
        )


def _apply_scene_appearance(scene: Any, app: Appearance) -> None:
    import mujoco

    m = scene.model
    mat = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, "tissue")
    if mat >= 0:
        m.mat_rgba[mat, :3] = np.clip(np.asarray(app.tint) * m.mat_rgba[mat, :3], 0, 1)
    light = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, "scope_light")
    if light >= 0:
        m.light_diffuse[light] *= app.light
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name.startswith("instrument_") and name.endswith("_shaft"):
            m.geom_rgba[g, :3] = app.instrument_rgb


def _degrade(img: np.ndarray, app: Appearance, rng: np.random.Generator) -> np.ndarray:
    """Blur, smoke, exposure and noise on an RGB uint8 frame."""
    import cv2

    out = img.astype(np.float32)
    if app.blur_sigma > 0:
        s = app.blur_sigma * img.shape[1] / 320.0
        out = cv2.GaussianBlur(out, (0, 0), sigmaX=s, sigmaY=s)
    if app.smoke > 0:
        h, w = img.shape[:2]
        haze = cv2.resize(rng.random((max(2, h // 32), max(2, w // 32))).astype(np.float32), (w, h))
        alpha = (app.smoke * haze)[:, :, None]
        out = (1 - alpha) * out + alpha * 235.0
    out = out * app.exposure + rng.normal(0.0, app.noise_std, out.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


def target_box(
    target_world: np.ndarray, T_cam: Any, K: Any, radius: float = TARGET_RADIUS
) -> tuple[float, float, float, float] | None:
    """(cx, cy, w, h) normalised to the image: the target's projected footprint, or None
    when the target is behind the camera or its centre falls outside the image."""
    try:
        pixel, z = project(target_world, T_cam, K)
    except PointBehindCamera:
        return None
    u, v = float(pixel[0]), float(pixel[1])
    if not (0 <= u < K.width and 0 <= v < K.height):
        return None
    half_w, half_h = K.fx * radius / z, K.fy * radius / z
    x0, x1 = max(0.0, u - half_w), min(float(K.width), u + half_w)
    y0, y1 = max(0.0, v - half_h), min(float(K.height), v + half_h)
    return (
        0.5 * (x0 + x1) / K.width,
        0.5 * (y0 + y1) / K.height,
        (x1 - x0) / K.width,
        (y1 - y0) / K.height,
    )


def _off_centre_targets(K: Any, rng: np.random.Generator) -> Any:
    """Targets for the controller shifted by a smooth random offset (two sinusoids per axis,
    up to `OFF_CENTRE` of the image): the camera still moves about the trocar as in the
    loop, but the working tip is not held at the image centre, so the labels cover the
    whole image instead of its centre only."""
    from rcmctl.sim.runner import default_target_factory

    target_of = default_target_factory()
    amp = OFF_CENTRE * np.array([K.width, K.height]) * rng.uniform(0.3, 1.0, 2)
    freq = rng.uniform(0.05, 0.4, (2, 2))  # [Hz] per axis, two components
    phase = rng.uniform(0, 2 * np.pi, (2, 2))

    def make(obs: Any) -> Any:
        t = obs.stamp
        offset = 0.5 * amp * np.sin(2 * np.pi * freq * t + phase).sum(axis=1)
        target = target_of(obs)
        return replace(target, pixel=tuple(float(x) for x in np.asarray(target.pixel) - offset))

    return make


def write_video(
    root: Path,
    split: str,
    seed: int,
    *,
    problem: Any,
    frames: int = 200,
    size: tuple[int, int] = (320, 240),
    camera_rate: float = 30.0,
) -> dict[str, Any]:
    """Render one randomised episode into the SurgAtt layout; returns its record."""
    import cv2

    from rcmctl.sim.compare import make_method
    from rcmctl.sim.oracle import OraclePerception
    from rcmctl.sim.render import LaparoscopeRenderer
    from rcmctl.sim.runner import run_episode
    from rcmctl.sim.scenarios import make_scenario
    from rcmctl.sim.scene import Scene, SceneConfig

    rng = np.random.default_rng(seed)
    scenario_name = PAPER_SCENARIOS[int(rng.integers(len(PAPER_SCENARIOS)))]
    n_instruments = int(rng.integers(1, 3))
    scene = Scene(
        problem,
        SceneConfig(texture_seed=TEXTURE_SEED_OFFSET + seed, n_instruments=n_instruments),
    )
    app = Appearance.draw(rng)
    _apply_scene_appearance(scene, app)
    duration = frames / camera_rate
    scenario = make_scenario(scenario_name, scene.anatomy, seed=seed, duration=duration)
    dt = float(scene.model.opt.timestep)
    name = f"sim{seed:06d}"
    img_dir = root / "images" / split / name
    lab_dir = root / "labels" / split / name
    img_dir.mkdir(parents=True, exist_ok=True)
    lab_dir.mkdir(parents=True, exist_ok=True)
    boxes = 0
    with LaparoscopeRenderer(scene, *size) as renderer:
        K = renderer.intrinsics

        def on_frame(scene_: Any, world: Any, obs: Any, frame: int) -> None:
            nonlocal boxes
            rgb = _degrade(renderer.rgb(), app, rng)
            stem = f"{name}_frame_{frame:04d}"
            if not cv2.imwrite(
                str(img_dir / f"{stem}.jpg"),
                np.ascontiguousarray(rgb[:, :, ::-1]),
                [cv2.IMWRITE_JPEG_QUALITY, app.jpeg_quality],
            ):
                raise SimError(f"cannot write {str(img_dir / stem)!r}.jpg (disk full?)")
            tip_body = int(scene_.instrument_bodies[world.target_instrument])
            box = target_box(world.target, scene_.camera_pose(), K)
            if box is not None and not scene_.line_of_sight(world.target, ignore_body=tip_body):
                box = None
            line = "" if box is None else "0 " + " ".join(f"{x:.6f}" for x in box) + "\n"
            (lab_dir / f"{stem}.txt").write_text(line)
            boxes += box is not None

        oracle = OraclePerception(
            scene.intrinsics, seed=seed, working_distance=scene.config.working_distance
        )
        log = run_episode(
            scene,
            scenario,
            make_method("hqp", problem, dt),
            oracle,
            method_name="hqp",
            camera_rate=camera_rate,
            target_factory=_off_centre_targets(scene.intrinsics, rng),
            on_frame=on_frame,
            record_distance=False,
        )
    return {
        "video": name,
        "split": split,
        "seed": seed,
        "scenario": scenario_name,
        "instruments": n_instruments,
        "frames": int(log.frame_t.size),
        "boxes": boxes,
        "appearance": app.__dict__,
    }


def write_dataset(
    out: str | Path,
    problem: Any,
    *,
    videos: int,
    seed: int = TRAIN_SEED_START,
    val_videos: int = 0,
    val_seed: int = 900,
    frames: int = 200,
    size: tuple[int, int] = (320, 240),
    camera_rate: float = 30.0,
    progress: Any = None,
) -> list[dict[str, Any]]:
    """`videos` training videos (seeds seed, seed + 1, ...) and `val_videos` held-out ones
    (seeds val_seed, ...): deterministic per seed. Returns one record per video."""
    if videos < 0 or val_videos < 0 or videos + val_videos == 0:
        raise InvalidValue(
            f"need videos >= 0, val_videos >= 0 and at least one, got {videos}, {val_videos}"
        )
    if videos and seed < TRAIN_SEED_START:
        raise InvalidValue(
            f"training seeds start at {TRAIN_SEED_START} (episodes and tests use the seeds "
            f"below, which must stay out of the training data), got seed {seed}"
        )
    train_seeds = range(seed, seed + videos)
    val_seeds = range(val_seed, val_seed + val_videos)
    if set(train_seeds) & set(val_seeds):
        raise InvalidValue(
            f"training seeds {seed}..{seed + videos - 1} overlap the held-out seeds "
            f"{val_seed}..{val_seed + val_videos - 1}"
        )
    if frames < 2 or not math.isfinite(frames):
        raise InvalidValue(f"frames must be >= 2, got {frames}")
    root = Path(out)
    records = []
    for split, seeds in (("train", train_seeds), ("val", val_seeds)):
        for s in seeds:
            records.append(
                write_video(
                    root,
                    split,
                    s,
                    problem=problem,
                    frames=frames,
                    size=size,
                    camera_rate=camera_rate,
                )
            )
            if progress is not None:
                progress(records[-1])
    return records
