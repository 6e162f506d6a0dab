"""Strict lexicographic hierarchical QP (exact active-set level 1, exact null-space QPs below;
ProxQP as the fallback)."""

from __future__ import annotations

import math
import time

import numpy as np
from numpy.typing import NDArray

from rcmctl.control import kernel
from rcmctl.control.limits import LimitKind, LimitRows, active_rows
from rcmctl.control.limits.base import BOX_KINDS
from rcmctl.control.solvers import active_set
from rcmctl.control.solvers._proxqp import proxqp
from rcmctl.control.solvers.base import HierarchyProblem, Solution, Solver, level_residuals
from rcmctl.control.solvers.linalg import null_basis, qp_1d, qp_2d, scatter_table
from rcmctl.errors import InvalidValue
from rcmctl.kinematics.tolerances import GRAM_RANK_RTOL, ROW_RTOL

Vec = NDArray[np.float64]
ROW_RTOL2 = ROW_RTOL**2  # == 1e-24 exactly
_PQP = proxqp  # the baseline build: see _proxqp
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
    that unconstrained minimiser meets every limit, which makes it the optimum; else
    exactly by the primal active-set solver of `active_set` (from x = 0, or from the
    least-norm feasible point when a row has h < 0); only if that has no feasible start
    (conflicting limits), reaches its cap (`ACTIVE_SET_MAX_ITER`) or is singular, with
    ProxQP dense, warm-started from its previous solve)

        min_x  c_1 ||J_1 x - v_1||^2 + reg ||x||^2,   c_k = 1 / max(1, max_i ||J_k,i||^2)
        s.t.   G x <= h                                         (all limits, hard)

    and level k >= 2 the same problem restricted to x = x*_{k-1} + Z_k y, with Z_k an
    orthonormal basis of the null space of J_1 .. J_{k-1} stacked (`null_basis`), so that
    every higher level's task velocity J_i x*_{k-1} is kept exactly:

        min_y  c_k ||J_k Z_k y - (v_k - J_k x*_{k-1})||^2 + reg ||x*_{k-1} + Z_k y||^2
        s.t.   G Z_k y <= max(h - G x*_{k-1}, 0)

    (rows that x*_{k-1} meets keep their room; a row it breaks, which only conflicting
    limits can cause, may not get worse). The reduced QPs are tiny: with a 7-DoF arm and
    the scope (8 variables) and a 6-row first level, 2 variables at level 2 and 1 at level
    3, solved exactly (`qp_1d`, `qp_2d`: closed form and line enumeration, no iteration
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
    When a limit binds and the reduced levels have at most 2 free variables, the whole
    cascade is one compiled call (`active_set.cascade`, the same arithmetic as the Python
    levels below; `active_set=False` restores the ProxQP level 1 of earlier versions).
    `max_iter` (ProxQP's outer and inner iterations, 30) bounds the time of its solves.
    Each level's objective is scaled by c_k so that the absolute tolerance means the same
    at every level (the weighted RCM rows would otherwise make the dual residual stall).

    Every limit kind is held exactly. At level 1, the rows of the box kinds
    (`LimitKind.BOX`: joint position dampers, the insertion range; `LimitKind.VELOCITY`:
    velocity limits) with a single non-zero entry are passed to ProxQP as box constraints
    l_box <= x <= u_box (the tightest per variable) and met exactly by clipping the result
    into the box; all other rows (general and collision kinds) are general inequalities
    (`_split`). The preconditioner is computed at the first solve and kept.
    """

    name = "hqp"
    ACTIVE_SET_MAX_ITER = 64
    """Iteration cap of the exact level-1 active-set solver (`active_set.lsi`; a step adds
    a row or drops one, at most n rows are working: panda's ticks take 1-4)."""

    def __init__(
        self,
        regularization: float = 1e-9,
        eps_abs: float = 1e-8,
        max_iter: int = 30,
        primal_infeasibility_solving: bool = True,
        active_set: bool = True,
    ):
        if not (np.isfinite(regularization) and regularization > 0):
            raise InvalidValue(f"regularization must be > 0, got {regularization}")
        self.primal_infeasibility_solving = bool(primal_infeasibility_solving)
        self.regularization = float(regularization)
        self.eps_abs = float(eps_abs)
        self.max_iter = int(max_iter)
        self.active_set = bool(active_set)
        self._x1: Vec | None = None  # the last level-1 optimum (the active set's 2nd start)
        # the last level-1 working set W[:W[n]] (the active set's guess; `active_set.lsi`)
        self._W1 = np.zeros(1, dtype=np.int64)
        self._warm = False  # the active-set functions compiled / loaded for this process
        self._qps: list = []
        self._dims: list[tuple[int, int, int, bool] | None] = []
        self._split_kinds: tuple[LimitKind, ...] | None = None
        self._n_rows = -1
        self._single: NDArray[np.intp] | None = None
        self._reg: Vec = np.zeros((0, 0))

    def reset(self) -> None:
        self._x1 = None
        self._W1 = np.zeros(1, dtype=np.int64)
        self._qps, self._dims = [], []
        self._split_kinds = None
        self._n_rows = -1
        self._single = None

    @staticmethod
    def _violation(rows: LimitRows, x: Vec, tol: float = 1e-6) -> float:
        """Largest violation at x of a limit row, beyond tol (1 + |h|); 0 when within."""
        if not rows.size:
            return 0.0
        excess = rows.G @ x - rows.h - tol * (1.0 + np.abs(rows.h))
        return max(0.0, float(np.max(excess)))

    def _split(self, rows: LimitRows, n: int) -> tuple[Vec, Vec, Vec, Vec]:
        """(C, u, l_box, u_box): general rows C x <= u and box bounds from single-entry rows.

        Rows of the box kinds (`LimitKind.BOX`, `LimitKind.VELOCITY`) with exactly one
        non-zero entry become box bounds on that entry's variable; every other row
        (general and collision kinds, whose rows n^T J change with q even when they have
        one non-zero entry; a box-kind row with several entries or none) stays a general
        row. The classification is cached on the rows' structure: it is reused while every
        cached box row still has its one non-zero entry in the same column with the same
        sign (checked every call: the entries at the cached columns are non-zero with the
        cached signs, and those rows hold no other non-zero entry), and rebuilt otherwise,
        so a row moving between columns from tick to tick is bounded where it is.
        Coefficients and right-hand sides are read every call. Each bound goes to its
        variable through a padded index table (variable x its bounding rows, padding ->
        +-inf), so the tightest bound per variable is one gather and one min / max."""
        G = rows.G
        kinds = rows.kinds
        if kinds is not self._split_kinds or rows.size != self._n_rows:
            if len(kinds) == rows.size:
                cand = np.array([k in BOX_KINDS for k in kinds], dtype=bool)
            else:  # rows without kinds are general
                cand = np.zeros(rows.size, dtype=bool)
            self._cand = np.flatnonzero(cand)
            self._split_kinds, self._n_rows = kinds, rows.size
            self._single = None
        coef = None
        if self._single is not None:
            single = self._single
            coef = G[single, self._cols]
            if not (
                np.array_equal(coef > 0, self._pos)
                and coef.all()
                # with every entry at its cached column non-zero, the rows' non-zero count
                # equals their number only if each has no other
                and np.count_nonzero(G[single]) == single.size
            ):
                coef = None
        if coef is None:
            cand = self._cand
            nnz = np.count_nonzero(G[cand], axis=1)
            single = cand[nnz == 1]
            box = np.zeros(rows.size, dtype=bool)
            box[single] = True
            cols = np.argmax(G[single] != 0.0, axis=1)
            coef = G[single, cols]
            pos = coef > 0
            self._single, self._cols, self._pos = single, cols, pos
            self._general = np.flatnonzero(~box)
            pad = single.size  # index of the +-inf appended to the bounds
            self._upper_idx = scatter_table(cols, pos, n, pad)
            self._lower_idx = scatter_table(cols, ~pos, n, pad)
        bound = rows.h[self._single] / coef
        u_box = np.append(bound, np.inf)[self._upper_idx].min(axis=1)
        l_box = np.append(bound, -np.inf)[self._lower_idx].max(axis=1)
        return G[self._general], rows.h[self._general], l_box, u_box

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
        # x = (c J^T J + reg I)^-1 c J^T v = J^T (J J^T + (reg / c) I)^-1 v (`kernel.hqp_level1`)
        x = np.empty(n)
        if kernel.hqp_level1(
            np.ascontiguousarray(J, dtype=float), np.ascontiguousarray(v, dtype=float),
            self.regularization, x,
        ) and (not rows.size or np.all(rows.G @ x <= rows.h)):  # fmt: skip
            self._x1 = x
            return x, "solved"
        if self.active_set and rows.size:
            x, ok = self._level1_active_set(J, v, rows, n)
            if ok:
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

    def _warm_up(self, J: Vec, v: Vec, lev: NDArray[np.int64], G: Vec, h: Vec) -> None:
        """Run the active-set functions once on this tick's arrays (results discarded), so
        that numba compiles them, or loads them from its cache (0.7 s), at the first tick,
        the one docs/embedding.md says to take before a real-time loop, and not at the
        first tick on which a limit binds."""
        n = J.shape[1]
        L = lev.shape[0] - 1
        x = np.zeros(n)
        active_set.cascade(
            J, v, lev, G, h, self.regularization, GRAM_RANK_RTOL, ROW_RTOL2, 1e-12, 1e-6, x,
            False, self.ACTIVE_SET_MAX_ITER, np.empty(n), np.empty(n), np.empty(L),
            np.empty(h.shape[0], dtype=np.int64), np.zeros(n + 1, dtype=np.int64),
        )  # fmt: skip
        J0 = np.ascontiguousarray(J[lev[0] : lev[1]], dtype=float)
        v0 = np.ascontiguousarray(v[lev[0] : lev[1]], dtype=float)
        active_set.level1(
            J0, v0, self.regularization, np.ascontiguousarray(G, dtype=float),
            np.ascontiguousarray(h, dtype=float), x, False, self.ACTIVE_SET_MAX_ITER,
            np.empty(n), np.empty(n, dtype=np.int64), 0,
        )  # fmt: skip
        self._warm = True

    def _level1_active_set(self, J: Vec, v: Vec, rows: LimitRows, n: int) -> tuple[Vec, bool]:
        """Level 1 by the exact active-set solver (`active_set.level1`: from x = 0 when
        every h >= 0, else from the last level-1 optimum if it meets the limits); False
        when it has no feasible start, reaches its cap or is inaccurate (then ProxQP)."""
        x = np.empty(n)
        start = self._x1 if self._x1 is not None and self._x1.shape == (n,) else x
        st, _, _ = active_set.level1(
            np.ascontiguousarray(J, dtype=float), np.ascontiguousarray(v, dtype=float),
            self.regularization, np.ascontiguousarray(rows.G, dtype=float),
            np.ascontiguousarray(rows.h, dtype=float), start, start is not x,
            self.ACTIVE_SET_MAX_ITER, x, np.empty(n, dtype=np.int64), 0,
        )  # fmt: skip
        if st != active_set.SOLVED:
            return x, False
        self._x1 = x
        return x, True

    def _reduced_level(
        self, k: int, J: Vec, v: Vec, rows: LimitRows, x: Vec, Z: Vec
    ) -> tuple[Vec, str]:
        """Level k >= 2 on x = x* + Z y: the best y within the limits (see the class doc)."""
        r = Z.shape[1]
        if r == 0:  # the higher levels fix every variable: x* is this level's optimum
            return x, "solved"
        # H, g and the unconstrained minimiser x* - Z H^-1 g (`kernel.hqp_reduced`), the
        # optimum whenever it meets every limit
        H, g, x_free = np.empty((r, r)), np.empty(r), np.empty(x.shape[0])
        if not kernel.hqp_reduced(
            np.ascontiguousarray(J, dtype=float), np.ascontiguousarray(v, dtype=float), x,
            np.ascontiguousarray(Z, dtype=float), self.regularization, H, g, x_free,
        ):  # fmt: skip
            return np.full(x.shape[0], np.nan), "failed"  # (H = c Z^T J^T J Z + reg I > 0)
        if not rows.size or np.all(rows.G @ x_free <= rows.h):
            return x_free, "solved"
        G = rows.G
        CZ = G @ Z
        d = np.maximum(rows.h - G @ x, 0.0)  # x* feasible: rows violated at x* get no worse
        # rows constant on the feasible set (G_i Z = 0, e.g. padding) cannot change
        live = np.square(CZ).sum(axis=1) > ROW_RTOL2 * (1.0 + np.square(G).sum(axis=1))
        CZ, d = CZ[live], d[live]
        if r == 1:
            y = qp_1d(H, g, CZ, d)
        elif r == 2:
            y = qp_2d(H, g, CZ, d)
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
        Js, vs = problem.jacobians, problem.velocities
        sizes = [J.shape[0] for J in Js]
        lev = np.zeros(len(Js) + 1, dtype=np.int64)
        np.cumsum(sizes, out=lev[1:])
        J = np.ascontiguousarray(np.vstack(Js), dtype=float)
        v = np.ascontiguousarray(np.concatenate(vs), dtype=float)
        return self.solve_stacked(J, v, lev, problem.limits, problem)

    def solve_stacked(
        self,
        J: Vec,
        v: Vec,
        lev: NDArray[np.int64],
        rows: LimitRows,
        problem=None,
        free_failed: bool = False,
        cascade_failed: bool = False,
    ) -> Solution:
        """`solve_problem` on the levels stacked: level k is J[lev[k]:lev[k+1]] (J, v
        contiguous); `problem` the same as a `HierarchyProblem` if the caller has it;
        `free_failed`: the caller ran `kernel.hqp_free` on these rows and a limit binds;
        `cascade_failed`: and `active_set.cascade` did not finish (the controller's common
        tick, `active_set.fast_tick`)."""
        t0 = time.perf_counter()
        n = J.shape[1]
        L = lev.shape[0] - 1
        # the common tick: every level's unconstrained minimiser meets the limits
        # (`kernel.hqp_free`: the closed forms of the cascade below, checked in one call)
        G = rows.G if rows.size else np.zeros((0, n))
        h = rows.h if rows.size else np.zeros(0)
        xi, res, active = np.empty(n), np.empty(L), np.empty(h.shape[0], dtype=np.int64)
        if free_failed:
            ok, nact = False, 0
        else:
            ok, nact = kernel.hqp_free(
                J, v, lev, G, h, self.regularization, GRAM_RANK_RTOL, 1e-6, xi, res, active
            )
        if self.active_set and not self._warm:
            self._warm_up(J, v, lev, G, h)
        if not ok and self.active_set and not cascade_failed:
            # a limit binds: the cascade with level 1's exact active-set QP, one call
            # (falls through to the general cascade below if it cannot finish)
            start = self._x1 if self._x1 is not None and self._x1.shape == (n,) else xi
            x1 = np.empty(n)
            W1 = self._W1
            if W1.shape[0] != n + 1:
                W1 = self._W1 = np.zeros(n + 1, dtype=np.int64)
            code, nact = active_set.cascade(
                J, v, lev, G, h, self.regularization, GRAM_RANK_RTOL, ROW_RTOL2, 1e-12,
                1e-6, start, start is not xi, self.ACTIVE_SET_MAX_ITER, xi, x1, res, active,
                W1,
            )  # fmt: skip
            ok = code == 0
            if ok:
                self._x1 = x1
        if ok:
            labels = rows.labels
            return Solution._new(
                xi,
                tuple(res.tolist()),
                tuple([labels[i] for i in active[:nact].tolist()]) if nact else (),
                ("solved",) * L,
                time.perf_counter() - t0,
            )
        if problem is None:
            b = lev.tolist()
            problem = HierarchyProblem(
                tuple(J[b[k] : b[k + 1]] for k in range(L)),
                tuple(v[b[k] : b[k + 1]] for k in range(L)),
                rows,
                n,
            )
        Js, vs = problem.jacobians, problem.velocities
        x, st = self._first_level(Js[0], vs[0], rows, n)
        status = [st]
        Z: Vec | None = None  # orthonormal basis of the higher levels' null space
        above = Js[0] if st != "failed" else None  # the last level that binds the next one
        for k in range(1, len(Js)):
            if above is not None:
                Z = null_basis(above, Z, n)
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
            level_residuals(problem, x),
            active_rows(rows, x, rows.G @ x if rows.size else None),
            tuple(status),
            time.perf_counter() - t0,
        )
