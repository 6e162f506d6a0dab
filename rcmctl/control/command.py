"""What one control tick returns: the joint `Command` and its `Diagnostics`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class Diagnostics:
    """What happened in one `step`."""

    mode: str
    rcm_error: float  # [m] ||p_trocar - p_rcm(q, lam)|| at the input state
    orientation_error: float  # [rad] camera vs R_des (track), vs the held optical axis (else)
    active_limits: tuple[str, ...]
    residuals: tuple[float, ...]  # per level ||J_k xi_dot - v_k||
    level_status: tuple[str, ...]
    step_time: float  # [s] whole step: state update + references + tasks + limits + solve
    stopped: bool
    reason: str
    lambda_target: float
    min_distance: float | None  # [m] closest robot-obstacle pair within d_influence, or None
    smoothing_fallback: bool = False
    # [s] of step_time spent shaping the references (Ruckig step, q_ref, R_ref): what a
    # peer solver fed the same references does not pay
    reference_time: float = 0.0


@dataclass(frozen=True)
class Command:
    """Joint command of one tick. Always finite."""

    q_next: Vec  # (nq,)
    qdot: Vec  # (nv,)
    lam_next: float
    lam_dot: float
    diagnostics: Diagnostics
