"""Evaluation metrics for attention tracking (paper Sec. V-A "Evaluation Metrics").

Boxes are (x0, y0, x1, y1) in frame pixels; a missing prediction is a row of NaN and
counts as a failure: IoU 0, center error = the image diagonal (the largest possible
error), no detection for mAP. (SurgAtt-Tracker's script drops such frames instead.)
"""

from __future__ import annotations

import numpy as np

COCO_IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)
_RECALL_POINTS = np.linspace(0.0, 1.0, 101)


def box_iou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """IoU of paired boxes: pred, gt (N, 4) -> (N,). NaN prediction rows give 0."""
    p = np.asarray(pred, dtype=np.float64).reshape(-1, 4)
    g = np.asarray(gt, dtype=np.float64).reshape(-1, 4)
    iw = np.clip(np.minimum(p[:, 2], g[:, 2]) - np.maximum(p[:, 0], g[:, 0]), 0, None)
    ih = np.clip(np.minimum(p[:, 3], g[:, 3]) - np.maximum(p[:, 1], g[:, 1]), 0, None)
    inter = iw * ih
    area_p = np.clip(p[:, 2] - p[:, 0], 0, None) * np.clip(p[:, 3] - p[:, 1], 0, None)
    area_g = np.clip(g[:, 2] - g[:, 0], 0, None) * np.clip(g[:, 3] - g[:, 1], 0, None)
    union = area_p + area_g - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, 0.0)
    return np.nan_to_num(iou, nan=0.0)


def center_error(pred_center: np.ndarray, gt_center: np.ndarray, diagonal: float) -> np.ndarray:
    """||c - c*|| [px], (N, 2) each -> (N,); a NaN prediction costs `diagonal`."""
    err = np.linalg.norm(np.asarray(pred_center, float) - np.asarray(gt_center, float), axis=-1)
    return np.where(np.isfinite(err), err, float(diagonal))


def average_precision(iou: np.ndarray, scores: np.ndarray, threshold: float) -> float:
    """COCO-style AP for one box per frame and one GT per frame.

    Predictions are ranked by score (a NaN score or a missing box is no detection); a
    prediction is a true positive when its IoU with its frame's GT is >= threshold.
    Precision is made monotone and sampled at 101 recall points (pycocotools' rule).
    """
    iou = np.asarray(iou, float)
    scores = np.asarray(scores, float)
    n_gt = iou.shape[0]
    if n_gt == 0:
        return float("nan")
    det = np.isfinite(scores)
    order = np.argsort(-scores[det], kind="mergesort")
    tp = (iou[det][order] >= threshold - 1e-12).astype(np.float64)
    if tp.size == 0:
        return 0.0
    ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, np.finfo(float).eps)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    idx = np.searchsorted(recall, _RECALL_POINTS, side="left")
    sampled = np.where(idx < precision.size, precision[np.minimum(idx, precision.size - 1)], 0.0)
    return float(sampled.mean())


def mean_average_precision(
    pred: np.ndarray, gt: np.ndarray, scores: np.ndarray
) -> dict[str, float]:
    """mAP@0.5, mAP@0.75 and mAP@0.5:0.95 (mean over 0.50:0.05:0.95) of paired boxes.

    pred, gt: (N, 4); scores: (N,). A NaN box or NaN score is no detection for that frame.
    """
    pred = np.asarray(pred, float).reshape(-1, 4)
    iou = box_iou(pred, gt)
    scores = np.where(np.all(np.isfinite(pred), axis=1), np.asarray(scores, float), np.nan)
    aps = [average_precision(iou, scores, t) for t in COCO_IOU_THRESHOLDS]
    return {"map50": aps[0], "map75": aps[5], "map50_95": float(np.mean(aps))}


def coco_map(pred: np.ndarray, gt: np.ndarray, scores: np.ndarray) -> dict[str, float]:
    """Reference: the same mAPs computed by pycocotools (one image per frame)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    def xywh(b: np.ndarray) -> list[float]:
        return [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]

    images = [{"id": i + 1, "width": 1, "height": 1} for i in range(len(gt))]
    anns = [
        {
            "id": i + 1,
            "image_id": i + 1,
            "category_id": 1,
            "bbox": xywh(g),
            "iscrowd": 0,
            "area": float((g[2] - g[0]) * (g[3] - g[1])),
        }
        for i, g in enumerate(gt)
    ]
    coco_gt = COCO()
    coco_gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1}]}
    coco_gt.createIndex()
    dets = [
        {"image_id": i + 1, "category_id": 1, "bbox": xywh(p), "score": float(s)}
        for i, (p, s) in enumerate(zip(pred, scores, strict=True))
        if np.all(np.isfinite(p)) and np.isfinite(s)
    ]
    if not dets:
        return {"map50": 0.0, "map75": 0.0, "map50_95": 0.0}
    coco_dt = coco_gt.loadRes(dets)
    ev = COCOeval(coco_gt, coco_dt, "bbox")
    ev.params.areaRng = [[0.0, 1e12]]
    ev.params.areaRngLbl = ["all"]
    ev.params.maxDets = [1]
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
    prec = ev.eval["precision"][:, :, 0, 0, 0]  # (iou thresholds, 101 recall points)
    prec = np.where(prec < 0, 0.0, prec)
    per_t = prec.mean(axis=1)
    return {"map50": float(per_t[0]), "map75": float(per_t[5]), "map50_95": float(per_t.mean())}


def nce_curve(errors_px: list[np.ndarray], diagonals: list[float], bins: int = 10) -> np.ndarray:
    """Normalised center error over normalised video progress.

    NCE_t = ||c_t - c*_t|| / d_img; progress t / (T - 1) in [0, 1] is split into `bins`
    equal bins; each bin is averaged per video, then across videos. Returns (bins,).
    """
    per_video = []
    for err, diag in zip(errors_px, diagonals, strict=True):
        n = len(err)
        if n == 0:
            continue
        progress = np.arange(n) / max(n - 1, 1)
        b = np.minimum((progress * bins).astype(int), bins - 1)
        nce = np.asarray(err, float) / diag
        per_video.append([nce[b == k].mean() if np.any(b == k) else np.nan for k in range(bins)])
    if not per_video:
        return np.full(bins, np.nan)
    table = np.array(per_video, float)
    counts = np.isfinite(table).sum(axis=0)
    sums = np.where(np.isfinite(table), table, 0.0).sum(axis=0)
    return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def temporal_instability(pred_center: np.ndarray, gt_center: np.ndarray, diagonal: float) -> float:
    """Motion-aware temporal instability of one video.

    mean_t ||(c_{t+1} - c_t) - (c*_{t+1} - c*_t)|| / d_img: prediction motion that the ground
    truth does not have (jitter, jumps, lag). A missing prediction at t or t+1 costs 1.
    """
    p = np.asarray(pred_center, float)
    g = np.asarray(gt_center, float)
    if len(p) < 2:
        return float("nan")
    d = np.linalg.norm((p[1:] - p[:-1]) - (g[1:] - g[:-1]), axis=-1) / diagonal
    return float(np.where(np.isfinite(d), d, 1.0).mean())


def trajectory_smoothness(pred_center: np.ndarray, diagonal: float) -> float:
    """mean_t ||a_t|| / d_img with a_t = p_{t+1} - 2 p_t + p_{t-1}; missing frames skipped."""
    p = np.asarray(pred_center, float)
    if len(p) < 3:
        return float("nan")
    a = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=-1) / diagonal
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")
