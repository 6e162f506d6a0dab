"""Evaluate checkpoints and baselines on a SurgAtt-format split; print a paper-style table.

Protocol: every video is streamed from its first frame with a fresh state. Tracking
baselines are initialised with the ground-truth box of the first frame, so, for every
method alike, metrics are computed on the frames after the first that have a label.
A missing prediction counts as a failure (see perception.metrics). MCE is in pixels of
the data set's own frames (the resolution is printed with the table). FPS is frames /
wall time of the method's step() on this machine (frame decoding excluded). `picture`
("full" by default, "auto" for recordings with black borders) is the trackers' picture
option; the classical baseline and the checkpoints use it, the centre box and TrackerMIL
see the whole frame.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from perception.baselines import CenterBoxBaseline, ClassicalBaseline, MILBaseline
from perception.checkpoint import load_model
from perception.data.surgatt import SurgAttDataset
from perception.errors import DatasetError, InvalidConfig
from perception.metrics import (
    box_iou,
    center_error,
    mean_average_precision,
    nce_curve,
    temporal_instability,
    trajectory_smoothness,
)
from perception.refine import TipRefinedTracker
from perception.tracker import SurgLATTracker

BASELINES = ("center", "mil", "classical")


def _mean_train_size(root: str | Path) -> tuple[float, float]:
    """Mean normalised GT (w, h) of the train split (for the centre box); 0.25 if none."""
    try:
        ds = SurgAttDataset(root, "train")
    except DatasetError:  # no train split next to the evaluated one
        return 0.25, 0.25
    sizes = [f.box[2:] for v in ds.videos for f in v.frames if f.box is not None]
    return (
        (float(np.mean([s[0] for s in sizes])), float(np.mean([s[1] for s in sizes])))
        if sizes
        else (0.25, 0.25)
    )


class _ModelRunner:
    def __init__(self, path: str, picture: object = "full", tips: bool = False):
        model = load_model(path)
        self.tracker: SurgLATTracker | TipRefinedTracker
        if tips:
            self.tracker = TipRefinedTracker(model, color_order="bgr", picture=picture)
        else:
            self.tracker = SurgLATTracker(model, color_order="bgr", picture=picture)

    def reset(self, frame: np.ndarray, init_box_px: np.ndarray) -> None:
        del frame, init_box_px  # SurgLAT needs no initial box
        self.tracker.reset()

    def step(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        out = self.tracker.step(frame)
        return np.array(out.box_px), out.score


def _run(
    method: Any,
    videos: list[tuple[list[np.ndarray], np.ndarray]],
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    boxes, scores, gts, diags, per_video = [], [], [], [], []
    frames_timed, seconds = 0, 0.0
    for k, (frames, gt) in enumerate(videos):
        if progress is not None:
            progress(k)
        h, w = frames[0].shape[:2]
        diag = float(np.hypot(w, h))
        first = int(np.flatnonzero(np.isfinite(gt[:, 0]))[0])
        method.reset(frames[first], gt[first])
        vb, vs = [], []
        for t, frame in enumerate(frames):
            if t < first:
                vb.append(np.full(4, np.nan))
                vs.append(np.nan)
                continue
            if t == first and isinstance(method, MILBaseline):
                vb.append(gt[first].copy())  # its initialisation; not scored
                vs.append(1.0)
                continue
            t0 = time.perf_counter()
            b, s = method.step(frame)
            seconds += time.perf_counter() - t0
            frames_timed += 1
            vb.append(b)
            vs.append(s)
        vb_arr, vs_arr = np.array(vb), np.array(vs)
        keep = np.isfinite(gt[:, 0])
        keep[: first + 1] = False
        boxes.append(vb_arr[keep])
        scores.append(vs_arr[keep])
        gts.append(gt[keep])
        diags.append(diag)
        per_video.append((vb_arr[keep], gt[keep], diag))
    pred = np.concatenate(boxes)
    gt_all = np.concatenate(gts)
    score = np.concatenate(scores)
    iou = box_iou(pred, gt_all)
    ctr_p = lambda b: (b[:, :2] + b[:, 2:]) / 2.0  # noqa: E731
    errs = [center_error(ctr_p(p), ctr_p(g), d) for p, g, d in per_video]
    res: dict[str, Any] = {
        "frames": len(iou),
        "iou": float(iou.mean()),
        "mce_px": float(np.concatenate(errs).mean()),
        **mean_average_precision(pred, gt_all, score),
        "nce_curve": [float(v) for v in nce_curve(errs, diags)],
        "instability": float(
            np.nanmean([temporal_instability(ctr_p(p), ctr_p(g), d) for p, g, d in per_video])
        ),
        "smoothness": float(
            np.nanmean([trajectory_smoothness(ctr_p(p), d) for p, g, d in per_video])
        ),
        "missing": int((~np.isfinite(pred[:, 0])).sum()),
        "fps": frames_timed / seconds if seconds > 0 else float("nan"),
    }
    res["nce"] = float(np.nanmean(res["nce_curve"]))
    return res


def evaluate_split(
    root: str | Path,
    split: str,
    models: dict[str, str],
    baselines: list[str],
    max_videos: int | None = None,
    threads: int | None = None,
    picture: object = "full",
    tips: bool = False,
) -> dict[str, Any]:
    """Run every model checkpoint and baseline on the split; returns metrics per method.
    With `tips`, each checkpoint runs a second time as a `TipRefinedTracker` ("NAME +
    tips")."""
    if max_videos is not None and not (isinstance(max_videos, int) and max_videos >= 0):
        raise InvalidConfig("max_videos", max_videos, "an integer >= 0, or None for all")
    unknown = [b for b in baselines if b not in BASELINES]
    if unknown:
        raise InvalidConfig("baselines", unknown, f"a subset of {BASELINES}")
    if threads:
        torch.set_num_threads(threads)
    ds = SurgAttDataset(root, split)
    videos = []
    for record in ds.videos[: max_videos or None]:
        frames, record = ds.load_video(record)
        if not frames:
            continue
        h, w = frames[0].shape[:2]
        gt = np.full((len(frames), 4), np.nan)
        for t, f in enumerate(record.frames):
            if f.box is not None:
                cx, cy, bw, bh = f.box
                gt[t] = [(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h]
        if np.isfinite(gt[:, 0]).sum() >= 2:
            videos.append((frames, gt))
    if not videos:
        raise DatasetError(
            f"no video of split {split!r} in {str(root)!r} has two labelled frames to score"
        )
    methods: dict[str, Any] = {}
    if "center" in baselines:
        methods["Fixed centre box"] = CenterBoxBaseline(*_mean_train_size(root))
    if "mil" in baselines:
        methods["OpenCV TrackerMIL (GT init)"] = MILBaseline()
    if "classical" in baselines:
        methods["Classical (instrument tips)"] = ClassicalBaseline(picture)
    for name, path in models.items():
        methods[name] = _ModelRunner(path, picture)
        if tips:
            methods[f"{name} + tips"] = _ModelRunner(path, picture, tips=True)
    shape = videos[0][0][0].shape
    results: dict[str, Any] = {
        "_meta": {"split": split, "videos": len(videos), "resolution": f"{shape[1]}x{shape[0]}"}
    }
    t0 = time.perf_counter()
    for i, (name, method) in enumerate(methods.items()):

        def say(k: int, name: str = name, i: int = i) -> None:
            # progress on stderr, one line per video (the table goes to stdout at the end)
            print(
                f"evaluate: method {i + 1}/{len(methods)} {name}: video {k + 1}/{len(videos)} "
                f"({time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )

        results[name] = _run(method, videos, say)
    return results


def format_table(results: dict[str, Any], root: str | Path, split: str) -> str:
    meta = results["_meta"]
    head = (
        f"{'Model':<34} | {'IoU↑':>6} | {'MCE↓ px':>8} | {'mAP@.5↑':>7} | {'mAP@.75↑':>8} | "
        f"{'mAP@.5:.95↑':>11} | {'NCE↓':>6} | {'Instab.↓':>8} | {'FPS↑':>7}"
    )
    scored = next(r["frames"] for k, r in results.items() if k != "_meta")
    lines = [
        f"{root} split={split}: {meta['videos']} videos, {scored} scored frames, "
        f"MCE in pixels at {meta['resolution']}",
        head,
        "-" * len(head),
    ]
    for name, r in results.items():
        if name == "_meta":
            continue
        lines.append(
            f"{name:<34} | {r['iou']:6.3f} | {r['mce_px']:8.2f} | {r['map50']:7.3f} | "
            f"{r['map75']:8.3f} | {r['map50_95']:11.3f} | {r['nce']:6.3f} | "
            f"{r['instability']:8.4f} | {r['fps']:7.1f}"
        )
    lines.append("")
    lines.append("NCE over normalised video progress (10 bins, 0-10 % ... 90-100 %):")
    for name, r in results.items():
        if name != "_meta":
            lines.append(f"{name:<34} | " + " ".join(f"{v:.3f}" for v in r["nce_curve"]))
    return "\n".join(lines)
