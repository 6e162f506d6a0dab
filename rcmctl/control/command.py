"""What one control tick returns: the joint `Command` and its `Diagnostics`.

Both are frozen dataclasses. The controller's tick builds them through `_new` (the
instance dict filled in one update instead of the frozen `__init__`'s one
`object.__setattr__` per field: about 0.5 us instead of 3.7 us a tick); the result is the
same object the constructor gives (same fields, equality, repr, immutability).
"""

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

    @classmethod
    def _new(cls, fields: dict) -> Diagnostics:
        """A `Diagnostics` whose fields are the dict `fields` (taken, not copied: the
        controller's fast path passes a fresh dict of all 13 fields, checked by
        tests/test_kernel.py)."""
        out = object.__new__(cls)
        object.__setattr__(out, "__dict__", fields)
        return out


@dataclass(frozen=True)
class Command:
    """Joint command of one tick. Always finite."""

    q_next: Vec  # (nq,)
    qdot: Vec  # (nv,)
    lam_next: float
    lam_dot: float
    diagnostics: Diagnostics

    @classmethod
    def _new(
        cls, q_next: Vec, qdot: Vec, lam_next: float, lam_dot: float, diagnostics: Diagnostics
    ) -> Command:
        """`Command(...)` without the frozen `__init__`'s per-field cost (see the module)."""
        out = object.__new__(cls)
        object.__setattr__(
            out,
            "__dict__",
            {
                "q_next": q_next,
                "qdot": qdot,
                "lam_next": lam_next,
                "lam_dot": lam_dot,
                "diagnostics": diagnostics,
            },
        )
        return out
