"""Center decoding: the soft-argmaxes recover a known peak to sub-cell accuracy."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.losses import gaussian_target
from perception.model.center import axis_soft_argmax, full_soft_argmax


@settings(max_examples=40, deadline=None)
@given(cx=st.floats(0.2, 0.8), cy=st.floats(0.2, 0.8))
def test_axis_soft_argmax_recovers_peak_subcell(cx, cy):
    size = 32
    # logits = log of a Gaussian peaked at a non-cell-centre location (softmax -> that Gaussian)
    g = gaussian_target(torch.tensor([[cx, cy]], dtype=torch.float64), size, 1.5)
    heatmap = g.log() + 3.0
    center, p_x, p_y = axis_soft_argmax(heatmap)
    err_cells = (center[0] - torch.tensor([cx, cy], dtype=torch.float64)).abs() * size
    assert float(err_cells.max()) < 0.05  # well below one cell
    torch.testing.assert_close(p_x.sum(-1), torch.ones(1, dtype=torch.float64))
    torch.testing.assert_close(p_y.sum(-1), torch.ones(1, dtype=torch.float64))


@settings(max_examples=20, deadline=None)
@given(cx=st.floats(0.2, 0.8), cy=st.floats(0.2, 0.8))
def test_full_soft_argmax_recovers_peak_subcell(cx, cy):
    g = gaussian_target(torch.tensor([[cx, cy]], dtype=torch.float64), 16, 1.0)
    center, _, _ = full_soft_argmax(g.log())
    assert float((center[0] - torch.tensor([cx, cy], dtype=torch.float64)).abs().max()) * 16 < 0.05


def test_axis_marginals_of_separable_heatmap():
    """For H(y, x) = a(y) + b(x), P_x = softmax(b), P_y = softmax(a)."""
    a = torch.randn(6, dtype=torch.float64)
    b = torch.randn(9, dtype=torch.float64)
    heatmap = (a[:, None] + b[None, :]).unsqueeze(0)
    _, p_x, p_y = axis_soft_argmax(heatmap)
    torch.testing.assert_close(p_x[0], torch.softmax(b, 0))
    torch.testing.assert_close(p_y[0], torch.softmax(a, 0))


def test_uniform_heatmap_gives_image_centre():
    center, _, _ = axis_soft_argmax(torch.zeros(1, 7, 5))
    torch.testing.assert_close(center, torch.tensor([[0.5, 0.5]]))
