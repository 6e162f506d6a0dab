"""Visual token projection (paper Sec. III-B-1, "Visual Token Encoding")."""

from __future__ import annotations

import math

import torch
from torch import nn

from perception.errors import InvalidShape


def sincos_pos_embed_2d(h: int, w: int, dim: int) -> torch.Tensor:
    """Fixed 2D sine-cosine positional embedding, (h * w, dim), row-major.

    Half of the channels encode the row (y), half the column (x), each as
    [sin(pos * f_k), cos(pos * f_k)] with f_k = 10000^(-k / (dim / 4)).
    """
    if dim % 4 != 0:
        raise InvalidShape("positional embedding dim", "a multiple of 4", (dim,))
    quarter = dim // 4
    freq = torch.exp(-math.log(10000.0) * torch.arange(quarter, dtype=torch.float32) / quarter)
    ys, xs = torch.meshgrid(
        torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij"
    )
    ey = ys.reshape(-1, 1) * freq  # (h*w, dim/4)
    ex = xs.reshape(-1, 1) * freq
    return torch.cat([ey.sin(), ey.cos(), ex.sin(), ex.cos()], dim=1)


class TokenProjection(nn.Module):
    """F_t = LN(W tokens) + PE_2d: encoder tokens (B, h*w, D) -> projected tokens (B, h*w, C)."""

    def __init__(self, embed_dim: int, hidden_dim: int, grid: tuple[int, int]):
        super().__init__()
        self.proj = nn.Linear(embed_dim, hidden_dim)
        self.norm = nn.LayerNorm(hidden_dim)
        self.grid = grid
        self.embed_dim = embed_dim
        self.register_buffer(
            "pos", sincos_pos_embed_2d(grid[0], grid[1], hidden_dim), persistent=False
        )

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        n = self.grid[0] * self.grid[1]
        if tokens.ndim != 3 or tokens.shape[1] != n or tokens.shape[2] != self.embed_dim:
            raise InvalidShape("encoder tokens", f"(B, {n}, {self.embed_dim})", tuple(tokens.shape))
        return self.norm(self.proj(tokens)).add_(self.pos)  # in place: LN keeps its input
