"""Training objective of SurgLAT (paper Sec. III-B-5).

    L = w_hm L_hm + w_center L_center + w_scale L_scale + w_temp L_temp

Centers are compared in heatmap-cell units (normalised coordinate x heatmap side), so
SmoothL1's quadratic zone (|e| < 1) is one cell wide whatever the heatmap size.
Shapes: heatmap (B, T, Hm, Hm) logits; center, target_center (B, T, 2) normalised (x, y);
log_size (B, T, 2); target_size (B, T, 2) normalised (w, h); valid (B, T) bool.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from perception.config import LossWeights
from perception.model.surglat import SequenceOutput


def gaussian_target(center: torch.Tensor, size: int, sigma_cells: float) -> torch.Tensor:
    """G(c*)(i, j) = exp(-((j + 0.5 - c*_x S)^2 + (i + 0.5 - c*_y S)^2) / (2 sigma^2)).

    center: (..., 2) normalised -> (..., S, S) with peak 1 at c* (sigma in cells).
    """
    idx = torch.arange(size, device=center.device, dtype=center.dtype) + 0.5
    dx2 = (idx - center[..., 0:1] * size) ** 2  # (..., S) over x
    dy2 = (idx - center[..., 1:2] * size) ** 2  # (..., S) over y
    return torch.exp(-(dy2.unsqueeze(-1) + dx2.unsqueeze(-2)) / (2.0 * sigma_cells**2))


def axis_target(coord: torch.Tensor, size: int, sigma_cells: float) -> torch.Tensor:
    """1-D Gaussian over the `size` bins around coord * size, normalised to sum 1: (..., S)."""
    idx = torch.arange(size, device=coord.device, dtype=coord.dtype) + 0.5
    g = torch.exp(-((idx - coord.unsqueeze(-1) * size) ** 2) / (2.0 * sigma_cells**2))
    return g / g.sum(-1, keepdim=True)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


@dataclass(frozen=True)
class LossTerms:
    total: torch.Tensor
    hm: torch.Tensor
    center: torch.Tensor
    scale: torch.Tensor
    temp: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {
            k: float(getattr(self, k).detach()) for k in ("total", "hm", "center", "scale", "temp")
        }


def heatmap_loss(
    heatmap: torch.Tensor, target_center: torch.Tensor, valid: torch.Tensor, sigma_cells: float
) -> torch.Tensor:
    """L_hm = BCEWithLogits(H_t, G(c*_t)), mean over cells and valid frames."""
    g = gaussian_target(target_center, heatmap.shape[-1], sigma_cells)
    per_frame = F.binary_cross_entropy_with_logits(heatmap, g, reduction="none").mean((-1, -2))
    return _masked_mean(per_frame, valid)


def center_loss(
    center: torch.Tensor,
    p_x: torch.Tensor,
    p_y: torch.Tensor,
    target_center: torch.Tensor,
    valid: torch.Tensor,
    sigma_cells: float,
) -> torch.Tensor:
    """L_center = L_axis + SmoothL1(c_t, c*_t); L_axis = CE(P_x, bins(x*)) + CE(P_y, bins(y*)).

    The axis targets are 1-D Gaussians (sigma in cells) over the bins, so L_axis is minimal,
    and its gradient zero, when P_x, P_y equal the target distributions.
    """
    size = p_x.shape[-1]
    tx = axis_target(target_center[..., 0], size, sigma_cells)
    ty = axis_target(target_center[..., 1], size, sigma_cells)
    ce = -(tx * p_x.clamp_min(1e-12).log()).sum(-1) - (ty * p_y.clamp_min(1e-12).log()).sum(-1)
    l1 = F.smooth_l1_loss(center * size, target_center * size, reduction="none").sum(-1)
    return _masked_mean(ce + l1, valid)


def scale_loss(
    log_size: torch.Tensor, target_size: torch.Tensor, valid: torch.Tensor, eps: float
) -> torch.Tensor:
    """L_scale = SmoothL1(log(s_t + eps), log(s*_t + eps)); log_size is log s_t."""
    pred = torch.log(log_size.exp() + eps)
    l1 = F.smooth_l1_loss(pred, torch.log(target_size + eps), reduction="none").sum(-1)
    return _masked_mean(l1, valid)


def temporal_loss(
    center: torch.Tensor, target_center: torch.Tensor, valid: torch.Tensor, size: int
) -> torch.Tensor:
    """L_temp = 1/(T-1) sum_{t=2..T} SmoothL1(c_t - c_{t-1}, c*_t - c*_{t-1}) (cell units)."""
    if center.shape[1] < 2:
        return center.sum() * 0.0
    d_pred = (center[:, 1:] - center[:, :-1]) * size
    d_true = (target_center[:, 1:] - target_center[:, :-1]) * size
    both = valid[:, 1:] & valid[:, :-1]
    return _masked_mean(F.smooth_l1_loss(d_pred, d_true, reduction="none").sum(-1), both)


def surglat_loss(
    out: SequenceOutput,
    target_center: torch.Tensor,
    target_size: torch.Tensor,
    valid: torch.Tensor,
    weights: LossWeights,
) -> LossTerms:
    """Weighted sum of the four terms over a (B, T) sequence."""
    size = out.heatmap.shape[-1]
    sigma = weights.hm_sigma * size / 32.0  # the same physical width at every heatmap size
    hm = heatmap_loss(out.heatmap, target_center, valid, sigma)
    ctr = center_loss(out.center, out.p_x, out.p_y, target_center, valid, sigma)
    scl = scale_loss(out.log_size, target_size, valid, weights.log_eps)
    tmp = temporal_loss(out.center, target_center, valid, size)
    total = weights.hm * hm + weights.center * ctr + weights.scale * scl + weights.temp * tmp
    return LossTerms(total, hm, ctr, scl, tmp)
