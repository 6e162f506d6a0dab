"""Frame encoders: an `Encoder` protocol, a DINOv3 adapter and a small trainable CNN.

Every encoder takes RGB images as float tensors in [0, 1], shape (B, 3, H, W),
and returns dense patch tokens (B, h * w, D) in row-major grid order
(index = row * w + col). Resizing to the encoder's input size and any
normalisation happen inside the encoder.

`build_encoder(spec)` builds one from a `perception.config.EncoderSpec`, `encoder_spec`
gives a built encoder's spec, and `fit_model_config` takes a SurgLAT config's input
size, grid and width from a spec without building the encoder.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import nn

from perception.config import EncoderSpec, SurgLATConfig
from perception.errors import InvalidConfig, InvalidShape, WeightsNotFound

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@runtime_checkable
class Encoder(Protocol):
    """What SurgLAT needs from a frame encoder."""

    @property
    def grid(self) -> tuple[int, int]:
        """(h, w) of the token grid."""
        ...

    @property
    def embed_dim(self) -> int:
        """Token width D."""
        ...

    @property
    def frozen(self) -> bool:
        """True when the encoder is not trained (its tokens may be cached)."""
        ...

    @property
    def input_size(self) -> int:
        """Side of the square input the encoder resizes to [px]."""
        ...

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, 3, H, W) RGB in [0, 1] -> tokens: (B, h * w, D)."""
        ...


def _check_images(images: torch.Tensor) -> None:
    if not isinstance(images, torch.Tensor):
        raise InvalidShape("images", "a torch.Tensor (B, 3, H, W)", (type(images).__name__,))
    if images.ndim != 4 or images.shape[1] != 3:
        raise InvalidShape("images", "(B, 3, H, W)", tuple(images.shape))
    if not images.is_floating_point():
        raise InvalidShape(
            "images", f"a float tensor in [0, 1], got dtype {images.dtype}", tuple(images.shape)
        )


def _resize(images: torch.Tensor, size: int) -> torch.Tensor:
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False)


class _EncoderModule(nn.Module, ABC):
    """What both encoders share: the square input, the token grid, ImageNet normalisation
    and the `Encoder` properties. Subclasses set `FROZEN` and implement `encode`."""

    FROZEN: bool = False

    def _init_geometry(self, input_size: int, side: int, embed_dim: int) -> None:
        self._input_size = input_size
        self._grid = (side, side)
        self._embed_dim = embed_dim
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def grid(self) -> tuple[int, int]:
        return self._grid

    @property
    def embed_dim(self) -> int:
        return self._embed_dim

    @property
    def frozen(self) -> bool:
        return self.FROZEN

    @property
    def input_size(self) -> int:
        return self._input_size

    def _normalised(self, images: torch.Tensor) -> torch.Tensor:
        """Checked, resized to the square input and ImageNet-normalised (B, 3, S, S)."""
        _check_images(images)
        return (_resize(images, self._input_size) - self.mean) / self.std

    @abstractmethod
    def encode(self, images: torch.Tensor) -> torch.Tensor: ...

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.encode(images)


class DINOv3Encoder(_EncoderModule):
    """Frozen DINOv3 ViT from a local directory (transformers `DINOv3ViTModel`).

    The model's output sequence is [CLS, R register tokens, h * w patch tokens];
    the adapter drops the first 1 + R tokens. Loading is offline only
    (`local_files_only=True`): no weights are ever downloaded.
    """

    FROZEN = True

    def __init__(
        self, weights_dir: str | os.PathLike[str], input_size: int = EncoderSpec.input_size
    ):
        super().__init__()
        path = Path(weights_dir)
        _dinov3_config(path, need_weights=True)
        from transformers import DINOv3ViTModel

        try:
            model = DINOv3ViTModel.from_pretrained(path, local_files_only=True)
        except (OSError, ValueError, RuntimeError) as exc:
            raise WeightsNotFound(path, f"DINOv3ViTModel weights ({exc})") from exc
        self._wrap(model, input_size)

    @classmethod
    def from_model(
        cls, model: nn.Module, input_size: int = EncoderSpec.input_size
    ) -> DINOv3Encoder:
        """Wrap an already built `DINOv3ViTModel` (e.g. a random-init one for timing)."""
        self = cls.__new__(cls)
        nn.Module.__init__(self)
        self._wrap(model, input_size)
        return self

    def _wrap(self, model: nn.Module, input_size: int) -> None:
        config = model.config
        side = _vit_grid(input_size, int(config.patch_size))
        self.model = model
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.num_prefix_tokens = 1 + int(config.num_register_tokens)
        self._init_geometry(input_size, side, int(config.hidden_size))

    def train(self, mode: bool = True) -> DINOv3Encoder:
        super().train(mode)
        self.model.eval()  # frozen: never switch dropout / drop-path on
        return self

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, 3, H, W) RGB in [0, 1] -> tokens (B, h * w, D)."""
        x = self._normalised(images)
        hidden = self.model(pixel_values=x).last_hidden_state  # (B, 1 + R + h*w, D)
        tokens = hidden[:, self.num_prefix_tokens :, :]
        expected = self._grid[0] * self._grid[1]
        if tokens.shape[1] != expected:
            raise InvalidShape("DINOv3 patch tokens", f"(B, {expected}, D)", tuple(tokens.shape))
        return tokens


class CNNEncoder(_EncoderModule):
    """Small trainable CNN: `depth` stride-2 conv blocks, then a 3 x 3 conv to `embed_dim`.

    input_size / 2**depth must be an integer; it is the grid side.
    """

    def __init__(
        self,
        input_size: int = EncoderSpec.input_size,
        embed_dim: int = EncoderSpec.embed_dim,
        depth: int = EncoderSpec.depth,
        width: int = EncoderSpec.width,
    ):
        super().__init__()
        side = _cnn_grid(input_size, depth)
        layers: list[nn.Module] = []
        c_in = 3
        for i in range(depth):
            c_out = width * (2 ** min(i, 2))
            layers += [
                nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False),
                nn.GroupNorm(8 if c_out % 8 == 0 else 1, c_out),
                nn.GELU(),
                nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
                nn.GroupNorm(8 if c_out % 8 == 0 else 1, c_out),
                nn.GELU(),
            ]
            c_in = c_out
        layers.append(nn.Conv2d(c_in, embed_dim, 3, padding=1))
        self.net = nn.Sequential(*layers)
        self._init_geometry(input_size, side, embed_dim)
        self.depth = depth
        self.width = width

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images: (B, 3, H, W) RGB in [0, 1] -> tokens (B, h * w, D)."""
        x = self._normalised(images)
        feat = self.net(x)  # (B, D, h, w)
        return feat.flatten(2).transpose(1, 2)


def _cnn_grid(input_size: int, depth: int) -> int:
    if input_size % (2**depth) != 0:
        raise InvalidConfig("input_size", input_size, f"a multiple of 2**depth = {2**depth}")
    return input_size // 2**depth


def _vit_grid(input_size: int, patch: int) -> int:
    if input_size % patch != 0:
        raise InvalidConfig("input_size", input_size, f"a multiple of the patch size {patch}")
    return input_size // patch


def _dinov3_config(path: Path, need_weights: bool) -> Any:
    """The `DINOv3ViTConfig` in directory `path` (offline); WeightsNotFound if the directory
    lacks it (or, with `need_weights`, the weights) or holds another model type."""
    config_file = path / "config.json"
    weight_files = [path / "model.safetensors", path / "pytorch_model.bin"]
    looked_for = str(config_file)
    if need_weights:
        looked_for += f" and one of {[str(p) for p in weight_files]}"
    if not path.is_dir() or not config_file.is_file():
        raise WeightsNotFound(path, looked_for)
    has_weights = any(p.is_file() for p in weight_files) or any(path.glob("*.safetensors"))
    if need_weights and not has_weights:
        raise WeightsNotFound(path, looked_for)
    from transformers import DINOv3ViTConfig

    try:
        config = DINOv3ViTConfig.from_pretrained(path, local_files_only=True)
    except (OSError, ValueError, KeyError) as exc:
        raise WeightsNotFound(path, f"a DINOv3ViTConfig in {config_file} ({exc})") from exc
    if getattr(config, "model_type", None) != "dinov3_vit":
        raise WeightsNotFound(
            path, f"model_type 'dinov3_vit' in {config_file}, got {config.model_type!r}"
        )
    return config


def _weights_dir(spec: EncoderSpec) -> Path:
    if not spec.weights_dir:
        raise WeightsNotFound("", "a DINOv3 directory in encoder.weights_dir (--dinov3-dir)")
    return Path(spec.weights_dir)


def build_encoder(spec: EncoderSpec) -> CNNEncoder | DINOv3Encoder:
    """The encoder `spec` describes (a DINOv3 one loads its weights from spec.weights_dir)."""
    if spec.kind == "cnn":
        return CNNEncoder(spec.input_size, spec.embed_dim, spec.depth, spec.width)
    return DINOv3Encoder(_weights_dir(spec), input_size=spec.input_size)


def encoder_spec(encoder: nn.Module) -> EncoderSpec:
    """The spec that rebuilds `encoder` (its weights aside)."""
    if isinstance(encoder, CNNEncoder):
        return EncoderSpec(
            kind="cnn",
            input_size=encoder.input_size,
            embed_dim=encoder.embed_dim,
            depth=encoder.depth,
            width=encoder.width,
        )
    if isinstance(encoder, DINOv3Encoder):
        return EncoderSpec(
            kind="dinov3",
            input_size=encoder.input_size,
            weights_dir=str(encoder.model.name_or_path),
        )
    raise InvalidConfig("encoder", type(encoder).__name__, "CNNEncoder or DINOv3Encoder")


def fit_model_config(model: SurgLATConfig, spec: EncoderSpec) -> SurgLATConfig:
    """`model` with input_size, grid and embed_dim of the encoder `spec` describes (a DINOv3
    spec reads its config.json, not its weights)."""
    if spec.kind == "cnn":
        side, width = _cnn_grid(spec.input_size, spec.depth), spec.embed_dim
    else:
        config = _dinov3_config(_weights_dir(spec), need_weights=False)
        side, width = _vit_grid(spec.input_size, int(config.patch_size)), int(config.hidden_size)
    return replace(model, input_size=spec.input_size, grid=side, embed_dim=width)
