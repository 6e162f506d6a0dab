"""The picture area of a frame: where the endoscope image is, inside black borders.

Real recordings put the endoscope picture inside black borders: pillarboxed (a 4:3 or 5:4
picture in a 16:9 frame), letterboxed, or behind the circular mask of the optics. A model
that sees the borders puts its attention on them. `PictureSource` finds the area at the
start of a clip and again after a cut, and the trackers run on that area only.

Detection (`detect_picture`) works on the brightest colour channel of each pixel, maximum
over the first `PICTURE_FRAMES` frames of a clip (an instrument shaft lying on the border
in one frame has usually moved a few frames later):

1. a pixel is *lit* when its brightest channel exceeds `BLACK_LEVEL`;
2. a row (column) belongs to the picture when more than `LINE_FRACTION` of it is lit; the
   picture's rows (columns) are the longest run of such rows (columns), so a status line in
   a black border, separated from the picture by black rows, is not part of it;
3. a border thinner than `MIN_BORDER_FRACTION` of the side is no border (those rows stay in
   the picture: dark vignetting, a few lines of encoder junk);
4. when at least three of the four corners of that rectangle are black (`CORNER_*`), the
   picture is behind a circular mask: a circle is fitted to the lit region's boundary (the
   first and last lit pixel of each row and column, leaving out points on the frame's own
   edge) by least squares with outliers dropped (an instrument shaft crossing the mask edge
   moves boundary points inwards), and the rectangle becomes the circle's bounding box
   inside the frame;
5. a picture narrower or lower than `MIN_PICTURE_FRACTION` of the frame is "not found"
   (an all-black frame, a title card): the full frame is used and `found` is False.

Cuts (`CutDetector`): the decorrelation of colour thumbnails of the picture in consecutive
frames,

    D_t = 1 - <T~_t, T~_{t-1}> / (|T~_t| |T~_{t-1}|)
    (T: CUT_THUMB x CUT_THUMB x 3 thumbnail, T~ = T minus its mean per colour channel)

is a cut when D_t > CUT_MIN_DECORRELATION and D_t > CUT_RATIO * mean(D over the last
CUT_HISTORY frames): a one-frame jump much larger than the recent motion, so sustained
fast camera motion, which raises the recent mean as well, is no cut. Removing the means and
normalising makes D_t blind to global brightness and contrast changes (smoke, the light
source, auto exposure), which change no scene; a change to or from a flat (black) picture,
as in a fade through black, is a cut (D_t = 1).
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from perception.errors import InvalidConfig

# --- detection thresholds (8-bit levels, fractions of the frame) ---------------------------
BLACK_LEVEL = 24  # brightest channel <= this is black: decoded video black is 0-16 (limited-
#                   range black is 16; ringing next to the picture edge adds a few levels);
#                   tissue, even in shadow, keeps its red channel above ~30
LINE_FRACTION = 0.05  # a picture row (column) has more than 5 % lit pixels: border rows are
#                       black but for on-screen text; a dark instrument shaft touching the
#                       border covers at most about a third of a picture row
MIN_BORDER_FRACTION = 0.01  # borders thinner than 1 % of the side (and than MIN_BORDER_PX)
MIN_BORDER_PX = 2  #          are not cropped: real pillar- and letterbox bars are far wider
MIN_PICTURE_FRACTION = 0.25  # a picture covers at least a quarter of the frame's width and
#                              height; anything smaller is an overlay, a logo or nothing
CORNER_FRACTION = 0.08  # the corner squares tested for a circular mask: 8 % of the side
CORNER_LIT_MAX = 0.05  # a corner is black when at most 5 % of it is lit (a mask's corners
#                        are black; vignetting darkens corners without making them black)
CIRCLE_TOLERANCE = 0.02  # boundary points within 2 % of the radius (or 2 px) are inliers
CIRCLE_MIN_INLIERS = 0.5  # at least half the boundary points must lie on the circle
CIRCLE_TRIALS = 256  # RANSAC triples: with half the points outliers, P(no clean triple) ~ 1e-15
PICTURE_FRAMES = 5  # frames of a clip whose brightness maximum the detection uses
DETECT_SIDE = 640  # [px] detection runs on every s-th pixel, s making the longer side at
#                    most this (1 ms at 1080p instead of 100); edges are then placed exactly
PICTURE_TOLERANCE = 0.005  # a re-detection moving no edge by more (of the side) is ignored

# --- cut test ------------------------------------------------------------------------------
CUT_THUMB = 32  # thumbnail side [px]: averages out noise, smoke texture and small motion
CUT_MIN_DECORRELATION = 0.15  # D_t above 0.15: on the 30 synthetic videos consecutive
#                               frames of one video have D_t 0.007 (median; 99th percentile
#                               0.08: pans, instruments, smoke), the first frame of one video
#                               after the last of another 0.19-0.6; with CUT_RATIO 2 of 6,384
#                               frames were false cuts (instruments that jump in the render)
#                               and 97 % of 870 such joins cuts
CUT_RATIO = 4.0  # and above 4 x the recent mean: sustained fast motion is no cut
CUT_HISTORY = 8  # frames in that recent mean
CUT_FLAT_STD = 2.0  # a thumbnail varying by less (8-bit levels) is flat (black, a title):
#                     flat to structured or back is a cut (D_t = 1), flat to flat none


PictureSpec = Literal["auto", "full"] | tuple[int, int, int, int]


@dataclass(frozen=True)
class PictureArea:
    """The endoscope picture inside a frame, in frame pixels.

    x0, y0, x1, y1: the rectangle [px]; x1, y1 exclusive (the crop is frame[y0:y1, x0:x1]).
    circle: (cx, cy, r) [px] of a circular mask, or None. found: False when detection found
    no picture and the full frame stands in for it.
    """

    x0: int
    y0: int
    x1: int
    y1: int
    circle: tuple[float, float, float] | None = None
    found: bool = True

    @classmethod
    def full(cls, height: int, width: int, found: bool = True) -> PictureArea:
        return cls(0, 0, int(width), int(height), None, found)

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0

    @property
    def rect(self) -> tuple[int, int, int, int]:
        return (self.x0, self.y0, self.x1, self.y1)

    def crop(self, frame: np.ndarray) -> np.ndarray:
        """frame (H, W, 3) -> the picture (height, width, 3); outside a circle set to 0."""
        out = frame[self.y0 : self.y1, self.x0 : self.x1]
        if self.circle is None:
            return out
        return np.where(self.mask()[..., None], out, 0).astype(frame.dtype)

    def mask(self) -> np.ndarray:
        """(height, width) bool over the crop: True inside the picture."""
        return _mask(self)

    def contains(self, x: float, y: float) -> bool:
        """Whether the point (x, y) [px] lies in the picture."""
        if not (self.x0 <= x < self.x1 and self.y0 <= y < self.y1):
            return False
        if self.circle is None:
            return True
        cx, cy, r = self.circle
        return bool(np.hypot(x - cx, y - cy) <= r)

    def clamp_point(self, x: float, y: float) -> tuple[float, float]:
        """The point of the picture nearest to (x, y) [px] (x0 <= x < x1, y0 <= y < y1)."""
        if self.circle is not None:
            cx, cy, r = self.circle
            d = float(np.hypot(x - cx, y - cy))
            if d > r:
                inner = r * (1.0 - 1e-9) / d  # a hair inside: rounding must not leave it
                x, y = cx + (x - cx) * inner, cy + (y - cy) * inner
        eps = 1e-3  # keeps x < x1: the last pixel spans [x1 - 1, x1)
        return (
            float(np.clip(x, self.x0, self.x1 - eps)),
            float(np.clip(y, self.y0, self.y1 - eps)),
        )

    def clip_box(self, box: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) [px] clipped to the picture rectangle."""
        bx0, by0, bx1, by1 = (float(v) for v in box)
        return (
            float(np.clip(bx0, self.x0, self.x1)),
            float(np.clip(by0, self.y0, self.y1)),
            float(np.clip(bx1, self.x0, self.x1)),
            float(np.clip(by1, self.y0, self.y1)),
        )

    def to_json(self) -> dict[str, object]:
        """The fields a `rcmctl perceive` line carries."""
        return {
            "picture": [self.x0, self.y0, self.x1, self.y1],
            "picture_circle": None if self.circle is None else [float(v) for v in self.circle],
            "picture_found": self.found,
        }


@functools.lru_cache(maxsize=4)
def _mask(area: PictureArea) -> np.ndarray:
    if area.circle is None:
        return np.ones((area.height, area.width), bool)
    cx, cy, r = area.circle
    yy, xx = np.mgrid[area.y0 : area.y1, area.x0 : area.x1]
    return (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r


def parse_picture(spec: object) -> PictureSpec:
    """ "auto", "full", "X0,Y0,X1,Y1" or (x0, y0, x1, y1) integers with 0 <= x0 < x1 and
    0 <= y0 < y1 [px]; anything else raises InvalidConfig naming it."""
    expected = "'auto', 'full' or X0,Y0,X1,Y1 (integer pixels, 0 <= X0 < X1, 0 <= Y0 < Y1)"
    if isinstance(spec, str):
        if spec in ("auto", "full"):
            return spec  # type: ignore[return-value]
        try:
            spec = tuple(int(p) for p in spec.split(","))
        except ValueError:
            raise InvalidConfig("picture", spec, expected) from None
    ok = (
        isinstance(spec, (tuple, list))
        and len(spec) == 4
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in spec)
    )
    if not ok:
        raise InvalidConfig("picture", spec, expected)
    x0, y0, x1, y1 = (int(v) for v in spec)  # type: ignore[union-attr]
    if not (0 <= x0 < x1 and 0 <= y0 < y1):
        raise InvalidConfig("picture", (x0, y0, x1, y1), expected)
    return (x0, y0, x1, y1)


def _longest_run(flags: np.ndarray) -> tuple[int, int]:
    """[start, stop) of the longest run of True; (0, 0) if none."""
    padded = np.concatenate([[0], flags.astype(np.int8), [0]])
    edges = np.flatnonzero(np.diff(padded))
    if edges.size == 0:
        return 0, 0
    starts, stops = edges[0::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def _thick(lo: int, hi: int, n: int) -> tuple[int, int]:
    """Drop borders thinner than the minimum thickness."""
    t = max(MIN_BORDER_PX, round(MIN_BORDER_FRACTION * n))
    return (0 if lo < t else lo), (n if n - hi < t else hi)


def _circles_through(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumcircles of point triples p (K, 3, 2) -> centres (K, 2), radii (K,) (inf if
    the points are collinear)."""
    a, b, c = p[:, 0], p[:, 1], p[:, 2]
    d = 2.0 * (a[:, 0] * (b[:, 1] - c[:, 1]) + b[:, 0] * (c[:, 1] - a[:, 1]))
    d = d + 2.0 * c[:, 0] * (a[:, 1] - b[:, 1])
    sa, sb, sc = (a**2).sum(1), (b**2).sum(1), (c**2).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (sa * (b[:, 1] - c[:, 1]) + sb * (c[:, 1] - a[:, 1]) + sc * (a[:, 1] - b[:, 1])) / d
        uy = (sa * (c[:, 0] - b[:, 0]) + sb * (a[:, 0] - c[:, 0]) + sc * (b[:, 0] - a[:, 0])) / d
    centre = np.column_stack([ux, uy])
    r = np.linalg.norm(a - centre, axis=1)
    return centre, np.where(np.isfinite(r), r, np.inf)


def fit_circle(points: np.ndarray) -> tuple[float, float, float, float] | None:
    """Robust circle fit: points (N, 2) [px] -> (cx, cy, r, inlier fraction), or None.

    RANSAC over CIRCLE_TRIALS random triples (seeded: the result is a pure function of the
    points) picks the circle, of radius at most the points' extent, with the most points
    within max(2 px, CIRCLE_TOLERANCE r);
    then an algebraic least-squares (Kasa) refit on those inliers, twice: x^2 + y^2 =
    a x + b y + c, cx = a/2, cy = b/2, r^2 = c + cx^2 + cy^2. Boundary points an
    instrument shaft pulled inwards are outliers and take no part in the refit.
    """
    pts = np.asarray(points, np.float64)
    if len(pts) < 8:
        return None
    rng = np.random.default_rng(0)
    centre, r = _circles_through(pts[rng.integers(0, len(pts), (CIRCLE_TRIALS, 3))])
    # the points span at least the circle's radius (a mask's boundary shows most of it);
    # larger circles through three nearly collinear points would win by their tolerance
    extent = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    ok = np.isfinite(r) & (r > 0) & (r <= extent)
    if not ok.any():
        return None
    centre, r = centre[ok], r[ok]
    dist = np.linalg.norm(pts[None, :, :] - centre[:, None, :], axis=2)  # (K, N)
    tol = np.maximum(2.0, CIRCLE_TOLERANCE * r)[:, None]
    best = int(np.argmax((np.abs(dist - r[:, None]) <= tol).sum(axis=1)))
    (cx, cy), radius = centre[best], float(r[best])
    for _ in range(2):
        keep = np.abs(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - radius) <= max(
            2.0, CIRCLE_TOLERANCE * radius
        )
        p = pts[keep]
        if len(p) < 8:
            return None
        a = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
        sol, *_ = np.linalg.lstsq(a, (p**2).sum(axis=1), rcond=None)
        cx, cy = sol[0] / 2.0, sol[1] / 2.0
        r2 = sol[2] + cx * cx + cy * cy
        if not (np.isfinite(r2) and r2 > 0):
            return None
        radius = float(np.sqrt(r2))
    resid = np.abs(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - radius)
    inliers = float((resid <= max(2.0, CIRCLE_TOLERANCE * radius)).mean())
    return float(cx), float(cy), radius, inliers


def _boundary_points(lit: np.ndarray, rect: tuple[int, int, int, int]) -> np.ndarray:
    """(N, 2) [px]: first and last lit pixel of each row and column of rect, without the
    points on the frame's own edge (there the frame, not the mask, cuts the picture)."""
    x0, y0, x1, y1 = rect
    h, w = lit.shape
    sub = lit[y0:y1, x0:x1]
    pts = []
    rows = np.flatnonzero(sub.any(axis=1))
    if rows.size:
        r = sub[rows]
        first = r.argmax(axis=1) + x0
        last = r.shape[1] - r[:, ::-1].argmax(axis=1) + x0
        y = rows + y0 + 0.5
        for x in (first.astype(float), last.astype(float)):
            inner = (x > 0) & (x < w)
            pts.append(np.column_stack([x, y])[inner])
    cols = np.flatnonzero(sub.any(axis=0))
    if cols.size:
        c = sub[:, cols]
        first = c.argmax(axis=0) + y0
        last = c.shape[0] - c[::-1].argmax(axis=0) + y0
        x = cols + x0 + 0.5
        for y in (first.astype(float), last.astype(float)):
            inner = (y > 0) & (y < h)
            pts.append(np.column_stack([x, y])[inner])
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def detect_picture(bright: np.ndarray) -> PictureArea:
    """bright: (H, W) uint8, each pixel's brightest channel (maximum over a few frames)
    -> the picture area. The steps and thresholds are in the module docstring."""
    h, w = bright.shape
    lit = np.asarray(bright) > BLACK_LEVEL
    y0, y1 = _longest_run(lit.mean(axis=1) > LINE_FRACTION)
    x0, x1 = _longest_run(lit.mean(axis=0) > LINE_FRACTION)
    if y1 - y0 < MIN_PICTURE_FRACTION * h or x1 - x0 < MIN_PICTURE_FRACTION * w:
        return PictureArea.full(h, w, found=False)
    y0, y1 = _thick(y0, y1, h)
    x0, x1 = _thick(x0, x1, w)
    sub = lit[y0:y1, x0:x1]
    k = max(2, round(CORNER_FRACTION * min(sub.shape)))
    corners = (sub[:k, :k], sub[:k, -k:], sub[-k:, :k], sub[-k:, -k:])
    if sum(float(c.mean()) <= CORNER_LIT_MAX for c in corners) >= 3:
        # the lit region without specks (text, noise) before its boundary is taken
        kernel = np.ones((3, 3), np.uint8)
        clean = cv2.morphologyEx(lit.astype(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)
        fit = fit_circle(_boundary_points(clean, (x0, y0, x1, y1)))
        if fit is not None and fit[3] >= CIRCLE_MIN_INLIERS:
            cx, cy, r, _ = fit
            bx0, by0 = max(0, int(np.floor(cx - r))), max(0, int(np.floor(cy - r)))
            bx1, by1 = min(w, int(np.ceil(cx + r))), min(h, int(np.ceil(cy + r)))
            if bx1 - bx0 >= MIN_PICTURE_FRACTION * w and by1 - by0 >= MIN_PICTURE_FRACTION * h:
                return PictureArea(bx0, by0, bx1, by1, (cx, cy, r), True)
    return PictureArea(x0, y0, x1, y1, None, True)


def _moved(a: PictureArea, b: PictureArea, h: int, w: int) -> bool:
    """Whether two detections in an (h, w) frame differ by more than PICTURE_TOLERANCE."""
    if a.found != b.found or (a.circle is None) != (b.circle is None):
        return True
    tx, ty = max(1.0, PICTURE_TOLERANCE * w), max(1.0, PICTURE_TOLERANCE * h)
    return (
        abs(a.x0 - b.x0) > tx
        or abs(a.x1 - b.x1) > tx
        or abs(a.y0 - b.y0) > ty
        or abs(a.y1 - b.y1) > ty
    )


class CutDetector:
    """Streaming cut test on the picture (module docstring: D_t and the CUT_* constants)."""

    def __init__(self) -> None:
        self.history: deque[float] = deque(maxlen=CUT_HISTORY)
        self.reference: np.ndarray | None = None
        self.last_diff = 0.0  # D_t of the last call

    def reset(self) -> None:
        self.history.clear()
        self.reference = None
        self.last_diff = 0.0

    @staticmethod
    def thumbnail(picture: np.ndarray) -> np.ndarray:
        """picture (h, w, 3) uint8 -> (CUT_THUMB, CUT_THUMB, 3) float32 (every s-th pixel
        first, s keeping >= 4 source pixels per thumbnail pixel: a few ms at 1080p)."""
        step = max(1, min(picture.shape[:2]) // (4 * CUT_THUMB))
        sparse = np.ascontiguousarray(picture[::step, ::step])
        small = cv2.resize(sparse, (CUT_THUMB, CUT_THUMB), interpolation=cv2.INTER_AREA)
        return small.astype(np.float32)

    def is_cut(self, picture: np.ndarray) -> bool:
        """picture: this frame cropped to the current area; compared with the last one."""
        thumb = self.thumbnail(picture)
        if self.reference is None:
            self.reference = thumb
            return False
        a = thumb - thumb.mean(axis=(0, 1))
        b = self.reference - self.reference.mean(axis=(0, 1))
        flat_a, flat_b = a.std() < CUT_FLAT_STD, b.std() < CUT_FLAT_STD
        if flat_a or flat_b:  # a black (or uniform) frame has no structure to correlate
            d = 0.0 if flat_a and flat_b else 1.0
        else:
            d = 1.0 - float((a * b).sum()) / float(np.sqrt((a * a).sum() * (b * b).sum()))
        self.last_diff = d
        recent = float(np.mean(self.history)) if self.history else 0.0
        cut = d > CUT_MIN_DECORRELATION and d > CUT_RATIO * recent
        if not cut:
            self.history.append(d)
            self.reference = thumb
        return cut

    def restart(self, picture: np.ndarray) -> None:
        """After a cut or on a new area: this crop is the reference, the history is empty."""
        self.history.clear()
        self.reference = self.thumbnail(picture)


class PictureSource:
    """The picture area of each frame of a stream, for `spec` "full", "auto" or (x0, y0, x1, y1).

    `update(frame) -> (area, cut)`. "full": the whole frame. A rectangle: checked against
    the frame (InvalidConfig naming it if it does not fit). "auto": detected over the first
    PICTURE_FRAMES frames of the stream, re-tried on every frame while none is found (a fade
    from black), then kept until a cut (`cut` is True on that frame) or a change of frame
    size starts the detection again.
    """

    def __init__(self, spec: object = "full"):
        self.spec = parse_picture(spec)
        self.cuts = CutDetector()
        self.area: PictureArea | None = None
        self._shape: tuple[int, int] | None = None
        self._bright: np.ndarray | None = None
        self._seen = 0  # frames of the detection since the area was first found

    def reset(self) -> None:
        self.cuts.reset()
        self.area = None
        self._shape = None
        self._bright = None
        self._seen = 0

    def update(self, frame: np.ndarray) -> tuple[PictureArea, bool]:
        h, w = frame.shape[:2]
        if self.spec == "full":
            self.area = PictureArea.full(h, w)
            return self.area, False
        if isinstance(self.spec, tuple):
            x0, y0, x1, y1 = self.spec
            if x1 > w or y1 > h:
                raise InvalidConfig("picture", self.spec, f"a rectangle inside the {w} x {h} frame")
            self.area = PictureArea(x0, y0, x1, y1)
            return self.area, False
        cut = False
        if self.area is None or self._shape != (h, w):
            self._restart(h, w)
        elif self.cuts.is_cut(_rect_crop(self.area, frame)):
            cut = True
            self._restart(h, w)
        if self.area is None or not self.area.found or self._seen < PICTURE_FRAMES:
            sparse = _brightest(frame[:: self._step, :: self._step])
            self._bright = np.maximum(self._bright, sparse)
            new = _detect_full_resolution(self._bright, self._step, frame)
            was_found = self.area is not None and self.area.found
            self._seen = self._seen + 1 if was_found else 1
            if self.area is None or _moved(new, self.area, h, w):
                self.area = new
                self.cuts.restart(_rect_crop(new, frame))
        return self.area, cut

    def _restart(self, h: int, w: int) -> None:
        self._shape = (h, w)
        self._step = max(1, -(-max(h, w) // DETECT_SIDE))  # ceil: at most DETECT_SIDE
        self._bright = np.zeros(((h - 1) // self._step + 1, (w - 1) // self._step + 1), np.uint8)
        self._seen = 0
        self.area = None


def _rect_crop(area: PictureArea, frame: np.ndarray) -> np.ndarray:
    """The picture's rectangle without the circle mask (outside it the frame is black)."""
    return frame[area.y0 : area.y1, area.x0 : area.x1]


def _brightest(image: np.ndarray) -> np.ndarray:
    """(h, w, 3) -> (h, w): each pixel's brightest channel (fast on strided views too)."""
    return np.maximum(np.maximum(image[..., 0], image[..., 1]), image[..., 2])


def _detect_full_resolution(bright: np.ndarray, step: int, frame: np.ndarray) -> PictureArea:
    """detect_picture on every step-th pixel (bright), mapped to the frame; a rectangle's
    edges are then placed exactly, with the full-resolution rows and columns of this frame
    within step pixels of each coarse edge."""
    h, w = frame.shape[:2]
    coarse = detect_picture(bright)
    if step == 1:
        return coarse
    if not coarse.found:
        return PictureArea.full(h, w, found=False)
    if coarse.circle is not None:  # sparse pixel i is frame pixel i * step
        cx, cy, r = coarse.circle
        cx, cy, r = (cx - 0.5) * step + 0.5, (cy - 0.5) * step + 0.5, r * step
        x0, y0 = max(0, int(np.floor(cx - r))), max(0, int(np.floor(cy - r)))
        x1, y1 = min(w, int(np.ceil(cx + r))), min(h, int(np.ceil(cy + r)))
        return PictureArea(x0, y0, x1, y1, (cx, cy, r), True)
    x0 = coarse.x0 * step
    y0 = coarse.y0 * step
    x1 = w if coarse.x1 == bright.shape[1] else coarse.x1 * step
    y1 = h if coarse.y1 == bright.shape[0] else coarse.y1 * step

    def row_lit(a: int, b: int) -> np.ndarray:  # rows a..b-1, across the coarse picture
        return (_brightest(frame[a:b, x0:x1:step]) > BLACK_LEVEL).mean(axis=1) > LINE_FRACTION

    def col_lit(a: int, b: int) -> np.ndarray:
        return (_brightest(frame[y0:y1:step, a:b]) > BLACK_LEVEL).mean(axis=0) > LINE_FRACTION

    ny0, ny1 = _refine(row_lit, y0, y1, h, step)
    nx0, nx1 = _refine(col_lit, x0, x1, w, step)
    return PictureArea(nx0, ny0, nx1, ny1, None, True)


def _refine(lit: Callable[[int, int], np.ndarray], lo: int, hi: int, n: int, step: int):
    """Exact [lo, hi) from the lines within step of each coarse edge (lit(a, b): flags of
    lines a..b-1); an edge on the frame's own border stays there."""
    if lo > 0:
        a = max(0, lo - step)
        hits = np.flatnonzero(lit(a, min(n, lo + step)))
        lo = a + int(hits[0]) if hits.size else lo
    if hi < n:
        a = max(0, hi - step)
        hits = np.flatnonzero(lit(a, min(n, hi + step)))
        hi = a + int(hits[-1]) + 1 if hits.size else hi
    return lo, hi
