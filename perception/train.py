"""Two-stage SurgLAT training (paper Sec. III-B-5 and Sec. V-A).

Stage 1 ("clips"): random clips of T = 32 frames, memory reset at each clip, AdamW
lr 2e-5, weight decay 1e-4. Stage 2 ("streaming"): groups of B videos are processed
chronologically in consecutive segments of T = 64 frames; the latent memory is carried
(detached) across segment boundaries and reset only when the group changes; lr 1e-5.
Every default is overridable (CLI: `python -m perception train --help`).

Runs single-process or under `torchrun` (DistributedDataParallel, gloo on CPU, nccl on
GPU). Each rank trains on a disjoint shard with the same number of steps. A frozen
encoder's tokens can be computed once and cached (`cache_tokens`). Checkpoints
(`last.pt`) are written every `checkpoint_every` steps and at each epoch end; `resume`
continues from the last one. Progress goes to tqdm and to `out_dir/train.log`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from perception.checkpoint import build_encoder, save_model
from perception.config import LossWeights, SurgLATConfig
from perception.data.arrays import VideoArrays, load_split
from perception.data.surgatt import clip_starts
from perception.errors import DatasetError, InvalidConfig, WeightsNotFound
from perception.losses import surglat_loss
from perception.model import MemoryState, SurgLAT

LOG = logging.getLogger("perception.train")


@dataclass(frozen=True)
class StageConfig:
    name: str
    epochs: int  # paper: 5 per stage
    seq_len: int  # paper: T = 32 (clips), 64 (streaming segments)
    lr: float  # paper: 2e-5 (clips), 1e-5 (streaming)
    weight_decay: float = 1e-4  # paper: AdamW weight decay 1e-4
    batch_size: int = 4  # [project] clips (stage 1) or parallel videos (stage 2) per step
    clip_stride: int = 0  # [project] stage-1 clip start spacing; 0 = seq_len // 2
    max_steps: int = 0  # [project] cap on optimiser steps in this stage; 0 = no cap
    warmup_steps: int = 20  # [project] linear warm-up, then cosine decay to 10 % of lr

    def __post_init__(self) -> None:
        for name in ("epochs", "max_steps", "warmup_steps", "clip_stride"):
            if getattr(self, name) < 0:
                raise InvalidConfig(
                    f"{self.name}.{name}", getattr(self, name), "a non-negative integer"
                )
        for name in ("seq_len", "batch_size"):
            if getattr(self, name) < 1:
                raise InvalidConfig(
                    f"{self.name}.{name}", getattr(self, name), "a positive integer"
                )
        if not self.lr > 0:
            raise InvalidConfig(f"{self.name}.lr", self.lr, "a positive float")


STAGE1 = StageConfig("clips", epochs=5, seq_len=32, lr=2e-5)
STAGE2 = StageConfig("streaming", epochs=5, seq_len=64, lr=1e-5)


@dataclass(frozen=True)
class TrainConfig:
    data_root: str
    out_dir: str
    model: SurgLATConfig = field(default_factory=SurgLATConfig)
    encoder: dict[str, Any] = field(
        default_factory=lambda: {"type": "dinov3", "weights_dir": "", "input_size": 512}
    )
    loss: LossWeights = field(default_factory=LossWeights)
    stage1: StageConfig = STAGE1
    stage2: StageConfig = STAGE2
    seed: int = 0
    split: str = "train"
    max_videos: int = 0  # 0 = all videos of the split
    cache_tokens: bool = True  # frozen encoder only: encode every frame once
    flip: bool = True  # horizontal-flip augmentation (not with cached tokens)
    grad_clip: float = 1.0
    checkpoint_every: int = 50
    num_threads: int = 0  # torch intra-op threads per process; 0 = cores / world size

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d


@dataclass
class Progress:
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
        and are marked invalid."""
        xs, cs, ss, vs = [], [], [], []
        for vi, idx, flip in items:
            v = self.videos[vi]
            inside = idx < len(v)
            j = np.minimum(idx, len(v) - 1)
            if self.tokens is not None:
                xs.append(self.tokens[vi][torch.from_numpy(j)].float())
            else:
                img = v.images[j]
                if flip:
                    img = img[:, :, ::-1]
                xs.append(
                    torch.from_numpy(np.ascontiguousarray(img)).permute(0, 3, 1, 2).float() / 255.0
                )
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


def _cache_tokens(model: SurgLAT, videos: list[VideoArrays], chunk: int = 16) -> list[torch.Tensor]:
    out = []
    with torch.no_grad():
        for v in tqdm(videos, desc="caching encoder tokens", disable=_dist_info()[0] != 0):
            parts = []
            for s in range(0, len(v), chunk):
                img = torch.from_numpy(v.images[s : s + chunk]).permute(0, 3, 1, 2).float() / 255.0
                parts.append(model.encode(img).half())
            out.append(torch.cat(parts))
    return out


def _save_last(
    path: Path, model: SurgLAT, opt: torch.optim.Optimizer, progress: Progress, cfg: TrainConfig
) -> None:
    payload = {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "progress": asdict(progress),
        "config": cfg.to_json(),
    }
    tmp = path.with_suffix(".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def train(cfg: TrainConfig, resume: bool = False) -> Path:
    """Run both stages; returns the path of the final model (`out_dir/model.pt`)."""
    out_dir = Path(cfg.out_dir)
    rank, world = _dist_info()
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
    if world > 1:
        dist.barrier()
    _setup_logging(out_dir, rank)
    torch.set_num_threads(cfg.num_threads or max(1, (os.cpu_count() or 1) // world))
    torch.manual_seed(cfg.seed)
    model = SurgLAT(build_encoder(cfg.encoder), cfg.model)
    videos, _ = load_split(cfg.data_root, cfg.split, cfg.model.input_size, cfg.max_videos or None)
    if not videos:
        raise DatasetError(f"no readable frames in split {cfg.split!r} of {cfg.data_root!r}")
    cached = cfg.cache_tokens and model.encoder.frozen
    data = _Data(videos, _cache_tokens(model, videos) if cached else None)
    flip = cfg.flip and not cached
    n_frames = sum(len(v) for v in videos)
    if rank == 0:
        LOG.info("config %s", json.dumps(cfg.to_json()))
        LOG.info(
            "data: %d videos, %d frames, world size %d, cached tokens %s",
            len(videos),
            n_frames,
            world,
            cached,
        )

    progress = Progress()
    last = out_dir / "last.pt"
    opt_state = None
    if resume:
        if not last.is_file():
            raise WeightsNotFound(last, "a training checkpoint last.pt to resume from")
        payload = torch.load(last, map_location="cpu", weights_only=False)
        model.load_state_dict(payload["model"])
        progress = Progress(**payload["progress"])
        opt_state = payload["optimizer"]
        LOG.info("resumed at %s", payload["progress"])
    net: torch.nn.Module = (
        DistributedDataParallel(model, find_unused_parameters=True) if world > 1 else model
    )
    params = [p for p in model.parameters() if p.requires_grad]
    t_start = time.perf_counter() - progress.elapsed_s
    last_saved = progress.global_step

    for si, stage in enumerate((cfg.stage1, cfg.stage2)):
        if si < progress.stage or stage.epochs == 0:
            continue
        opt = torch.optim.AdamW(params, lr=stage.lr, weight_decay=stage.weight_decay)
        if opt_state is not None and si == progress.stage:
            opt.load_state_dict(opt_state)
        per_epoch = _steps_per_epoch(data, stage, si, cfg.seed, rank, world, flip)
        total = per_epoch * stage.epochs
        if stage.max_steps:
            total = min(total, stage.max_steps)
        bar = tqdm(
            total=total,
            initial=progress.step,
            desc=f"stage {si + 1} ({stage.name})",
            disable=rank != 0,
        )

        def optimise(
            loss: torch.Tensor,
            progress: Progress,
            stage: StageConfig = stage,
            total: int = total,
            opt: torch.optim.Optimizer = opt,
            bar: tqdm = bar,
        ) -> None:
            for g in opt.param_groups:
                g["lr"] = stage.lr * _lr_factor(progress.step, total, stage.warmup_steps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            progress.step += 1
            progress.global_step += 1
            bar.update(1)

        done = False
        for epoch in range(progress.epoch if si == progress.stage else 0, stage.epochs):
            progress.epoch = epoch
            if si == 0:
                units: list[Any] = _stage1_batches(data, stage, cfg.seed, epoch, rank, world, flip)
            else:
                units = _stage2_groups(data, stage, cfg.seed, epoch, rank, world)
            for bi in range(progress.batch, len(units)):
                if stage.max_steps and progress.step >= stage.max_steps:
                    done = True
                    break
                if si == 0:
                    batch = data.gather(units[bi])
                    out, _ = net(batch["x"], None, cached)
                    terms = surglat_loss(
                        out, batch["center"], batch["size"], batch["valid"], cfg.loss
                    )
                    optimise(terms.total, progress)
                else:
                    group = units[bi]
                    longest = max(len(v) for v in data.videos)
                    state: MemoryState | None = None
                    seg_terms: list[dict[str, float]] = []
                    for s in range(
                        0, math.ceil(longest / stage.seq_len) * stage.seq_len, stage.seq_len
                    ):
                        if stage.max_steps and progress.step >= stage.max_steps:
                            break
                        idx = np.arange(s, s + stage.seq_len)
                        batch = data.gather([(vi, idx, False) for vi in group])
                        out, state = net(batch["x"], state, cached)
                        terms = surglat_loss(
                            out, batch["center"], batch["size"], batch["valid"], cfg.loss
                        )
                        optimise(terms.total, progress)
                        state = state.detach()
                        if bool(batch["valid"].any()):
                            seg_terms.append(terms.as_floats())
                progress.batch = bi + 1
                progress.elapsed_s = time.perf_counter() - t_start
                if rank == 0:
                    # stage 2: mean over the group's segments that hold labelled frames
                    shown = (
                        terms.as_floats()
                        if si == 0
                        else {k: float(np.mean([t[k] for t in seg_terms])) for k in seg_terms[0]}
                        if seg_terms
                        else terms.as_floats()
                    )
                    bar.set_postfix(loss=f"{shown['total']:.3f}")
                    if progress.global_step % 10 == 0 or si == 1:
                        LOG.info(
                            "stage %d epoch %d step %d %s",
                            si + 1,
                            epoch,
                            progress.step,
                            json.dumps({k: round(v, 4) for k, v in shown.items()}),
                        )
                    if progress.global_step - last_saved >= cfg.checkpoint_every:
                        _save_last(last, model, opt, progress, cfg)
                        last_saved = progress.global_step
            if done:
                break
            progress.batch = 0
            if rank == 0:
                _save_last(last, model, opt, replace(progress, epoch=epoch + 1), cfg)
        bar.close()
        progress = replace(progress, stage=si + 1, epoch=0, batch=0, step=0)
        opt_state = None
        if rank == 0:
            _save_last(last, model, opt, progress, cfg)

    elapsed = time.perf_counter() - t_start
    final = out_dir / "model.pt"
    if rank == 0:
        meta = {
            "train_config": cfg.to_json(),
            "train_time_s": round(elapsed, 1),
            "videos": len(videos),
            "frames": n_frames,
            "world_size": world,
            "global_steps": progress.global_step,
        }
        save_model(final, model, extra=meta)
        LOG.info("done in %.1f s, %d steps -> %s", elapsed, progress.global_step, final)
    if world > 1:
        dist.barrier()
    return final
