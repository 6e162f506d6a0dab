"""The paper's damped pseudo-inverse null-space projection (Sec. IV-C), N levels."""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from rcmctl.control import kernel
from rcmctl.control.limits import LimitKind, LimitRows
from rcmctl.control.solvers.base import HierarchyProblem, Solution, Solver
from rcmctl.errors import InvalidValue
from rcmctl.kinematics.tolerances import GRAM_RANK_RTOL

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
    the rows of kind `velocity`; `"all"` to every row whatever its kind (position dampers,
    general and collision rows included: at a bound the motion stops instead of sliding
    along it, which only a QP can do; a row with h < 0, e.g. a collision row asking to
    move away, or a damper's h rounded to -1e-16 at its bound, leaves no room: no level
    may move further into it, xi_dot = 0 still being feasible for it, but none is made
    to move out); `"none"` returns the raw projection. pinv cannot hold the `box`,
    `general` and `collision` kinds (nor, in `"all"`, make an h < 0 row's escape): rows
    still violated are reported in `active_limits`.

    The arithmetic is the control kernel's (`kernel.pinv_solve`, `kernel.damped_pinv`).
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

    def scale_rows(self, rows: LimitRows) -> NDArray[np.int64]:
        """Indices of the rows the levels are scaled to (see the class docstring)."""
        if self.limit_mode == "none" or not rows.size:
            return _NO_ROWS
        if self.limit_mode == "all":  # every row; one with h < 0 gives no room (kernel)
            return np.arange(rows.size, dtype=np.int64)
        if rows.kinds is not self._mask_kinds:
            sel = [i for i, k in enumerate(rows.kinds) if k is LimitKind.VELOCITY]
            self._mask = np.array(sel, dtype=np.int64)
            self._mask_kinds = rows.kinds
        return self._mask

    def solve_problem(self, problem: HierarchyProblem) -> Solution:
        t0 = time.perf_counter()
        n = problem.n
        Js = problem.jacobians
        sizes = [J.shape[0] for J in Js]
        lev = np.zeros(len(Js) + 1, dtype=np.int64)
        np.cumsum(sizes, out=lev[1:])
        J = np.ascontiguousarray(np.vstack(Js), dtype=float)
        v = np.ascontiguousarray(np.concatenate(problem.velocities), dtype=float)
        rows = problem.limits
        G = rows.G if rows.size else np.zeros((0, n))
        h = rows.h if rows.size else np.zeros(0)
        xi, res, scales, active = (
            np.empty(n), np.empty(len(Js)), np.empty(len(Js)), np.empty(h.shape[0], np.int64)
        )  # fmt: skip
        nact, flags = kernel.pinv_solve(
            J, v, lev, np.ascontiguousarray(G, dtype=float), np.ascontiguousarray(h, dtype=float),
            self.scale_rows(rows), self.damping, self.threshold, GRAM_RANK_RTOL, ACTIVE_TOL,
            xi, res, scales, active,
        )  # fmt: skip
        return self.solution(rows, xi, res, scales, active, nact, flags, time.perf_counter() - t0)

    @staticmethod
    def solution(rows, xi, res, scales, active, nact, flags, solve_time) -> Solution:
        """The `Solution` of a `kernel.pinv_solve` call."""
        status = ("failed",) if flags & kernel.F_FAILED else ("solved",)
        labels = rows.labels
        return Solution._new(
            xi,
            tuple(res.tolist()),
            tuple([labels[i] for i in active[:nact].tolist()]) if nact else (),
            status * res.shape[0],
            solve_time,
            tuple(scales.tolist()),
        )


ACTIVE_TOL = 1e-6  # `limits.active_rows`' default tolerance
_NO_ROWS = np.zeros(0, dtype=np.int64)
