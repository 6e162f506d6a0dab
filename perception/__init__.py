"""perception: the SurgLAT attention tracker (PyTorch).

The public API, importable from `perception` (each name is imported from its module on
first use, so `import perception` alone loads neither torch nor OpenCV):

- tracking: `SurgLATTracker`, `AttentionOutput`, `SurgLAT`, `ClassicalTracker` (zero
  weights: instrument tips by colour), `TipRefinedTracker` (SurgLAT's centre placed on the
  tip its heatmap ranks highest);
- picture area: `PictureArea`, `PictureSource`, `detect_picture` (the endoscope picture
  inside black borders or a circular mask);
- checkpoints: `load_model`, `save_model`, `read_checkpoint`, `Checkpoint`,
  `SHIPPED_CHECKPOINT`;
- depth branch: `AttentionTargetPipeline`, `Target`, `DepthAnythingEstimator`,
  `DepthEnvelope`, `MotionSetpoint`;
- encoders: `Encoder` (protocol), `CNNEncoder`, `DINOv3Encoder`, `build_encoder`;
- configs: `SurgLATConfig`, `EncoderSpec`, `LossWeights`, `StageConfig`, `TrainConfig`;
- errors: `PerceptionError` (the base of every error in `perception.errors`).

Training itself is `perception.train.train` (a submodule of that name shadows it here).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "perception.backbones": ("CNNEncoder", "DINOv3Encoder", "Encoder", "build_encoder"),
    "perception.baselines": ("ClassicalTracker",),
    "perception.checkpoint": (
        "SHIPPED_CHECKPOINT",
        "Checkpoint",
        "load_model",
        "read_checkpoint",
        "save_model",
    ),
    "perception.config": (
        "EncoderSpec",
        "LossWeights",
        "StageConfig",
        "SurgLATConfig",
        "TrainConfig",
    ),
    "perception.depth": (
        "AttentionTargetPipeline",
        "DepthAnythingEstimator",
        "DepthEnvelope",
        "MotionSetpoint",
        "Target",
    ),
    "perception.errors": ("PerceptionError",),
    "perception.model": ("SurgLAT",),
    "perception.picture": ("PictureArea", "PictureSource", "detect_picture"),
    "perception.refine": ("TipRefinedTracker",),
    "perception.tracker": ("AttentionOutput", "SurgLATTracker"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "SHIPPED_CHECKPOINT",
    "AttentionOutput",
    "AttentionTargetPipeline",
    "CNNEncoder",
    "Checkpoint",
    "ClassicalTracker",
    "DINOv3Encoder",
    "DepthAnythingEstimator",
    "DepthEnvelope",
    "Encoder",
    "EncoderSpec",
    "LossWeights",
    "MotionSetpoint",
    "PerceptionError",
    "PictureArea",
    "PictureSource",
    "StageConfig",
    "SurgLAT",
    "SurgLATConfig",
    "SurgLATTracker",
    "Target",
    "TipRefinedTracker",
    "TrainConfig",
    "build_encoder",
    "detect_picture",
    "load_model",
    "read_checkpoint",
    "save_model",
]


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'perception' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
