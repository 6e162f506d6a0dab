"""Closed-loop metrics of the testbed (definitions in docs/theory.md, "Simulation testbed").

- centering error e_c = ||(u, v) - (cx, cy)|| [px] of the ground-truth target;
- center-reference IoU: IoU of the target's ROI box (a box of `roi_fraction`
  of the image width and height centred on the ground-truth target pixel) with
  the same box centred on the image centre; 1 when centred, 0 when the boxes
  no longer overlap (|du| >= w or |dv| >= h). With dx = |du|, dy = |dv|:
      I = max(0, w - dx) max(0, h - dy),  IoU = I / (2 w h - I);
- smoothness: mean ||a_t||, a_t = p_{t+1} - 2 p_t + p_{t-1} on the camera
  position p_t sampled at the camera frames (second difference, [mm]);
- RCM error ||p_trocar - p_rcm(q, lambda)|| [mm] from the measured joint
  positions and the controller's lambda, through `RcmKinematics`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import InvalidShape, InvalidValue
from rcmctl.kinematics.camera import Intrinsics
from rcmctl.kinematics.rcm import RcmKinematics
from rcmctl.kinematics.robot import Robot
from rcmctl.sim.log import EpisodeLog

Vec = NDArray[np.float64]

ROI_FRACTION = 1.0 / 3.0  # ROI box side as a fraction of the image width / height
# [rad] a tick counts as a limit violation beyond this excess: a joint held exactly on its
# limit by the servo reads a few 1e-7 rad beyond it
LIMIT_TOLERANCE = 1e-4


def centering_error(pixels: ArrayLike, intrinsics: Intrinsics) -> Vec:
    """||(u, v) - (cx, cy)|| [px] per row of `pixels` (n, 2)."""
    uv = _validate.point_rows("pixels", pixels, 2)
    return np.linalg.norm(uv - intrinsics.center[None, :], axis=1)


def center_reference_iou(
    pixels: ArrayLike, intrinsics: Intrinsics, roi_fraction: float = ROI_FRACTION
) -> Vec:
    """Center-reference IoU per row of `pixels` (n, 2); NaN rows give NaN."""
    if not 0.0 < roi_fraction <= 1.0:
        raise InvalidValue(f"roi_fraction must be in (0, 1], got {roi_fraction}")
    d = np.abs(_validate.point_rows("pixels", pixels, 2) - intrinsics.center[None, :])
    w, h = roi_fraction * intrinsics.width, roi_fraction * intrinsics.height
    inter = np.clip(w - d[:, 0], 0.0, None) * np.clip(h - d[:, 1], 0.0, None)
    return inter / (2.0 * w * h - inter)


def second_differences(p: ArrayLike) -> Vec:
    """a_t = p_{t+1} - 2 p_t + p_{t-1}, (n - 2, dim) for p (n, dim)."""
    arr = np.asarray(p, dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 3:
        raise InvalidShape("positions", "(n >= 3, dim)", arr.shape)
    return arr[2:] - 2.0 * arr[1:-1] + arr[:-2]


def smoothness(p: ArrayLike) -> float:
    """mean_t ||a_t|| of positions p (n, dim), in the units of p."""
    return float(np.mean(np.linalg.norm(second_differences(p), axis=1)))


def rcm_errors(kin: RcmKinematics, q: ArrayLike, lam: ArrayLike, p_trocar: ArrayLike) -> Vec:
    """||p_trocar - p_rcm(q_k, lam_k)|| [m] for each row of q (n, nq) and lam (n,)."""
    Q = np.asarray(q, dtype=float)
    L = np.asarray(lam, dtype=float).reshape(-1)
    if Q.ndim != 2 or Q.shape[0] != L.shape[0]:
        raise InvalidShape("q", f"(n = {L.shape[0]}, nq)", Q.shape)
    return np.array([kin.rcm_error_norm(qk, lk, p_trocar) for qk, lk in zip(Q, L, strict=True)])


def shaft_distances(kin: RcmKinematics, q: ArrayLike, p_trocar: ArrayLike) -> Vec:
    """Distance [m] from the trocar to the shaft line for each row of q (n, nq)."""
    return np.array([kin.lambda_at(qk, p_trocar).distance for qk in np.asarray(q, dtype=float)])


def joint_limit_excess(robot: Robot, q: ArrayLike) -> Vec:
    """Per tick, the largest excursion [rad or m] beyond a position limit (0 when within)."""
    Q = np.asarray(q, dtype=float)
    theta = np.array([robot.angles(qk) for qk in Q]).reshape(Q.shape[0], robot.nv)
    over = np.maximum(theta - robot.upper[None, :], robot.lower[None, :] - theta)
    over = np.where(robot.continuous[None, :], 0.0, over)
    return np.clip(over.max(axis=1), 0.0, None) if Q.shape[0] else np.zeros(0)


def episode_summary(log: EpisodeLog, kin: RcmKinematics) -> dict[str, float]:
    """The compare metrics of one episode, recomputed from its logged trajectories.

    Keys (units in the name): rcm_mean_mm, rcm_max_mm (||p_trocar - p_rcm(q, lam)|| from
    the measured q and the controller's lambda), shaft_max_mm (trocar to shaft line),
    center_mean_px, center_final_px, iou_mean, smoothness_mm, limit_violations (ticks
    with a joint more than LIMIT_TOLERANCE beyond its limits), limit_excess_mrad (the
    largest excursion beyond a limit), min_distance_mm, tick_median_us,
    tick_p99_us (the method's own step time, diagnostics.step_time), loop_median_us
    (wall time of the step call in the loop), track_median_ms, valid_fraction,
    stopped_ticks, depth_error_mean_mm (|camera-frame target depth - working distance|).
    """
    meta = log.meta
    p_trocar = np.asarray(meta["p_trocar"], dtype=float)
    fx, fy, cx, cy, w, h = meta["intrinsics"]
    K = Intrinsics(fx, fy, cx, cy, int(w), int(h))
    rcm = rcm_errors(kin, log.q, log.lam, p_trocar)
    shaft = shaft_distances(kin, log.q, p_trocar)
    seen = np.all(np.isfinite(log.pixel_gt), axis=1)
    center = centering_error(np.where(seen[:, None], log.pixel_gt, 0.0), K)
    center = np.where(seen, center, np.nan)
    iou = np.where(seen, center_reference_iou(np.where(seen[:, None], log.pixel_gt, 0.0), K), 0.0)
    excess = joint_limit_excess(kin.robot, log.q)
    p_mm = 1e3 * log.p_cam
    wd = float(meta.get("working_distance", np.nan))
    tick_us = 1e6 * log.solve_time
    return {
        "rcm_mean_mm": float(1e3 * rcm.mean()),
        "rcm_max_mm": float(1e3 * rcm.max()),
        "shaft_max_mm": float(1e3 * shaft.max()),
        "center_mean_px": float(np.nanmean(center)) if seen.any() else float("nan"),
        "center_final_px": float(center[-1]),
        "iou_mean": float(iou.mean()),
        "smoothness_mm": smoothness(p_mm) if p_mm.shape[0] >= 3 else float("nan"),
        "limit_violations": int(np.count_nonzero(excess > LIMIT_TOLERANCE)),
        "limit_excess_mrad": float(1e3 * excess.max()) if excess.size else 0.0,
        "min_distance_mm": float(1e3 * np.nanmin(log.min_distance))
        if np.isfinite(log.min_distance).any()
        else float("nan"),
        "tick_median_us": float(np.median(tick_us)),
        "tick_p99_us": float(np.percentile(tick_us, 99)),
        "loop_median_us": float(1e6 * np.median(log.tick_time)),
        "track_median_ms": float(1e3 * np.median(log.track_time)),
        "valid_fraction": float(np.mean(log.obs_valid)),
        "stopped_ticks": int(np.count_nonzero(log.stopped)),
        "depth_error_mean_mm": float(1e3 * np.nanmean(np.abs(log.depth_gt - wd)))
        if np.isfinite(wd) and np.isfinite(log.depth_gt).any()
        else float("nan"),
    }
