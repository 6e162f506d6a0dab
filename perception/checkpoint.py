"""Saving and loading SurgLAT models (encoder spec + config + weights in one .pt file)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from perception.backbones import CNNEncoder, DINOv3Encoder
from perception.config import SurgLATConfig
from perception.errors import InvalidConfig, WeightsNotFound
from perception.model import SurgLAT

SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "surglat_synth_cnn.pt"
FORMAT_VERSION = 1


def build_encoder(spec: dict[str, Any]) -> torch.nn.Module:
    """spec: {"type": "cnn", input_size, embed_dim, depth, width} or {"type": "dinov3", weights_dir,
    input_size}."""
    kind = spec.get("type")
    if kind == "cnn":
        return CNNEncoder(
            input_size=int(spec["input_size"]),
            embed_dim=int(spec["embed_dim"]),
            depth=int(spec["depth"]),
            width=int(spec["width"]),
        )
    if kind == "dinov3":
        return DINOv3Encoder(spec["weights_dir"], input_size=int(spec["input_size"]))
    raise InvalidConfig("encoder.type", kind, "'cnn' or 'dinov3'")


def encoder_spec(encoder: torch.nn.Module) -> dict[str, Any]:
    if isinstance(encoder, CNNEncoder):
        return {
            "type": "cnn",
            "input_size": encoder.input_size,
            "embed_dim": encoder.embed_dim,
            "depth": encoder.depth,
            "width": encoder.width,
        }
    if isinstance(encoder, DINOv3Encoder):
        return {
            "type": "dinov3",
            "weights_dir": str(encoder.model.name_or_path),
            "input_size": encoder.input_size,
        }
    raise InvalidConfig("encoder", type(encoder).__name__, "CNNEncoder or DINOv3Encoder")


def model_state(model: SurgLAT) -> dict[str, torch.Tensor]:
    """Weights to store: a frozen encoder's weights live in its own directory and are skipped."""
    state = model.state_dict()
    if model.encoder.frozen:
        state = {k: v for k, v in state.items() if not k.startswith("encoder.")}
    return state


def save_model(
    path: str | os.PathLike[str], model: SurgLAT, extra: dict[str, Any] | None = None
) -> None:
    payload = {
        "format": FORMAT_VERSION,
        "config": model.config.to_dict(),
        "encoder": encoder_spec(model.encoder),
        "state_dict": {k: v.detach().cpu() for k, v in model_state(model).items()},
        "extra": extra or {},
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(str(path) + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise WeightsNotFound(p, "a SurgLAT checkpoint file (.pt) written by perception.train")
    try:
        payload = torch.load(p, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several unrelated types for a bad file
        raise WeightsNotFound(
            p, f"a readable torch checkpoint ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(payload, dict) or "config" not in payload or "state_dict" not in payload:
        raise WeightsNotFound(p, "a dict with 'config', 'encoder' and 'state_dict'")
    return payload


def load_model(path: str | os.PathLike[str] = SHIPPED_CHECKPOINT, device: str = "cpu") -> SurgLAT:
    """Rebuild a SurgLAT (encoder + heads) from a checkpoint written by `save_model`."""
    payload = read_checkpoint(path)
    config = SurgLATConfig.from_dict(payload["config"])
    model = SurgLAT(build_encoder(payload["encoder"]), config)
    strict = not model.encoder.frozen
    model.load_state_dict(payload["state_dict"], strict=strict)
    return model.to(device).eval()
