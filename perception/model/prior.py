"""Memory-conditioned prior center (paper Sec. III-B-2)."""

from __future__ import annotations

import torch
from torch import nn


def cell_centres(
    n: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Normalised cell-centre coordinates (n,): (i + 0.5) / n."""
    return (torch.arange(n, device=device, dtype=dtype) + 0.5) / n


def gaussian_grid(
    center: torch.Tensor,
    grid: tuple[int, int],
    sigma: float,
    centres: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """A(i, j) = exp(-((x_j - p_x)^2 + (y_i - p_y)^2) / (2 sigma^2)).

    center: (B, 2) normalised (x, y); cell centres x_j = (j + 0.5) / w, y_i = (i + 0.5) / h,
    passed in as `centres` = (xs (w,), ys (h,)) by callers that keep them, else built here.
    Evaluated as the outer product exp(-(y_i - p_y)^2 / 2 sigma^2) exp(-(x_j - p_x)^2 / 2 sigma^2)
    (h + w exponentials instead of h * w). Returns (B, h * w), row-major.
    """
    h, w = grid
    if centres is None:
        centres = (
            cell_centres(w, center.device, center.dtype),
            cell_centres(h, center.device, center.dtype),
        )
    xs, ys = centres
    gx = torch.exp(-((xs - center[:, 0:1]) ** 2) / (2.0 * sigma**2))  # (B, w)
    gy = torch.exp(-((ys - center[:, 1:2]) ** 2) / (2.0 * sigma**2))  # (B, h)
    return (gy.unsqueeze(2) * gx.unsqueeze(1)).reshape(center.shape[0], h * w)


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
        # cell centres depend on the grid only: built once (not saved in the state dict)
        self.register_buffer("xs", cell_centres(grid[1]), persistent=False)
        self.register_buffer("ys", cell_centres(grid[0]), persistent=False)

    def forward(
        self, features: torch.Tensor, z_prev: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        p = torch.sigmoid(self.center_mlp(z_prev.mean(dim=1)))  # (B, 2)
        a = gaussian_grid(p, self.grid, self.sigma, (self.xs, self.ys))  # (B, h*w)
        return features * (1.0 + self.alpha * a.unsqueeze(-1)), p, a
