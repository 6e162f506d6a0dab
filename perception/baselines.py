"""Non-learned baselines: a fixed centre box and OpenCV TrackerMIL for the evaluate
command, and `ClassicalTracker`, a zero-weights attention tracker (instrument tips by
colour) that runs on any video without training (`rcmctl perceive --model classical`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from perception.errors import InvalidConfig
from perception.geometry import Letterbox
from perception.picture import PictureArea, PictureSource
from perception.tracker import AttentionOutput, validate_frame


class CenterBoxBaseline:
    """A fixed box at the frame centre; size = a fixed fraction of the frame (w_frac, h_frac)."""

    def __init__(self, w_frac: float, h_frac: float):
        self.w_frac = float(w_frac)
        self.h_frac = float(h_frac)

    def reset(self, frame: np.ndarray, init_box_px: np.ndarray) -> None:
        del frame, init_box_px  # needs neither

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        h, w = validate_frame(frame).shape[:2]
        bw, bh = self.w_frac * w, self.h_frac * h
        return np.array([(w - bw) / 2, (h - bh) / 2, (w + bw) / 2, (h + bh) / 2]), 1.0


class MILBaseline:
    """OpenCV TrackerMIL initialised with the first ground-truth box.

    A failed update is a missing prediction (NaN box), which the metrics count as a failure.
    TrackerMIL reports no confidence: the score is 1 on success.
    """

    def __init__(self) -> None:
        self.tracker: cv2.Tracker | None = None

    def reset(self, frame: np.ndarray, init_box_px: np.ndarray) -> None:
        x0, y0, x1, y1 = (float(v) for v in init_box_px)
        self.tracker = cv2.TrackerMIL_create()
        self.tracker.init(
            validate_frame(frame),
            (
                round(x0),
                round(y0),
                max(1, round(x1 - x0)),
                max(1, round(y1 - y0)),
            ),
        )

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        if self.tracker is None:
            return np.full(4, np.nan), float("nan")
        ok, (x, y, w, h) = self.tracker.update(validate_frame(frame))
        if not ok:
            return np.full(4, np.nan), float("nan")
        return np.array([x, y, x + w, y + h], float), 1.0


# --- the classical (zero-weights) attention tracker ---------------------------------------
# Fixed constants, chosen from what instruments and tissue look like, not fitted to any
# evaluation. Levels are 8-bit; fractions are of the picture (its diagonal, area or side).
WORK_SIDE = 160  # [px] longer side the picture is analysed at: a shaft 1/6 of the width
#                  is still ~25 px wide there, a 1920 x 1080 frame costs a few ms
DARK_CHROMA = 12  # a pixel is grey when max - min of its channels is below
MAX_SATURATION = 0.25  # max(DARK_CHROMA, MAX_SATURATION * brightest channel): steel, black
#                        and grey shafts have HSV saturation below ~0.2, tissue (red, pink,
#                        yellow fat) 0.4-0.8; DARK_CHROMA keeps dark tissue, whose
#                        saturation is ill-defined near black, out unless it is truly grey
MIN_AREA = 0.004  # an instrument covers at least 0.4 % of the picture; smaller grey blobs
#                   are specular spots (bright, unsaturated, small) or noise
MAX_AREA = 0.35  # a grey blob over 35 % of the picture is smoke, gauze or fascia
MAX_GREY = 0.6  # over 60 % of the picture grey: smoke or fog; the attention holds still
BORDER_BAND = 0.02  # an instrument enters the picture from its border: its blob must reach
#                     the band this far (of the longer side, at least 2 px) inside the edge
MIN_LENGTH = 0.12  # from its border contact to its tip an instrument spans at least 12 % of
#                    the diagonal; shorter blobs on the border are dark corners or specks
TIP_QUANTILE = 0.97  # tip = mean of the blob's pixels at >= 97 % of its largest distance
#                      from the border contact (the jaws' end, robust to one stray pixel)
TOGETHER = 0.2  # two tips closer than 20 % of the diagonal work together (grasp and cut,
#                 retract and dissect): the attention is between them
TRACK_MATCH = 0.15  # a tip belongs to the instrument whose border contact moved by less
TRACK_TTL = 15  # [frames] an instrument unseen for longer is forgotten
MOTION_ALPHA = 0.2  # EMA factor of each tip's speed: the active instrument is the moving one
SWITCH_RATIO = 1.5  # another tip takes the attention when it moves 1.5 x faster (hysteresis)
SMOOTH_ALPHA = 0.35  # exponential smoothing of the attention centre and box size:
#                      c_t = c_{t-1} + SMOOTH_ALPHA (p_t - c_{t-1}); time constant
#                      -1 / ln(1 - 0.35) = 2.3 frames (80 ms at 30 fps): removes the
#                      segmentation jitter, lags a moving tip by about two frames
BOX_MIN = 0.25  # box side: max(BOX_MIN, spread + BOX_PAD) x the picture's shorter side,
BOX_PAD = 0.15  # spread = the tips' extent per axis (0 for one tip): the jaws and the
#                 tissue they work on at a typical working distance
SCORE_ALPHA = 0.2  # score = EMA of "a tip was found in this frame": 0 until an instrument
#                    is seen, decays while none is
HEATMAP_SIZE = 32  # [cells] of the Gaussian heatmap it reports (sigma = box side / 4)
INPUT_SIZE = 128  # [px] side of the nominal letterboxed input that heatmap covers


@dataclass
class _Instrument:
    entry: np.ndarray  # (2,) border contact [work px]
    tip: np.ndarray  # (2,) [work px]
    speed: float  # EMA of the tip's speed [work px / frame]
    missed: int  # frames since last seen


@dataclass
class ClassicalState:
    """All state of a ClassicalTracker."""

    instruments: list[_Instrument] = field(default_factory=list)
    active: int | None = None  # index into instruments
    center: np.ndarray | None = None  # (2,) smoothed attention [frame px]
    size: np.ndarray | None = None  # (2,) smoothed box size [frame px]
    score: float = 0.0
    frame_index: int = 0
    picture: PictureArea | None = None


def find_tips(image: np.ndarray, inside: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """Instrument tips in a picture: image (h, w, 3) uint8 BGR, inside (h, w) bool.

    Returns [(tip, entry)] [px of image] per instrument, or None when the picture is mostly
    grey (smoke, fog: no decision). Instruments are grey blobs (low saturation, any
    brightness) larger than MIN_AREA and smaller than MAX_AREA that reach the border band
    of the picture. Each separate stretch of a blob on the band is where one instrument
    enters (crossing instruments make one blob with two entries); its tip is the blob's
    point farthest from that entry, at least MIN_LENGTH away and not on the band itself
    (an instrument crossing the whole picture shows no tip).
    """
    h, w = inside.shape
    v = image.max(axis=2).astype(np.float32)
    chroma = v - image.min(axis=2).astype(np.float32)
    grey = inside & (chroma < np.maximum(DARK_CHROMA, MAX_SATURATION * v))
    n_inside = max(1, int(inside.sum()))
    if grey.sum() > MAX_GREY * n_inside:
        return None
    kernel = np.ones((3, 3), np.uint8)
    grey = cv2.morphologyEx(grey.astype(np.uint8), cv2.MORPH_OPEN, kernel)
    b = max(2, round(BORDER_BAND * max(h, w)))
    padded = np.pad(inside.astype(np.uint8), 1)
    core = cv2.erode(padded, np.ones((2 * b + 1, 2 * b + 1), np.uint8))[1:-1, 1:-1]
    band = inside & (core == 0)
    diag = float(np.hypot(h, w))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(grey, connectivity=8)
    tips = []
    for i in range(1, n):
        area = int(stats[i, cv2.CC_STAT_AREA])
        if not MIN_AREA * n_inside <= area <= MAX_AREA * n_inside:
            continue
        x0, y0 = stats[i, cv2.CC_STAT_LEFT], stats[i, cv2.CC_STAT_TOP]
        bw, bh = stats[i, cv2.CC_STAT_WIDTH], stats[i, cv2.CC_STAT_HEIGHT]
        blob = labels[y0 : y0 + bh, x0 : x0 + bw] == i
        contact = (blob & band[y0 : y0 + bh, x0 : x0 + bw]).astype(np.uint8)
        n_entries, entry_labels = cv2.connectedComponents(contact, connectivity=8)
        ys, xs = np.nonzero(blob)
        pts = np.column_stack([xs + x0, ys + y0]) + 0.5
        off_band = ~band[ys + y0, xs + x0]
        for e in range(1, n_entries):
            ey, ex = np.nonzero(entry_labels == e)
            if ey.size < b:  # a corner of the blob grazing the band
                continue
            entry = np.array([ex.mean() + x0, ey.mean() + y0]) + 0.5
            d = np.linalg.norm(pts - entry, axis=1)
            k = int(np.argmax(d))
            if d[k] < MIN_LENGTH * diag or not off_band[k]:
                continue
            far = d >= TIP_QUANTILE * d[k]
            tips.append((pts[far].mean(axis=0), entry))
    return tips


def work_picture(
    frame: np.ndarray, area: PictureArea, color_order: Literal["bgr", "rgb"] = "bgr"
) -> tuple[np.ndarray, np.ndarray]:
    """The picture of `frame` as `find_tips` analyses it: (image (h, w, 3) uint8 BGR,
    inside (h, w) bool), the area's crop resized so that its longer side is at most
    WORK_SIDE; a work pixel (x, y) is frame pixel (x0 + x * W / w, y0 + y * H / h)."""
    crop = area.crop(frame)
    if color_order == "rgb":
        crop = cv2.cvtColor(crop, cv2.COLOR_RGB2BGR)
    scale = min(1.0, WORK_SIDE / max(area.width, area.height))
    ww, wh = max(1, round(area.width * scale)), max(1, round(area.height * scale))
    small = cv2.resize(crop, (ww, wh), interpolation=cv2.INTER_AREA)
    inside = cv2.resize(area.mask().astype(np.uint8), (ww, wh), interpolation=cv2.INTER_NEAREST)
    return small, inside.astype(bool)


class ClassicalTracker:
    """Zero-weights attention tracker: instrument tips by colour, no training.

    Each frame: the picture area (`picture`, as `SurgLATTracker`'s), instruments segmented
    from tissue by colour (`find_tips`), the tips associated with the instruments of earlier
    frames by their border contact, and the attention put at the active tip (the one moving
    most, with hysteresis) or between two tips that work together; centre and box size are
    exponentially smoothed (SMOOTH_ALPHA) and the box is sized from the tips' spread. Its
    parameters are the module's constants. `step` returns an `AttentionOutput` like
    SurgLATTracker's, with a Gaussian heatmap, so the depth pipeline takes it as well.
    """

    input_size = INPUT_SIZE

    def __init__(self, picture: object = "full", color_order: Literal["bgr", "rgb"] = "bgr"):
        if color_order not in ("bgr", "rgb"):
            raise InvalidConfig("color_order", color_order, "'bgr' or 'rgb'")
        self.color_order = color_order
        self.picture = PictureSource(picture)
        self.state = ClassicalState()

    def reset(self) -> None:
        """Forget everything: instruments, attention, picture area."""
        self.picture.reset()
        self.state = ClassicalState()

    def set_picture(self, picture: object) -> None:
        """Change the picture option ("full", "auto", (x0, y0, x1, y1)); resets the tracker."""
        self.picture = PictureSource(picture)
        self.reset()

    def step(self, frame: np.ndarray) -> AttentionOutput:
        area, cut = self.picture.update(validate_frame(frame))
        if cut or (self.state.picture is not None and self.state.picture != area):
            self.state = ClassicalState()
        st = self.state
        st.picture = area
        small, inside = work_picture(frame, area, self.color_order)
        tips = find_tips(small, inside)
        offset = np.array([area.x0, area.y0], np.float64)
        wh, ww = inside.shape
        sx, sy = area.width / ww, area.height / wh  # work px -> picture px
        found = self._attend(tips, float(np.hypot(ww, wh)))
        short = min(area.width, area.height)
        if found is not None:
            point_w, spread_w = found
            point = point_w * [sx, sy] + offset
            size = np.maximum(BOX_MIN * short, spread_w * [sx, sy] + BOX_PAD * short)
            if st.center is None:
                st.center, st.size = point, size
            else:
                st.center = st.center + SMOOTH_ALPHA * (point - st.center)
                st.size = st.size + SMOOTH_ALPHA * (size - st.size)
        elif st.center is None:  # nothing seen yet: the picture's centre, no confidence
            st.center = offset + np.array([area.width, area.height]) / 2.0
            st.size = np.full(2, BOX_MIN * short)
        st.score += SCORE_ALPHA * (float(found is not None) - st.score)
        index = st.frame_index
        st.frame_index += 1
        cx, cy = area.clamp_point(float(st.center[0]), float(st.center[1]))
        half = st.size / 2.0
        box = (cx - half[0], cy - half[1], cx + half[0], cy + half[1])
        return AttentionOutput(
            heatmap=self._heatmap(area, np.array([cx, cy]) - offset, st.size, st.score),
            center_px=(cx, cy),
            box_px=area.clip_box(box),
            score=float(st.score),
            frame_index=index,
            picture=area,
        )

    def _attend(
        self, tips: list[tuple[np.ndarray, np.ndarray]] | None, diag: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """Update the instruments with this frame's tips; (attention point, spread) [work
        px] or None when no tip is seen."""
        st = self.state
        seen: list[int] = []
        for inst in st.instruments:
            inst.missed += 1
        for tip, entry in tips or []:
            free = [k for k in range(len(st.instruments)) if k not in seen]
            dist = [float(np.linalg.norm(st.instruments[k].entry - entry)) for k in free]
            if dist and min(dist) < TRACK_MATCH * diag:
                k = free[int(np.argmin(dist))]
                inst = st.instruments[k]
                moved = float(np.linalg.norm(tip - inst.tip))
                inst.speed += MOTION_ALPHA * (moved - inst.speed)
                inst.entry, inst.tip, inst.missed = entry, tip, 0
            else:
                st.instruments.append(_Instrument(entry, tip, 0.0, 0))
                k = len(st.instruments) - 1
            seen.append(k)
        keep = [k for k, inst in enumerate(st.instruments) if inst.missed <= TRACK_TTL]
        active = st.instruments[st.active] if st.active is not None else None
        st.instruments = [st.instruments[k] for k in keep]
        seen = [keep.index(k) for k in seen]
        st.active = next((k for k, i in enumerate(st.instruments) if i is active), None)
        if not seen:
            return None
        if len(seen) >= 2:
            pairs = [(a, b) for i, a in enumerate(seen) for b in seen[i + 1 :]]
            gaps = [np.linalg.norm(st.instruments[a].tip - st.instruments[b].tip) for a, b in pairs]
            a, b = pairs[int(np.argmin(gaps))]
            if min(gaps) < TOGETHER * diag:
                ta, tb = st.instruments[a].tip, st.instruments[b].tip
                return (ta + tb) / 2.0, np.abs(ta - tb)
        best = max(seen, key=lambda k: st.instruments[k].speed)
        if st.active in seen and (
            SWITCH_RATIO * st.instruments[st.active].speed >= st.instruments[best].speed
        ):
            best = st.active
        st.active = best
        return st.instruments[best].tip.copy(), np.zeros(2)

    @staticmethod
    def _heatmap(
        area: PictureArea, center: np.ndarray, size: np.ndarray, peak: float
    ) -> np.ndarray:
        """(HEATMAP_SIZE, HEATMAP_SIZE) Gaussian over the letterboxed picture, peak = score."""
        box = Letterbox(area.height, area.width, INPUT_SIZE)
        c = box.frame_to_input(center)
        sigma = np.maximum(box.size_to_input(size) / 4.0, 1e-3)
        g = (np.arange(HEATMAP_SIZE) + 0.5) / HEATMAP_SIZE
        hx = np.exp(-0.5 * ((g - c[0]) / sigma[0]) ** 2)
        hy = np.exp(-0.5 * ((g - c[1]) / sigma[1]) ** 2)
        return (peak * hy[:, None] * hx[None, :]).astype(np.float32)


class ClassicalBaseline:
    """`ClassicalTracker` with the evaluate command's interface (no ground-truth init)."""

    def __init__(self, picture: object = "full") -> None:
        self.tracker = ClassicalTracker(picture=picture, color_order="bgr")

    def reset(self, frame: np.ndarray, init_box_px: np.ndarray) -> None:
        del frame, init_box_px  # zero weights, no initial box
        self.tracker.reset()

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        out = self.tracker.step(frame)
        return np.array(out.box_px), out.score
