"""SurgLAT checkpoint files: one format for trained models and training runs.

A checkpoint (`.pt`, written by `torch.save`) holds the model weights, the full config
and metadata:

    {"format": 2,
     "model": SurgLATConfig.to_dict(), "encoder": EncoderSpec.to_dict(),
     "train": the rest of the TrainConfig that produced the weights (None if not trained),
     "metadata": {...}, "state_dict": {...},
     "resume": {"optimizer": ..., "progress": ...}}   # only in a run's resume file last.pt

`read_checkpoint` returns it as a typed `Checkpoint`; it also reads the format-1 files
written before (the shipped checkpoint is one). A frozen encoder's weights stay in its own
directory and are not stored.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from perception._files import replace_file
from perception.backbones import build_encoder, encoder_spec
from perception.config import EncoderSpec, SurgLATConfig, TrainConfig
from perception.errors import InvalidConfig, WeightsNotFound
from perception.model import SurgLAT

# trained on synthetic generator version 2 (the look of robotic-surgery video): the default
# of `rcmctl perceive` (docs/perception.md, "Shipped checkpoint")
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "surglat_synth2_cnn.pt"
# trained on generator version 1, the default until version 2 (format 1; the earlier tables)
SYNTH_V1_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "surglat_synth_cnn.pt"
# trained on the MuJoCo testbed's rendered views (`rcmctl sim-dataset`): the default of
# `rcmctl compare/track --perception surglat` (docs/perception.md, "Simulator checkpoint")
SIM_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "surglat_sim_cnn.pt"
FORMAT_VERSION = 2
_V2_KEYS = {"model", "encoder", "train", "metadata", "state_dict", "resume"}
_LEGACY_FORMAT = 1  # model config in "config", encoder {"type": ...}, metadata in "extra"
_V1_KEYS = {"config", "encoder", "state_dict", "extra"}


@dataclass(frozen=True)
class Checkpoint:
    """The content of a checkpoint file.

    model, encoder: what `load_model` builds. state_dict: the weights (without a frozen
    encoder's). train: the resolved config of the training run that wrote the file (its
    `model` and `encoder` are the fields above), None for a model saved outside training.
    metadata: facts about the run (train_time_s, videos, frames, world_size, global_steps)
    or whatever the caller stored. resume: only in a run's resume file (last.pt): the
    optimiser state and the position in the schedule.
    """

    model: SurgLATConfig
    encoder: EncoderSpec
    state_dict: dict[str, torch.Tensor]
    train: TrainConfig | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    resume: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.train is not None:
            if self.train.model != self.model:
                raise InvalidConfig("train.model", self.train.model, f"the model {self.model}")
            if self.train.encoder != self.encoder:
                raise InvalidConfig(
                    "train.encoder", self.train.encoder, f"the encoder {self.encoder}"
                )


def model_state(model: SurgLAT) -> dict[str, torch.Tensor]:
    """Weights to store (CPU copies); a frozen encoder's live in its own directory."""
    state = model.state_dict()
    if model.encoder.frozen:
        state = {k: v for k, v in state.items() if not k.startswith("encoder.")}
    return {k: v.detach().cpu() for k, v in state.items()}


def save_model(
    path: str | os.PathLike[str],
    model: SurgLAT,
    train: TrainConfig | None = None,
    metadata: dict[str, Any] | None = None,
    resume: dict[str, Any] | None = None,
) -> None:
    """Write `model` to `path` atomically, with the config `train` of the run that trained it
    (its encoder spec is the one stored), `metadata`, and for a resume file the optimiser
    state in `resume`."""
    write_checkpoint(
        path,
        Checkpoint(
            model=model.config,
            encoder=encoder_spec(model.encoder) if train is None else train.encoder,
            state_dict=model_state(model),
            train=train,
            metadata=metadata or {},
            resume=resume,
        ),
    )


def write_checkpoint(path: str | os.PathLike[str], checkpoint: Checkpoint) -> None:
    """Write `checkpoint` to `path` atomically (a temporary file, then a rename)."""
    train = None
    if checkpoint.train is not None:
        train = {
            k: v for k, v in checkpoint.train.to_dict().items() if k not in ("model", "encoder")
        }
    payload = {
        "format": FORMAT_VERSION,
        "model": checkpoint.model.to_dict(),
        "encoder": checkpoint.encoder.to_dict(),
        "train": train,
        "metadata": checkpoint.metadata,
        "state_dict": checkpoint.state_dict,
        "resume": checkpoint.resume,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    replace_file(path, lambda tmp: torch.save(payload, tmp))


def read_checkpoint(path: str | os.PathLike[str]) -> Checkpoint:
    """The checkpoint in `path` (format 2, or the format-1 files written before)."""
    p = Path(path)
    if not p.is_file():
        raise WeightsNotFound(p, "a SurgLAT checkpoint file (.pt) written by perception.train")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several unrelated types for a bad file
        raise WeightsNotFound(
            p, f"a readable torch checkpoint ({type(exc).__name__}: {exc})"
        ) from exc
    version = payload.get("format") if isinstance(payload, dict) else None
    if version == FORMAT_VERSION and _V2_KEYS <= set(payload):
        return _read_v2(payload)
    if version == _LEGACY_FORMAT and _V1_KEYS <= set(payload):
        return _read_v1(payload)
    raise WeightsNotFound(
        p, f"a SurgLAT checkpoint: format {FORMAT_VERSION} with {sorted(_V2_KEYS)}"
    )


def _read_v2(payload: dict[str, Any]) -> Checkpoint:
    model = SurgLATConfig.from_dict(payload["model"])
    encoder = EncoderSpec.from_dict(payload["encoder"])
    train = None
    if payload["train"] is not None:
        train = TrainConfig.from_dict(
            {**payload["train"], "model": payload["model"], "encoder": payload["encoder"]}
        )
    return Checkpoint(
        model, encoder, payload["state_dict"], train, payload["metadata"], payload["resume"]
    )


def _legacy_encoder(spec: dict[str, Any]) -> dict[str, Any]:
    """Format 1 stored the encoder as {"type": kind, ...}."""
    rest = {k: v for k, v in spec.items() if k != "type"}
    return {"kind": spec.get("type"), **rest}


def _read_v1(payload: dict[str, Any]) -> Checkpoint:
    extra = dict(payload["extra"])
    legacy_train = extra.pop("train_config", None)
    encoder = _legacy_encoder(payload["encoder"])
    train = None
    if legacy_train is not None:
        train = TrainConfig.from_dict(
            {**legacy_train, "model": payload["config"], "encoder": encoder}
        )
    return Checkpoint(
        SurgLATConfig.from_dict(payload["config"]),
        EncoderSpec.from_dict(encoder),
        payload["state_dict"],
        train,
        extra,
    )


def load_weights(model: SurgLAT, checkpoint: Checkpoint, path: str | os.PathLike[str]) -> None:
    """Copy the checkpoint's weights into `model`; only a frozen encoder's may be absent."""
    result = model.load_state_dict(checkpoint.state_dict, strict=False)
    frozen = model.encoder.frozen
    missing = [k for k in result.missing_keys if not (frozen and k.startswith("encoder."))]
    if missing or result.unexpected_keys:
        raise WeightsNotFound(
            path,
            f"weights for this model (missing {missing[:3]}, unexpected "
            f"{list(result.unexpected_keys)[:3]})",
        )


def load_model(path: str | os.PathLike[str] = SHIPPED_CHECKPOINT, device: str = "cpu") -> SurgLAT:
    """Rebuild a SurgLAT (encoder + heads) from a checkpoint file."""
    checkpoint = read_checkpoint(path)
    model = SurgLAT(build_encoder(checkpoint.encoder), checkpoint.model)
    load_weights(model, checkpoint, path)
    return model.to(device).eval()
