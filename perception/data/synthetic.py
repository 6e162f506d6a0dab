"""Deterministic synthetic laparoscopic videos written in the SurgAtt-1.16M layout.

Each video (seeded by (seed, split, index)) has a procedural tissue texture with vessels,
one to three instruments whose shafts enter from the image border with two jaws at the
tip, and an attention box around the active instrument's tip-tissue interaction point.
Over time: switches of the active instrument, smooth camera motion (pan + zoom), cautery
smoke, specular highlights, bleeding near the active tip and occluders (gauze / a passing
shaft / lens fog). The active instrument is recognisable over time from its
opening-closing jaws (idle ones rest half open, so a single frame is often ambiguous) and,
only during activation episodes (about a third of the frames), from the tissue reaction
(indentation shadow, cautery glow) at its tip; occlusion, smoke and fog hide the tip for a
while. Which instrument is active is thus a temporal latent variable, as in surgery.

Everything is vectorised numpy / cv2; a 320 x 256 frame takes about 5 ms on one CPU core.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from perception.errors import InvalidConfig
from perception.schema import Config, doc

# Bit-reproducible 2-vector arithmetic. The generators used np.linalg.norm and `rot @ d`,
# which go through BLAS, and OpenBLAS picks its kernel by CPU: the data of the earlier
# sessions (and the digests tests/test_perception_data.py records) came from the SkylakeX
# kernel. These helpers write out that kernel's rounding (checked against it on several
# 100,000 random inputs), so the data are the same on every machine: dot(d, d) there is
# d0 d0, then one fused multiply-add of d1 d1 (the Haswell / Zen kernels round it
# differently); a 2 x 2 matrix-vector product row i is fma(r_i0, d0, r_i1 d1) (the generic
# kernel rounds it differently).


def _fma(a: float, b: float, c: float) -> float:
    """a * b + c rounded once: exact rational arithmetic, then one correctly rounded
    conversion (`math.fma` from Python 3.13 gives the same); a non-finite or overflowing
    case falls back to a * b + c."""
    try:
        return float(Fraction(a) * Fraction(b) + Fraction(c))
    except (ValueError, OverflowError):  # nan / inf operands, or a result beyond a float
        return a * b + c


def _norm2(d: np.ndarray) -> float:
    """||d|| of a 2-vector as OpenBLAS's SkylakeX kernel computes np.linalg.norm (above)."""
    d0, d1 = float(d[0]), float(d[1])
    return math.sqrt(_fma(d1, d1, d0 * d0))


def _rotate2(c: float, s: float, d: np.ndarray) -> np.ndarray:
    """[[c, -s], [s, c]] @ d as OpenBLAS's SkylakeX kernel computes it (above)."""
    d0, d1 = float(d[0]), float(d[1])
    return np.array([_fma(c, d0, -s * d1), _fma(s, d0, c * d1)])


MAX_SIDE = 4096  # [px] a frame side of the generator: 4K video; a video is held in memory
MAX_FRAMES = 100_000  # frames per video (about an hour at 30 fps)


@dataclass(frozen=True)
class SyntheticConfig(Config):
    """Frame size, video length and encoding of the synthetic videos (`generate` flags)."""

    width: int = field(
        default=320, metadata=doc("frame width [px]; non-square on purpose (letterboxing)")
    )
    height: int = field(default=256, metadata=doc("frame height [px]"))
    frames_min: int = field(
        default=160, metadata=doc("frames per video, drawn uniformly in [frames_min, frames_max]")
    )
    frames_max: int = field(default=260, metadata=doc("most frames per video"))
    jpeg_quality: int = field(default=90, metadata=doc("JPEG quality of the written frames"))

    def __post_init__(self) -> None:
        if not (32 <= self.width <= MAX_SIDE and 32 <= self.height <= MAX_SIDE):
            raise InvalidConfig(
                "width/height", (self.width, self.height), f"32 to {MAX_SIDE} px each"
            )
        if not 1 <= self.frames_min <= self.frames_max <= MAX_FRAMES:
            raise InvalidConfig(
                "frames_min/max",
                (self.frames_min, self.frames_max),
                f"1 <= frames_min <= frames_max <= {MAX_FRAMES}",
            )
        if not 0 <= self.jpeg_quality <= 100:
            raise InvalidConfig("jpeg_quality", self.jpeg_quality, "0 to 100 (OpenCV's range)")


def _smooth_noise(
    rng: np.random.Generator, h: int, w: int, scales: tuple[float, ...]
) -> np.ndarray:
    """Sum of blurred white-noise octaves, normalised to [0, 1]: (h, w) float32."""
    out = np.zeros((h, w), np.float32)
    for i, s in enumerate(scales):
        n = rng.standard_normal((h, w)).astype(np.float32)
        out += cv2.GaussianBlur(n, (0, 0), s) * (s**0.8) / (i + 1)
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def _tissue_canvas(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Large BGR float32 tissue texture in [0, 1] with vessels and fat patches."""
    base = _smooth_noise(rng, h, w, (24.0, 8.0, 2.5))
    fine = _smooth_noise(rng, h, w, (1.2,))
    hue = rng.uniform(-0.05, 0.05)
    # BGR: reddish-pink tissue
    img = np.stack(
        [
            0.25 + 0.20 * base + 0.05 * fine + hue,
            0.22 + 0.25 * base + 0.05 * fine,
            0.55 + 0.35 * base + 0.05 * fine - hue,
        ],
        axis=-1,
    )
    fat = _smooth_noise(rng, h, w, (30.0,)) > 0.72
    img[fat] = img[fat] * 0.4 + np.array([0.45, 0.75, 0.85], np.float32) * 0.6
    vessels = np.zeros((h, w), np.float32)
    for _ in range(rng.integers(6, 14)):
        pts = [rng.uniform([0, 0], [w, h])]
        ang = rng.uniform(0, 2 * np.pi)
        for _ in range(rng.integers(4, 10)):
            ang += rng.normal(0, 0.5)
            pts.append(pts[-1] + rng.uniform(20, 60) * np.array([np.cos(ang), np.sin(ang)]))
        cv2.polylines(
            vessels, [np.array(pts, np.int32)], False, 1.0, int(rng.integers(1, 4)), cv2.LINE_AA
        )
    vessels = cv2.GaussianBlur(vessels, (0, 0), 1.0)[..., None]
    img = img * (1 - 0.5 * vessels) + np.array([0.15, 0.05, 0.45], np.float32) * 0.5 * vessels
    return np.clip(img, 0, 1).astype(np.float32)


def _smooth_path(
    rng: np.random.Generator,
    n: int,
    lo: np.ndarray,
    hi: np.ndarray,
    hold: tuple[int, int],
    stiffness: float = 0.08,
) -> np.ndarray:
    """Critically damped pursuit of random waypoints inside [lo, hi]: (n, dim)."""
    dim = lo.shape[0]
    pos = rng.uniform(lo, hi)
    vel = np.zeros(dim)
    goal = rng.uniform(lo, hi)
    left = rng.integers(*hold)
    out = np.empty((n, dim))
    k, d = stiffness, 2.0 * np.sqrt(stiffness)
    for t in range(n):
        left -= 1
        if left <= 0:
            goal, left = rng.uniform(lo, hi), rng.integers(*hold)
        vel += k * (goal - pos) - d * vel
        pos = pos + vel
        out[t] = pos
    return out


def _episodes(rng: np.random.Generator, n: int, rate: float, dur: tuple[int, int]) -> np.ndarray:
    """Smooth on/off envelope in [0, 1] of random episodes (expected `rate` per 100 frames)."""
    env = np.zeros(n, np.float32)
    for _ in range(rng.poisson(rate * n / 100.0)):
        start, length = rng.integers(0, n), rng.integers(*dur)
        t = np.arange(length)
        ramp = np.minimum(1.0, np.minimum(t + 1, length - t) / 6.0)
        stop = min(n, start + length)
        env[start:stop] = np.maximum(env[start:stop], ramp[: stop - start])
    return env


def _border_point(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    side = rng.integers(0, 3)  # left, right, bottom: trocars are rarely at the top of the view
    if side == 0:
        return np.array([-10.0, rng.uniform(0.2, 1.0) * h])
    if side == 1:
        return np.array([w + 10.0, rng.uniform(0.2, 1.0) * h])
    return np.array([rng.uniform(0.0, 1.0) * w, h + 10.0])


@dataclass(frozen=True)
class Video:
    """A rendered video: frames (T, H, W, 3) uint8 BGR, boxes (T, 4) normalised cx, cy, w, h."""

    frames: np.ndarray
    boxes: np.ndarray
    active: np.ndarray  # (T,) index of the active instrument


def render_video(seed: int, cfg: SyntheticConfig = SyntheticConfig()) -> Video:
    """Render one video, a pure function of (seed, cfg)."""
    rng = np.random.default_rng(seed)
    w, h = cfg.width, cfg.height
    n = int(rng.integers(cfg.frames_min, cfg.frames_max + 1))
    ch, cw = int(h * 1.8), int(w * 1.8)
    canvas = _tissue_canvas(rng, ch, cw)
    # camera: pan (canvas offset of the view's centre) and zoom
    cam = _smooth_path(
        rng, n, np.array([0.5 * w, 0.5 * h]), np.array([cw - 0.5 * w, ch - 0.5 * h]), (30, 90), 0.01
    )
    zoom = 1.0 + 0.15 * np.sin(np.linspace(0, rng.uniform(1, 4) * np.pi, n) + rng.uniform(0, 6))
    n_tools = int(rng.integers(1, 4))
    entries = [_border_point(rng, w, h) for _ in range(n_tools)]
    tips = [
        _smooth_path(
            rng, n, np.array([0.15 * w, 0.15 * h]), np.array([0.85 * w, 0.85 * h]), (20, 70), 0.05
        )
        for _ in range(n_tools)
    ]
    # active instrument: piecewise constant with switches every 40-120 frames
    active = np.zeros(n, np.int64)
    t, cur = 0, int(rng.integers(0, n_tools))
    while t < n:
        length = int(rng.integers(40, 120))
        active[t : t + length] = cur
        t += length
        if n_tools > 1:
            cur = int((cur + rng.integers(1, n_tools)) % n_tools)
    jaw_phase = rng.uniform(0, 2 * np.pi, n_tools)
    smoke = _episodes(rng, n, 0.6, (20, 60))
    bleed = _episodes(rng, n, 0.4, (30, 90))
    occl = _episodes(rng, n, 0.8, (10, 35))
    # energy / grasp activation of the active instrument: the tissue reacts only then
    activation = _episodes(rng, n, 1.2, (10, 40))
    fog = _episodes(rng, n, 0.2, (10, 30))
    occl_kind = rng.integers(0, 2, size=n)  # per-episode kind is read at its first frame below
    smoke_tex = _smooth_noise(rng, h, w, (12.0, 4.0))
    spec_pts = rng.uniform([0, 0], [cw, ch], size=(int(rng.integers(15, 40)), 2))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    vignette = np.clip(
        1.25 - 0.9 * (((xx - w / 2) / (0.62 * w)) ** 2 + ((yy - h / 2) / (0.62 * h)) ** 2),
        0.15,
        1.0,
    )[..., None].astype(np.float32)
    tool_gray = rng.uniform(0.45, 0.75, n_tools)

    frames = np.empty((n, h, w, 3), np.uint8)
    boxes = np.empty((n, 4), np.float64)
    box_base = rng.uniform(0.18, 0.3) * np.array([w, h]) * rng.uniform(0.85, 1.15, 2)
    box_scale = 1.0 + 0.2 * np.sin(np.linspace(0, rng.uniform(2, 6), n) + rng.uniform(0, 6))
    occl_pos = None
    for t in range(n):
        s = zoom[t]
        # view pixel (u, v) <- canvas (cam + (u - w/2) / s)
        m = np.array([[1 / s, 0, cam[t, 0] - w / (2 * s)], [0, 1 / s, cam[t, 1] - h / (2 * s)]])
        img = cv2.warpAffine(
            canvas,
            m,
            (w, h),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REFLECT,
        )
        # specular highlights fixed to the tissue
        for p in spec_pts:
            u = (p[0] - cam[t, 0]) * s + w / 2
            v = (p[1] - cam[t, 1]) * s + h / 2
            if -5 < u < w + 5 and -5 < v < h + 5:
                cv2.ellipse(
                    img, (int(u), int(v)), (3, 2), 30.0, 0, 360, (1.0, 1.0, 1.0), -1, cv2.LINE_AA
                )
        a = int(active[t])
        tip_a = tips[a][t]
        d_a = tip_a - entries[a]
        d_a = d_a / max(_norm2(d_a), 1e-6)
        focus = tip_a + 10.0 * d_a  # tip-tissue interaction point, just ahead of the jaws
        # tissue reaction at the active tip (indentation shadow, cautery glow), only while the
        # instrument is activated; otherwise only its moving jaws tell which one is active
        if activation[t] > 0:
            glow = activation[t] * (0.5 + 0.5 * np.sin(0.5 * t + jaw_phase[a]))
            ctr = (int(focus[0]), int(focus[1]))
            layer = np.zeros((h, w), np.float32)
            cv2.circle(layer, ctr, 13, 1.0, -1, cv2.LINE_AA)
            layer = (layer * activation[t])[..., None]
            img = img * (1 - layer) + np.array([0.1, 0.1, 0.25], np.float32) * layer
            cv2.circle(img, ctr, 6, (0.6 + 0.4 * glow, 0.85, 1.0), -1, cv2.LINE_AA)
        if bleed[t] > 0:
            r = int(8 + 18 * bleed[t])
            cv2.ellipse(
                img,
                (int(focus[0] - 8), int(focus[1] + 10)),
                (r, int(r * 0.7)),
                20.0,
                0,
                360,
                (0.05, 0.02, 0.35),
                -1,
                cv2.LINE_AA,
            )
        img = cv2.GaussianBlur(img, (3, 3), 0)
        # instruments
        for k in range(n_tools):
            tip, ent = tips[k][t], entries[k]
            d = tip - ent
            d = d / max(_norm2(d), 1e-6)
            nrm = np.array([-d[1], d[0]])
            g = tool_gray[k]
            cv2.line(
                img,
                tuple(ent.astype(int)),
                tuple(tip.astype(int)),
                (g * 0.5, g * 0.5, g * 0.5),
                15,
                cv2.LINE_AA,
            )
            cv2.line(
                img,
                tuple((ent + 3 * nrm).astype(int)),
                tuple((tip + 3 * nrm).astype(int)),
                (g, g, g * 1.05),
                5,
                cv2.LINE_AA,
            )
            # jaws: the active one opens and closes, idle ones rest half open
            opening = 0.15 + (
                0.45 * (0.5 + 0.5 * np.sin(0.35 * t + jaw_phase[k])) if k == a else 0.1
            )
            for sign in (-1, 1):
                ang = sign * opening
                end = tip + 16 * _rotate2(float(np.cos(ang)), float(np.sin(ang)), d)
                cv2.line(
                    img,
                    tuple(tip.astype(int)),
                    tuple(end.astype(int)),
                    (0.2, 0.2, 0.22),
                    4,
                    cv2.LINE_AA,
                )
        # smoke: a drifting veil denser around the active tip
        if smoke[t] > 0:
            dist = np.sqrt((xx - focus[0]) ** 2 + (yy - focus[1]) ** 2)
            dens = (
                smoke[t]
                * np.clip(1.2 - dist / (0.6 * w), 0, 1)
                * (0.5 + 0.5 * np.roll(smoke_tex, t, 1))
            )
            img = img * (1 - 0.85 * dens[..., None]) + 0.8 * 0.85 * dens[..., None]
        # occluders: gauze or a dark passing shaft over the interaction region
        if occl[t] > 0:
            if occl_pos is None:
                occl_pos = focus + rng.normal(0, 12, 2)
                kind = int(occl_kind[t])
            layer = np.zeros((h, w), np.float32)
            if kind == 0:
                cv2.ellipse(layer, tuple(occl_pos.astype(int)), (45, 35), 0.0, 0, 360, 1.0, -1)
                color = np.array([0.85, 0.9, 0.92], np.float32)
            else:
                cv2.line(
                    layer,
                    (int(occl_pos[0] - 200), int(occl_pos[1] + 60)),
                    (int(occl_pos[0] + 200), int(occl_pos[1] - 60)),
                    1.0,
                    40,
                )
                color = np.array([0.12, 0.12, 0.13], np.float32)
            layer = cv2.GaussianBlur(layer, (0, 0), 4.0)[..., None] * occl[t]
            img = img * (1 - layer) + color * layer
        else:
            occl_pos = None
        if fog[t] > 0:
            img = cv2.GaussianBlur(img, (0, 0), 1 + 5 * fog[t]) * (1 - 0.3 * fog[t]) + 0.3 * fog[t]
        img = img * vignette
        noise = rng.normal(0, 0.015, (h, w, 1)).astype(np.float32)
        frames[t] = np.clip((img + noise) * 255.0, 0, 255).astype(np.uint8)
        bw, bh = box_base * box_scale[t] * (1.0 + 0.1 * (s - 1.0))
        x0, y0 = max(0.0, focus[0] - bw / 2), max(0.0, focus[1] - bh / 2)
        x1, y1 = min(float(w), focus[0] + bw / 2), min(float(h), focus[1] + bh / 2)
        boxes[t] = [(x0 + x1) / 2 / w, (y0 + y1) / 2 / h, (x1 - x0) / w, (y1 - y0) / h]
    return Video(frames=frames, boxes=boxes, active=active)


def video_seed(seed: int, split: str, index: int) -> int:
    """Independent seed per (seed, split, video index)."""
    split_code = int.from_bytes(split.encode()[:8].ljust(8, b"\0"), "little")
    return int(np.random.SeedSequence([seed, split_code, index]).generate_state(1)[0])


GENERATOR_VERSIONS = (1, 2)
VARIANTS = ("train", "unseen")


def _check_version(version: int, variant: str) -> None:
    if version not in GENERATOR_VERSIONS:
        raise InvalidConfig("generator_version", version, f"one of {GENERATOR_VERSIONS}")
    if variant not in VARIANTS:
        raise InvalidConfig("variant", variant, f"one of {VARIANTS}")
    if version == 1 and variant != "train":
        raise InvalidConfig("variant", variant, "'train' (version 1 has one set of ranges)")


def render(
    seed: int, cfg: SyntheticConfig = SyntheticConfig(), version: int = 2, variant: str = "train"
) -> Video:
    """One video of generator `version` (1: `render_video`, the data of the earlier tables;
    2: `synthetic_v2.render_video_v2` with the `variant` factor ranges)."""
    _check_version(version, variant)
    if version == 1:
        return render_video(seed, cfg)
    from perception.data import synthetic_v2

    return synthetic_v2.render_video_v2(seed, cfg, synthetic_v2.VARIANTS[variant])


def write_split(
    root: str | Path,
    split: str,
    num_videos: int,
    seed: int,
    cfg: SyntheticConfig = SyntheticConfig(),
    version: int = 2,
    variant: str = "train",
) -> list[str]:
    """Write `num_videos` videos of `split` in the SurgAtt-1.16M layout; returns the video names.

    The split's metadata (generator version, variant, seed, config and, for version 2, the
    factor ranges) goes to `root/generator_{split}.json`."""
    if num_videos < 1:
        raise InvalidConfig("num_videos", num_videos, "a positive integer")
    _check_version(version, variant)
    root = Path(root)
    names = []
    for i in range(num_videos):
        name = f"synth_{split}_{i:03d}"
        video = render(video_seed(seed, split, i), cfg, version, variant)
        img_dir = root / "images" / split / name
        lbl_dir = root / "labels" / split / name
        img_dir.mkdir(parents=True, exist_ok=True)
        lbl_dir.mkdir(parents=True, exist_ok=True)
        for t, (frame, box) in enumerate(zip(video.frames, video.boxes, strict=True)):
            stem = f"{name}_frame_{t:04d}"
            ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
            if not ok:
                raise InvalidConfig("jpeg_quality", cfg.jpeg_quality, "a quality OpenCV can encode")
            buf.tofile(str(img_dir / f"{stem}.jpg"))
            (lbl_dir / f"{stem}.txt").write_text(
                f"0 {box[0]:.6f} {box[1]:.6f} {box[2]:.6f} {box[3]:.6f}\n"
            )
        names.append(name)
    meta: dict[str, object] = {
        "generator_version": version,
        "variant": variant,
        "seed": seed,
        "split": split,
        "videos": names,
        "config": cfg.to_dict(),
    }
    if version == 2:
        from perception.data import synthetic_v2

        meta["ranges"] = synthetic_v2.VARIANTS[variant].to_dict()
    (root / f"generator_{split}.json").write_text(json.dumps(meta, indent=2) + "\n")
    return names
