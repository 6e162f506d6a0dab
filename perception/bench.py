"""Benchmarks: `python -m perception.bench [--long-frames N] [--threads T] [--paper-e2e]`.

1. SurgLAT heads (everything after the encoder) at the paper configuration (32 x 32 grid,
   C = 256, 16 evidence / 4 state tokens, caches 16 / 64), batch 1, random encoder tokens:
   median and worst ms per frame, and the per-frame time around frame 10 and frame N
   (default 5,000) of one uninterrupted stream (bounded caches: the ratio should be ~1).
2. End-to-end FPS of the shipped checkpoint (CNN encoder + heads) through SurgLATTracker on
   synthetic frames at the data set's resolution (letterbox and colour conversion included).
3. With --paper-e2e: end-to-end FPS of the paper configuration with a random-initialised
   DINOv3 ViT-B/16 (12 layers, 768 wide, 4 registers) at 512 x 512, on --device.
4. With --decode (instead of 1-3): `train --stream`'s frame decoding, a clip of 32
   1920 x 1080 JPEG frames (quality 90, written to a temporary folder) read and
   letterboxed into 512 x 512 inputs by `StreamedFrames` with 1, 2, ... --decode-threads
   threads, the settings interleaved over --decode-rounds rounds: median and worst ms per
   clip and frames per second.

The heads are timed twice in one process: with glibc's default malloc settings, then
after `perception.runtime.keep_freed_memory()` (what `python -m perception` and `rcmctl
perceive` do at start); items 2 and 3 run after it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from perception.config import SurgLATConfig
from perception.model import SurgLATHeads
from perception.runtime import keep_freed_memory


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time_stream(step: Callable[[], None], frames: int, device: torch.device) -> list[float]:
    out = []
    for _ in range(frames):
        t0 = time.perf_counter()
        step()
        _sync(device)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def bench_heads(long_frames: int, device: torch.device) -> dict[str, float]:
    torch.manual_seed(0)
    cfg = SurgLATConfig()
    heads = SurgLATHeads(cfg).to(device).eval()
    tokens = torch.randn(1, cfg.grid * cfg.grid, cfg.embed_dim, device=device)
    state = heads.init_state(1, device)

    def step() -> None:
        nonlocal state
        _, state = heads.step(tokens, state)

    with torch.inference_mode():
        ms = _time_stream(step, long_frames + 20, device)
    steady = ms[cfg.long_cache + 10 :]  # after both caches are full
    early = statistics.median(ms[10:30])
    late = statistics.median(ms[long_frames : long_frames + 20])
    return {
        "median_ms": statistics.median(steady),
        "worst_ms": max(steady),
        "p99_ms": float(np.percentile(steady, 99)),
        "frame10_ms": early,
        f"frame{long_frames}_ms": late,
        "late_over_early": late / early,
    }


def bench_shipped(frames: int) -> dict[str, float]:
    from perception.checkpoint import SHIPPED_CHECKPOINT, load_model
    from perception.data.synthetic import SyntheticConfig, render_video
    from perception.tracker import SurgLATTracker

    video = render_video(12345, SyntheticConfig(frames_min=frames, frames_max=frames))
    tracker = SurgLATTracker(load_model(SHIPPED_CHECKPOINT))
    for f in video.frames[:10]:
        tracker.step(f)
    tracker.reset()
    it = iter(video.frames)
    ms = _time_stream(lambda: tracker.step(next(it)), frames, torch.device("cpu"))
    h, w = video.frames.shape[1:3]
    return {
        "input": tracker.input_size,
        "frame": f"{w}x{h}",
        "median_ms": statistics.median(ms),
        "worst_ms": max(ms[10:]),
        "fps": 1e3 / statistics.median(ms),
    }


def bench_paper_e2e(frames: int, device: torch.device) -> dict[str, float]:
    from transformers import DINOv3ViTConfig, DINOv3ViTModel

    from perception.backbones import DINOv3Encoder

    torch.manual_seed(0)
    dcfg = DINOv3ViTConfig(
        hidden_size=768,
        intermediate_size=3072,
        num_hidden_layers=12,
        num_attention_heads=12,
        patch_size=16,
        num_register_tokens=4,
    )
    # random init: timing only (no weights can be downloaded here)
    encoder = DINOv3Encoder.from_model(DINOv3ViTModel(dcfg), input_size=512).to(device)
    heads = SurgLATHeads(SurgLATConfig()).to(device).eval()
    image = torch.rand(1, 3, 512, 512, device=device)
    state = heads.init_state(1, device)

    def step() -> None:
        nonlocal state
        _, state = heads.step(encoder.encode(image), state)

    with torch.inference_mode():
        _time_stream(step, 3, device)
        ms = _time_stream(step, frames, device)
    return {"median_ms": statistics.median(ms), "fps": 1e3 / statistics.median(ms)}


def bench_decode(max_threads: int, rounds: int) -> dict[int, list[float]]:
    """Seconds per 32-frame clip for 1 .. max_threads decoding threads (item 4)."""
    import tempfile
    from pathlib import Path

    import cv2

    from perception.data.arrays import StreamedFrames
    from perception.geometry import Letterbox

    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, (1080, 1920, 3), dtype=np.uint8)
    base = cv2.GaussianBlur(noise, (0, 0), 3)  # texture a JPEG encoder has to work on
    times: dict[int, list[float]] = {n: [] for n in range(1, max_threads + 1)}
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for i in range(32):
            path = Path(tmp) / f"frame_{i:04d}.jpg"
            cv2.imwrite(str(path), np.roll(base, 7 * i, axis=1), [cv2.IMWRITE_JPEG_QUALITY, 90])
            paths.append(path)
        box = Letterbox(1080, 1920, 512)
        clip = np.arange(32)
        StreamedFrames(paths, 1080, 1920, box)[clip]  # warm the page cache and OpenCV
        for _ in range(rounds):
            for n in times:
                frames = StreamedFrames(paths, 1080, 1920, box, n)
                t0 = time.perf_counter()
                frames[clip]
                times[n].append(time.perf_counter() - t0)
    return times


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m perception.bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--long-frames", type=int, default=5000)
    p.add_argument("--shipped-frames", type=int, default=300)
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = default)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--paper-e2e", action="store_true")
    p.add_argument("--paper-frames", type=int, default=20)
    p.add_argument("--decode", action="store_true", help="only item 4: frame decoding")
    p.add_argument("--decode-threads", type=int, default=4)
    p.add_argument("--decode-rounds", type=int, default=10)
    args = p.parse_args(argv)
    least = {  # each statistic needs frames: the heads' steady state starts after both caches
        "--long-frames": (args.long_frames, SurgLATConfig().long_cache + 36),
        "--shipped-frames": (args.shipped_frames, 20),  # the worst case skips 10 warm-up
        "--paper-frames": (args.paper_frames, 1),
        "--threads": (args.threads, 0),
        "--decode-threads": (args.decode_threads, 1),
        "--decode-rounds": (args.decode_rounds, 1),
    }
    for flag, (value, low) in least.items():
        if value < low:
            print(f"perception.bench: error: {flag} {value}: expected an integer >= {low}",
                  file=sys.stderr)  # fmt: skip
            return 2
    if args.decode:
        print("a clip of 32 frames 1920x1080 JPEG -> 512x512 inputs, per setting:")
        times = bench_decode(args.decode_threads, args.decode_rounds)
        one = statistics.median(times[1])
        for n, ts in times.items():
            med = statistics.median(ts)
            print(
                f"  loader threads {n}: median {med * 1e3:7.1f} ms, worst {max(ts) * 1e3:7.1f} "
                f"ms, {32 / med:6.1f} frames/s, x{one / med:.2f} of 1 thread"
            )
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        device = torch.device(args.device)
    except RuntimeError as exc:
        print(f"perception.bench: error: --device {args.device!r}: {exc}", file=sys.stderr)
        return 2
    if device.type == "cuda" and not torch.cuda.is_available():
        print(
            f"perception.bench: error: --device {args.device!r}: this torch build "
            f"({torch.__version__}) has no CUDA; install a CUDA build of torch "
            "(README: make test TORCH=... TORCH_INDEX=...) or use --device cpu",
            file=sys.stderr,
        )
        return 2
    print(f"torch {torch.__version__}, device {device}, threads {torch.get_num_threads()}")
    for tuned in (False, True):
        if tuned and not keep_freed_memory():
            print("(no glibc mallopt here: the heads are not re-timed)")
            break
        r = bench_heads(args.long_frames, device)
        malloc = "glibc keeping freed memory" if tuned else "default malloc settings"
        print(f"SurgLAT heads, paper config (32x32 grid, C=256), batch 1, {malloc}:")
        print(
            f"  median {r['median_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms, "
            f"worst {r['worst_ms']:.2f} ms"
        )
        print(
            f"  frame 10: {r['frame10_ms']:.2f} ms, frame {args.long_frames}: "
            f"{r[f'frame{args.long_frames}_ms']:.2f} ms, ratio {r['late_over_early']:.3f}"
        )
    s = bench_shipped(args.shipped_frames)
    print(f"Shipped checkpoint end to end (input {s['input']}, frames {s['frame']}, CPU):")
    print(f"  median {s['median_ms']:.2f} ms, worst {s['worst_ms']:.2f} ms, {s['fps']:.1f} FPS")
    if args.paper_e2e:
        e = bench_paper_e2e(args.paper_frames, device)
        print(f"Paper config end to end (random-init DINOv3 ViT-B/16 at 512, {device}):")
        print(f"  median {e['median_ms']:.1f} ms, {e['fps']:.2f} FPS")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
