"""Metrics on hand-computed cases and mAP against pycocotools."""

from __future__ import annotations

import numpy as np
import pytest

from perception.metrics import (
    average_precision,
    box_iou,
    center_error,
    coco_map,
    mean_average_precision,
    nce_curve,
    temporal_instability,
    trajectory_smoothness,
)


def test_iou_hand_cases():
    gt = np.array([[0, 0, 10, 10]] * 4, float)
    pred = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30], [np.nan] * 4])
    # identical, half overlap (50 / 150), disjoint, missing
    np.testing.assert_allclose(box_iou(pred, gt), [1.0, 1 / 3, 0.0, 0.0])


def test_center_error_missing_costs_diagonal():
    err = center_error(np.array([[3.0, 4.0], [np.nan, np.nan]]), np.zeros((2, 2)), diagonal=100.0)
    np.testing.assert_allclose(err, [5.0, 100.0])


def test_ap_hand_case():
    # ranks: TP, FP, TP, of 4 GT; recall 0.25, 0.25, 0.5; precision 1, 0.5, 0.667
    iou = np.array([0.9, 0.1, 0.8, 0.0])
    scores = np.array([0.9, 0.8, 0.7, np.nan])  # last frame has no prediction
    ap = average_precision(iou, scores, 0.5)
    r = np.linspace(0, 1, 101)
    expected = np.where(r <= 0.25, 1.0, np.where(r <= 0.5, 2 / 3, 0.0)).mean()
    assert ap == pytest.approx(expected)


def test_perfect_predictions_give_map_one():
    gt = np.array([[0, 0, 10, 10], [5, 5, 20, 30]], float)
    m = mean_average_precision(gt, gt, np.array([0.3, 0.9]))
    assert m == {"map50": 1.0, "map75": 1.0, "map50_95": 1.0}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_map_matches_pycocotools(seed):
    rng = np.random.default_rng(seed)
    n = 120
    xy = rng.uniform(0, 200, (n, 2))
    wh = rng.uniform(20, 80, (n, 2))
    gt = np.concatenate([xy, xy + wh], 1)
    noise = rng.normal(0, 1, (n, 4)) * rng.uniform(1, 25, (n, 1))
    pred = gt + noise
    pred[:, 2:] = np.maximum(pred[:, 2:], pred[:, :2] + 1)
    scores = rng.uniform(0, 1, n)
    pred[rng.choice(n, 10, replace=False)] = np.nan  # missing predictions
    ours = mean_average_precision(pred, gt, scores)
    ref = coco_map(pred, gt, scores)
    for k in ("map50", "map75", "map50_95"):
        assert ours[k] == pytest.approx(ref[k], abs=1e-9), k
    assert 0.0 < ours["map50_95"] < ours["map50"] < 1.0


def test_nce_curve_bins_progress():
    # video of 10 frames; error grows linearly; 2 bins average frames 0-4 and 5-9
    err = np.arange(10, dtype=float)
    curve = nce_curve([err], [10.0], bins=2)
    np.testing.assert_allclose(curve, [0.2, 0.7])


def test_instability_zero_when_motion_matches_gt_and_positive_for_jitter():
    gt = np.stack([np.arange(20.0), np.zeros(20)], 1)
    assert temporal_instability(gt + 5.0, gt, 100.0) == pytest.approx(0.0)  # constant offset
    jitter = gt + np.stack([np.zeros(20), np.where(np.arange(20) % 2, 2.0, -2.0)], 1)
    assert temporal_instability(jitter, gt, 100.0) == pytest.approx(0.04)
    assert trajectory_smoothness(gt, 100.0) == pytest.approx(0.0)
    assert trajectory_smoothness(jitter, 100.0) == pytest.approx(0.08)
