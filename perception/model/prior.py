"""Memory-conditioned prior center (paper Sec. III-B-2)."""

from __future__ import annotations

import torch
from torch import nn


def gaussian_grid(center: torch.Tensor, grid: tuple[int, int], sigma: float) -> torch.Tensor:
    """A(i, j) = exp(-((x_j - p_x)^2 + (y_i - p_y)^2) / (2 sigma^2)).

    center: (B, 2) normalised (x, y); cell centres x_j = (j + 0.5) / w, y_i = (i + 0.5) / h.
    Returns (B, h * w), row-major.
    """
    h, w = grid
    ys = (torch.arange(h, device=center.device, dtype=center.dtype) + 0.5) / h
    xs = (torch.arange(w, device=center.device, dtype=center.dtype) + 0.5) / w
    dx2 = (xs.view(1, 1, w) - center[:, 0].view(-1, 1, 1)) ** 2
    dy2 = (ys.view(1, h, 1) - center[:, 1].view(-1, 1, 1)) ** 2
    return torch.exp(-(dx2 + dy2) / (2.0 * sigma**2)).reshape(center.shape[0], h * w)


class MemoryPrior(nn.Module):
    """p_t = sigmoid(MLP(mean_k Z_{t-1})); A_t = Gaussian(p_t); F_prior = F_t (1 + alpha A_t).

    Z_prev: (B, K, C), F: (B, h*w, C) -> F_prior (B, h*w, C), p_t (B, 2), A_t (B, h*w).
    alpha is learnable, initialised from the config; sigma is fixed.
    """

    def __init__(self, hidden_dim: int, grid: tuple[int, int], alpha: float, sigma: float):
        super().__init__()
        self.center_mlp = nn.Sequential(
            nn.LayerNorm(hidden_dim),
            nn.Linear(hidden_dim, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, 2),
        )
        self.alpha = nn.Parameter(torch.tensor(float(alpha)))
        self.grid = grid
        self.sigma = sigma

    def forward(
        self, features: torch.Tensor, z_prev: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        p = torch.sigmoid(self.center_mlp(z_prev.mean(dim=1)))  # (B, 2)
        a = gaussian_grid(p, self.grid, self.sigma)  # (B, h*w)
        return features * (1.0 + self.alpha * a.unsqueeze(-1)), p, a
