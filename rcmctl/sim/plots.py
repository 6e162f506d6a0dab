"""PNG plots of compare runs (matplotlib's object API with the Agg canvas: no pyplot state).

- errors over time, one figure per scenario: RCM error [mm], centering error [px] and
  center-reference IoU against time, one line per method;
- joint positions against their limits, one figure per scenario, one panel per joint;
- tick-time histogram of every method over all scenarios.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rcmctl._io import atomic_output
from rcmctl.kinematics.camera import Intrinsics
from rcmctl.kinematics.rcm import RcmKinematics
from rcmctl.sim.log import EpisodeLog
from rcmctl.sim.metrics import center_reference_iou, centering_error, rcm_errors

_COLORS = {"pinv": "tab:orange", "hqp": "tab:blue", "placo": "tab:green"}


def _color(method: str) -> str | None:
    return _COLORS.get(method)


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    with atomic_output(path, "plot") as tmp:  # a whole PNG or none
        fig.savefig(tmp, dpi=110, format="png")
    return path


def _intrinsics(log: EpisodeLog) -> Intrinsics:
    fx, fy, cx, cy, w, h = log.meta["intrinsics"]
    return Intrinsics(fx, fy, cx, cy, int(w), int(h))


def plot_errors(logs: Mapping[str, EpisodeLog], kin: RcmKinematics, path: Path, title: str) -> Path:
    """RCM error, centering error and IoU over time for each method of one scenario."""
    fig = Figure(figsize=(9, 7.5), layout="constrained")
    ax_rcm, ax_c, ax_iou = fig.subplots(3, 1, sharex=True)
    for method, log in logs.items():
        p_t = np.asarray(log.meta["p_trocar"])
        stride = max(1, log.t.size // 2000)  # plots need no 1 kHz resolution
        rcm = 1e3 * rcm_errors(kin, log.q[::stride], log.lam[::stride], p_t)
        ax_rcm.plot(log.t[::stride], rcm, label=method, color=_color(method), lw=1.0)
        K = _intrinsics(log)
        seen = np.all(np.isfinite(log.pixel_gt), axis=1)
        px = np.where(seen[:, None], log.pixel_gt, K.center[None, :])
        c = np.where(seen, centering_error(px, K), np.nan)
        iou = np.where(seen, center_reference_iou(px, K), 0.0)
        ax_c.plot(log.frame_t, c, label=method, color=_color(method), lw=1.0)
        ax_iou.plot(log.frame_t, iou, label=method, color=_color(method), lw=1.0)
        lost = ~log.obs_valid
        if lost.any():
            ax_c.plot(log.frame_t[lost], c[lost], "x", color=_color(method), ms=3, alpha=0.5)
    ax_rcm.set_ylabel("RCM error [mm]")
    ax_c.set_ylabel("centering error [px]\n(x: no detection)")
    ax_iou.set_ylabel("center-reference IoU")
    ax_iou.set_ylim(-0.02, 1.02)
    ax_iou.set_xlabel("time [s]")
    for ax in (ax_rcm, ax_c, ax_iou):
        ax.grid(alpha=0.3)
    ax_rcm.legend(loc="upper right")
    fig.suptitle(title)
    return _save(fig, path)


def plot_joints(logs: Mapping[str, EpisodeLog], kin: RcmKinematics, path: Path, title: str) -> Path:
    """Joint positions of each method against the position limits (dashed)."""
    robot = kin.robot
    nv = robot.nv
    cols = 4 if nv > 6 else 3
    rows = int(np.ceil(nv / cols))
    fig = Figure(figsize=(3.2 * cols, 2.4 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True)).ravel()
    for method, log in logs.items():
        stride = max(1, log.t.size // 2000)
        theta = np.array([robot.angles(q) for q in log.q[::stride]])
        for j in range(nv):
            axes[j].plot(log.t[::stride], theta[:, j], color=_color(method), lw=1.0, label=method)
    for j in range(nv):
        ax = axes[j]
        if not robot.continuous[j]:
            for lim in (robot.lower[j], robot.upper[j]):
                ax.axhline(lim, color="k", ls="--", lw=0.8)
        ax.set_title(robot.joint_names[j], fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[nv:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=8)
    fig.supxlabel("time [s]")
    fig.supylabel("joint position [rad] (dashed: limits)")
    fig.suptitle(title)
    return _save(fig, path)


def plot_tick_times(logs: Mapping[str, list[EpisodeLog]], path: Path, title: str) -> Path:
    """Histogram of each method's own tick time (diagnostics.step_time), scenarios pooled."""
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots()
    pooled = {m: 1e6 * np.concatenate([lg.solve_time for lg in v]) for m, v in logs.items()}
    hi = max(float(np.percentile(t, 99.9)) for t in pooled.values())
    lo = max(min(float(t.min()) for t in pooled.values()), 1.0)
    bins = np.geomspace(lo, max(hi, lo * 1.01), 80)
    for method, us in pooled.items():
        ax.hist(
            us,
            bins=bins,
            histtype="step",
            lw=1.4,
            color=_color(method),
            label=f"{method}: median {np.median(us):.0f} us, p99 {np.percentile(us, 99):.0f} us",
        )
    ax.set_xscale("log")
    ax.set_xlabel("tick time: the method's step (state update + tasks + limits + solve) [us]")
    ax.set_ylabel("ticks")
    ax.axvline(1000.0, color="k", ls=":", lw=0.8)
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(title)
    return _save(fig, path)


def plot_depth(
    logs: Mapping[str, EpisodeLog],
    traces: Mapping[str, np.ndarray],
    scope_length: float,
    path: Path,
    title: str,
) -> Path:
    """The axial regulation over time, per method: the camera-to-target distance along the
    optical axis (the render's depth at the true target) relative to its start, with the
    distance ratio perception measured (rho, dashed); the insertion depth (1 - lambda) L;
    perception's d_op and d_set; and the depth error D it reported (`traces`: (t, d_op,
    d_set, rho, D) rows per perceived frame, from `LearnedPerception.depth_trace`)."""
    fig = Figure(figsize=(9, 9.5), layout="constrained")
    ax_z, ax_ins, ax_d, ax_e = fig.subplots(4, 1, sharex=True)
    for method, log in logs.items():
        c = _color(method)
        z = log.depth_gt
        ax_z.plot(log.frame_t, z / z[0], color=c, lw=1.0, label=f"{method} true")
        ax_ins.plot(log.t, 1e3 * (1.0 - log.lam) * scope_length, color=c, lw=1.0, label=method)
        tr = traces.get(method)
        if tr is not None and len(tr):
            ax_z.plot(tr[:, 0], tr[:, 3], color=c, lw=1.0, ls="--", label=f"{method} perceived")
            ax_d.plot(tr[:, 0], tr[:, 1], color=c, lw=1.0, label=f"{method} d_op")
            ax_d.plot(tr[:, 0], tr[:, 2], color=c, lw=1.0, ls="--", label=f"{method} d_set")
            ax_e.plot(tr[:, 0], tr[:, 4], color=c, lw=1.0, label=f"{method} D")
    for band in (0.75, 1.25):
        ax_z.axhline(band, color="k", ls=":", lw=0.8)
    ax_e.axhline(0.0, color="k", ls=":", lw=0.8)
    ax_z.set_ylabel("distance / initial")
    ax_ins.set_ylabel("insertion depth [mm]")
    ax_d.set_ylabel("normalised depth")
    ax_e.set_ylabel("D (> 0: too far)")
    ax_e.set_xlabel("time [s]")
    for ax in (ax_z, ax_ins, ax_d, ax_e):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    ax_z.set_title(title)
    return _save(fig, path)
