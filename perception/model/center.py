"""Differentiable center decoding from a heatmap (paper Sec. III-B-4 and Table V)."""

from __future__ import annotations

import torch


def _coords(n: int, like: torch.Tensor) -> torch.Tensor:
    """Normalised cell-centre coordinates (n,): (i + 0.5) / n."""
    return (torch.arange(n, device=like.device, dtype=like.dtype) + 0.5) / n


def axis_soft_argmax(heatmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """P_x = Softmax(LogSumExp_y H), P_y = Softmax(LogSumExp_x H), c = (E_Px[x], E_Py[y]).

    heatmap: (B, Hm, Wm) logits -> center (B, 2) normalised (x, y), P_x (B, Wm), P_y (B, Hm).
    """
    p_x = torch.softmax(torch.logsumexp(heatmap, dim=1), dim=-1)
    p_y = torch.softmax(torch.logsumexp(heatmap, dim=2), dim=-1)
    cx = (p_x * _coords(heatmap.shape[2], heatmap)).sum(-1)
    cy = (p_y * _coords(heatmap.shape[1], heatmap)).sum(-1)
    return torch.stack([cx, cy], dim=-1), p_x, p_y


def full_soft_argmax(heatmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """P = Softmax over all cells of H; c = E_P[(x, y)]. Marginals of P are returned as P_x, P_y.

    heatmap: (B, Hm, Wm) logits -> center (B, 2), P_x (B, Wm), P_y (B, Hm).
    """
    b, h, w = heatmap.shape
    p = torch.softmax(heatmap.reshape(b, h * w), dim=-1).reshape(b, h, w)
    p_x, p_y = p.sum(1), p.sum(2)
    cx = (p_x * _coords(w, heatmap)).sum(-1)
    cy = (p_y * _coords(h, heatmap)).sum(-1)
    return torch.stack([cx, cy], dim=-1), p_x, p_y
