"""Episode logs: what a closed-loop run recorded, saved as one .npz per (scenario, method).

Control-rate arrays (one row per tick k, before the physics step of tick k):
    t (N,) [s], q (N, nq) measured configuration (pinocchio coordinates), lam (N,)
    the lambda fed to the controller, q_cmd (N, nq), qdot_cmd (N, nv), lam_cmd (N,),
    rcm_error_ctrl (N,) [m] the controller's own diagnostic, tick_time (N,) [s] wall time
    of the method's step call as the loop sees it, solve_time (N,) [s] the method's own
    measure of its step (diagnostics.step_time: state update + tasks + limits + solve;
    the column keeps its saved name),
    stopped (N,) bool.
Camera-rate arrays (one row per frame f):
    frame_t (F,) [s], target_world (F, 3), pixel_gt (F, 2) [px] ground-truth projection,
    depth_gt (F,) [m], pixel_obs (F, 2), obs_valid (F,) bool, obs_reason (F,) int
    (index into `rcmctl.sim.oracle.REASONS`), p_cam (F, 3) camera position (MuJoCo),
    min_distance (F,) [m] robot-obstacle distance, track_time (F,) [s].
`meta` holds the problem file, scenario, method, seed, duration, rates, joint names,
trocar and intrinsics, so that a log can be re-evaluated without the run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rcmctl._io import atomic_output
from rcmctl.errors import SimError

CONTROL_FIELDS = (
    "t",
    "q",
    "lam",
    "q_cmd",
    "qdot_cmd",
    "lam_cmd",
    "rcm_error_ctrl",
    "tick_time",
    "solve_time",
    "stopped",
)
FRAME_FIELDS = (
    "frame_t",
    "target_world",
    "pixel_gt",
    "depth_gt",
    "pixel_obs",
    "obs_valid",
    "obs_reason",
    "p_cam",
    "min_distance",
    "track_time",
)


@dataclass
class EpisodeLog:
    """Arrays of one episode (see the module docstring for shapes and units)."""

    meta: dict[str, Any]
    t: NDArray[np.float64]
    q: NDArray[np.float64]
    lam: NDArray[np.float64]
    q_cmd: NDArray[np.float64]
    qdot_cmd: NDArray[np.float64]
    lam_cmd: NDArray[np.float64]
    rcm_error_ctrl: NDArray[np.float64]
    tick_time: NDArray[np.float64]
    solve_time: NDArray[np.float64]
    stopped: NDArray[np.bool_]
    frame_t: NDArray[np.float64]
    target_world: NDArray[np.float64]
    pixel_gt: NDArray[np.float64]
    depth_gt: NDArray[np.float64]
    pixel_obs: NDArray[np.float64]
    obs_valid: NDArray[np.bool_]
    obs_reason: NDArray[np.int64]
    p_cam: NDArray[np.float64]
    min_distance: NDArray[np.float64]
    track_time: NDArray[np.float64]
    stop_reasons: list[str] = field(default_factory=list)

    @classmethod
    def allocate(
        cls, meta: dict[str, Any], n_ticks: int, n_frames: int, nq: int, nv: int
    ) -> EpisodeLog:
        """Zero-filled arrays for n_ticks control ticks and n_frames camera frames."""
        f, b, i = np.float64, np.bool_, np.int64
        return cls(
            meta=dict(meta),
            t=np.zeros(n_ticks, f),
            q=np.zeros((n_ticks, nq), f),
            lam=np.zeros(n_ticks, f),
            q_cmd=np.zeros((n_ticks, nq), f),
            qdot_cmd=np.zeros((n_ticks, nv), f),
            lam_cmd=np.zeros(n_ticks, f),
            rcm_error_ctrl=np.zeros(n_ticks, f),
            tick_time=np.zeros(n_ticks, f),
            solve_time=np.zeros(n_ticks, f),
            stopped=np.zeros(n_ticks, b),
            frame_t=np.zeros(n_frames, f),
            target_world=np.zeros((n_frames, 3), f),
            pixel_gt=np.full((n_frames, 2), np.nan, f),
            depth_gt=np.full(n_frames, np.nan, f),
            pixel_obs=np.zeros((n_frames, 2), f),
            obs_valid=np.zeros(n_frames, b),
            obs_reason=np.zeros(n_frames, i),
            p_cam=np.zeros((n_frames, 3), f),
            min_distance=np.zeros(n_frames, f),
            track_time=np.zeros(n_frames, f),
        )

    def truncate(self, n_ticks: int, n_frames: int) -> None:
        """Keep the first n_ticks / n_frames rows (an episode that ended early)."""
        for name in CONTROL_FIELDS:
            setattr(self, name, getattr(self, name)[:n_ticks])
        for name in FRAME_FIELDS:
            setattr(self, name, getattr(self, name)[:n_frames])

    def save(self, path: str | Path) -> Path:
        """Write the log as a compressed .npz (meta as JSON), whole or not at all (a temporary
        file renamed); returns the path. The name must end in .npz (numpy would append it)."""
        path = Path(path)
        if path.suffix != ".npz":
            raise SimError(f"episode log {str(path)!r}: expected a file name ending in .npz")
        arrays = {name: getattr(self, name) for name in (*CONTROL_FIELDS, *FRAME_FIELDS)}
        meta = dict(self.meta, stop_reasons=self.stop_reasons)
        with atomic_output(path, "episode log") as tmp:
            np.savez_compressed(tmp, meta=np.array(json.dumps(meta)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> EpisodeLog:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise SimError(f"cannot read episode log {str(path)!r}: {exc}") from exc
        names = {f.name for f in fields(cls)} - {"meta", "stop_reasons"}
        missing = sorted(names - set(data))
        if missing or "meta" not in data:
            raise SimError(f"episode log {str(path)!r} lacks arrays {missing or ['meta']}")
        meta = json.loads(str(data["meta"]))
        reasons = list(meta.pop("stop_reasons", []))
        return cls(meta=meta, stop_reasons=reasons, **{k: data[k] for k in names})
