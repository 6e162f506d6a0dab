"""State-conditioned heatmap and ROI decoder (paper Sec. III-B-4)."""

from __future__ import annotations

from itertools import islice

import torch
import torch.nn.functional as F
from torch import nn

from perception.model.attention import StateToTokenAttention


class StateConditionedDecoder(nn.Module):
    """G_t = F'_t + CrossAttn(F'_t, Z_t);  G~_t = G_t (1 + g(Z_t)) + b(Z_t)  (FiLM);
    U_t = ConvHead(G~_t) at heatmap_size (mid channels); H_t = Logit(U_t);
    log s_t = ScaleHead([mean Z_t, sum softmax(H_t) U_t]).

    With center_decoding = "regression", c_t = sigmoid(RegHead(same input)) instead of the heatmap.

    G~_t is never built: ConvHead starts with a 1x1 conv (W_r, b_r), CrossAttn(F'_t, Z_t) =
    A^T V + b_o (`StateToTokenAttention.factors`) and FiLM is a per-channel affine map, so
    W_r G~_t + b_r = W' F'_t + (W' V^T) A + (W' b_o + W_r b(Z_t) + b_r) with
    W' = W_r diag(1 + g(Z_t)). The 1x1 conv thus reads the C-wide tokens once, straight into
    its mid-wide (B, mid, h, w) output; the interpolation to heatmap_size (bilinear, a convex
    combination of pixels) commutes with it and runs on the mid channels.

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
        b = f_refined.shape[0]
        h, w = self.grid
        attn, values = self.state_to_token.factors(f_refined, z)  # (B, nh*K, N), (B, nh*K, C)
        gain, bias = self.film(z.mean(1)).chunk(2, dim=-1)  # (B, C) each
        reduce = self.conv[0]  # 1x1 conv C -> mid
        w_r = reduce.weight.flatten(1)  # (mid, C)
        w_film = w_r * (1.0 + gain).unsqueeze(1)  # W' (B, mid, C)
        b_film = w_film @ self.state_to_token.o.bias + bias @ w_r.t() + reduce.bias  # (B, mid)
        y = torch.baddbmm(b_film.unsqueeze(1), f_refined, w_film.transpose(1, 2))  # (B, N, mid)
        y = torch.baddbmm(y, attn.transpose(1, 2), values @ w_film.transpose(1, 2))
        # tokens are row-major (h, w), so (B, N, mid) is the channels-last layout oneDNN's
        # convolutions prefer: no transpose is materialised
        feat = y.view(b, h, w, -1).permute(0, 3, 1, 2)  # (B, mid, h, w), channels last
        if (h, w) != (self.heatmap_size, self.heatmap_size):
            feat = F.interpolate(
                feat,
                size=(self.heatmap_size, self.heatmap_size),
                mode="bilinear",
                align_corners=False,
            )
        for layer in islice(self.conv, 1, None):
            feat = layer(feat)  # (B, mid, Hm, Hm)
        heatmap = self.logit(feat).squeeze(1)  # (B, Hm, Hm)
        attn = torch.softmax(heatmap.flatten(1), dim=-1)  # (B, Hm*Hm)
        pooled = torch.einsum("bn,bcn->bc", attn, feat.flatten(2))
        head_in = torch.cat([z.mean(1), pooled], dim=-1)
        reg = torch.sigmoid(self.reg_head(head_in)) if self.reg_head is not None else None
        return heatmap, self.scale_head(head_in), reg
