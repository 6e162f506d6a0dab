"""`rcmctl perceive`: run the SurgLAT perception adapter on a video and write the targets.

The video is read with OpenCV frame by frame, as a camera would deliver it; every frame
goes through the streaming tracker (`--model surglat`; `surglat-tips`, its centre placed on
the instrument tip its heatmap ranks highest; or the zero-weights `classical` one) and,
with `--depth-weights`, the depth branch, and yields one target line: pixel
(x, y), depth error D = d_op - d_set (or null without a depth model), validity, score,
box, time stamp and the picture area the tracker ran on. x, y, D, valid and stamp are the
fields `rcmctl.Target.from_perception` turns into a controller target, so the file can be
replayed into `LaparoscopeController.track`.

`--picture auto` (the default) finds the endoscope picture inside black borders (pillar-
or letterbox, a circular mask) at the start and after each cut (perception.picture); the
tracker runs on that area only and its centre and box stay inside it.

torch and OpenCV are imported here only, when the command runs: the control core stays
free of them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from rcmctl._io import JsonLinesSink, atomic_output, check_paths
from rcmctl._json import finite
from rcmctl._progress import Progress
from rcmctl.cli._types import float_in, int_at_least
from rcmctl.errors import InvalidValue, RcmctlError

EXIT_INTERRUPTED = 130  # as rcmctl.cli (not imported: the package imports this module)


def picture_arg(text: str) -> str | tuple[int, int, int, int]:
    """argparse type of --picture: auto, full or X0,Y0,X1,Y1 (integer pixels)."""
    if text in ("auto", "full"):
        return text
    try:
        x0, y0, x1, y1 = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected auto, full or X0,Y0,X1,Y1 (four integers), got {text!r}"
        ) from None
    if not (0 <= x0 < x1 and 0 <= y0 < y1):
        raise argparse.ArgumentTypeError(
            f"expected a rectangle with 0 <= X0 < X1 and 0 <= Y0 < Y1, got {text!r}"
        )
    return (x0, y0, x1, y1)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--video", required=True, type=Path, help="input video (any OpenCV format)")
    p.add_argument(
        "--model",
        choices=("surglat", "surglat-tips", "classical"),
        default="surglat",
        help="surglat: the SurgLAT tracker (--checkpoint); surglat-tips: SurgLAT with its "
        "centre placed on the instrument tip its heatmap ranks highest "
        "(perception.refine); classical: zero-weights instrument tips by colour, no training "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="SurgLAT checkpoint (default: the shipped synthetic-data checkpoint)",
    )
    p.add_argument(
        "--picture",
        type=picture_arg,
        default="auto",
        metavar="auto|full|X0,Y0,X1,Y1",
        help="picture area the tracker runs on: auto-detected inside black borders or a "
        "circular mask (default), the full frame, or a fixed rectangle [px, X1/Y1 exclusive]",
    )
    p.add_argument(
        "--depth-weights",
        type=Path,
        default=None,
        help="local Depth Anything directory (config.json + weights); without it D is null",
    )
    p.add_argument(
        "--depth-reference",
        choices=("frame", "temporal"),
        default=None,
        help="with --depth-weights, how D is measured: frame (default: the paper's "
        "D = d_op - d_set, each depth map normalised on its own) or temporal (D = rho - "
        "rho_set, rho the operative distance relative to the first frame's, from the "
        "looming of the attended surface; perception.depth.TemporalDepthReference)",
    )
    p.add_argument("--out", type=Path, required=True, help="targets, one JSON object per line")
    p.add_argument("--annotate", type=Path, default=None, help="write an annotated MP4 here")
    p.add_argument(
        "--max-frames", type=int_at_least(1), default=None, help="stop after this many frames"
    )
    p.add_argument(
        "--min-score",
        type=float_in(0.0, 1.0),
        default=0.05,
        help="heatmap peak below which a target is invalid",
    )
    p.add_argument(
        "--d-near", type=float_in(0.0, 1.0), default=0.3, help="depth envelope, near end"
    )
    p.add_argument("--d-far", type=float_in(0.0, 1.0), default=0.7, help="depth envelope, far end")


def _draw(frame: np.ndarray, line: dict[str, Any]) -> np.ndarray:
    import cv2

    out = frame.copy()
    px0, py0, px1, py1 = line["picture"]
    cv2.rectangle(out, (px0, py0), (px1 - 1, py1 - 1), (255, 128, 0), 1)
    if line["picture_circle"] is not None:
        cx, cy, r = line["picture_circle"]
        cv2.circle(out, (round(cx), round(cy)), round(r), (255, 128, 0), 1)
    cv2.drawMarker(
        out, ((px0 + px1) // 2, (py0 + py1) // 2), (255, 255, 255), cv2.MARKER_CROSS, 16, 1
    )
    x0, y0, x1, y1 = (round(v) for v in line["box_px"])
    color = (0, 255, 0) if line["valid"] else (0, 0, 255)
    cv2.rectangle(out, (x0, y0), (x1, y1), color, 1)
    cv2.circle(out, (round(line["x"]), round(line["y"])), 3, color, -1)
    return out


VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi")  # containers OpenCV writes with mp4v


def _check_args(args: argparse.Namespace) -> None:
    """Every flag checked, and every output against every input, before anything is opened."""
    if args.max_frames is not None and args.max_frames < 1:
        raise InvalidValue(f"--max-frames must be >= 1, got {args.max_frames}")
    if not (math.isfinite(args.min_score) and 0.0 <= args.min_score <= 1.0):
        raise InvalidValue(f"--min-score must be a number in [0, 1], got {args.min_score}")
    for flag, v in (("--d-near", args.d_near), ("--d-far", args.d_far)):
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise InvalidValue(f"{flag} must be a number in [0, 1], got {v}")
    if not args.d_near < args.d_far:
        raise InvalidValue(f"--d-near ({args.d_near}) must be below --d-far ({args.d_far})")
    if args.depth_reference is not None and args.depth_weights is None:
        raise InvalidValue(
            f"--depth-reference {args.depth_reference} needs --depth-weights (without a depth "
            "model D is null)"
        )
    if args.model == "classical" and args.checkpoint is not None:
        raise InvalidValue(
            f"--checkpoint {str(args.checkpoint)!r} is a SurgLAT checkpoint; --model classical "
            "has no weights (drop --checkpoint, or use --model surglat)"
        )
    if not args.video.is_file():
        raise InvalidValue(f"--video: no such file {str(args.video)!r}")
    if args.annotate is not None and args.annotate.suffix.lower() not in VIDEO_SUFFIXES:
        raise InvalidValue(
            f"--annotate {str(args.annotate)!r}: expected a video file name ending in "
            f"{', '.join(VIDEO_SUFFIXES)}"
        )
    check_paths(
        [("--out", args.out), ("--annotate", args.annotate)],
        [("--video", args.video), ("--checkpoint", args.checkpoint)],
    )


class _Stamps:
    """Frame stamps [s]: the container's timestamps while they increase, frame index / fps
    from the first one that does not (a container without timestamps reads 0 for every
    frame); never decreasing, so a dropped or corrupt frame does not shift later stamps."""

    def __init__(self, fps: float):
        self.fps = fps
        self.last = -math.inf
        self.use_container = True

    def __call__(self, cap: Any, cv2: Any, index: int) -> float:
        stamp = index / self.fps
        if self.use_container:
            ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            if math.isfinite(ms) and ms / 1e3 > self.last:
                stamp = ms / 1e3
            else:
                self.use_container = False
        stamp = max(stamp, math.nextafter(self.last, math.inf)) if index else stamp
        self.last = stamp
        return stamp


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    try:
        import cv2

        from perception.baselines import ClassicalTracker
        from perception.checkpoint import SHIPPED_CHECKPOINT, load_model
        from perception.depth import (
            AttentionTargetPipeline,
            DepthAnythingEstimator,
            DepthEnvelope,
            MotionSetpoint,
        )
        from perception.errors import PerceptionError
        from perception.refine import TipRefinedTracker
        from perception.runtime import keep_freed_memory
        from perception.tracker import SurgLATTracker
    except ImportError as exc:
        raise InvalidValue(
            f"rcmctl perceive needs the perception extra (torch, opencv): {exc}; "
            "pip install 'rcmctl[perception]'"
        ) from exc
    keep_freed_memory()  # a streaming process: no per-frame page faults (perception.runtime)
    cap = cv2.VideoCapture(str(args.video))
    if not cap.isOpened():
        raise InvalidValue(f"--video: OpenCV cannot open {str(args.video)!r} as a video")
    fps = cap.get(cv2.CAP_PROP_FPS)
    fps = fps if np.isfinite(fps) and fps > 0 else 30.0
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    _check_picture(args, cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    tracker: Any
    if args.model == "classical":
        tracker = ClassicalTracker(picture=args.picture, color_order="bgr")
    else:
        checkpoint = args.checkpoint or SHIPPED_CHECKPOINT
        try:
            model = load_model(checkpoint)
        except (PerceptionError, RuntimeError, OSError) as exc:
            # RuntimeError: torch's load_state_dict on a checkpoint of another architecture
            raise InvalidValue(f"--checkpoint: cannot load {str(checkpoint)!r}: {exc}") from exc
    try:
        if args.model == "surglat":
            tracker = SurgLATTracker(model, color_order="bgr", picture=args.picture)
        elif args.model == "surglat-tips":
            tracker = TipRefinedTracker(model, color_order="bgr", picture=args.picture)
        pipeline = None
        if args.depth_weights is not None:
            pipeline = AttentionTargetPipeline(
                tracker,
                DepthAnythingEstimator(args.depth_weights),
                MotionSetpoint(DepthEnvelope(args.d_near, args.d_far)),
                min_score=args.min_score,
                depth_reference=args.depth_reference or "frame",
            )
    except PerceptionError as exc:
        raise InvalidValue(str(exc)) from exc

    sink = JsonLinesSink(args.out, "--out")
    annotated = contextlib.ExitStack()
    writer = None
    times: list[float] = []
    n_valid = n_low = skipped = index = n_restarts = 0
    no_picture: list[int] = []  # frames whose picture area was not found
    stamps = _Stamps(fps)
    limit = args.max_frames if args.max_frames is not None else None
    total = (
        min(x for x in (limit, declared or None) if x is not None) if (limit or declared) else None
    )
    progress = Progress(total, "perceive frames", every=max(1, (total or 1000) // 10))
    try:
        with sink, annotated, progress:
            while limit is None or index < limit:
                ok, frame = cap.read()
                if not ok:
                    # a corrupt frame inside the declared length: skip it, a few at most
                    if declared and index + skipped < declared and skipped < 8:
                        skipped += 1
                        continue
                    break
                if index == 0:
                    _check_picture(args, frame.shape[1], frame.shape[0])
                stamp = stamps(cap, cv2, index)
                t0 = time.perf_counter()
                try:
                    if pipeline is not None:
                        target = pipeline.step(frame, stamp)
                        out = pipeline.last
                        x, y, D, valid = target.x, target.y, target.D, target.valid
                    else:
                        out = tracker.step(frame)
                        x, y = out.center_px
                        D = None
                        valid = bool(out.score >= args.min_score and out.picture.contains(x, y))
                except PerceptionError as exc:
                    raise InvalidValue(f"frame {index} of {args.video}: {exc}") from exc
                times.append(time.perf_counter() - t0)
                n_restarts += int(index > 0 and out.frame_index == 0)
                if not out.picture.found:
                    if not no_picture or no_picture[-1] != index - 1:
                        print(
                            f"rcmctl: warning: frame {index}: no picture area found (the "
                            "frame is black or nearly so); results are for the full frame",
                            file=sys.stderr,
                        )
                    no_picture.append(index)
                line = {
                    "frame": index,
                    "stamp": stamp,
                    "x": float(x),
                    "y": float(y),
                    "D": None if D is None else float(D),
                    "valid": bool(valid),
                    "score": float(out.score),
                    "box_px": [float(v) for v in out.box_px],
                    **out.picture.to_json(),
                }
                sink.write(json.dumps(finite(line), allow_nan=False))
                n_valid += int(valid)
                n_low += int(out.score < args.min_score)
                if args.annotate is not None:
                    if writer is None:
                        writer = _open_annotation(cv2, args.annotate, fps, frame, annotated)
                    writer.write(_draw(frame, line))
                index += 1
                progress.update()
    except KeyboardInterrupt:
        cap.release()
        print(
            f"rcmctl: interrupted after {sink.count} frames; {sink.count} complete lines kept "
            f"in {args.out}" + (" (no annotated video written)" if args.annotate else ""),
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    except RcmctlError as exc:
        cap.release()
        raise InvalidValue(f"{exc} ({sink.count} frames written to {args.out})") from exc
    cap.release()
    if index == 0:
        raise InvalidValue(f"--video: {str(args.video)!r} has no readable frame")
    ms = 1e3 * np.asarray(times)
    summary = (
        f"perceive: {index} frames at {fps:g} fps from {args.video}; model {args.model}; "
        f"{n_valid} valid targets; "
        + (
            f"with depth (reference {pipeline.depth_reference}); "
            if pipeline is not None
            else "without depth; "
        )
        + f"picture {_describe_picture(args.picture, out.picture)}"
        + (f", {n_restarts} restarts (cuts, new picture area)" if n_restarts else "")
        + f"; per frame median {np.median(ms):.1f} ms, worst {np.max(ms):.1f} ms"
    )
    warnings = []
    if no_picture:
        warnings.append(
            f"no picture area found in {len(no_picture)} of {index} frames (first: frame "
            f"{no_picture[0]}): the video is black there; those results are for the full frame"
        )
    if declared and index + skipped < declared and limit is None:
        warnings.append(
            f"read {index} of the {declared} frames the container declares "
            f"({skipped} unreadable skipped): the video ends early or is corrupt"
        )
    elif skipped:
        warnings.append(f"{skipped} unreadable frames skipped")
    if n_low > index / 2:
        warnings.append(
            f"the score stayed below --min-score {args.min_score:g} on {n_low} of {index} "
            "frames: the model is not sure where the attention is (see docs/perception.md)"
        )
    if warnings:
        summary += "; warning: " + "; ".join(warnings)
        for w in warnings:
            print(f"rcmctl: warning: {w}", file=sys.stderr)
    print(summary)
    print(f"wrote {args.out}" + (f" and {args.annotate}" if args.annotate else ""))
    return 0


MIN_FRAME_SIDE = 16  # [px] smaller frames hold no picture to track (the model's input is 128)


def _check_picture(args: argparse.Namespace, width: float, height: float) -> None:
    """The frame must be at least MIN_FRAME_SIDE px each way, and a --picture rectangle
    must lie inside it (exit 2 naming them)."""
    if 0 < width < MIN_FRAME_SIDE or 0 < height < MIN_FRAME_SIDE:
        raise InvalidValue(
            f"--video {str(args.video)!r}: frames of {int(width)} x {int(height)} px; expected "
            f"at least {MIN_FRAME_SIDE} x {MIN_FRAME_SIDE} px (nothing to track in less)"
        )
    if not isinstance(args.picture, tuple) or not (width > 0 and height > 0):
        return  # no rectangle, or the container does not say: checked at the first frame
    x0, y0, x1, y1 = args.picture
    if x1 > width or y1 > height:
        raise InvalidValue(
            f"--picture {x0},{y0},{x1},{y1} lies outside the {int(width)} x {int(height)} frame "
            f"of {str(args.video)!r} (X1 <= {int(width)} and Y1 <= {int(height)} expected)"
        )


def _describe_picture(spec: object, area: Any) -> str:
    rect = ",".join(str(v) for v in area.rect)
    kind = "circle, " if area.circle is not None else ""
    mode = spec if isinstance(spec, str) else "fixed"
    return f"{rect} ({kind}{mode}" + ("" if area.found else ", not found") + ")"


def _open_annotation(
    cv2: Any, path: Path, fps: float, frame: np.ndarray, stack: contextlib.ExitStack
) -> Any:
    """An mp4v writer on a temporary file that replaces `path` when the stack closes."""
    tmp = stack.enter_context(atomic_output(path, "--annotate"))
    h, w = frame.shape[:2]
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise InvalidValue(
            f"--annotate {str(path)!r}: OpenCV cannot write a {w} x {h} mp4v video there"
        )
    stack.callback(writer.release)  # released before atomic_output checks and renames
    return writer
