"""Hyperparameters of SurgLAT and its training objective.

Every field carries the paper's default (SurgLAT, Sec. III-B and Sec. V-A
"Implementation Details") or, where the paper is silent, the project's choice,
marked "[project]". Ablation switches follow the paper's ablation tables.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

from perception.errors import InvalidConfig

CenterDecoding = Literal["axis", "full", "regression"]
CENTER_DECODINGS: tuple[str, ...] = ("axis", "full", "regression")


@dataclass(frozen=True)
class SurgLATConfig:
    """SurgLAT architecture. Defaults reproduce the paper's configuration."""

    input_size: int = 512  # square network input [px]; paper: frames resized to 512 x 512
    grid: int = 32  # token grid side; paper: 512 / 16 (ViT-B/16) = 32 x 32 tokens
    embed_dim: int = 768  # encoder token width D; DINOv3 ViT-B/16 hidden size
    hidden_dim: int = 256  # C; paper: "projected to a hidden dimension of C = 256"
    num_heads: int = 8  # [project] attention heads in every attention block
    dense_layers: int = 1  # [project] dense self-attention layers of the spatial transformer
    dense_ffn_ratio: int = 2  # [project] FFN width / C in the dense layers (CPU budget)
    num_evidence_tokens: int = 16  # paper: "16 learnable evidence tokens"
    num_state_tokens: int = 4  # paper: "4 latent state tokens"
    short_cache: int = 16  # paper: short-term cache of 16 previous states
    long_cache: int = 64  # paper: long-term cache of 64 previous states
    long_stride: int = 1  # [project] push every k-th state into the long cache (paper: 1)
    num_prototypes: int = 8  # [project] LMPool output prototypes P^l
    prior_alpha: float = 1.0  # [project] initial alpha in F (1 + alpha A_t); learnable
    prior_sigma: float = 0.12  # [project] std of the Gaussian prior A_t, in input-normalised units
    gamma_init: float = 0.1  # paper: learnable residual scale gamma initialised to 0.1
    dropout: float = 0.0  # [project] attention / FFN dropout
    heatmap_size: int = 32  # paper ablation: 16, 32 (default), 64
    center_decoding: CenterDecoding = "axis"  # paper ablation: axis / full soft-argmax / regression
    use_prior: bool = True  # paper ablation: memory-conditioned prior center on/off
    use_short_memory: bool = True  # paper ablation: short-term cache on/off
    use_long_memory: bool = True  # paper ablation: long-term cache on/off
    # [project] carry Z_{t-1} between frames. The paper's "w/o prior & memory" row has no
    # temporal information, so that ablation also restarts from the learned Z_0 each frame.
    recurrent_state: bool = True

    def __post_init__(self) -> None:
        positive = (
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
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidConfig(name, value, "a positive integer")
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
        """The paper's ablation row "w/o prior, short and long memory" (Table IV, first row)."""
        base = cls(**overrides)
        return replace(
            base,
            use_prior=False,
            use_short_memory=False,
            use_long_memory=False,
            recurrent_state=False,
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SurgLATConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidConfig("<keys>", unknown, f"fields of SurgLATConfig: {sorted(known)}")
        return cls(**data)


@dataclass(frozen=True)
class LossWeights:
    """Weights of L = w_hm L_hm + w_center L_center + w_scale L_scale + w_temp L_temp.

    The paper sums the four terms with unit weights (Sec. III-B, "Loss Function").
    """

    hm: float = 1.0  # paper: 1
    center: float = 1.0  # paper: 1
    scale: float = 1.0  # paper: 1
    temp: float = 1.0  # paper: 1
    hm_sigma: float = 1.5  # [project] std of the Gaussian target G(c*) in heatmap cells at 32 x 32
    log_eps: float = 1e-4  # [project] epsilon in log(s + eps)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or value < 0:
                raise InvalidConfig(f.name, value, "a non-negative number")
        if self.hm_sigma <= 0:
            raise InvalidConfig("hm_sigma", self.hm_sigma, "a positive number")
