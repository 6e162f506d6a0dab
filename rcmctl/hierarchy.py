"""Prioritised velocity solvers on xi_dot = [v; lambda_dot], one interface:

    solver.solve(levels, limits, state) -> Solution

`levels` is a sequence of priority levels (each a sequence of tasks, highest first),
`limits` a sequence of `Limit` objects (rows G xi_dot <= h). Building (J_k, v_k, G, h)
and solving are separate (`build`, `solve_problem`) so tests can inspect the matrices
and benchmarks can time each half.

- `PinvSolver`: the paper's damped pseudo-inverse null-space projection (Sec. IV-C),
  recursive for N levels; limits only by scaling each level's contribution, top-down.
- `HqpSolver`: a strict lexicographic QP cascade; every limit is a hard inequality at
  every level; level 1 is a warm-started ProxQP dense QP, each lower level a small QP on
  the null space of the levels above it (the higher optima kept exactly).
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
    """Strict lexicographic hierarchical QP, all limits hard at every level.

    Level 1 solves (in closed form, x = J_1^T (J_1 J_1^T + (reg / c_1) I)^-1 v_1, when
    that unconstrained minimiser meets every limit, which makes it the optimum; else with
    ProxQP dense, warm-started from its previous solve)

        min_x  c_1 ||J_1 x - v_1||^2 + reg ||x||^2,   c_k = 1 / max(1, max_i ||J_k,i||^2)
        s.t.   G x <= h                                         (all limits, hard)

    and level k >= 2 the same problem restricted to x = x*_{k-1} + Z_k y, with Z_k an
    orthonormal basis of the null space of J_1 .. J_{k-1} stacked (`_null_basis`), so that
    every higher level's task velocity J_i x*_{k-1} is kept exactly:

        min_y  c_k ||J_k Z_k y - (v_k - J_k x*_{k-1})||^2 + reg ||x*_{k-1} + Z_k y||^2
        s.t.   G Z_k y <= max(h - G x*_{k-1}, 0)

    (rows that x*_{k-1} meets keep their room; a row it breaks, which only conflicting
    limits can cause, may not get worse). The reduced QPs are tiny: with a 7-DoF arm and
    the scope (8 variables) and a 6-row first level, 2 variables at level 2 and 1 at level
    3, solved exactly (`_qp_1d`, `_qp_2d`: closed form and line enumeration, no iteration
    cap); 3 or more free variables (a more redundant robot) go to ProxQP.

    Why the null-space reduction and not the higher optima as equality constraints: when
    a level is infeasible under the limits its optimum sits on active limits whose
    normals lie (up to the regularisation) in the row space of its Jacobian, so kept
    equalities J_i x = J_i x* plus those active limits are linearly dependent; ProxQP
    then ran into its iteration cap at the level below (on `rcmctl bench control` on
    panda: 3.5 % of the 2-level and 17 % of the 3-level ticks once a joint velocity
    limit saturated, the level falling back to the higher level's point). In the
    reduced space those limits are ordinary half-planes.

    A level whose task is infeasible with the limits minimises its residual (that is
    the least-squares objective: the residual is the slack) and reports it; if the limits
    themselves conflict, ProxQP returns the closest feasible point at level 1
    (`primal_infeasibility_solving`) and the status says so. A non-finite level-1 result
    gives xi_dot = 0 ("failed"); a non-finite lower level is dropped ("failed": the point
    above is kept and the level binds nothing below); an unconverged ProxQP level whose
    point breaks a limit more than the higher level's point keeps that point
    ("<status>:previous_level_kept").
    `max_iter` (ProxQP's outer and inner iterations, 30) bounds the time of level 1.
    Each level's objective is scaled by c_k so that the absolute tolerance means the same
    at every level (the weighted RCM rows would otherwise make the dual residual stall).

    At level 1, rows of G with a single non-zero entry (joint position dampers, velocity
    limits, the insertion range) are passed to ProxQP as box constraints l_box <= x <=
    u_box (the tightest per variable) and met exactly by clipping the result into the
    box; only the others (collision rows) are general inequalities. The preconditioner
    is computed at the first solve and kept.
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
        self._dims: list[tuple[int, int, int, bool] | None] = []
        self._split_labels: tuple[str, ...] | None = None
        self._n_rows = -1
        self._reg: Vec = np.zeros((0, 0))

    def reset(self) -> None:
        self._qps, self._dims = [], []
        self._split_labels = None
        self._n_rows = -1

    @staticmethod
    def _violation(rows: LimitRows, x: Vec, tol: float = 1e-6) -> float:
        """Largest violation at x of a limit row, beyond tol (1 + |h|); 0 when within."""
        if not rows.size:
            return 0.0
        excess = rows.G @ x - rows.h - tol * (1.0 + np.abs(rows.h))
        return max(0.0, float(np.max(excess)))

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

    def _qp(self, k: int, n: int, n_eq: int, n_in: int, box: bool = True):
        dims = (n, n_eq, n_in, box)
        if k < len(self._qps) and self._dims[k] == dims:
            return self._qps[k], True
        qp = _PQP.dense.QP(n, n_eq, n_in, box)
        s = qp.settings
        s.eps_abs = self.eps_abs
        s.eps_rel = 0.0
        s.max_iter = self.max_iter
        s.max_iter_in = self.max_iter  # bounds the inner (semi-smooth Newton) iterations too
        s.primal_infeasibility_solving = self.primal_infeasibility_solving
        s.initial_guess = _PQP.InitialGuess.NO_INITIAL_GUESS
        while len(self._qps) <= k:  # a slot per level (reduced levels may need none)
            self._qps.append(None)
            self._dims.append(None)
        self._qps[k], self._dims[k] = qp, dims
        return qp, False

    def _first_level(self, J: Vec, v: Vec, rows: LimitRows, n: int) -> tuple[Vec, str]:
        """Level 1 on all n variables: the unconstrained minimiser when it meets every
        limit (then it is the QP's optimum), else ProxQP (box + general rows, warm start)."""
        # objective scaled by c = 1 / max(1, largest squared row norm): same minimiser,
        # but ProxQP's absolute dual tolerance then means the same at every level
        c = 1.0 / max(1.0, float(np.square(J).sum(axis=1).max()))
        # x = (c J^T J + reg I)^-1 c J^T v = J^T (J J^T + (reg / c) I)^-1 v (m x m, SPD)
        M = J @ J.T
        M.flat[:: M.shape[0] + 1] += self.regularization / c
        _, w, info = lapack.dposv(M, v)
        if info == 0:
            x = J.T @ w
            if math.isfinite(x.sum()) and (not rows.size or np.all(rows.G @ x <= rows.h)):
                return x, "solved"
        C, u, l_box, u_box = self._split(rows, n)
        n_in = u.shape[0]
        if self._reg.shape[0] != n:
            self._reg = self.regularization * np.eye(n)
        H = c * (J.T @ J) + self._reg
        g = -c * (J.T @ v)
        qp, warm = self._qp(0, n, 0, n_in)
        Cq, lq, uq = (C, np.full(n_in, -np.inf), u) if n_in else (None, None, None)
        if warm:
            qp.update(
                H=H, g=g, C=Cq, l=lq, u=uq, l_box=l_box, u_box=u_box, update_preconditioner=False
            )
        else:
            qp.init(H, g, None, None, Cq, lq, uq, l_box, u_box)
        qp.solve()
        # from the second solve on, start from the previous tick's primal-dual solution
        qp.settings.initial_guess = _PQP.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        res = qp.results
        x = np.array(res.x, dtype=float)  # a copy: res.x views ProxQP's buffer
        code = res.info.status
        if x.shape != (n,) or not math.isfinite(x.sum()):
            return np.zeros(n), "failed"
        if np.all(l_box <= u_box):  # exact on the box rows (ProxQP meets them to eps_abs)
            x = np.minimum(np.maximum(x, l_box), u_box)
        st = _STATUS.get(code) or str(code)
        if st != "solved" and self._violation(rows, x) > self._violation(rows, np.zeros(n)):
            # unconverged (or infeasible limits) and worse on the limits than standing
            # still: stand still
            return np.zeros(n), f"{st}:previous_level_kept"
        return x, st

    def _reduced_level(
        self, k: int, J: Vec, v: Vec, rows: LimitRows, x: Vec, Z: Vec
    ) -> tuple[Vec, str]:
        """Level k >= 2 on x = x* + Z y: the best y within the limits (see the class doc)."""
        r = Z.shape[1]
        if r == 0:  # the higher levels fix every variable: x* is this level's optimum
            return x, "solved"
        c = 1.0 / max(1.0, float(np.square(J).sum(axis=1).max()))
        JZ = J @ Z
        H = c * (JZ.T @ JZ)
        H.flat[:: r + 1] += self.regularization
        g = -c * (JZ.T @ (v - J @ x)) + self.regularization * (Z.T @ x)
        # the unconstrained minimiser is the optimum whenever it meets every limit
        x_free = x - Z @ _solve_small(H, g)
        if not rows.size or np.all(rows.G @ x_free <= rows.h):
            return x_free, "solved"
        G = rows.G
        CZ = G @ Z
        d = np.maximum(rows.h - G @ x, 0.0)  # x* feasible: rows violated at x* get no worse
        # rows constant on the feasible set (G_i Z = 0, e.g. padding) cannot change
        live = np.square(CZ).sum(axis=1) > 1e-24 * (1.0 + np.square(G).sum(axis=1))
        CZ, d = CZ[live], d[live]
        if r == 1:
            y = _qp_1d(H, g, CZ, d)
        elif r == 2:
            y = _qp_2d(H, g, CZ, d)
        else:
            return self._reduced_proxqp(k, H, g, CZ, d, rows, x, Z)
        return x + Z @ y, "solved"

    def _reduced_proxqp(self, k, H, g, CZ, d, rows, x, Z) -> tuple[Vec, str]:
        """A reduced level with 3 or more free directions: ProxQP (cold, preconditioned)."""
        r, m = Z.shape[1], d.shape[0]
        qp, _ = self._qp(k, r, 0, m, box=False)
        qp.settings.initial_guess = _PQP.InitialGuess.NO_INITIAL_GUESS
        if m:
            qp.init(H, g, None, None, CZ, np.full(m, -np.inf), d)
        else:
            qp.init(H, g, None, None, None, None, None)
        qp.solve()
        res = qp.results
        y = np.asarray(res.x, dtype=float)
        code = res.info.status
        st = _STATUS.get(code) or str(code)
        if y.shape != (r,) or not math.isfinite(y.sum()):
            return x, "failed"
        x_new = x + Z @ y
        if st != "solved" and self._violation(rows, x_new) > self._violation(rows, x):
            # unconverged and worse on the limits than the higher level's point: keep it
            return x, f"{st}:previous_level_kept"
        return x_new, st

    def solve_problem(self, problem: HierarchyProblem) -> Solution:
        t0 = time.perf_counter()
        n = problem.n
        rows = problem.limits
        Js, vs = problem.jacobians, problem.velocities
        x, st = self._first_level(Js[0], vs[0], rows, n)
        status = [st]
        Z: Vec | None = None  # orthonormal basis of the higher levels' null space
        above = Js[0] if st != "failed" else None  # the last level that binds the next one
        for k in range(1, len(Js)):
            if above is not None:
                Z = _null_basis(above, Z, n)
            elif Z is None:
                Z = np.eye(n)
            x_k, st = self._reduced_level(k, Js[k], vs[k], rows, x, Z)
            above = Js[k]
            if not math.isfinite(x_k.sum()):
                # a non-finite task: this level is dropped (its point is the one above) and
                # binds nothing below
                x_k, st, above = x, "failed", None
            x = x_k
            status.append(st)
        return Solution(
            x,
            _residuals(problem, x),
            active_rows(rows, x, rows.G @ x if rows.size else None),
            tuple(status),
            time.perf_counter() - t0,
        )


def _null_basis(J: Vec, Z: Vec | None, n: int, rank_tol: float = 1e-7) -> Vec:
    """Orthonormal basis (n, r) of the null space of J within span(Z) (Z None: R^n).

    From the eigen-decomposition of (J Z)^T (J Z); directions whose singular value is
    below rank_tol * max(1, s_max) count as null (the damped pseudo-inverse's rank rule).
    """
    B = J if Z is None else J @ Z
    r_in = B.shape[1]
    if r_in == 0:
        return np.zeros((n, 0)) if Z is None else Z
    w, W = _eigh(B.T @ B)  # ascending: the null directions come first
    k = int(np.searchsorted(w, rank_tol**2 * max(1.0, float(w[-1])), side="right"))
    W = W[:, :k]
    return W if Z is None else Z @ W


def _solve_small(H: Vec, b: Vec) -> Vec:
    """H^-1 b for a small SPD H: closed form for 1 x 1 and 2 x 2 (numpy's solve costs
    more than the arithmetic there), LAPACK beyond."""
    r = H.shape[0]
    if r == 1:
        return b / H[0, 0]
    if r == 2:
        (h00, h01), (h10, h11) = H.tolist()
        b0, b1 = b.tolist()
        det = h00 * h11 - h01 * h10
        return np.array([(h11 * b0 - h01 * b1) / det, (h00 * b1 - h10 * b0) / det])
    return np.linalg.solve(H, b)


def _qp_1d(H: Vec, g: Vec, C: Vec, d: Vec) -> Vec:
    """argmin 1/2 H y^2 + g y s.t. C y <= d (one variable, d >= 0): exact, closed form."""
    y = -g[0] / H[0, 0]
    if C.shape[0]:
        c = C[:, 0]  # no zero entries (the caller drops rows with G_i Z = 0)
        ratio = d / c
        y = min(y, float(np.min(ratio, where=c > 0, initial=np.inf)))
        y = max(y, float(np.max(ratio, where=c < 0, initial=-np.inf)))
    return np.array([y])


def _qp_2d(H: Vec, g: Vec, C: Vec, d: Vec, tol: float = 1e-12) -> Vec:
    """argmin 1/2 y^T H y + g^T y s.t. C y <= d (two variables, H > 0, d >= 0): exact.

    The unconstrained minimiser y0 if it is feasible. Otherwise some row active at the
    optimum is violated by y0 (were all of them met at y0, the segment from the optimum
    toward y0 would be a feasible descent direction), so the optimum is the best of the
    1-D optima on the lines C_i y = d_i of the rows y0 violates, each within the other
    rows; y = 0 is feasible (d >= 0), the fallback if rounding leaves no candidate.
    """
    y0 = -_solve_small(H, g)
    if not C.shape[0]:
        return y0
    excess = C @ y0 - (1.0 + tol) * d  # d >= 0
    lines = np.flatnonzero(excess > tol)
    if not lines.size:
        return y0
    Ci, di = C[lines], d[lines]
    norm = np.sqrt(np.square(Ci).sum(axis=1))
    P = Ci * (di / np.square(norm))[:, None]  # a point of each line C_i y = d_i
    U = Ci[:, ::-1] * (np.array([-1.0, 1.0]) / norm[:, None])  # its unit direction
    a = ((U @ H) * U).sum(axis=1)
    t = -((P @ H + g) * U).sum(axis=1) / a  # each line's unconstrained optimum
    slack = d[:, None] - C @ P.T  # [j, i]: row j along line i is  CU[j, i] t <= slack[j, i]
    CU = C @ U.T
    scale = tol * np.sqrt(np.square(C).sum(axis=1))[:, None]
    up, down = CU > scale, CU < -scale
    ratio = slack / np.where(up | down, CU, 1.0)
    hi = np.min(ratio, axis=0, where=up, initial=np.inf)
    lo = np.max(ratio, axis=0, where=down, initial=-np.inf)
    # rows parallel to a line hold along all of it or nowhere on it
    parallel_ok = np.all((slack >= -tol * (1.0 + d)[:, None]) | up | down, axis=0)
    Y = P + np.minimum(np.maximum(t, lo), hi)[:, None] * U
    f = 0.5 * ((Y @ H) * Y).sum(axis=1) + Y @ g
    f[(lo > hi + tol) | ~parallel_ok] = np.inf
    best = int(np.argmin(f))
    return Y[best] if np.isfinite(f[best]) else np.zeros(2)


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
