"""Configuration of SurgLAT, its encoder, its loss and its training: every default, once.

Every field carries the paper's default (SurgLAT, Sec. III-B and Sec. V-A
"Implementation Details") or, where the paper is silent, the project's choice,
marked "[project]". Ablation switches follow the paper's ablation tables.

Each field is declared once: its default, and in its metadata (`perception.schema.doc`)
its help text (what the field is) and its command-line spelling. `python -m perception
train` generates its flags from these classes (`perception.flags`), and a run's resolved
`TrainConfig` is written to `RUN/config.json`, which `--config` replays. The classes
import no torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal, get_args

from perception.errors import InvalidConfig
from perception.schema import Config, doc

CenterDecoding = Literal["axis", "full", "regression"]
CENTER_DECODINGS: tuple[str, ...] = get_args(CenterDecoding)
EncoderKind = Literal["cnn", "dinov3"]
ENCODER_KINDS: tuple[str, ...] = get_args(EncoderKind)

_FROM_ENCODER = "; in training taken from the encoder"


def _positive_ints(config: object, names: tuple[str, ...], prefix: str = "") -> None:
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise InvalidConfig(prefix + name, value, "a positive integer")


@dataclass(frozen=True)
class SurgLATConfig(Config):
    """SurgLAT architecture (the heads after the encoder). Defaults reproduce the paper."""

    input_size: int = field(
        default=512,
        metadata=doc("square network input [px]; paper: 512 x 512" + _FROM_ENCODER, cli=False),
    )
    grid: int = field(
        default=32,
        metadata=doc("token grid side; paper: 512 / 16 (ViT-B/16) = 32" + _FROM_ENCODER, cli=False),
    )
    embed_dim: int = field(
        default=768,
        metadata=doc("encoder token width D; DINOv3 ViT-B/16: 768" + _FROM_ENCODER, cli=False),
    )
    hidden_dim: int = field(default=256, metadata=doc("hidden width C; paper: 256"))
    num_heads: int = field(
        default=8, metadata=doc("attention heads in every attention block [project]")
    )
    dense_layers: int = field(
        default=1, metadata=doc("dense self-attention layers of the spatial mixer [project]")
    )
    dense_ffn_ratio: int = field(
        default=2, metadata=doc("FFN width / C in the dense layers [project]")
    )
    num_evidence_tokens: int = field(
        default=16, metadata=doc("learnable evidence tokens; paper: 16")
    )
    num_state_tokens: int = field(default=4, metadata=doc("latent state tokens; paper: 4"))
    short_cache: int = field(
        default=16, metadata=doc("short-term cache of previous states; paper: 16")
    )
    long_cache: int = field(
        default=64, metadata=doc("long-term cache of previous states; paper: 64")
    )
    long_stride: int = field(
        default=1, metadata=doc("push every k-th state into the long cache [project]")
    )
    num_prototypes: int = field(default=8, metadata=doc("LMPool output prototypes P^l [project]"))
    prior_alpha: float = field(
        default=1.0, metadata=doc("initial alpha in F (1 + alpha A_t), learnable [project]")
    )
    prior_sigma: float = field(
        default=0.12, metadata=doc("std of the prior A_t, in input units [project]")
    )
    gamma_init: float = field(
        default=0.1, metadata=doc("initial learnable residual scale gamma; paper: 0.1")
    )
    dropout: float = field(default=0.0, metadata=doc("attention / FFN dropout [project]"))
    heatmap_size: int = field(default=32, metadata=doc("heatmap side; paper ablation: 16, 32, 64"))
    center_decoding: CenterDecoding = field(
        default="axis",
        metadata=doc(
            "centre from the heatmap: axis / full soft-argmax / regression (paper ablation)"
        ),
    )
    use_prior: bool = field(
        default=True, metadata=doc("memory-conditioned prior centre (paper ablation)", flag="prior")
    )
    use_short_memory: bool = field(
        default=True, metadata=doc("short-term cache (paper ablation)", flag="short-memory")
    )
    use_long_memory: bool = field(
        default=True, metadata=doc("long-term cache (paper ablation)", flag="long-memory")
    )
    recurrent_state: bool = field(
        default=True,
        metadata=doc(
            "carry Z_{t-1} between frames; off restarts from the learned Z_0 every frame [project]"
        ),
    )

    def __post_init__(self) -> None:
        _positive_ints(
            self,
            (
                "input_size",
                "grid",
                "embed_dim",
                "hidden_dim",
                "num_heads",
                "dense_layers",
                "dense_ffn_ratio",
                "num_evidence_tokens",
                "num_state_tokens",
                "short_cache",
                "long_cache",
                "long_stride",
                "num_prototypes",
                "heatmap_size",
            ),
        )
        if self.hidden_dim % self.num_heads != 0:
            raise InvalidConfig(
                "hidden_dim", self.hidden_dim, f"a multiple of num_heads={self.num_heads}"
            )
        if self.center_decoding not in CENTER_DECODINGS:
            raise InvalidConfig(
                "center_decoding", self.center_decoding, f"one of {CENTER_DECODINGS}"
            )
        if not self.prior_sigma > 0.0:
            raise InvalidConfig("prior_sigma", self.prior_sigma, "a positive float")
        if not 0.0 <= self.dropout < 1.0:
            raise InvalidConfig("dropout", self.dropout, "a float in [0, 1)")

    @classmethod
    def no_prior_no_memory(cls, **overrides: Any) -> SurgLATConfig:
        """The paper's ablation row "w/o prior, short and long memory" (Table IV, first row).

        Without prior and caches Z_{t-1} would still carry information between frames; the
        row has no temporal information, so it also sets `recurrent_state=False`.
        """
        base = cls(**overrides)
        return replace(
            base,
            use_prior=False,
            use_short_memory=False,
            use_long_memory=False,
            recurrent_state=False,
        )


@dataclass(frozen=True)
class EncoderSpec(Config):
    """Which frame encoder to build (`perception.backbones.build_encoder`).

    kind "dinov3": the paper's frozen DINOv3 ViT, loaded offline from `weights_dir`; the
    patch size and width in its config.json give the token grid and D. kind "cnn": a
    `CNNEncoder` trained with the heads, grid = input_size / 2**depth, D = embed_dim.
    The fields of the other kind are kept but not used.
    """

    kind: EncoderKind = field(
        default="dinov3",
        metadata=doc(
            "frame encoder: dinov3 (paper, frozen) or cnn (small, trained)", flag="encoder"
        ),
    )
    input_size: int = field(
        default=SurgLATConfig.input_size,
        metadata=doc("square input side the encoder resizes frames to [px]"),
    )
    weights_dir: str = field(
        default="",
        metadata=doc("dinov3: local DINOv3 directory (config.json + weights)", flag="dinov3-dir"),
    )
    embed_dim: int = field(
        default=64, metadata=doc("cnn: token width D [project]", flag="cnn-embed-dim")
    )
    depth: int = field(
        default=3, metadata=doc("cnn: stride-2 conv blocks [project]", flag="cnn-depth")
    )
    width: int = field(
        default=16, metadata=doc("cnn: channels of the first block [project]", flag="cnn-width")
    )

    def __post_init__(self) -> None:
        if self.kind not in ENCODER_KINDS:
            raise InvalidConfig("encoder.kind", self.kind, f"one of {ENCODER_KINDS}")
        _positive_ints(self, ("input_size", "embed_dim", "depth", "width"), "encoder.")
        if not isinstance(self.weights_dir, str):
            raise InvalidConfig("encoder.weights_dir", self.weights_dir, "a directory path")


@dataclass(frozen=True)
class LossWeights(Config):
    """Weights of L = w_hm L_hm + w_center L_center + w_scale L_scale + w_temp L_temp.

    The paper sums the four terms with unit weights (Sec. III-B, "Loss Function").
    """

    hm: float = field(
        default=1.0, metadata=doc("weight of the heatmap loss; paper: 1", flag="w-hm")
    )
    center: float = field(
        default=1.0, metadata=doc("weight of the centre loss; paper: 1", flag="w-center")
    )
    scale: float = field(
        default=1.0, metadata=doc("weight of the scale loss; paper: 1", flag="w-scale")
    )
    temp: float = field(
        default=1.0, metadata=doc("weight of the temporal loss; paper: 1", flag="w-temp")
    )
    hm_sigma: float = field(
        default=1.5,
        metadata=doc("std of the Gaussian heatmap target, in cells at 32 x 32 [project]"),
    )
    log_eps: float = field(
        default=1e-4, metadata=doc("epsilon in log(s + eps) of the scale loss [project]")
    )

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or value < 0:
                raise InvalidConfig(f.name, value, "a non-negative number")
        if self.hm_sigma <= 0:
            raise InvalidConfig("hm_sigma", self.hm_sigma, "a positive number")


@dataclass(frozen=True)
class StageConfig(Config):
    """One training stage (optimiser AdamW, linear warm-up, then cosine decay to 10 % of lr)."""

    name: str = field(metadata=doc("stage name in logs and errors", cli=False))
    epochs: int = field(metadata=doc("epochs; paper: 5 per stage"))
    seq_len: int = field(metadata=doc("frames per clip (stage 1) or segment (stage 2)"))
    lr: float = field(metadata=doc("peak learning rate"))
    weight_decay: float = field(
        default=1e-4, metadata=doc("AdamW weight decay; paper: 1e-4", shared=True)
    )
    batch_size: int = field(
        default=4,
        metadata=doc(
            "clips (stage 1) or parallel videos (stage 2) per step [project]", shared=True
        ),
    )
    clip_stride: int = field(
        default=0, metadata=doc("stage 1: clip start spacing, 0 = seq_len // 2 [project]")
    )
    max_steps: int = field(
        default=0, metadata=doc("cap on optimiser steps in this stage, 0 = none [project]")
    )
    warmup_steps: int = field(default=20, metadata=doc("linear warm-up steps [project]"))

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


STAGE1 = StageConfig("clips", epochs=5, seq_len=32, lr=2e-5)  # paper: T = 32, lr 2e-5
STAGE2 = StageConfig("streaming", epochs=5, seq_len=64, lr=1e-5)  # paper: T = 64, lr 1e-5


@dataclass(frozen=True)
class TrainConfig(Config):
    """A training run (`perception.train.train`): data, model, encoder, loss, both stages.

    `model`'s input_size, grid and embed_dim must match the encoder (the CLI takes them
    from it). Resuming a run refuses a config that differs from the stored one, except in
    the fields that change nothing that is trained (out_dir, num_threads, checkpoint_every,
    device, loader_threads).
    """

    data_root: str = field(metadata=doc("SurgAtt-format data set root", flag="data"))
    out_dir: str = field(
        metadata=doc(
            "run directory (train.log, config.json, last.pt, model.pt)",
            flag="out",
            free_on_resume=True,
        )
    )
    model: SurgLATConfig = field(default=SurgLATConfig(), metadata=doc("architecture"))
    encoder: EncoderSpec = field(default=EncoderSpec(), metadata=doc("frame encoder"))
    loss: LossWeights = field(default=LossWeights(), metadata=doc("loss weights"))
    stage1: StageConfig = field(
        default=STAGE1,
        metadata=doc(
            "stage 1, clips", prefix="stage1-", aliases={"seq_len": "clip-len", "lr": "lr1"}
        ),
    )
    stage2: StageConfig = field(
        default=STAGE2,
        metadata=doc(
            "stage 2, streaming", prefix="stage2-", aliases={"seq_len": "seg-len", "lr": "lr2"}
        ),
    )
    seed: int = field(default=0, metadata=doc("seed of the initial weights and of the data order"))
    split: str = field(default="train", metadata=doc("split of the data set to train on"))
    max_videos: int = field(default=0, metadata=doc("use the split's first N videos, 0 = all"))
    init_from: str = field(
        default="",
        metadata=doc(
            "fine-tune: start from this checkpoint's weights (same architecture; without "
            "--config its run's settings are the base, --data and --out required)"
        ),
    )
    cache_tokens: bool = field(
        default=True, metadata=doc("frozen encoder only: encode every frame once")
    )
    flip: bool = field(
        default=True, metadata=doc("horizontal-flip augmentation (not with cached tokens)")
    )
    grad_clip: float = field(default=1.0, metadata=doc("gradient clipping norm"))
    checkpoint_every: int = field(
        default=50,
        metadata=doc(
            "write last.pt every N optimiser steps (and at epoch ends)", free_on_resume=True
        ),
    )
    num_threads: int = field(
        default=0,
        metadata=doc(
            "torch threads per process, 0 = cores / world size", flag="threads", free_on_resume=True
        ),
    )
    device: str = field(
        default="auto",
        metadata=doc(
            "where the model and batches live: auto (cuda:LOCAL_RANK when CUDA is available, "
            "else cpu), cpu, cuda (cuda:LOCAL_RANK) or cuda:N",
            free_on_resume=True,
        ),
    )
    stream: bool = field(
        default=False,
        metadata=doc(
            "read and letterbox each batch's frames from disk instead of holding the split "
            "in memory (for data sets larger than RAM; with every frame decodable the same "
            "batches and weights; an undecodable frame is a black unlabelled one instead of "
            "being skipped, so a resume keeps the setting)",
        ),
    )
    loader_threads: int = field(
        default=1,
        metadata=doc(
            "with --stream: frames of a clip decoded side by side by this many threads "
            "(OpenCV releases the GIL; the same batches and weights for any number)",
            free_on_resume=True,
        ),
    )

    def __post_init__(self) -> None:
        for name in ("seed", "max_videos", "checkpoint_every", "num_threads"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise InvalidConfig(name, value, "a non-negative integer")
        lt = self.loader_threads
        if not isinstance(lt, int) or isinstance(lt, bool) or lt < 1:
            raise InvalidConfig("loader_threads", lt, "a positive integer")
        if not self.grad_clip > 0:
            raise InvalidConfig("grad_clip", self.grad_clip, "a positive number")
        device = self.device
        if not isinstance(device, str) or not (
            device in ("auto", "cpu", "cuda")
            or (device.startswith("cuda:") and device[5:].isdigit() and device[5:].isascii())
        ):
            raise InvalidConfig("device", device, "auto, cpu, cuda or cuda:N")
