"""`rcmctl sim-dataset`: rendered closed-loop episodes as SurgLAT training data (SurgAtt layout)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rcmctl.cli._types import int_at_least, positive_float, render_size


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="dataset root (images/, labels/)")
    p.add_argument("--problem", default="panda", help="problem TOML file or bundled name")
    p.add_argument("--videos", type=int_at_least(0), required=True, help="training videos")
    p.add_argument(
        "--seed", type=int_at_least(0), default=1000, help="seed of the first training video"
    )
    p.add_argument("--val-videos", type=int_at_least(0), default=0, help="held-out videos")
    p.add_argument(
        "--val-seed", type=int_at_least(0), default=900, help="seed of the first held-out video"
    )
    p.add_argument("--frames", type=int_at_least(2), default=200, help="frames per video")
    p.add_argument("--size", type=render_size, default=(320, 240), metavar="WxH")
    p.add_argument("--camera-rate", type=positive_float, default=30.0, help="frames per second")


def run(args: argparse.Namespace) -> int:
    from rcmctl._io import check_writable, staged_folder, write_text_atomic
    from rcmctl._progress import Progress
    from rcmctl.errors import InvalidValue
    from rcmctl.problem import Problem
    from rcmctl.sim.dataset import write_dataset

    if args.out.exists() and not args.out.is_dir():
        raise InvalidValue(f"--out {str(args.out)!r} is an existing file; expected a folder")
    if (args.out / "images").exists() and any((args.out / "images").iterdir()):
        raise InvalidValue(f"--out {str(args.out)!r} already holds a dataset; give a new folder")
    check_writable("--out", args.out / "videos.json")
    problem = Problem.load(args.problem)
    # the dataset is written to a temporary folder, moved into --out once complete: a run
    # that fails or is interrupted leaves --out as it was (no partial dataset that the
    # next run would refuse as "already holds a dataset")
    with (
        staged_folder(args.out, "--out") as staging,
        Progress(args.videos + args.val_videos, "sim-dataset videos") as bar,
    ):
        records = write_dataset(
            staging,
            problem,
            videos=args.videos,
            seed=args.seed,
            val_videos=args.val_videos,
            val_seed=args.val_seed,
            frames=args.frames,
            size=args.size,
            camera_rate=args.camera_rate,
            progress=lambda r: bar.update(1, f"{r['video']} {r['scenario']}"),
        )
        write_text_atomic(staging / "videos.json", json.dumps(records, indent=2) + "\n", "--out")
    frames = sum(r["frames"] for r in records)
    boxes = sum(r["boxes"] for r in records)
    print(f"wrote {len(records)} videos, {frames} frames ({boxes} with a box) to {args.out}")
    return 0
