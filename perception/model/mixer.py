"""Spatial token mixer with learnable evidence tokens (paper Sec. III-B-2)."""

from __future__ import annotations

import torch
from torch import nn

from perception.model.attention import FewQueryCrossAttention, SelfAttentionLayer


class SpatialTransformer(nn.Module):
    """F'_t = SpatialTransformer(F_prior); S_t = CrossAttn(Q_s, F'_t, F'_t), then SelfAttn + FFN.

    F_prior: (B, h*w, C) -> F' (B, h*w, C), S (B, M, C) with M learnable evidence queries Q_s.
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        num_layers: int,
        ffn_ratio: int,
        num_evidence: int,
        dropout: float,
    ):
        super().__init__()
        self.dense = nn.ModuleList(
            [
                SelfAttentionLayer(hidden_dim, num_heads, ffn_ratio, dropout)
                for _ in range(num_layers)
            ]
        )
        self.dense_norm = nn.LayerNorm(hidden_dim)
        self.queries = nn.Parameter(torch.randn(num_evidence, hidden_dim) * 0.02)  # Q_s
        self.read = FewQueryCrossAttention(hidden_dim, num_heads, dropout)
        self.refine = SelfAttentionLayer(hidden_dim, num_heads, 4, dropout)

    def forward(self, f_prior: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = f_prior
        for layer in self.dense:
            x = layer(x)
        f_refined = self.dense_norm(x)
        q = self.queries.unsqueeze(0).expand(f_prior.shape[0], -1, -1)
        s = q + self.read(q, f_refined)
        return f_refined, self.refine(s)
