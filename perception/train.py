"""Two-stage SurgLAT training (paper Sec. III-B-5 and Sec. V-A).

Stage 1 ("clips"): random clips of T = 32 frames, memory reset at each clip, AdamW
lr 2e-5, weight decay 1e-4. Stage 2 ("streaming"): groups of B videos are processed
chronologically in consecutive segments of T = 64 frames; the latent memory is carried
(detached) across segment boundaries and reset only when the group changes; lr 1e-5.
Every default is a field of `perception.config.TrainConfig` (CLI: `python -m perception
train --help`).

Runs single-process or under `torchrun` (DistributedDataParallel, gloo on CPU, nccl on
GPU). The model and each batch live on `device` (`resolve_device`: under torchrun on a
CUDA machine, rank r on cuda:LOCAL_RANK). Each rank trains on a disjoint shard with the
same number of steps. The split is held in memory, or with `stream` read from disk batch
by batch (`perception.data.arrays.stream_split`). A frozen encoder's tokens can be computed
once and cached (`cache_tokens`, kept on the CPU). The resolved config is
written to `out_dir/config.json`; the resume file `last.pt` (a checkpoint with the
optimiser state, `perception.checkpoint`) every `checkpoint_every` steps and at each epoch
end; `resume` continues from it when the config matches the stored one. Progress goes to
tqdm and to `out_dir/train.log`; the final model is `out_dir/model.pt`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from perception.backbones import build_encoder
from perception.checkpoint import Checkpoint, load_weights, read_checkpoint, save_model
from perception.config import StageConfig, TrainConfig
from perception.data.arrays import VideoArrays, load_split, stream_split
from perception.data.surgatt import clip_starts
from perception.errors import ConfigMismatch, DatasetError, InvalidConfig, WeightsNotFound
from perception.losses import surglat_loss
from perception.model import MemoryState, SurgLAT
from perception.schema import config_differences

LOG = logging.getLogger("perception.train")


@dataclass
class Progress:
    """Position of a run in its schedule (stored in the resume file)."""

    stage: int = 0
    epoch: int = 0
    batch: int = 0  # next batch (stage 1) or video group (stage 2) of the epoch
    step: int = 0  # optimiser steps in the current stage
    global_step: int = 0
    elapsed_s: float = 0.0


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def resolve_device(spec: str, world: int = 1) -> torch.device:
    """The device of `TrainConfig.device` for one of `world` ranks: "auto" is cuda when CUDA
    is available, else cpu; "cuda" is cuda:LOCAL_RANK (torchrun's local rank; 0 in a
    single process). Raises InvalidConfig naming the value when CUDA is asked for and not
    available, the index is not a device of this machine, or several ranks would share
    one GPU (cuda:N, or no LOCAL_RANK, with world > 1)."""
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise InvalidConfig(
            "device", spec, "a CUDA device, but torch.cuda.is_available() is False here "
            "(use --device cpu or auto)",
        )  # fmt: skip
    if spec != "cuda" and world > 1:
        raise InvalidConfig(
            "device", spec, f"cuda or auto under torchrun: each of the {world} ranks takes "
            "its own GPU, cuda:LOCAL_RANK",
        )  # fmt: skip
    local = os.environ.get("LOCAL_RANK", "0" if world == 1 else "")
    if spec == "cuda" and not (local.isdigit() and local.isascii()):
        raise InvalidConfig(
            "LOCAL_RANK", local, "a non-negative integer (set by torchrun; it picks each "
            "rank's GPU)",
        )  # fmt: skip
    index = int(local) if spec == "cuda" else int(spec[5:])
    count = torch.cuda.device_count()
    if index >= count:
        raise InvalidConfig(
            "device", f"cuda:{index}", f"one of this machine's {count} CUDA devices"
        )
    return torch.device("cuda", index)


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """The batch on `device`, its input then made the network's float: frames travel as
    uint8 (scaled by 1 / 255 there) and cached tokens as float16, a quarter and a half of
    the bytes of float32."""
    if device.type != "cpu":
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    x = batch["x"]
    batch["x"] = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    return batch


def _setup_logging(out_dir: Path, rank: int) -> None:
    LOG.setLevel(logging.INFO)
    LOG.propagate = False
    for h in list(LOG.handlers):
        LOG.removeHandler(h)
        h.close()
    if rank == 0:
        fh = logging.FileHandler(out_dir / "train.log")
        fh.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
        LOG.addHandler(fh)


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    frac = (step - warmup) / max(1, total - warmup)
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, frac)))


class _Data:
    """Training tensors: letterboxed frames (or cached tokens) and targets per video."""

    def __init__(self, videos: list[VideoArrays], tokens: list[torch.Tensor] | None):
        self.videos = videos
        self.tokens = tokens

    def gather(self, items: list[tuple[int, np.ndarray, bool]]) -> dict[str, torch.Tensor]:
        """items: (video, frame indices (T,), flip). Indices past the end repeat the last frame
        and are marked invalid. "x" is uint8 frames (B, T, 3, S, S) or float16 tokens; `_to`
        makes it float on the training device."""
        xs, cs, ss, vs = [], [], [], []
        for vi, idx, flip in items:
            v = self.videos[vi]
            inside = idx < len(v)
            j = np.minimum(idx, len(v) - 1)
            if self.tokens is not None:
                xs.append(self.tokens[vi][torch.from_numpy(j)])
            else:
                img = v.images[j]
                if flip:
                    img = img[:, :, ::-1]
                xs.append(torch.from_numpy(np.ascontiguousarray(img)).permute(0, 3, 1, 2))
            c = v.centers[j].copy()
            if flip:
                c[:, 0] = 1.0 - c[:, 0]
            cs.append(torch.from_numpy(c).float())
            ss.append(torch.from_numpy(v.sizes[j]).float())
            vs.append(torch.from_numpy(v.valid[j] & inside))
        return {
            "x": torch.stack(xs),
            "center": torch.stack(cs),
            "size": torch.stack(ss),
            "valid": torch.stack(vs),
        }


class _Fetcher:
    """`_Data.gather` for the training loop. With `ahead` (streamed frames), the next
    request is gathered in a background thread while the current step runs: decoding
    (OpenCV releases the GIL) overlaps the step. Gathers run one at a time and in the
    loop's order, so the batches are the same as without it."""

    def __init__(self, data: _Data, ahead: bool):
        self.data = data
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="gather") if ahead else None
        self.pending: tuple[tuple[Any, ...], Future[dict[str, torch.Tensor]]] | None = None

    @staticmethod
    def _key(items: list[tuple[int, np.ndarray, bool]]) -> tuple[Any, ...]:
        return tuple((vi, idx.tobytes(), flip) for vi, idx, flip in items)

    def get(
        self,
        items: list[tuple[int, np.ndarray, bool]],
        upcoming: list[tuple[int, np.ndarray, bool]] | None = None,
    ) -> dict[str, torch.Tensor]:
        """The batch of `items`; with `ahead`, `upcoming` is gathered next, in the thread."""
        pending, self.pending = self.pending, None
        batch = None
        if pending is not None:
            ready = pending[1].result()  # (also when it was for other items: in order)
            if pending[0] == self._key(items):
                batch = ready
        if batch is None:
            batch = self.data.gather(items)
        if self.pool is not None and upcoming is not None:
            self.pending = (self._key(upcoming), self.pool.submit(self.data.gather, upcoming))
        return batch

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pending = None


def _stage1_batches(
    data: _Data, stage: StageConfig, seed: int, epoch: int, rank: int, world: int, flip: bool
) -> list[list[tuple[int, np.ndarray, bool]]]:
    stride = stage.clip_stride or max(1, stage.seq_len // 2)
    clips = [
        (vi, s)
        for vi, v in enumerate(data.videos)
        for s in clip_starts(len(v), stage.seq_len, stride)
    ]
    if not clips:
        raise DatasetError(
            f"no video has {stage.seq_len} frames (stage {stage.name!r}); lower seq_len"
        )
    rng = np.random.default_rng([seed, 1, epoch])
    order = rng.permutation(len(clips))
    flips = rng.random(len(clips)) < 0.5 if flip else np.zeros(len(clips), bool)
    per_rank = len(clips) // world
    mine = order[rank * per_rank : (rank + 1) * per_rank]
    items = [
        (clips[i][0], np.arange(clips[i][1], clips[i][1] + stage.seq_len), bool(flips[i]))
        for i in mine
    ]
    n = len(items) // stage.batch_size
    return [items[b * stage.batch_size : (b + 1) * stage.batch_size] for b in range(n)]


def _stage2_groups(
    data: _Data, stage: StageConfig, seed: int, epoch: int, rank: int, world: int
) -> list[list[int]]:
    """Groups of `batch_size` videos streamed side by side (fewer if the shard is smaller).

    Videos that do not fill a last group are left out of this epoch; the shuffle differs per
    epoch, so every video is used over several epochs. Every rank gets the same group count.
    """
    rng = np.random.default_rng([seed, 2, epoch])
    order = rng.permutation(len(data.videos))
    per_rank = len(order) // world
    mine = order[rank * per_rank : (rank + 1) * per_rank]
    size = min(stage.batch_size, len(mine))
    n = len(mine) // size if size else 0
    return [[int(v) for v in mine[g * size : (g + 1) * size]] for g in range(n)]


def _steps_per_epoch(
    data: _Data, stage: StageConfig, index: int, seed: int, rank: int, world: int, flip: bool
) -> int:
    if index == 0:
        return len(_stage1_batches(data, stage, seed, 0, rank, world, flip))
    longest = max(len(v) for v in data.videos)
    return len(_stage2_groups(data, stage, seed, 0, rank, world)) * math.ceil(
        longest / stage.seq_len
    )


def _cache_tokens(
    model: SurgLAT, videos: list[VideoArrays], device: torch.device, chunk: int = 16
) -> list[torch.Tensor]:
    """Every frame's encoder tokens (float16, on the CPU), encoded on `device`."""
    out = []
    with torch.no_grad():
        for v in tqdm(videos, desc="caching encoder tokens", disable=_dist_info()[0] != 0):
            parts = []
            for s in range(0, len(v), chunk):
                img = torch.from_numpy(v.images[s : s + chunk]).permute(0, 3, 1, 2).float() / 255.0
                parts.append(model.encode(img.to(device)).half().cpu())
            out.append(torch.cat(parts))
    return out


@dataclass
class _Run:
    """What the steps of one training run share."""

    cfg: TrainConfig
    out_dir: Path
    rank: int
    world: int
    device: torch.device
    model: SurgLAT
    net: torch.nn.Module  # the model, or its DistributedDataParallel wrapper
    params: list[torch.nn.Parameter]
    data: _Data
    cached: bool  # data holds encoder tokens, not images
    flip: bool
    progress: Progress
    t_start: float
    last_saved: int  # global step of the last periodic resume file


@dataclass
class _Stage:
    """One stage being trained: its config, optimiser, step budget and progress bar."""

    index: int
    config: StageConfig
    opt: torch.optim.Optimizer
    total: int
    bar: tqdm


def train(cfg: TrainConfig, resume: bool = False) -> Path:
    """Run both stages; returns the path of the final model (`out_dir/model.pt`).

    With `resume`, continues from `out_dir/last.pt` (weights, optimiser, position); its
    stored config must equal `cfg` except in the fields free on resume, else
    `ConfigMismatch` names the first field that differs.
    """
    out_dir, rank, world, device, created = _start(cfg)
    try:
        model = build_model(cfg)
        restored = _restore(cfg, model) if resume else None
        model.to(device)
        data, cached = build_data(cfg, model, device)
        for si, stage in enumerate((cfg.stage1, cfg.stage2)):  # e.g. no video long enough
            if stage.epochs:
                _steps_per_epoch(data, stage, si, cfg.seed, rank, world, cfg.flip and not cached)
    except BaseException:  # nothing written yet but the empty log: take back what _start made
        _undo_start(out_dir, rank, created)
        raise
    progress = restored.progress if restored else Progress()
    if world == 1:
        net: torch.nn.Module = model
    elif device.type == "cuda":
        net = DistributedDataParallel(
            model, device_ids=[device.index], output_device=device.index,
            find_unused_parameters=True,
        )  # fmt: skip
    else:
        net = DistributedDataParallel(model, find_unused_parameters=True)
    run = _Run(
        cfg=cfg,
        out_dir=out_dir,
        rank=rank,
        world=world,
        device=device,
        model=model,
        net=net,
        params=[p for p in model.parameters() if p.requires_grad],
        data=data,
        cached=cached,
        flip=cfg.flip and not cached,
        progress=progress,
        t_start=time.perf_counter() - progress.elapsed_s,
        last_saved=progress.global_step,
    )
    _record_start(run, resumed=restored is not None)
    opt_state = restored.optimizer if restored else None
    for si, stage in enumerate((cfg.stage1, cfg.stage2)):
        if si < run.progress.stage or stage.epochs == 0:
            continue
        _run_stage(run, si, stage, opt_state if si == run.progress.stage else None)
        opt_state = None
    return _finish(run)


def _start(cfg: TrainConfig) -> tuple[Path, int, int, torch.device, list[Path]]:
    """Run directory, log file, threads, seed and device; returns (out_dir, rank, world
    size, device, what this call created: the log file and the folders, innermost first)."""
    out_dir = Path(cfg.out_dir)
    rank, world = _dist_info()
    device = resolve_device(cfg.device, world)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    created: list[Path] = []
    if rank == 0:
        missing = [out_dir, *out_dir.parents]
        missing = missing[: next(i for i, p in enumerate(missing) if p.exists())]
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        try:
            out_dir.mkdir()
        except FileExistsError:  # there before (or made by another process meanwhile)
            missing = missing[1:]
        if not (out_dir / "train.log").exists():
            created.append(out_dir / "train.log")
        created += missing
    if world > 1:
        dist.barrier()
    _setup_logging(out_dir, rank)
    torch.set_num_threads(cfg.num_threads or max(1, (os.cpu_count() or 1) // world))
    torch.manual_seed(cfg.seed)
    return out_dir, rank, world, device, created


def _undo_start(out_dir: Path, rank: int, created: list[Path]) -> None:
    """After a failure before anything but the log was written: the log closed, then what
    `_start` created removed again, the empty log and the folders left empty by that."""
    for h in list(LOG.handlers):
        LOG.removeHandler(h)
        h.close()
    for path in created:
        with contextlib.suppress(OSError):  # (a folder something else was put in stays)
            if path.name == "train.log" and path.parent == out_dir:
                if path.is_file() and path.stat().st_size == 0:
                    path.unlink()
            else:
                path.rmdir()  # only if nothing else is in it


def build_model(cfg: TrainConfig) -> SurgLAT:
    """The encoder and the heads of `cfg`, initialised from the torch RNG, or with
    `cfg.init_from` from that checkpoint's weights (fine-tuning); a checkpoint of another
    architecture raises InvalidConfig naming the first field that differs."""
    model = SurgLAT(build_encoder(cfg.encoder), cfg.model)
    if cfg.init_from:
        checkpoint = read_checkpoint(cfg.init_from)
        differences = config_differences(checkpoint.model, cfg.model, path="model.")
        stored, wanted = checkpoint.encoder, cfg.encoder
        if stored.kind == "dinov3":  # its weights stay in their folder, wherever it is
            stored = replace(stored, weights_dir=wanted.weights_dir)
        differences += config_differences(stored, wanted, path="encoder.")
        if differences:
            name, theirs, ours = differences[0]
            raise InvalidConfig(
                "init_from",
                cfg.init_from,
                f"a checkpoint of the configured architecture ({name} is {theirs!r} there, "
                f"{ours!r} here)",
            )
        load_weights(model, checkpoint, cfg.init_from)
    return model


def build_data(
    cfg: TrainConfig, model: SurgLAT, device: torch.device | None = None
) -> tuple[_Data, bool]:
    """The training split, in memory or with `cfg.stream` read from disk per batch; with a
    frozen encoder and `cache_tokens`, its tokens (encoded on `device`, default the CPU)
    instead of the images. Returns the data and whether it holds tokens."""
    size, limit = cfg.model.input_size, cfg.max_videos or None
    if cfg.stream:
        videos = stream_split(cfg.data_root, cfg.split, size, limit, cfg.loader_threads)
    else:
        videos, _ = load_split(cfg.data_root, cfg.split, size, limit)
    if not videos:
        raise DatasetError(f"no readable frames in split {cfg.split!r} of {cfg.data_root!r}")
    cached = cfg.cache_tokens and model.encoder.frozen
    tokens = _cache_tokens(model, videos, device or torch.device("cpu")) if cached else None
    return _Data(videos, tokens), cached


@dataclass(frozen=True)
class ResumeFile:
    """A run's resume file (last.pt): the checkpoint, and from it the run's config, the
    optimiser state and the position in the schedule."""

    checkpoint: Checkpoint
    config: TrainConfig
    optimizer: dict[str, Any]
    progress: Progress


def read_resume(path: str | os.PathLike[str]) -> ResumeFile:
    """The resume file `path`; WeightsNotFound if it is missing or not a resume file."""
    last = Path(path)
    if not last.is_file():
        raise WeightsNotFound(last, "a training checkpoint last.pt to resume from")
    checkpoint = read_checkpoint(last)
    if checkpoint.train is None or checkpoint.resume is None:
        raise WeightsNotFound(last, "a resume file written by perception.train")
    return ResumeFile(
        checkpoint,
        checkpoint.train,
        checkpoint.resume["optimizer"],
        Progress(**checkpoint.resume["progress"]),
    )


def _restore(cfg: TrainConfig, model: SurgLAT) -> ResumeFile:
    """out_dir/last.pt, its config checked against `cfg`, its weights loaded into `model`."""
    last = Path(cfg.out_dir) / "last.pt"
    stored = read_resume(last)
    differences = config_differences(stored.config, cfg, skip_free_on_resume=True)
    if differences:
        raise ConfigMismatch(*differences[0])
    load_weights(model, stored.checkpoint, last)
    return stored


def _record_start(run: _Run, resumed: bool) -> None:
    """config.json and the first log lines (rank 0)."""
    if run.rank != 0:
        return
    config = run.cfg.to_dict()
    (run.out_dir / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    LOG.info("config %s", json.dumps(config))
    LOG.info(
        "data: %d videos, %d frames (%s), world size %d, device %s, cached tokens %s",
        len(run.data.videos),
        sum(len(v) for v in run.data.videos),
        "streamed from disk" if run.cfg.stream else "in memory",
        run.world,
        run.device,
        run.cached,
    )
    if resumed:
        LOG.info("resumed at %s", asdict(run.progress))


def _run_stage(
    run: _Run, index: int, config: StageConfig, opt_state: dict[str, Any] | None
) -> None:
    """Stage `index` from run.progress on: optimiser, schedule, epochs, resume files."""
    progress = run.progress
    opt = torch.optim.AdamW(run.params, lr=config.lr, weight_decay=config.weight_decay)
    if opt_state is not None:
        opt.load_state_dict(opt_state)
    per_epoch = _steps_per_epoch(
        run.data, config, index, run.cfg.seed, run.rank, run.world, run.flip
    )
    total = per_epoch * config.epochs
    if config.max_steps:
        total = min(total, config.max_steps)
    bar = tqdm(
        total=total,
        initial=progress.step,
        desc=f"stage {index + 1} ({config.name})",
        disable=run.rank != 0,
    )
    stage = _Stage(index, config, opt, total, bar)
    for epoch in range(progress.epoch if index == progress.stage else 0, config.epochs):
        progress.epoch = epoch
        if not _run_epoch(run, stage, epoch):
            break
        progress.batch = 0
        if run.rank == 0:
            _save_last(run, opt, replace(progress, epoch=epoch + 1))
    bar.close()
    run.progress = replace(progress, stage=index + 1, epoch=0, batch=0, step=0)
    if run.rank == 0:
        _save_last(run, opt, run.progress)


def _run_epoch(run: _Run, stage: _Stage, epoch: int) -> bool:
    """One epoch from run.progress.batch on; False when the stage's max_steps ended it."""
    cfg, progress = run.cfg, run.progress
    if stage.index == 0:
        units: list[Any] = _stage1_batches(
            run.data, stage.config, cfg.seed, epoch, run.rank, run.world, run.flip
        )
    else:
        units = _stage2_groups(run.data, stage.config, cfg.seed, epoch, run.rank, run.world)
    fetch = _Fetcher(run.data, ahead=cfg.stream and not run.cached)
    try:
        for bi in range(progress.batch, len(units)):
            if _capped(stage.config, progress):
                return False
            following = None
            if bi + 1 < len(units) and not _last_step(stage.config, progress):
                following = units[bi + 1]
            if stage.index == 0:
                shown = _train_clips(run, stage, fetch, units[bi], following)
            else:
                shown = _train_group(run, stage, fetch, units[bi], following)
            progress.batch = bi + 1
            progress.elapsed_s = time.perf_counter() - run.t_start
            if run.rank == 0:
                _report(run, stage, epoch, shown)
    finally:
        fetch.close()
    return True


def _capped(config: StageConfig, progress: Progress) -> bool:
    return bool(config.max_steps) and progress.step >= config.max_steps


def _last_step(config: StageConfig, progress: Progress) -> bool:
    """The next step is the stage's last (max_steps): nothing to fetch after it."""
    return bool(config.max_steps) and progress.step + 1 >= config.max_steps


def _train_clips(
    run: _Run,
    stage: _Stage,
    fetch: _Fetcher,
    items: list[tuple[int, np.ndarray, bool]],
    following: list[tuple[int, np.ndarray, bool]] | None = None,
) -> dict[str, float]:
    """Stage 1: one step on a batch of clips, each from a fresh memory; its loss terms
    (`following`: the next batch, for the fetcher)."""
    batch = _to(fetch.get(items, following), run.device)
    out, _ = run.net(batch["x"], None, run.cached)
    terms = surglat_loss(out, batch["center"], batch["size"], batch["valid"], run.cfg.loss)
    _optimise(run, stage, terms.total)
    return terms.as_floats()


def _train_group(
    run: _Run,
    stage: _Stage,
    fetch: _Fetcher,
    group: list[int],
    following: list[int] | None = None,
) -> dict[str, float]:
    """Stage 2: the group's videos side by side, one step per segment, the memory carried
    (detached) across segments. Returns the loss terms averaged over the segments that hold
    labelled frames (the last segment's if none does); `following`: the next group, whose
    first segment the fetcher gathers after this group's last."""
    seq_len = stage.config.seq_len
    longest = max(len(v) for v in run.data.videos)
    starts = range(0, math.ceil(longest / seq_len) * seq_len, seq_len)

    def segment(videos: list[int], s: int) -> list[tuple[int, np.ndarray, bool]]:
        idx = np.arange(s, s + seq_len)
        return [(vi, idx, False) for vi in videos]

    state: MemoryState | None = None
    seg_terms: list[dict[str, float]] = []
    for k, s in enumerate(starts):
        if _capped(stage.config, run.progress):
            break
        upcoming: list[tuple[int, np.ndarray, bool]] | None = None
        if not _last_step(stage.config, run.progress):
            if k + 1 < len(starts):
                upcoming = segment(group, starts[k + 1])
            elif following is not None:
                upcoming = segment(following, 0)
        batch = _to(fetch.get(segment(group, s), upcoming), run.device)
        out, state = run.net(batch["x"], state, run.cached)
        terms = surglat_loss(out, batch["center"], batch["size"], batch["valid"], run.cfg.loss)
        _optimise(run, stage, terms.total)
        state = state.detach()
        if bool(batch["valid"].any()):
            seg_terms.append(terms.as_floats())
    if not seg_terms:
        return terms.as_floats()
    return {k: float(np.mean([t[k] for t in seg_terms])) for k in seg_terms[0]}


def _optimise(run: _Run, stage: _Stage, loss: torch.Tensor) -> None:
    """One optimiser step on `loss` at the scheduled learning rate, gradients clipped."""
    progress, config = run.progress, stage.config
    for g in stage.opt.param_groups:
        g["lr"] = config.lr * _lr_factor(progress.step, stage.total, config.warmup_steps)
    stage.opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(run.params, run.cfg.grad_clip)
    stage.opt.step()
    progress.step += 1
    progress.global_step += 1
    stage.bar.update(1)


def _report(run: _Run, stage: _Stage, epoch: int, shown: dict[str, float]) -> None:
    """After a batch (rank 0): progress bar, log line, periodic resume file."""
    progress = run.progress
    stage.bar.set_postfix(loss=f"{shown['total']:.3f}")
    if progress.global_step % 10 == 0 or stage.index == 1:
        LOG.info(
            "stage %d epoch %d step %d %s",
            stage.index + 1,
            epoch,
            progress.step,
            json.dumps({k: round(v, 4) for k, v in shown.items()}),
        )
    if progress.global_step - run.last_saved >= run.cfg.checkpoint_every:
        _save_last(run, stage.opt, progress)
        run.last_saved = progress.global_step


def _metadata(run: _Run, elapsed_s: float) -> dict[str, Any]:
    return {
        "train_time_s": round(elapsed_s, 1),
        "videos": len(run.data.videos),
        "frames": sum(len(v) for v in run.data.videos),
        "world_size": run.world,
        "global_steps": run.progress.global_step,
    }


def _save_last(run: _Run, opt: torch.optim.Optimizer, progress: Progress) -> None:
    """The resume file out_dir/last.pt: the model checkpoint plus optimiser and `progress`."""
    save_model(
        run.out_dir / "last.pt",
        run.model,
        run.cfg,
        _metadata(run, progress.elapsed_s),
        resume={"optimizer": opt.state_dict(), "progress": asdict(progress)},
    )


def _finish(run: _Run) -> Path:
    """The final model out_dir/model.pt (rank 0) with the run's metadata."""
    elapsed = time.perf_counter() - run.t_start
    final = run.out_dir / "model.pt"
    if run.rank == 0:
        save_model(final, run.model, run.cfg, _metadata(run, elapsed))
        LOG.info("done in %.1f s, %d steps -> %s", elapsed, run.progress.global_step, final)
    if run.world > 1:
        dist.barrier()
    return final
