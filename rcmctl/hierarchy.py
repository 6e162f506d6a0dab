"""Prioritised velocity solvers on xi_dot = [v; lambda_dot], one interface:

    solver.solve(levels, limits, state) -> Solution

`levels` is a sequence of priority levels (each a sequence of tasks, highest first),
`limits` a sequence of `Limit` objects (rows G xi_dot <= h). Building (J_k, v_k, G, h)
and solving are separate (`build`, `solve_problem`) so tests can inspect the matrices
and benchmarks can time each half.

- `PinvSolver`: the paper's damped pseudo-inverse null-space projection (Sec. IV-C),
  recursive for N levels; limits only by scaling each level's contribution, top-down.
- `HqpSolver`: a strict lexicographic cascade of ProxQP dense QPs; every limit is a hard
  inequality at every level; the optimal task velocities of the higher levels are kept
  as equalities J_i xi_dot = J_i xi_dot*_{k-1}.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import proxsuite
from numpy.typing import NDArray
from scipy.linalg import lapack

from rcmctl.errors import InvalidValue
from rcmctl.limits import Limit, LimitRows, LimitSet, active_rows, stack_limits
from rcmctl.state import ControlState
from rcmctl.tasks import Level, stack

Vec = NDArray[np.float64]
_PQP = proxsuite.proxqp


@dataclass(frozen=True)
class HierarchyProblem:
    """The matrices of one tick: per level J_k (m_k, n) and v_k (m_k,), and the limits."""

    jacobians: tuple[Vec, ...]
    velocities: tuple[Vec, ...]
    limits: LimitRows
    n: int  # nv + 1


@dataclass(frozen=True)
class Solution:
    """Result of one solve.

    Attributes:
        xi_dot: (nv + 1,) [v; lambda_dot], always finite.
        residuals: one ||J_k xi_dot - v_k|| per level.
        active_limits: labels of the limit rows active or violated at xi_dot.
        status: one status string per level ("solved", "closest_feasible", "failed", ...).
        solve_time: [s] wall time of `solve_problem`.
        scales: per level, the scale applied to its contribution (pinv; empty for hqp).
    """

    xi_dot: Vec
    residuals: tuple[float, ...]
    active_limits: tuple[str, ...]
    status: tuple[str, ...]
    solve_time: float
    scales: tuple[float, ...] = ()


def build(
    levels: Sequence[Level], limits: Sequence[Limit], state: ControlState
) -> HierarchyProblem:
    """Evaluate every task (J_k, v_k = K e_k) and limit (G, h) at the state."""
    if not levels:
        raise InvalidValue("a hierarchy needs at least one level, got none")
    Js, vs = [], []
    for level in levels:
        J, v = stack(level, state)
        Js.append(J)
        vs.append(v)
    rows = limits.rows(state) if isinstance(limits, LimitSet) else stack_limits(limits, state)
    return HierarchyProblem(tuple(Js), tuple(vs), rows, state.n)


def _residuals(problem: HierarchyProblem, xi: Vec) -> tuple[float, ...]:
    out = []
    for J, v in zip(problem.jacobians, problem.velocities, strict=True):
        r = J @ xi - v
        out.append(math.sqrt(r @ r))
    return tuple(out)


class Solver(ABC):
    """Common interface of the hierarchical solvers."""

    name = "solver"

    def solve(
        self, levels: Sequence[Level], limits: Sequence[Limit] | LimitSet, state: ControlState
    ) -> Solution:
        return self.solve_problem(build(levels, limits, state))

    @abstractmethod
    def solve_problem(self, problem: HierarchyProblem) -> Solution: ...

    def reset(self) -> None:  # noqa: B027 (optional hook, not abstract)
        """Forget warm-start data (no-op for stateless solvers)."""


def _eigh(M: Vec) -> tuple[Vec, Vec]:
    """Eigenvalues (ascending) and eigenvectors of a small symmetric matrix: LAPACK dsyevd
    directly (a third of numpy.linalg.eigh's time at 6 x 6), numpy's eigh if it fails."""
    w, U, info = lapack.dsyevd(M)
    if info != 0:
        return np.linalg.eigh(M)
    return w, U


def damped_pinv(A: Vec, damping: float, threshold: float, rank_tol: float = 1e-7):
    """Damped pseudo-inverse A^# (n, m) and an orthonormal basis V_r (n, r) of A's row space.

    Singular-value-dependent damping (Maciejewski & Klein): with A = U S V^T,
    A^# = V diag(s / (s^2 + mu^2)) U^T, mu^2 = damping^2 (1 - (s / threshold)^2) for
    s < threshold, 0 above; singular values below rank_tol * max(1, s_max) are dropped.
    Computed from the symmetric eigen-decomposition A A^T = U S^2 U^T (`_eigh`; m <= 7
    rows: cheaper than an SVD), with V_r = A^T U_r / s_r and
    A^# = A^T U diag(1 / (s^2 + mu^2)) U^T.
    """
    m = A.shape[0]
    if m == 1:  # one row: closed form
        a = A[0]
        s2 = float(a @ a)
        s_ = np.sqrt(s2)
        if s_ <= rank_tol:
            return np.zeros((A.shape[1], 1)), np.zeros((A.shape[1], 0))
        mu2 = damping**2 * (1.0 - (s_ / threshold) ** 2) if s_ < threshold else 0.0
        return (a / (s2 + mu2))[:, None], (a / s_)[:, None]
    s2, U = _eigh(A @ A.T)
    AtU = A.T @ U
    if s2[0] >= threshold**2 and s2[0] > rank_tol**2 * max(1.0, float(s2[-1])):
        # full rank, every singular value above the threshold: no damping, nothing dropped
        # (the general expressions below reduce to these)
        return (AtU * (1.0 / s2)) @ U.T, AtU / np.sqrt(s2)
    keep = s2 > rank_tol**2 * max(1.0, float(s2[-1]))
    s2 = np.where(keep, s2, 0.0)
    mu2 = damping**2 * np.maximum(1.0 - s2 / threshold**2, 0.0)  # 0 for s >= threshold
    inv = keep / (s2 + mu2 + ~keep)
    return (AtU * inv) @ U.T, AtU[:, keep] / np.sqrt(s2[keep])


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
    result. `limit_mode="velocity"` scales to the
    velocity-limit rows; `"all"` to every row with h >= 0 (position dampers and
    collisions included: at a bound the motion stops instead of sliding along it, which
    only a QP can do); `"none"` returns the raw projection. Rows still violated are
    reported in `active_limits`.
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
        self._mask_labels: tuple[str, ...] | None = None
        self._mask = np.zeros(0, dtype=int)  # indices of the velocity-limit rows

    @staticmethod
    def _scale(G: Vec, h: Vec, parts: list[Vec], scales: list[float], n: int) -> Vec:
        """Priority-ordered scaling of the level contributions (see the class docstring)."""
        xi = np.zeros(n)
        for k, part in enumerate(parts):
            gd = G @ part
            room = np.maximum(h - G @ xi, 0.0)
            over = gd > room
            if np.any(over):
                scales[k] = float(np.clip(np.min(room[over] / gd[over]), 0.0, 1.0))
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
            if rows.labels is not self._mask_labels:
                if self.limit_mode == "velocity":
                    sel = [i for i, lab in enumerate(rows.labels) if lab.startswith("velocity:")]
                    self._mask = np.array(sel, dtype=int)
                self._mask_labels = rows.labels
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
            _residuals(problem, xi),
            active_rows(rows, xi, Gx),
            tuple(status),
            time.perf_counter() - t0,
            tuple(scales),
        )


_STATUS = {
    _PQP.PROXQP_SOLVED: "solved",
    _PQP.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: "closest_feasible",
    _PQP.PROXQP_MAX_ITER_REACHED: "max_iter",
    _PQP.PROXQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    _PQP.PROXQP_DUAL_INFEASIBLE: "dual_infeasible",
    _PQP.PROXQP_NOT_RUN: "not_run",
}


class HqpSolver(Solver):
    """Strict lexicographic hierarchical QP (ProxQP dense), all limits hard at every level.

    Level k solves

        min_x  c_k ||J_k x - v_k||^2 + reg ||x||^2,   c_k = 1 / max(1, max_i ||J_k,i||^2)
        s.t.   J_i x = J_i x*_{k-1}   for every level i < k      (previous optima kept)
               G x <= h                                         (all limits, hard)

    with x*_{k-1} the solution of level k - 1 (x*_0 = 0 and no equality at level 1).
    Keeping the achieved task velocities as equalities (rather than reducing to a
    null-space basis Z of the stacked Jacobians) keeps every QP the same size from tick
    to tick, so each level's ProxQP object is built once and then only `update()`d and
    warm-started from the previous tick's primal-dual solution; rank-deficient stacked
    equalities are handled by ProxQP's proximal (augmented-Lagrangian) method without an
    SVD per tick. A level whose task is infeasible with the limits minimises its
    residual (that is the least-squares objective: the residual is the slack) and
    reports it; if the limits themselves conflict, ProxQP returns the closest feasible
    point (`primal_infeasibility_solving`) and the level's status says so. A level whose
    result is not finite keeps the previous level's solution ("failed"), and so does a
    level that did not report "solved" (max_iter, numerically infeasible equalities)
    whose point breaks a limit or a higher level's equality more than the previous
    level's point ("<status>:previous_level_kept"): what leaves the solver is within the
    limits and keeps the higher levels whenever a higher level's point did. `max_iter`
    (outer and inner iterations, 30) bounds the time of a tick: a level below a saturated
    one has a degenerate feasible set (the higher optimum sits on active limits, so the
    kept equalities and the active limits are linearly dependent) on which the proximal
    method converges slowly or reports numerical infeasibility; it then keeps the
    higher level's point, which is feasible, and says so in its status. Each level's
    objective is scaled by c_k so that ProxQP's absolute tolerance means the same at
    every level (the weighted RCM rows would otherwise make the dual residual stall).

    Rows of G with a single non-zero entry (joint position dampers, velocity limits,
    the insertion range) are passed to ProxQP as box constraints l_box <= x <= u_box
    (the tightest per variable); only the others (collision rows) are general
    inequalities. The preconditioner is computed at a QP's first solve and kept.
    """

    name = "hqp"

    def __init__(
        self,
        regularization: float = 1e-9,
        eps_abs: float = 1e-8,
        max_iter: int = 30,
        primal_infeasibility_solving: bool = True,
    ):
        if not (np.isfinite(regularization) and regularization > 0):
            raise InvalidValue(f"regularization must be > 0, got {regularization}")
        self.primal_infeasibility_solving = bool(primal_infeasibility_solving)
        self.regularization = float(regularization)
        self.eps_abs = float(eps_abs)
        self.max_iter = int(max_iter)
        self._qps: list = []
        self._dims: list[tuple[int, int, int]] = []
        self._split_labels: tuple[str, ...] | None = None
        self._n_rows = -1
        self._reg: Vec = np.zeros((0, 0))

    def reset(self) -> None:
        self._qps, self._dims = [], []
        self._split_labels = None
        self._n_rows = -1

    @staticmethod
    def _violation(rows: LimitRows, x: Vec, A: Vec, b: Vec, tol: float = 1e-6) -> float:
        """Largest violation at x of a limit row, beyond tol (1 + |h|), or of a higher
        level's equality J_i x = J_i x*, beyond tol (1 + |b|); 0 when within."""
        worst = 0.0
        if rows.size:
            excess = rows.G @ x - rows.h - tol * (1.0 + np.abs(rows.h))
            worst = max(worst, float(np.max(excess)))
        if A.shape[0]:
            worst = max(worst, float(np.max(np.abs(A @ x - b) - tol * (1.0 + np.abs(b)))))
        return worst

    def _split(self, rows: LimitRows, n: int) -> tuple[Vec, Vec, Vec, Vec]:
        """(C, u, l_box, u_box): general rows C x <= u and box bounds from single-entry rows.

        Only coordinate limits (constant G rows: joint position, velocity, insertion) become
        box bounds; collision rows n^T J change with q, so they stay general rows even when
        they happen to have one nonzero entry (geometry on the first joint). The row
        classification is cached per label tuple; coefficients and right-hand sides are
        read every call. Each bound goes to its variable through a padded index table
        (variable x its bounding rows, padding -> +-inf), so the tightest bound per
        variable is one gather and one min / max."""
        coef = None
        if rows.labels is self._split_labels and rows.size == self._n_rows:
            coef = rows.G[self._single, self._cols]
            if not np.array_equal(coef > 0, self._pos):  # a coefficient changed sign
                coef = None
        if coef is None:
            G = rows.G
            nnz = np.count_nonzero(G, axis=1)
            coordinate = np.array(
                [not lab.startswith("collision:") for lab in rows.labels], dtype=bool
            )
            box = (nnz == 1) & coordinate
            single = np.flatnonzero(box)
            cols = np.argmax(G[single] != 0.0, axis=1)
            coef = G[single, cols]
            pos = coef > 0
            self._single, self._cols, self._pos = single, cols, pos
            self._general = np.flatnonzero(~box)
            self._split_labels, self._n_rows = rows.labels, rows.size
            pad = single.size  # index of the +-inf appended to the bounds
            self._upper_idx = _scatter_table(cols, pos, n, pad)
            self._lower_idx = _scatter_table(cols, ~pos, n, pad)
        bound = rows.h[self._single] / coef
        u_box = np.append(bound, np.inf)[self._upper_idx].min(axis=1)
        l_box = np.append(bound, -np.inf)[self._lower_idx].max(axis=1)
        return rows.G[self._general], rows.h[self._general], l_box, u_box

    def _qp(self, k: int, n: int, n_eq: int, n_in: int):
        dims = (n, n_eq, n_in)
        if k < len(self._qps) and self._dims[k] == dims:
            return self._qps[k], True
        qp = _PQP.dense.QP(n, n_eq, n_in, True)  # with box constraints
        s = qp.settings
        s.eps_abs = self.eps_abs
        s.eps_rel = 0.0
        s.max_iter = self.max_iter
        s.max_iter_in = self.max_iter  # bounds the inner (semi-smooth Newton) iterations too
        s.primal_infeasibility_solving = self.primal_infeasibility_solving
        s.initial_guess = _PQP.InitialGuess.NO_INITIAL_GUESS
        if k < len(self._qps):
            self._qps[k], self._dims[k] = qp, dims
        else:
            self._qps.append(qp)
            self._dims.append(dims)
        return qp, False

    def solve_problem(self, problem: HierarchyProblem) -> Solution:
        t0 = time.perf_counter()
        n = problem.n
        rows = problem.limits
        C, u, l_box, u_box = self._split(rows, n)
        n_in = u.shape[0]
        lo = np.full(n_in, -np.inf)
        if self._reg.shape[0] != n:
            self._reg = self.regularization * np.eye(n)
        reg = self._reg
        x_prev = np.zeros(n)
        eq_rows: list[Vec] = []
        status: list[str] = []
        for k, (J, v) in enumerate(zip(problem.jacobians, problem.velocities, strict=True)):
            # objective scaled by c = 1 / max(1, largest squared row norm): same minimiser,
            # but ProxQP's absolute dual tolerance then means the same for every level
            c = 1.0 / max(1.0, float(np.square(J).sum(axis=1).max()))
            H = c * (J.T @ J) + reg
            g = -c * (J.T @ v)
            if len(eq_rows) > 1:
                A = np.vstack(eq_rows)
            else:
                A = eq_rows[0] if eq_rows else np.zeros((0, n))
            b = A @ x_prev
            qp, warm = self._qp(k, n, A.shape[0], n_in)
            Aq, bq = (A, b) if A.shape[0] else (None, None)
            Cq, lq, uq = (C, lo, u) if n_in else (None, None, None)
            if warm:
                qp.update(
                    H=H,
                    g=g,
                    A=Aq,
                    b=bq,
                    C=Cq,
                    l=lq,
                    u=uq,
                    l_box=l_box,
                    u_box=u_box,
                    update_preconditioner=False,
                )
            else:
                qp.init(H, g, Aq, bq, Cq, lq, uq, l_box, u_box)
            qp.solve()
            # from the second solve on, start from the previous tick's primal-dual solution
            qp.settings.initial_guess = _PQP.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            res = qp.results
            x = np.asarray(res.x, dtype=float)
            code = res.info.status
            st = _STATUS.get(code) or str(code)
            if x.shape != (n,) or not math.isfinite(x.sum()):
                x = x_prev
                st = "failed"
            elif st != "solved" and self._violation(rows, x, A, b) > self._violation(
                rows, x_prev, A, b
            ):
                # an unconverged or numerically infeasible level whose point breaks a limit
                # more than the previous level's point: keep the previous level's point
                x = x_prev
                st = f"{st}:previous_level_kept"
            status.append(st)
            x_prev = x.copy()
            eq_rows.append(J)
        xi = x_prev
        return Solution(
            xi,
            _residuals(problem, xi),
            active_rows(rows, xi, rows.G @ xi if rows.size else None),
            tuple(status),
            time.perf_counter() - t0,
        )


def _scatter_table(cols: NDArray[np.intp], use: NDArray[np.bool_], n: int, pad: int):
    """(n, k) index table: row j lists the entries i with use[i] and cols[i] == j, padded
    with `pad` (k = the most entries of one variable, at least 1)."""
    per_var: list[list[int]] = [[] for _ in range(n)]
    for i in np.flatnonzero(use):
        per_var[int(cols[i])].append(int(i))
    width = max(1, max(len(r) for r in per_var))
    table = np.full((n, width), pad, dtype=np.intp)
    for j, r in enumerate(per_var):
        table[j, : len(r)] = r
    return table


def make_solver(name: str, **options) -> Solver:
    """`"pinv"` -> PinvSolver(**options), `"hqp"` -> HqpSolver(**options)."""
    if name == "pinv":
        return PinvSolver(**options)
    if name == "hqp":
        return HqpSolver(**options)
    raise InvalidValue(f"hierarchy must be 'hqp' or 'pinv', got {name!r}")
