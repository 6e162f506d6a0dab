"""SurgLAT: (H_t, B_t, Z_t) = Phi(I_t, Z_{t-1}, Z_s, Z_l)  (paper Eq. 1).

`SurgLATHeads` is everything after the encoder (operates on tokens, so tokens of
a frozen encoder can be cached); `SurgLAT` adds the encoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from perception.backbones import Encoder
from perception.config import SurgLATConfig
from perception.errors import InvalidConfig, InvalidShape
from perception.model.center import axis_soft_argmax, full_soft_argmax
from perception.model.decoder import StateConditionedDecoder
from perception.model.embedding import TokenProjection
from perception.model.memory import MemoryState, SourceSelectiveMemory
from perception.model.mixer import SpatialTransformer
from perception.model.prior import MemoryPrior


@dataclass(frozen=True)
class StepOutput:
    """Per-frame outputs in normalised input coordinates (letterboxed square input).

    heatmap: (B, Hm, Hm) logits H_t.  center: (B, 2) c_t = (x, y).  log_size: (B, 2) log (w, h).
    p_x: (B, Hm), p_y: (B, Hm) axis distributions.  prior_center: (B, 2) p_t (NaN if prior off).
    weights: (B, 3) router weights [w^c, w^s, w^l].  score: (B,) sigmoid(max H_t).
    """

    heatmap: torch.Tensor
    center: torch.Tensor
    log_size: torch.Tensor
    p_x: torch.Tensor
    p_y: torch.Tensor
    prior_center: torch.Tensor
    weights: torch.Tensor
    score: torch.Tensor

    @property
    def box(self) -> torch.Tensor:
        """B_t = [x - w/2, y - h/2, x + w/2, y + h/2], (B, 4) normalised."""
        half = self.log_size.exp() / 2.0
        return torch.cat([self.center - half, self.center + half], dim=-1)


@dataclass(frozen=True)
class SequenceOutput:
    """StepOutput fields stacked over time: heatmap (B, T, Hm, Hm), center (B, T, 2), ..."""

    heatmap: torch.Tensor
    center: torch.Tensor
    log_size: torch.Tensor
    p_x: torch.Tensor
    p_y: torch.Tensor
    prior_center: torch.Tensor
    weights: torch.Tensor
    score: torch.Tensor


class SurgLATHeads(nn.Module):
    """Projection + prior + spatial transformer + latent memory + decoder on encoder tokens."""

    def __init__(self, config: SurgLATConfig):
        super().__init__()
        self.config = config
        c = config
        grid = (c.grid, c.grid)
        self.projection = TokenProjection(c.embed_dim, c.hidden_dim, grid)
        self.prior = (
            MemoryPrior(c.hidden_dim, grid, c.prior_alpha, c.prior_sigma) if c.use_prior else None
        )
        self.mixer = SpatialTransformer(
            c.hidden_dim,
            c.num_heads,
            c.dense_layers,
            c.dense_ffn_ratio,
            c.num_evidence_tokens,
            c.dropout,
        )
        self.memory = SourceSelectiveMemory(
            c.hidden_dim,
            c.num_heads,
            c.num_state_tokens,
            c.short_cache,
            c.long_cache,
            c.long_stride,
            c.num_prototypes,
            c.gamma_init,
            c.dropout,
            use_short=c.use_short_memory and c.recurrent_state,
            use_long=c.use_long_memory and c.recurrent_state,
        )
        self.decoder = StateConditionedDecoder(
            c.hidden_dim,
            c.num_heads,
            grid,
            c.heatmap_size,
            c.dropout,
            regression=c.center_decoding == "regression",
        )

    def init_state(self, batch: int, device: torch.device | str | None = None) -> MemoryState:
        return self.memory.init_state(batch, device)

    def step(self, tokens: torch.Tensor, state: MemoryState) -> tuple[StepOutput, MemoryState]:
        """tokens: (B, h*w, D) of frame t, state at t-1 -> outputs at t, state at t."""
        if tokens.shape[0] != state.z.shape[0]:
            raise InvalidShape(
                "tokens", f"batch {state.z.shape[0]} (the state's batch)", tuple(tokens.shape)
            )
        f = self.projection(tokens)  # F_t (B, N, C)
        z_prev = (
            state.z
            if self.config.recurrent_state
            else self.memory.init_state(tokens.shape[0], tokens.device).z
        )
        if self.prior is not None:
            f, prior_center, _ = self.prior(f, z_prev)
        else:
            prior_center = torch.full((f.shape[0], 2), float("nan"), device=f.device, dtype=f.dtype)
        f_refined, s = self.mixer(f)  # F'_t (B, N, C), S_t (B, M, C)
        z, weights = self.memory(s, z_prev, state)  # Z_t (B, K, C)
        heatmap, log_size, reg_center = self.decoder(f_refined, z)
        mode = self.config.center_decoding
        if mode == "axis":
            center, p_x, p_y = axis_soft_argmax(heatmap)
        elif mode == "full":
            center, p_x, p_y = full_soft_argmax(heatmap)
        elif reg_center is not None:
            _, p_x, p_y = axis_soft_argmax(heatmap)
            center = reg_center
        else:
            raise InvalidConfig("center_decoding", mode, "'axis', 'full' or 'regression'")
        score = torch.sigmoid(heatmap.flatten(1).max(dim=1).values)
        out = StepOutput(heatmap, center, log_size, p_x, p_y, prior_center, weights, score)
        return out, self.memory.advance(state, z)

    def forward_sequence(
        self, tokens: torch.Tensor, state: MemoryState | None = None
    ) -> tuple[SequenceOutput, MemoryState]:
        """tokens: (B, T, h*w, D) -> outputs stacked over T, final state. Strictly causal."""
        if tokens.ndim != 4:
            raise InvalidShape("tokens", "(B, T, h*w, D)", tuple(tokens.shape))
        if state is None:
            state = self.init_state(tokens.shape[0], tokens.device)
        outs: list[StepOutput] = []
        for t in range(tokens.shape[1]):
            out, state = self.step(tokens[:, t], state)
            outs.append(out)
        stacked = {
            name: torch.stack([getattr(o, name) for o in outs], dim=1)
            for name in (
                "heatmap",
                "center",
                "log_size",
                "p_x",
                "p_y",
                "prior_center",
                "weights",
                "score",
            )
        }
        return SequenceOutput(**stacked), state


class SurgLAT(nn.Module):
    """Encoder + SurgLATHeads. images are RGB float (B, 3, S, S) in [0, 1], letterboxed."""

    def __init__(self, encoder: Encoder, config: SurgLATConfig):
        super().__init__()
        if tuple(encoder.grid) != (config.grid, config.grid):
            raise InvalidConfig("grid", config.grid, f"the encoder's grid {encoder.grid}")
        if encoder.embed_dim != config.embed_dim:
            raise InvalidConfig(
                "embed_dim", config.embed_dim, f"the encoder's width {encoder.embed_dim}"
            )
        if encoder.input_size != config.input_size:
            raise InvalidConfig(
                "input_size", config.input_size, f"the encoder's {encoder.input_size}"
            )
        if not isinstance(encoder, nn.Module):
            raise InvalidConfig("encoder", type(encoder).__name__, "a torch.nn.Module")
        self.encoder = encoder
        self.heads = SurgLATHeads(config)
        self.config = config

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, 3, S, S) -> tokens (B, h*w, D)."""
        return self.encoder.encode(images)

    def encode_sequence(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, T, 3, S, S) -> tokens (B, T, h*w, D); frames are encoded independently."""
        b, t = images.shape[:2]
        return self.encoder.encode(images.flatten(0, 1)).unflatten(0, (b, t))

    def init_state(self, batch: int, device: torch.device | str | None = None) -> MemoryState:
        return self.heads.init_state(batch, device)

    def step(self, images: torch.Tensor, state: MemoryState) -> tuple[StepOutput, MemoryState]:
        return self.heads.step(self.encode(images), state)

    def forward(
        self, x: torch.Tensor, state: MemoryState | None = None, is_tokens: bool = False
    ) -> tuple[SequenceOutput, MemoryState]:
        """x: images (B, T, 3, S, S), or encoder tokens (B, T, h*w, D) when is_tokens
        (cached tokens of a frozen encoder) -> SequenceOutput, final state."""
        if is_tokens:
            return self.heads.forward_sequence(x, state)
        if x.ndim != 5:
            raise InvalidShape("images", "(B, T, 3, S, S)", tuple(x.shape))
        return self.heads.forward_sequence(self.encode_sequence(x), state)
