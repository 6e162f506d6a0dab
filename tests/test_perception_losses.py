"""Losses: minimal at a perfect prediction, larger away from it."""

from __future__ import annotations

import torch

from perception.config import LossWeights
from perception.losses import (
    axis_target,
    center_loss,
    gaussian_target,
    heatmap_loss,
    scale_loss,
    surglat_loss,
    temporal_loss,
)
from perception.model.center import axis_soft_argmax
from perception.model.surglat import SequenceOutput

S = 16


def _targets(b=2, t=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    center = 0.3 + 0.4 * torch.rand(b, t, 2, generator=g, dtype=torch.float64)
    size = 0.1 + 0.2 * torch.rand(b, t, 2, generator=g, dtype=torch.float64)
    return center, size, torch.ones(b, t, dtype=torch.bool)


def test_scale_and_temporal_zero_at_perfect_prediction():
    center, size, valid = _targets()
    assert float(scale_loss(size.log(), size, valid, 1e-4)) < 1e-20
    assert float(temporal_loss(center, center, valid, S)) == 0.0
    assert float(scale_loss((size * 1.3).log(), size, valid, 1e-4)) > 0.01
    shifted = center.clone()
    shifted[:, 2:] += 0.05
    assert float(temporal_loss(shifted, center, valid, S)) > 0.0


def test_heatmap_loss_minimal_at_target_logits():
    center, _, valid = _targets()
    g = gaussian_target(center, S, 1.5).clamp(1e-6, 1 - 1e-6)
    best = g.log() - (1 - g).log()  # logit(G): the BCE minimiser
    best.requires_grad_(True)
    loss = heatmap_loss(best, center, valid, 1.5)
    loss.backward()
    assert float(best.grad.abs().max()) < 1e-6  # stationary point
    for scale in (0.8, 1.2):
        assert float(heatmap_loss(best.detach() * scale, center, valid, 1.5)) > float(loss.detach())


def test_center_loss_minimal_when_axes_match_targets():
    center, _, valid = _targets()
    px = axis_target(center[..., 0], S, 1.5)
    py = axis_target(center[..., 1], S, 1.5)
    ideal = center_loss(center, px, py, center, valid, 1.5)
    entropy = -(px * px.log()).sum(-1) - (py * py.log()).sum(-1)
    torch.testing.assert_close(ideal, entropy.mean())  # CE = entropy, SmoothL1 = 0
    worse = center_loss(
        center + 0.1,
        axis_target(center[..., 0] + 0.1, S, 1.5),
        axis_target(center[..., 1] + 0.1, S, 1.5),
        center,
        valid,
        1.5,
    )
    assert float(worse) > float(ideal) + 0.1


def test_invalid_frames_are_ignored():
    _, size, valid = _targets()
    bad = size.clone()
    bad[0, 1] = 10.0
    valid[0, 1] = False
    assert float(scale_loss(size.log(), bad, valid, 1e-4)) < 1e-20


def test_total_is_weighted_sum():
    center, size, valid = _targets(b=1, t=4)
    g = gaussian_target(center, S, 1.5)
    heatmap = 8.0 * g
    c, px, py = axis_soft_argmax(heatmap.flatten(0, 1))
    out = SequenceOutput(
        heatmap=heatmap,
        center=c.view(1, 4, 2),
        log_size=size.log(),
        p_x=px.view(1, 4, S),
        p_y=py.view(1, 4, S),
        prior_center=torch.zeros(1, 4, 2),
        weights=torch.zeros(1, 4, 3),
        score=torch.zeros(1, 4),
    )
    w = LossWeights(hm=2.0, center=0.5, scale=3.0, temp=0.25, hm_sigma=1.5 * 32 / S)
    terms = surglat_loss(out, center, size, valid, w)
    expected = 2.0 * terms.hm + 0.5 * terms.center + 3.0 * terms.scale + 0.25 * terms.temp
    torch.testing.assert_close(terms.total, expected)
