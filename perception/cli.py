"""`python -m perception {generate,train,evaluate}`.

The flags of `train` (and the data flags of `generate`) are generated from the config
dataclasses (`perception.config`, `perception.data.synthetic.SyntheticConfig`): names,
types, defaults and help all come from the fields. A training config is resolved as

    defaults  <  --config FILE (or, with --resume, the config stored in OUT/last.pt; or,
                 with --init-from CKPT, the config of CKPT's run but its data and out)  <  flags

then `--ablation` is applied and the model's input size, grid and width are taken from the
encoder. The run writes the result to OUT/config.json, so `--config OUT/config.json`
replays it and further flags override single fields.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from perception._files import replace_file
from perception.config import SurgLATConfig, TrainConfig
from perception.data.synthetic import GENERATOR_VERSIONS, SyntheticConfig
from perception.errors import ConfigFileError, InvalidConfig, PerceptionError
from perception.flags import ConfigFlag, add_config_flags, apply_flags, missing_flags
from perception.runtime import keep_freed_memory

ABLATIONS = ("none", "no-prior-no-memory")


@dataclass(frozen=True)
class _Parsers:
    """The parser, the train subparser and the generated flags of both config commands."""

    main: argparse.ArgumentParser
    train: argparse.ArgumentParser
    train_flags: list[ConfigFlag]
    generate_flags: list[ConfigFlag]


def _add_generate(sub: argparse._SubParsersAction) -> list[ConfigFlag]:
    p = sub.add_parser("generate", help="write a synthetic data set in the SurgAtt-1.16M layout")
    p.add_argument("--out", default="", help="data set root (images/ and labels/ are created)")
    p.add_argument(
        "--train-videos",
        type=int,
        default=24,
        help="videos of the train split (default: %(default)s)",
    )
    p.add_argument(
        "--val-videos", type=int, default=6, help="videos of the val split (default: %(default)s)"
    )
    p.add_argument(
        "--unseen-videos",
        type=int,
        default=0,
        help="videos of the 'unseen' split, written with the held-out factor ranges "
        "(synthetic_v2.UNSEEN_RANGES; generator version 2 only) (default: %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0, help="generator seed (default: %(default)s)")
    p.add_argument(
        "--generator-version",
        type=int,
        choices=GENERATOR_VERSIONS,
        default=None,
        help="1: the generator of the earlier tables (reproduced bit for bit); 2: robotic-"
        f"surgery appearance factors (default: {GENERATOR_VERSIONS[-1]})",
    )
    p.add_argument(
        "--examples",
        default="",
        metavar="DIR",
        help="instead of a data set, write one example image per appearance factor of "
        "version 2 to DIR (the pictures of docs/perception.md)",
    )
    return add_config_flags(p, SyntheticConfig)


def _add_train(sub: argparse._SubParsersAction) -> tuple[argparse.ArgumentParser, list[ConfigFlag]]:
    p = sub.add_parser(
        "train",
        help="two-stage SurgLAT training (paper defaults, overridable)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config",
        default="",
        help="JSON of TrainConfig fields to start from (e.g. a run's config.json); "
        "missing fields take their defaults, flags override",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/last.pt; its stored config is the base (unless --config), "
        "and a config that differs from it is refused",
    )
    p.add_argument(
        "--ablation",
        choices=ABLATIONS,
        default="none",
        help="no-prior-no-memory: SurgLATConfig.no_prior_no_memory (the paper's first "
        "ablation row: prior, both caches and the recurrent state off)",
    )
    return p, add_config_flags(p, TrainConfig)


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
        default="center,mil,classical",
        help="comma list of: center (fixed centre box), mil (OpenCV TrackerMIL), classical "
        "(zero-weights instrument-tip tracker); '' for none (default: %(default)s)",
    )
    p.add_argument(
        "--picture",
        choices=("full", "auto"),
        default="full",
        help="picture area the checkpoints and the classical baseline run on: the full frame, "
        "or auto-detected inside black borders (default: %(default)s)",
    )
    p.add_argument(
        "--tips",
        action="store_true",
        help="also run each checkpoint with its centre refined onto instrument tips "
        "(perception.refine.TipRefinedTracker; rows 'NAME + tips')",
    )
    p.add_argument("--max-videos", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", default="", help="also write the results to this JSON file")


def _parsers() -> _Parsers:
    parser = argparse.ArgumentParser(prog="python -m perception", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    generate_flags = _add_generate(sub)
    train_parser, train_flags = _add_train(sub)
    _add_evaluate(sub)
    return _Parsers(parser, train_parser, train_flags, generate_flags)


def _read_config_file(path: str) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigFileError(path, f"cannot be read ({exc.strerror})") from exc
    except json.JSONDecodeError as exc:
        raise ConfigFileError(path, f"is not JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigFileError(path, f"holds a JSON {type(data).__name__}, not an object")
    return data


def _resolve_train(args: argparse.Namespace, parsers: _Parsers) -> TrainConfig:
    """The training config of parsed `train` arguments (see the module docstring)."""
    from perception.backbones import fit_model_config

    flags = parsers.train_flags
    base = _read_config_file(args.config) if args.config else {}
    given = apply_flags(base, args, flags)
    out_dir, init_from = given.get("out_dir"), given.get("init_from")
    if args.resume and not args.config and out_dir is not None:
        from perception.train import read_resume

        base = read_resume(Path(out_dir) / "last.pt").config.to_dict()
    elif init_from and not args.config:
        base = _fine_tune_base(init_from)
    merged = apply_flags(base, args, flags)
    missing = missing_flags(merged, flags)
    if missing:
        parsers.train.error(
            f"the following arguments are required: {', '.join(missing)} (or --config)"
        )
    cfg = TrainConfig.from_dict(merged)
    if args.ablation == "no-prior-no-memory":
        cfg = replace(cfg, model=SurgLATConfig.no_prior_no_memory(**cfg.model.to_dict()))
    return replace(cfg, model=fit_model_config(cfg.model, cfg.encoder))


def _fine_tune_base(path: str) -> dict[str, Any]:
    """The config a fine-tuning run starts from: the checkpoint's own run (its model,
    encoder, stages and options), without its data and run directory, which must be given."""
    from perception.checkpoint import read_checkpoint

    checkpoint = read_checkpoint(path)
    if checkpoint.train is not None:
        base = checkpoint.train.to_dict()
    else:
        base = {"model": checkpoint.model.to_dict(), "encoder": checkpoint.encoder.to_dict()}
    base.pop("data_root", None)
    base.pop("out_dir", None)
    return base


def train_config(argv: Sequence[str]) -> TrainConfig:
    """The config `python -m perception train ARGV` would train with (nothing is run)."""
    parsers = _parsers()
    return _resolve_train(parsers.main.parse_args(["train", *argv]), parsers)


def _train(cfg: TrainConfig, resume: bool) -> None:
    import torch.distributed as dist

    from perception.train import resolve_device, train

    distributed = "RANK" in os.environ and "WORLD_SIZE" in os.environ
    if distributed and not dist.is_initialized():  # nccl for CUDA tensors, gloo for CPU ones
        world = int(os.environ["WORLD_SIZE"]) if os.environ["WORLD_SIZE"].isdigit() else 1
        cuda = resolve_device(cfg.device, world).type == "cuda"
        dist.init_process_group("nccl" if cuda else "gloo")
    try:
        path = train(cfg, resume=resume)
    finally:
        if distributed and dist.is_initialized():
            dist.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"model written to {path}")


def _generate(args: argparse.Namespace, flags: list[ConfigFlag]) -> None:
    from perception.data.synthetic import write_split

    cfg = SyntheticConfig.from_dict(apply_flags({}, args, flags))
    for flag, n in (
        ("--train-videos", args.train_videos),
        ("--val-videos", args.val_videos),
        ("--unseen-videos", args.unseen_videos),
    ):
        if n < 0:
            raise InvalidConfig(flag, n, "a number of videos >= 0")
    if args.seed < 0:
        raise InvalidConfig("--seed", args.seed, "an integer >= 0 (numpy's seeds)")
    if args.examples:
        from perception.data.examples import write_examples

        if args.out or args.generator_version not in (None, 2):
            what = "--out" if args.out else f"--generator-version {args.generator_version}"
            raise InvalidConfig(
                "--examples", args.examples, f"without {what} (the examples are of version 2)"
            )

        _check_out_dir("--examples", args.examples)
        try:
            for path in write_examples(args.examples, cfg):
                print(path)
        except OSError as exc:
            raise InvalidConfig(
                "--examples", args.examples, f"a writable directory ({exc})"
            ) from exc
        return
    if not args.out:
        raise InvalidConfig("--out", "", "a data set root (or --examples DIR)")
    _check_out_dir("--out", args.out)
    if args.generator_version is None:
        args.generator_version = GENERATOR_VERSIONS[-1]
    if args.train_videos + args.val_videos + args.unseen_videos == 0:
        raise InvalidConfig(
            "--train-videos/--val-videos/--unseen-videos", 0, "at least one video to write"
        )
    if args.unseen_videos > 0 and args.generator_version != 2:
        raise InvalidConfig(
            "--unseen-videos",
            args.unseen_videos,
            "0 with --generator-version 1 (no held-out ranges)",
        )
    splits = (
        ("train", args.train_videos, "train"),
        ("val", args.val_videos, "train"),
        ("unseen", args.unseen_videos, "unseen"),
    )
    for split, n, variant in splits:
        if n > 0:
            try:
                names = write_split(
                    args.out, split, n, args.seed, cfg, args.generator_version, variant
                )
            except OSError as exc:
                raise InvalidConfig("--out", args.out, f"a writable directory ({exc})") from exc
            print(f"{split}: {len(names)} videos -> {Path(args.out) / 'images' / split}")


def _check_out_dir(flag: str, path: str) -> None:
    """An output root that exists must be a directory (exit 2 naming it, no traceback)."""
    if Path(path).exists() and not Path(path).is_dir():
        raise InvalidConfig(flag, path, "a directory (this is an existing file)")


def _evaluate(args: argparse.Namespace) -> None:
    from perception.evaluate import evaluate_split, format_table

    models: dict[str, str] = {}
    for item in args.checkpoint:
        name, _, path = item.rpartition("=")
        if not path:
            raise InvalidConfig("--checkpoint", item, "NAME=PATH or PATH, with a path")
        name = name or Path(path).stem
        if name in models:
            raise InvalidConfig(
                "--checkpoint", item, f"a name not given twice ({name!r} is {models[name]!r})"
            )
        models[name] = path
    baselines = [b for b in args.baselines.split(",") if b]
    for flag, value in (("--max-videos", args.max_videos), ("--threads", args.threads)):
        if value < 0:
            raise InvalidConfig(flag, value, "an integer >= 0 (0: all videos / the default)")
    if not models and not baselines:
        raise InvalidConfig("--checkpoint/--baselines", "", "a checkpoint or a baseline to run")
    if args.tips and not models:
        raise InvalidConfig("--tips", True, "a --checkpoint to refine onto tips")
    json_path = Path(args.json) if args.json else None
    if json_path is not None and (json_path.is_dir() or not json_path.parent.is_dir()):
        raise InvalidConfig("--json", args.json, "a file name in an existing folder")
    results = evaluate_split(
        args.data,
        args.split,
        models,
        baselines,
        args.max_videos or None,
        args.threads or None,
        picture=args.picture,
        tips=args.tips,
    )
    print(format_table(results, args.data, args.split))
    if json_path is not None:
        text = json.dumps(results, indent=2)
        try:
            replace_file(json_path, lambda tmp: tmp.write_text(text))
        except OSError as exc:
            raise InvalidConfig("--json", args.json, f"a writable file ({exc.strerror})") from exc


def main(argv: Sequence[str] | None = None) -> int:
    parsers = _parsers()
    args = parsers.main.parse_args(argv)
    keep_freed_memory()  # per-frame temporaries stay mapped (perception.runtime)
    try:
        if args.command == "generate":
            _generate(args, parsers.generate_flags)
        elif args.command == "train":
            _train(_resolve_train(args, parsers), args.resume)
        else:
            _evaluate(args)
    except PerceptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
