"""The paper's damped pseudo-inverse null-space projection (Sec. IV-C), N levels."""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from rcmctl.control.limits import LimitKind, active_rows
from rcmctl.control.solvers.base import HierarchyProblem, Solution, Solver, level_residuals
from rcmctl.control.solvers.linalg import damped_pinv
from rcmctl.errors import InvalidValue

Vec = NDArray[np.float64]


class PinvSolver(Solver):
    """Damped pseudo-inverse null-space projection (paper Sec. IV-C), N levels.

    Two levels (the paper):
        xi_dot = J_1^# v_1 + N_1 (J_2 N_1)^# (v_2 - J_2 J_1^# v_1),  N_1 = I - J_1^# J_1.
    Recursively, with xi_0 = 0 and N_0 = I:
        xi_k = xi_{k-1} + (J_k N_{k-1})^# (v_k - J_k xi_{k-1}),
        N_k  = N_{k-1} - V_k V_k^T   (V_k: row space of J_k N_{k-1}),
    using N (J N)^# = (J N)^# for the symmetric projector N.

    A projection has no inequalities. Limits are handled only by scaling the levels'
    contributions dxi_k = xi_k - xi_{k-1} (priority-ordered task scaling): from the
    highest level down, s_k in [0, 1] is the largest scale with
    sum_{i<k} s_i dxi_i + s_k dxi_k within the rows, so a secondary task is sacrificed
    before the RCM correction, and xi_dot = 0 (always feasible for h >= 0) bounds the
    result. Which rows, by their `LimitKind`: `limit_mode="velocity"` (default) scales to
    the rows of kind `velocity`; `"all"` to every row with h >= 0 whatever its kind
    (position dampers, general and collision rows included: at a bound the motion stops
    instead of sliding along it, which only a QP can do); `"none"` returns the raw
    projection. pinv cannot hold the `box`, `general` and `collision` kinds (nor, in
    `"all"`, a row with h < 0, e.g. a collision row asking to move away): rows still
    violated are reported in `active_limits`.
    """

    name = "pinv"

    def __init__(
        self, damping: float = 1e-3, threshold: float = 1e-2, limit_mode: str = "velocity"
    ):
        if not (np.isfinite(damping) and damping >= 0):
            raise InvalidValue(f"damping must be >= 0, got {damping}")
        if not (np.isfinite(threshold) and threshold > 0):
            raise InvalidValue(f"threshold must be > 0, got {threshold}")
        if limit_mode not in ("velocity", "all", "none"):
            raise InvalidValue(
                f"limit_mode must be 'velocity', 'all' or 'none', got {limit_mode!r}"
            )
        self.damping = float(damping)
        self.threshold = float(threshold)
        self.limit_mode = limit_mode
        self._mask_kinds: tuple[LimitKind, ...] | None = None
        self._mask = np.zeros(0, dtype=int)  # indices of the velocity-kind rows

    @staticmethod
    def _scale(G: Vec, h: Vec, parts: list[Vec], scales: list[float], n: int) -> Vec:
        """Priority-ordered scaling of the level contributions (see the class docstring)."""
        xi = np.zeros(n)
        for k, part in enumerate(parts):
            gd = G @ part
            room = np.maximum(h - G @ xi, 0.0)
            over = gd > room
            if np.any(over):
                scales[k] = min(max(float(np.min(room[over] / gd[over])), 0.0), 1.0)
            xi = xi + scales[k] * part
        return xi

    def solve_problem(self, problem: HierarchyProblem) -> Solution:
        t0 = time.perf_counter()
        n = problem.n
        last = len(problem.jacobians) - 1
        xi = np.zeros(n)
        N: Vec | None = None  # None: the identity (level 1 projects nothing)
        parts = []
        for k, (J, v) in enumerate(zip(problem.jacobians, problem.velocities, strict=True)):
            A = J if N is None else J @ N
            A_pinv, V = damped_pinv(A, self.damping, self.threshold)
            dxi = A_pinv @ (v - J @ xi) if k else A_pinv @ v
            xi = xi + dxi
            parts.append(dxi)
            if k < last:  # the last level's null space is not needed
                N = (np.eye(n) if N is None else N) - V @ V.T
        status = ["solved"] * len(parts)
        rows = problem.limits
        scales = [1.0] * len(parts)
        Gx = rows.G @ xi if rows.size else None
        if self.limit_mode != "none" and Gx is not None:
            if rows.kinds is not self._mask_kinds:
                if self.limit_mode == "velocity":
                    sel = [i for i, k in enumerate(rows.kinds) if k is LimitKind.VELOCITY]
                    self._mask = np.array(sel, dtype=int)
                self._mask_kinds = rows.kinds
            sel = self._mask if self.limit_mode == "velocity" else rows.h >= 0.0
            h = rows.h[sel]
            if np.any(Gx[sel] > h):  # only then scale (the unscaled result is the common case)
                xi = self._scale(rows.G[sel], h, parts, scales, n)
                Gx = rows.G @ xi
        if not np.isfinite(xi.sum()):
            xi = np.zeros(n)
            Gx = None if Gx is None else np.zeros(rows.size)
            status = ["failed"] * len(status)
        return Solution(
            xi,
            level_residuals(problem, xi),
            active_rows(rows, xi, Gx),
            tuple(status),
            time.perf_counter() - t0,
            tuple(scales),
        )
