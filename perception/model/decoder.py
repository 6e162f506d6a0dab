"""State-conditioned heatmap and ROI decoder (paper Sec. III-B-4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from perception.model.attention import StateToTokenAttention


class StateConditionedDecoder(nn.Module):
    """G_t = F'_t + CrossAttn(F'_t, Z_t);  G~_t = G_t (1 + g(Z_t)) + b(Z_t)  (FiLM);
    H_t = ConvHead(G~_t) at heatmap_size; log s_t = ScaleHead([mean Z_t, sum softmax(H_t) G~_t]).

    With center_decoding = "regression", c_t = sigmoid(RegHead(same input)) instead of the heatmap.

    f_refined: (B, h*w, C), z: (B, K, C) ->
    heatmap logits (B, Hm, Hm), log_size (B, 2) log of normalised (w, h), regressed center (B, 2)
    or None.
    """

    def __init__(
        self,
        hidden_dim: int,
        num_heads: int,
        grid: tuple[int, int],
        heatmap_size: int,
        dropout: float,
        regression: bool = False,
    ):
        super().__init__()
        self.grid = grid
        self.heatmap_size = heatmap_size
        self.state_to_token = StateToTokenAttention(hidden_dim, num_heads)
        self.film = nn.Linear(hidden_dim, 2 * hidden_dim)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        # 1x1 reduce then 3x3: keeps the head at ~5 % of the cost of a C -> C 3x3 conv at 32 x 32
        mid = max(hidden_dim // 4, 8)
        self.conv = nn.Sequential(
            nn.Conv2d(hidden_dim, mid, 1),
            nn.GroupNorm(8 if mid % 8 == 0 else 1, mid),
            nn.GELU(),
            nn.Conv2d(mid, mid, 3, padding=1),
            nn.GELU(),
            nn.Conv2d(mid, mid, 3, padding=1),
            nn.GELU(),
        )
        self.logit = nn.Conv2d(mid, 1, 1)
        nn.init.constant_(self.logit.bias, -4.0)  # start near the background level of G(c*)
        self.scale_head = nn.Sequential(
            nn.LayerNorm(hidden_dim + mid),
            nn.Linear(hidden_dim + mid, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, 2),
        )
        # only built for center_decoding = "regression" (no unused parameters otherwise)
        self.reg_head = (
            nn.Sequential(
                nn.LayerNorm(hidden_dim + mid),
                nn.Linear(hidden_dim + mid, hidden_dim),
                nn.GELU(),
                nn.Linear(hidden_dim, 2),
            )
            if regression
            else None
        )

    def forward(
        self, f_refined: torch.Tensor, z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        b, _, c = f_refined.shape
        h, w = self.grid
        g = f_refined + self.state_to_token(f_refined, z)
        gain, bias = self.film(z.mean(1)).chunk(2, dim=-1)  # (B, C) each
        g = g * (1.0 + gain.unsqueeze(1)) + bias.unsqueeze(1)
        grid = g.transpose(1, 2).reshape(b, c, h, w)
        if (h, w) != (self.heatmap_size, self.heatmap_size):
            grid = F.interpolate(
                grid,
                size=(self.heatmap_size, self.heatmap_size),
                mode="bilinear",
                align_corners=False,
            )
        feat = self.conv(grid)  # (B, mid, Hm, Hm)
        heatmap = self.logit(feat).squeeze(1)  # (B, Hm, Hm)
        attn = torch.softmax(heatmap.flatten(1), dim=-1)  # (B, Hm*Hm)
        pooled = torch.einsum("bn,bcn->bc", attn, feat.flatten(2))
        head_in = torch.cat([z.mean(1), pooled], dim=-1)
        reg = torch.sigmoid(self.reg_head(head_in)) if self.reg_head is not None else None
        return heatmap, self.scale_head(head_in), reg
