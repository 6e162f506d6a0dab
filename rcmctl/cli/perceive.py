"""`rcmctl perceive`: run the SurgLAT perception adapter on a video and write the targets.

The video is read with OpenCV frame by frame, as a camera would deliver it; every frame
goes through the streaming tracker (and, with `--depth-weights`, the depth branch) and
yields one target line: pixel (x, y), depth error D = d_op - d_set (or null without a
depth model), validity, score, box and time stamp. Those are exactly the fields
`rcmctl.Target.from_perception` turns into a controller target, so the file can be
replayed into `LaparoscopeController.track`.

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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--video", required=True, type=Path, help="input video (any OpenCV format)")
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="SurgLAT checkpoint (default: the shipped synthetic-data checkpoint)",
    )
    p.add_argument(
        "--depth-weights",
        type=Path,
        default=None,
        help="local Depth Anything directory (config.json + weights); without it D is null",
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
    h, w = out.shape[:2]
    cv2.drawMarker(out, (w // 2, h // 2), (255, 255, 255), cv2.MARKER_CROSS, 16, 1)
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
    """Frame stamps [s] from the container's timestamps, or from frame indices / fps where
    the container has none (a dropped or corrupt frame then does not shift later stamps)."""

    def __init__(self, fps: float):
        self.fps = fps
        self.last = -math.inf
        self.use_container = True

    def __call__(self, cap: Any, cv2: Any, index: int) -> float:
        if self.use_container:
            ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            if math.isfinite(ms) and ms / 1e3 > self.last:
                self.last = ms / 1e3
                return self.last
            if index > 0 or not (math.isfinite(ms) and ms == 0.0):
                self.use_container = False  # not increasing: the container's stamps are unusable
            else:
                self.last = 0.0
                return 0.0
        return index / self.fps


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    try:
        import cv2

        from perception.checkpoint import SHIPPED_CHECKPOINT, load_model
        from perception.depth import (
            AttentionTargetPipeline,
            DepthAnythingEstimator,
            DepthEnvelope,
            MotionSetpoint,
        )
        from perception.errors import PerceptionError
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
    checkpoint = args.checkpoint or SHIPPED_CHECKPOINT
    try:
        model = load_model(checkpoint)
    except (PerceptionError, RuntimeError, OSError) as exc:
        # RuntimeError: torch's load_state_dict on a checkpoint of another architecture
        raise InvalidValue(f"--checkpoint: cannot load {str(checkpoint)!r}: {exc}") from exc
    try:
        tracker = SurgLATTracker(model, color_order="bgr")
        pipeline = None
        if args.depth_weights is not None:
            pipeline = AttentionTargetPipeline(
                tracker,
                DepthAnythingEstimator(args.depth_weights),
                MotionSetpoint(DepthEnvelope(args.d_near, args.d_far)),
                min_score=args.min_score,
            )
    except PerceptionError as exc:
        raise InvalidValue(str(exc)) from exc

    sink = JsonLinesSink(args.out, "--out")
    annotated = contextlib.ExitStack()
    writer = None
    times: list[float] = []
    n_valid = n_low = skipped = index = 0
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
                        h, w = frame.shape[:2]
                        valid = bool(out.score >= args.min_score and 0 <= x < w and 0 <= y < h)
                except PerceptionError as exc:
                    raise InvalidValue(f"frame {index} of {args.video}: {exc}") from exc
                times.append(time.perf_counter() - t0)
                line = {
                    "frame": index,
                    "stamp": stamp,
                    "x": float(x),
                    "y": float(y),
                    "D": None if D is None else float(D),
                    "valid": bool(valid),
                    "score": float(out.score),
                    "box_px": [float(v) for v in out.box_px],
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
        f"perceive: {index} frames at {fps:g} fps from {args.video}; {n_valid} valid targets; "
        f"{'with' if pipeline is not None else 'without'} depth; per frame median "
        f"{np.median(ms):.1f} ms, worst {np.max(ms):.1f} ms"
    )
    warnings = []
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
