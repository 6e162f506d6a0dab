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
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from rcmctl._json import finite
from rcmctl.errors import InvalidValue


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
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument(
        "--min-score", type=float, default=0.05, help="heatmap peak below which a target is invalid"
    )
    p.add_argument("--d-near", type=float, default=0.3, help="depth envelope, near end")
    p.add_argument("--d-far", type=float, default=0.7, help="depth envelope, far end")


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


def run(args: argparse.Namespace) -> int:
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
    if args.max_frames is not None and args.max_frames < 1:
        raise InvalidValue(f"--max-frames must be >= 1, got {args.max_frames}")
    if not args.video.is_file():
        raise InvalidValue(f"--video: no such file {str(args.video)!r}")
    cap = cv2.VideoCapture(str(args.video))
    if not cap.isOpened():
        raise InvalidValue(f"--video: OpenCV cannot open {str(args.video)!r} as a video")
    fps = cap.get(cv2.CAP_PROP_FPS)
    fps = fps if np.isfinite(fps) and fps > 0 else 30.0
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

    args.out.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    times: list[float] = []
    n_valid = 0
    index = 0
    with args.out.open("w") as sink:
        while args.max_frames is None or index < args.max_frames:
            ok, frame = cap.read()
            if not ok:
                break
            stamp = index / fps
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
            sink.write(json.dumps(finite(line), allow_nan=False) + "\n")
            n_valid += int(valid)
            if args.annotate is not None:
                if writer is None:
                    args.annotate.parent.mkdir(parents=True, exist_ok=True)
                    h, w = frame.shape[:2]
                    writer = cv2.VideoWriter(
                        str(args.annotate), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h)
                    )
                writer.write(_draw(frame, line))
            index += 1
    cap.release()
    if writer is not None:
        writer.release()
    if index == 0:
        raise InvalidValue(f"--video: {str(args.video)!r} has no readable frame")
    ms = 1e3 * np.asarray(times)
    print(
        f"perceive: {index} frames at {fps:g} fps from {args.video}; {n_valid} valid targets; "
        f"{'with' if pipeline is not None else 'without'} depth; per frame median "
        f"{np.median(ms):.1f} ms, worst {np.max(ms):.1f} ms"
    )
    print(f"wrote {args.out}" + (f" and {args.annotate}" if args.annotate else ""))
    return 0
