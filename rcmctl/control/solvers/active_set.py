"""An exact primal active-set solver for the HQP's least-squares levels (compiled).

The HQP's first level (`HqpSolver`) is the strictly convex least-squares problem with
inequalities (LSI)

    min_x  ||A x - b||^2   s.t.  G x <= h,      A = [sqrt(c) J; sqrt(reg) I],  b = [sqrt(c) v; 0]

i.e. c ||J x - v||^2 + reg ||x||^2 (reg = 1e-9: the Hessian c J^T J + reg I has a
condition number near 1e9, so nothing here forms it). `lsi` is the primal active-set
method (Nocedal & Wright, Numerical Optimization, 2nd ed., algorithm 16.3) started from a
feasible point. Each equality-constrained subproblem min ||A x - b|| s.t. G_W x = h_W
(W the working set) is solved in the null space of the working rows: a Householder QR
of G_W^T = Q [R; 0] gives x = Q_1 R^-T h_W + Q_2 y, and y is the least-squares solution
of (A Q_2) y = b - A Q_1 R^-T h_W by a second Householder QR (the condition number of
A Q_2 is that of A, about 1 / sqrt(reg), not its square). The multipliers of the working
rows come from R mu = -Q_1^T A^T (A x - b).

A row that blocks a step is added to W; a row is blocking only if G_i p > `PARALLEL_RTOL`
||G_i|| ||p|| (p the step), so a row (numerically) parallel to the working rows, e.g. a
duplicate, never enters W and W stays linearly independent. At a subproblem's minimiser
the working row with the most negative multiplier (below -`MU_RTOL` (1 + ||A^T b||) on
the unit row) leaves W; when none has, the point is the optimum (the KKT conditions hold:
the problem is strictly convex, so it is the unique optimum).

`level1` builds A, b from (J, v, reg) with the HQP's objective scale c and starts from
x = 0 when every h_i >= 0 (the robot within its limits), else from `x_start` if it
meets every row; otherwise it reports `NO_START` and the caller uses its general solver
(ProxQP, which also handles conflicting limits). Every result is checked against
G x <= h + `FEAS_RTOL` (1 + |h|) and reported `INACCURATE` otherwise.

The functions are compiled by `rcmctl.control._jit` (numba, cached per user), or run as
the same plain Python without numba / with RCMCTL_NO_JIT=1 (tests/test_hqp_active_set.py
runs both).
"""

from __future__ import annotations

import math

import numpy as np

from rcmctl.control import kernel
from rcmctl.control._jit import njit
from rcmctl.control.kernel import _apply_left, _householder, _qr_full

# status codes of `lsi` / `level1`
SOLVED, MAX_ITER, NO_START, SINGULAR, INACCURATE = 0, 1, 2, 3, 4
STATUS = {
    SOLVED: "solved",
    MAX_ITER: "max_iter",
    NO_START: "no_start",
    SINGULAR: "singular",
    INACCURATE: "inaccurate",
}
PARALLEL_RTOL = 1e-10  # a step p is blocked by row i only if G_i p > this * |G_i| |p|
MU_RTOL = 1e-12  # a working row leaves when its unit-row multiplier < -this (1 + |A^T b|)
FEAS_RTOL = 1e-9  # a result must meet G x <= h + this (1 + |h|)
PIVOT_RTOL = 1e-13  # a working set whose QR pivot is below this * |G_i| is singular
PHASE1_REG = 1e-6  # the weight of ||x||^2 in `min_norm_start`'s phase-1 problem
GUESS_RTOL = 1e-12  # a guessed working set's minimiser must meet G x <= h + this (1 + |h|)


@njit
def _lstsq(M, f, r, y, v):
    """y[:r] = argmin ||M[:, :r] y - f|| (M (p, >= r) full column rank, p >= r), by
    Householder QR; M and f are overwritten. Returns False on a zero pivot."""
    p = M.shape[0]
    for j in range(r):
        vv, alpha = _householder(M[:, :r], j, j, v)
        if vv == 0.0:
            if M[j, j] == 0.0:
                return False
            continue
        _apply_left(M[:, :r], j, j, v, vv)
        M[j, j] = alpha
        s = 0.0
        for i in range(p - j):
            s += v[i] * f[j + i]
        g = 2.0 * s / vv
        for i in range(p - j):
            f[j + i] -= g * v[i]
    for j in range(r - 1, -1, -1):
        s = f[j]
        for c in range(j + 1, r):
            s -= M[j, c] * y[c]
        if M[j, j] == 0.0:
            return False
        y[j] = s / M[j, j]
    return True


@njit
def _eqp(A, b, G, h, W, k, x, Q, R, CT, M, f, y, v):
    """x = argmin ||A x - b|| s.t. G_W x = h_W (W[:k] the working rows); Q, R keep the QR
    of G_W^T for the multipliers. Returns False if the working rows are (numerically)
    dependent or the least-squares factor is singular."""
    p, n = A.shape
    if k > n:
        return False
    for j in range(k):
        for i in range(n):
            CT[i, j] = G[W[j], i]
    _qr_full(CT, k, Q, R, v)
    # x_p = Q_1 R^-T h_W
    for j in range(k):
        nrm = 0.0
        for i in range(n):
            nrm += CT[i, j] * CT[i, j]
        if not abs(R[j, j]) > PIVOT_RTOL * math.sqrt(nrm):
            return False
        s = h[W[j]]
        for c in range(j):
            s -= R[c, j] * y[c]
        y[j] = s / R[j, j]
    for i in range(n):
        s = 0.0
        for j in range(k):
            s += Q[i, j] * y[j]
        x[i] = s
    r = n - k
    if r == 0:
        return True
    # y2 = argmin ||A Q_2 y2 - (b - A x_p)||, x = x_p + Q_2 y2
    for i in range(p):
        s = b[i]
        for c in range(n):
            s -= A[i, c] * x[c]
        f[i] = s
        for j in range(r):
            s = 0.0
            for c in range(n):
                s += A[i, c] * Q[c, k + j]
            M[i, j] = s
    if not _lstsq(M, f, r, y, v):
        return False
    for i in range(n):
        s = x[i]
        for j in range(r):
            s += Q[i, k + j] * y[j]
        x[i] = s
    return True


@njit
def _multipliers(A, b, x, k, Q, R, grad, mu):
    """mu[:k] with A^T (A x - b) + G_W^T mu = 0 (Q, R: the QR of G_W^T)."""
    p, n = A.shape
    for c in range(n):
        grad[c] = 0.0
    for i in range(p):
        s = -b[i]
        for c in range(n):
            s += A[i, c] * x[c]
        for c in range(n):
            grad[c] += A[i, c] * s
    # R mu = -Q_1^T grad
    for j in range(k - 1, -1, -1):
        s = 0.0
        for i in range(n):
            s -= Q[i, j] * grad[i]
        for c in range(j + 1, k):
            s -= R[j, c] * mu[c]
        mu[j] = s / R[j, j]


@njit
def _meets_to(G, h, x, rtol):
    """G x <= h + rtol (1 + |h|) on every row."""
    for i in range(h.shape[0]):
        s = 0.0
        for c in range(x.shape[0]):
            s += G[i, c] * x[c]
        if s - h[i] > rtol * (1.0 + abs(h[i])):
            return False
    return True


@njit
def _kkt_guess(A, b, G, h, W, k, xw, Q, R, CT, M, f, y, v, grad, mu, gnorm, mu_tol):
    """True when the working set W[:k] is the optimum's (`lsi`'s guess): W's rows distinct
    and in range, its subproblem's minimiser xw meets every row to GUESS_RTOL (1 + |h|) and
    the working rows' multipliers (unit rows) are >= -mu_tol."""
    m = h.shape[0]
    for j in range(k):
        if W[j] < 0 or W[j] >= m or gnorm[W[j]] == 0.0:
            return False
        for i in range(j):
            if W[i] == W[j]:
                return False
    if not _eqp(A, b, G, h, W, k, xw, Q, R, CT, M, f, y, v):
        return False
    tot = 0.0
    for c in range(xw.shape[0]):
        tot += xw[c]
    if not math.isfinite(tot):
        return False
    if not _meets_to(G, h, xw, GUESS_RTOL):
        return False
    _multipliers(A, b, xw, k, Q, R, grad, mu)
    for j in range(k):
        if not mu[j] * gnorm[W[j]] >= -mu_tol:
            return False
    return True


@njit
def lsi(A, b, G, h, x, max_iter, W, k_guess):
    """min ||A x - b||^2 s.t. G x <= h from the feasible point x (in: the start, out: the
    optimum); A (p, n) with full column rank. W (>= n ints) receives the final working
    set. Returns (status, iterations, |W|): SOLVED, MAX_ITER or SINGULAR.

    k_guess > 0: W[:k_guess] is a guess of the optimum's working set (the last tick's):
    its equality-constrained minimiser is taken as the optimum, in one subproblem, when it
    meets every other row (to `GUESS_RTOL` (1 + |h|)) and the working rows' multipliers are
    non-negative (the KKT conditions of the strictly convex problem: the unique optimum,
    which the iteration from x would reach); otherwise the iteration runs from x."""
    p, n = A.shape
    m = h.shape[0]
    Q = np.empty((n, n))
    R = np.empty((n, n))
    CT = np.empty((n, n))
    M = np.empty((p, n))
    f = np.empty(p)
    y = np.empty(n)
    v = np.empty(max(n, p))
    xw = np.empty(n)
    step = np.empty(n)
    grad = np.empty(n)
    mu = np.empty(n)
    gnorm = np.empty(m)
    inW = np.zeros(m, dtype=np.bool_)
    for i in range(m):
        s = 0.0
        for c in range(n):
            s += G[i, c] * G[i, c]
        gnorm[i] = math.sqrt(s)
    atb = 0.0
    for c in range(n):
        s = 0.0
        for i in range(p):
            s += A[i, c] * b[i]
        atb += s * s
    mu_tol = MU_RTOL * (1.0 + math.sqrt(atb))
    if 0 < k_guess <= n and _kkt_guess(A, b, G, h, W, k_guess, xw, Q, R, CT, M, f, y, v, grad,
                                       mu, gnorm, mu_tol):  # fmt: skip
        for c in range(n):
            x[c] = xw[c]
        return SOLVED, 1, k_guess
    k = 0
    for it in range(max_iter):
        if not _eqp(A, b, G, h, W, k, xw, Q, R, CT, M, f, y, v):
            return SINGULAR, it, k
        pn = 0.0
        for c in range(n):
            step[c] = xw[c] - x[c]
            pn += step[c] * step[c]
        pn = math.sqrt(pn)
        alpha = 1.0
        block = -1
        for i in range(m):
            if inW[i] or gnorm[i] == 0.0:
                continue
            gp = 0.0
            gx = 0.0
            for c in range(n):
                gp += G[i, c] * step[c]
                gx += G[i, c] * x[c]
            if gp > PARALLEL_RTOL * gnorm[i] * pn:
                t = max(h[i] - gx, 0.0) / gp
                if t < alpha:
                    alpha = t
                    block = i
        for c in range(n):
            x[c] += alpha * step[c]
        if block >= 0:
            if k >= n:  # n working rows fix x: a further blocking row is dependent on
                return SINGULAR, it + 1, k  # them (a duplicate, a degenerate vertex)
            W[k] = block
            inW[block] = True
            k += 1
            continue
        # x is the minimiser on the working set: optimal unless a multiplier is negative
        if k == 0:
            return SOLVED, it + 1, k
        _multipliers(A, b, x, k, Q, R, grad, mu)
        worst = -mu_tol
        j_out = -1
        for j in range(k):
            u = mu[j] * gnorm[W[j]]  # the multiplier of the unit row
            if u < worst:
                worst = u
                j_out = j
        if j_out < 0:
            return SOLVED, it + 1, k
        inW[W[j_out]] = False
        for j in range(j_out, k - 1):
            W[j] = W[j + 1]
        k -= 1
    return MAX_ITER, max_iter, k


@njit
def min_norm_start(G, h, x, max_iter):
    """A feasible start when some h_i < 0 (the robot beyond a limit, e.g. inside a
    collision margin), by the phase-1 problem on (x, t) solved with `lsi` itself:

        min  PHASE1_REG ||x||^2 + (t + 1)^2   s.t.  G x - t <= h,  -t <= 0

    started from the feasible (0, max(0, -min h)). When G x <= h has a solution the
    optimum has t = 0 (the objective still falls at t = 0), and x is the feasible point
    of least norm. Returns False when t stays above FEAS_RTOL (the limits conflict) or
    the phase-1 solve does not finish."""
    m, n = G.shape
    Ga = np.zeros((m + 1, n + 1))
    ha = np.zeros(m + 1)
    t0 = 0.0
    for i in range(m):
        for c in range(n):
            Ga[i, c] = G[i, c]
        Ga[i, n] = -1.0
        ha[i] = h[i]
        if -h[i] > t0:
            t0 = -h[i]
    Ga[m, n] = -1.0
    A = np.zeros((n + 1, n + 1))
    b = np.zeros(n + 1)
    r = math.sqrt(PHASE1_REG)
    for c in range(n):
        A[c, c] = r
    A[n, n] = 1.0
    b[n] = -1.0
    z = np.zeros(n + 1)
    z[n] = t0
    Wa = np.empty(n + 1, dtype=np.int64)
    st, _, _ = lsi(A, b, Ga, ha, z, max_iter, Wa, 0)
    if st != SOLVED or not abs(z[n]) <= FEAS_RTOL:
        return False
    for c in range(n):
        x[c] = z[c]
    return _meets_to(G, h, x, FEAS_RTOL)


@njit
def level1(J, v, reg, G, h, x_start, use_start, max_iter, x, W, k_guess):
    """The HQP's level 1, min c ||J x - v||^2 + reg ||x||^2 s.t. G x <= h (c = 1 / max(1,
    the largest squared row norm of J), `kernel.hqp_level1`'s scale), into x by `lsi`:
    started from 0 when h >= 0, else from `min_norm_start`'s point, else from x_start
    (use_start) if it meets every row.
    Returns (status, iterations, |W|); NO_START without a feasible start, INACCURATE if
    the result breaks a row by more than FEAS_RTOL (1 + |h|). W[:k_guess]: `lsi`'s guess
    of the working set (k_guess 0: none)."""
    mJ, n = J.shape
    m = h.shape[0]
    mx = 1.0
    for i in range(mJ):
        s = 0.0
        for c in range(n):
            s += J[i, c] * J[i, c]
        if s > mx:
            mx = s
    sc = math.sqrt(1.0 / mx)
    sr = math.sqrt(reg)
    A = np.zeros((mJ + n, n))
    b = np.zeros(mJ + n)
    for i in range(mJ):
        for c in range(n):
            A[i, c] = sc * J[i, c]
        b[i] = sc * v[i]
    for c in range(n):
        A[mJ + c, c] = sr
    zero_ok = True
    for i in range(m):
        if not h[i] >= 0.0:
            zero_ok = False
            break
    if zero_ok:
        for c in range(n):
            x[c] = 0.0
    elif not min_norm_start(G, h, x, max_iter):
        if not use_start or not kernel._meets(G, h, x_start):
            return NO_START, 0, 0
        for c in range(n):
            x[c] = x_start[c]
    st, it, k = lsi(A, b, G, h, x, max_iter, W, k_guess)
    if st != SOLVED:
        return st, it, k
    tot = 0.0
    for c in range(n):
        tot += x[c]
    if not math.isfinite(tot) or not _meets_to(G, h, x, FEAS_RTOL):
        return INACCURATE, it, k
    return SOLVED, it, k


@njit
def cascade(J, v, lev, G, h, reg, rtol, row_rtol2, qp2_tol, tol, x_start, use_start, max_iter,
            xi, x1, res, active, W1):  # fmt: skip
    """`HqpSolver`'s constrained cascade in one call, for robots whose reduced levels have at
    most 2 free variables: level 1 by its closed form (`kernel.hqp_level1`) when that meets
    G x <= h, else by `level1`; each lower level k on x = x* + Z_k y (Z_k from
    `kernel.null_basis`) by its unconstrained minimiser (`kernel.hqp_reduced`) when that
    meets the limits, else by `kernel.qp1` / `kernel.qp2` on the rows that vary on the
    level's feasible set, right-hand sides max(h - G x*, 0) (`HqpSolver._reduced_level`).
    Writes xi, level 1's point x1, the residuals, the active rows (tol (1 + |h|),
    `kernel.active_rows`) and returns (code, |active|): code 0 when every level was solved
    so, else the `level1` status + 1 (or 9: a level with 3 or more free variables, or a
    non-finite or singular level) and the caller runs the general cascade. W1 (n + 1
    ints): level 1's working set W1[:W1[n]], in (`lsi`'s guess) and out (kept as it was
    when the closed form holds or level 1 fails)."""
    n = J.shape[1]
    L = lev.shape[0] - 1
    m = h.shape[0]
    x = np.empty(n)
    W = np.empty(n, dtype=np.int64)
    J0 = J[lev[0] : lev[1]]
    v0 = v[lev[0] : lev[1]]
    if not (kernel.hqp_level1(J0, v0, reg, x) and kernel._meets(G, h, x)):
        k_guess = W1[n]
        for j in range(min(max(k_guess, 0), n)):
            W[j] = W1[j]
        st, _, k1 = level1(J0, v0, reg, G, h, x_start, use_start, max_iter, x, W, k_guess)
        if st != SOLVED:
            return st + 1, 0
        for j in range(k1):
            W1[j] = W[j]
        W1[n] = k1
    for c in range(n):
        x1[c] = x[c]
    Z = np.eye(n)
    Zn = np.empty((n, n))
    use_Z = False
    a0, a1 = lev[0], lev[1]
    r = n
    Gx = np.empty(m)
    for k in range(1, L):
        r = kernel.narrow_basis(J[a0:a1], Z, r, use_Z, rtol, Zn)
        use_Z = True
        a0, a1 = lev[k], lev[k + 1]
        if r == 0:
            continue
        if r > 2:
            return 9, 0
        H = np.empty((r, r))
        g = np.empty(r)
        x_free = np.empty(n)
        if not kernel.hqp_reduced(J[a0:a1], v[a0:a1], x, Z[:, :r], reg, H, g, x_free):
            return 9, 0
        if kernel._meets(G, h, x_free):
            for c in range(n):
                x[c] = x_free[c]
        else:
            CZ = np.empty((m, r))
            d = np.empty(m)
            nl = 0
            for i in range(m):
                s2 = 0.0
                gg = 0.0
                gx = 0.0
                for c in range(n):
                    gg += G[i, c] * G[i, c]
                    gx += G[i, c] * x[c]
                for j in range(r):
                    s = 0.0
                    for c in range(n):
                        s += G[i, c] * Z[c, j]
                    CZ[nl, j] = s
                    s2 += s * s
                if s2 > row_rtol2 * (1.0 + gg):  # rows constant on the feasible set drop
                    d[nl] = max(h[i] - gx, 0.0)
                    nl += 1
            y = np.empty(r)
            if r == 1:
                y[0] = kernel.qp1(H, g, CZ[:nl], d[:nl])
            else:
                kernel.qp2(H, g, CZ[:nl], d[:nl], qp2_tol, y)
            for c in range(n):
                s = x[c]
                for j in range(r):
                    s += Z[c, j] * y[j]
                x[c] = s
        tot = 0.0
        for c in range(n):
            tot += x[c]
        if not math.isfinite(tot):
            return 9, 0
    for c in range(n):
        xi[c] = x[c]
    kernel.level_residuals(J, v, lev, L, n, xi, res)
    for i in range(m):
        s = 0.0
        for c in range(n):
            s += G[i, c] * xi[c]
        Gx[i] = s
    return 0, kernel.active_rows(G, h, Gx, tol, active)


@njit
def fast_tick(
    prog, lam, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only, max_w, lam_ref, lam_ff,
    ori_ff, post_ff, F, I, JT, J, G, h, reg, rtol, row_rtol2, qp2_tol, tol, use_cascade,
    x_start, use_start, max_iter, x1, W1, q_next,
):  # fmt: skip
    """The hqp common tick after `admit_tick` in one call: `kernel.hqp_fast` and, when a
    limit binds and use_cascade, `cascade` on the same rows (xi, res and the active rows
    into F's and I's blocks, level 1's point into x1, its working set in W1) and
    `kernel.finish`. Returns (rows m, code, active rows, orientation error): code 0 done
    by the closed forms, 4 done by the cascade (x1 is the new level-1 start), 1 the
    cascade did not run or finish (the caller's general cascade on J[:m]), 2 and 5 as 0
    and 4 but xi not finite (the caller's stop; nothing finished)."""
    m, code, nact, err = kernel.hqp_fast(
        prog, lam, R_ref, q_ref, v_ff, omega_ff, R_goal, axis_only, max_w, lam_ref, lam_ff,
        ori_ff, post_ff, F, I, JT, J, G, h, reg, rtol, tol, q_next,
    )  # fmt: skip
    if code != 1 or not use_cascade:
        return m, code, nact, err
    n = JT.shape[0] + 1
    L = prog[prog.shape[0] - 1, 0] + 1
    olev, ov, oxi = I[kernel.I_LEV], I[kernel.I_V], I[kernel.I_XI]
    xi = F[oxi : oxi + n]
    c2, nact = cascade(
        J[:m], F[ov : ov + m], I[olev : olev + L + 1], G, h, reg, rtol, row_rtol2, qp2_tol,
        tol, x_start, use_start, max_iter, xi, x1, F[I[kernel.I_RES] : I[kernel.I_RES] + L],
        I[I[kernel.I_ACT] :], W1,
    )  # fmt: skip
    if c2 != 0:
        return m, 1, 0, 0.0
    finite, err = kernel.finish_fast(F, I, JT, xi, q_next, R_goal, axis_only)
    return m, 4 if finite else 5, nact, err
