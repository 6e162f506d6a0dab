"""`python -m perception {generate,train,evaluate}`."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from perception.config import CENTER_DECODINGS, LossWeights, SurgLATConfig
from perception.errors import PerceptionError
from perception.runtime import keep_freed_memory


def _add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="write a synthetic data set in the SurgAtt-1.16M layout")
    p.add_argument("--out", required=True, help="data set root (images/ and labels/ are created)")
    p.add_argument("--train-videos", type=int, default=24)
    p.add_argument("--val-videos", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--frames-min", type=int, default=160)
    p.add_argument("--frames-max", type=int, default=260)


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="two-stage SurgLAT training (paper defaults, overridable)")
    p.add_argument("--data", required=True, help="SurgAtt-format data set root")
    p.add_argument("--out", required=True, help="run directory (train.log, last.pt, model.pt)")
    p.add_argument("--split", default="train")
    p.add_argument("--max-videos", type=int, default=0)
    p.add_argument("--encoder", choices=("cnn", "dinov3"), default="dinov3")
    p.add_argument(
        "--dinov3-dir", default="", help="local DINOv3 directory (config.json + weights)"
    )
    p.add_argument("--input-size", type=int, default=512)
    p.add_argument("--cnn-embed-dim", type=int, default=64)
    p.add_argument("--cnn-depth", type=int, default=3)
    p.add_argument("--cnn-width", type=int, default=16)
    p.add_argument("--hidden-dim", type=int, default=256)
    p.add_argument("--num-heads", type=int, default=8)
    p.add_argument("--heatmap-size", type=int, default=32)
    p.add_argument("--center-decoding", choices=CENTER_DECODINGS, default="axis")
    p.add_argument("--no-prior", action="store_true")
    p.add_argument("--no-short-memory", action="store_true")
    p.add_argument("--no-long-memory", action="store_true")
    p.add_argument("--ablation", choices=("none", "no-prior-no-memory"), default="none")
    p.add_argument("--stage1-epochs", type=int, default=5)
    p.add_argument("--stage2-epochs", type=int, default=5)
    p.add_argument("--clip-len", type=int, default=32)
    p.add_argument("--seg-len", type=int, default=64)
    p.add_argument("--lr1", type=float, default=2e-5)
    p.add_argument("--lr2", type=float, default=1e-5)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--stage1-max-steps", type=int, default=0)
    p.add_argument("--stage2-max-steps", type=int, default=0)
    p.add_argument("--w-hm", type=float, default=1.0)
    p.add_argument("--w-center", type=float, default=1.0)
    p.add_argument("--w-scale", type=float, default=1.0)
    p.add_argument("--w-temp", type=float, default=1.0)
    p.add_argument("--no-cache-tokens", action="store_true")
    p.add_argument("--no-flip", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=50)
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="metrics table of checkpoints and baselines on a split")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="a model to evaluate (repeatable); PATH alone uses its file stem as name",
    )
    p.add_argument(
        "--baselines",
        default="center,mil",
        help="comma list of: center (fixed centre box), mil (OpenCV TrackerMIL); '' for none",
    )
    p.add_argument("--max-videos", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", default="", help="also write the results to this JSON file")


def _train(args: argparse.Namespace) -> None:
    import torch.distributed as dist

    from perception.train import STAGE1, STAGE2, TrainConfig, train

    if args.encoder == "cnn":
        encoder = {
            "type": "cnn",
            "input_size": args.input_size,
            "embed_dim": args.cnn_embed_dim,
            "depth": args.cnn_depth,
            "width": args.cnn_width,
        }
        grid, embed = args.input_size // 2**args.cnn_depth, args.cnn_embed_dim
    else:
        from transformers import DINOv3ViTConfig

        from perception.errors import WeightsNotFound

        cfg_file = Path(args.dinov3_dir) / "config.json"
        if not cfg_file.is_file():
            raise WeightsNotFound(args.dinov3_dir, f"{cfg_file} (pass --dinov3-dir)")
        dcfg = DINOv3ViTConfig.from_pretrained(args.dinov3_dir, local_files_only=True)
        encoder = {"type": "dinov3", "weights_dir": args.dinov3_dir, "input_size": args.input_size}
        grid, embed = args.input_size // dcfg.patch_size, dcfg.hidden_size
    model = SurgLATConfig(
        input_size=args.input_size,
        grid=grid,
        embed_dim=embed,
        hidden_dim=args.hidden_dim,
        num_heads=args.num_heads,
        heatmap_size=args.heatmap_size,
        center_decoding=args.center_decoding,
        use_prior=not args.no_prior,
        use_short_memory=not args.no_short_memory,
        use_long_memory=not args.no_long_memory,
    )
    if args.ablation == "no-prior-no-memory":
        model = replace(
            model,
            use_prior=False,
            use_short_memory=False,
            use_long_memory=False,
            recurrent_state=False,
        )
    cfg = TrainConfig(
        data_root=args.data,
        out_dir=args.out,
        model=model,
        encoder=encoder,
        loss=LossWeights(hm=args.w_hm, center=args.w_center, scale=args.w_scale, temp=args.w_temp),
        stage1=replace(
            STAGE1,
            epochs=args.stage1_epochs,
            seq_len=args.clip_len,
            lr=args.lr1,
            weight_decay=args.weight_decay,
            batch_size=args.batch_size,
            max_steps=args.stage1_max_steps,
        ),
        stage2=replace(
            STAGE2,
            epochs=args.stage2_epochs,
            seq_len=args.seg_len,
            lr=args.lr2,
            weight_decay=args.weight_decay,
            batch_size=args.batch_size,
            max_steps=args.stage2_max_steps,
        ),
        seed=args.seed,
        split=args.split,
        max_videos=args.max_videos,
        cache_tokens=not args.no_cache_tokens,
        flip=not args.no_flip,
        checkpoint_every=args.checkpoint_every,
        num_threads=args.threads,
    )
    distributed = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    if distributed and not dist.is_initialized():
        import torch

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    try:
        path = train(cfg, resume=args.resume)
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"model written to {path}")


def _evaluate(args: argparse.Namespace) -> None:
    from perception.evaluate import evaluate_split, format_table

    models = {}
    for item in args.checkpoint:
        name, _, path = item.rpartition("=")
        models[name or Path(path).stem] = path
    baselines = [b for b in args.baselines.split(",") if b]
    results = evaluate_split(
        args.data, args.split, models, baselines, args.max_videos or None, args.threads or None
    )
    print(format_table(results, args.data, args.split))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m perception", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_generate(sub)
    _add_train(sub)
    _add_evaluate(sub)
    args = parser.parse_args(argv)
    keep_freed_memory()  # per-frame temporaries stay mapped (perception.runtime)
    try:
        if args.command == "generate":
            from perception.data.synthetic import SyntheticConfig, write_split

            cfg = SyntheticConfig(
                width=args.width,
                height=args.height,
                frames_min=args.frames_min,
                frames_max=args.frames_max,
            )
            for split, n in (("train", args.train_videos), ("val", args.val_videos)):
                if n > 0:
                    names = write_split(args.out, split, n, args.seed, cfg)
                    print(f"{split}: {len(names)} videos -> {Path(args.out) / 'images' / split}")
        elif args.command == "train":
            _train(args)
        else:
            _evaluate(args)
    except PerceptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
