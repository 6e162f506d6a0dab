"""Small dense linear-algebra kernels of the solvers (exact, closed form where cheaper)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from rcmctl.control import kernel
from rcmctl.kinematics.tolerances import GRAM_RANK_RTOL

Vec = NDArray[np.float64]


def eigh(M: Vec) -> tuple[Vec, Vec]:
    """Eigenvalues (ascending) and eigenvectors of a small symmetric matrix: LAPACK dsyevd
    directly (a third of numpy.linalg.eigh's time at 6 x 6), numpy's eigh if it fails."""
    w, U, info = lapack.dsyevd(M)
    if info != 0:
        return np.linalg.eigh(M)
    return w, U


def damped_pinv(
    A: Vec, damping: float, threshold: float, rank_tol: float = GRAM_RANK_RTOL
) -> tuple[Vec, Vec]:
    """Damped pseudo-inverse A^# (n, m) and an orthonormal basis V_r (n, r) of A's row space.

    Singular-value-dependent damping (Maciejewski & Klein): with A = U S V^T,
    A^# = V diag(s / (s^2 + mu^2)) U^T, mu^2 = damping^2 (1 - (s / threshold)^2) for
    s < threshold, 0 above; singular values below rank_tol * max(1, s_max) are dropped
    (`GRAM_RANK_RTOL`: they come from eigenvalues of A A^T). The arithmetic is the
    control kernel's (`kernel.damped_pinv`, which `PinvSolver` runs); V_r is read off
    its row-space projector V_r V_r^T.
    """
    A = np.ascontiguousarray(A, dtype=float)
    m, n = A.shape
    Ap = np.empty((n, m))
    P = np.empty((n, n))
    kernel.damped_pinv(A, float(damping), float(threshold), float(rank_tol), Ap, P, True)
    w, W = eigh(P)
    return Ap, W[:, w > 0.5]


def null_basis(J: Vec, Z: Vec | None, n: int, rank_tol: float = GRAM_RANK_RTOL) -> Vec:
    """Orthonormal basis (n, r) of the null space of J within span(Z) (Z None: R^n).

    From the eigen-decomposition of (J Z)^T (J Z); directions whose singular value is
    below rank_tol * max(1, s_max) count as null (the damped pseudo-inverse's rank rule);
    when J Z has full row rank by a Cholesky certificate, the same null space from a
    Householder QR. The arithmetic is the control kernel's (`kernel.null_basis`).
    """
    J = np.ascontiguousarray(J, dtype=float)
    if Z is None:
        r_in = J.shape[1]
        Zc = np.zeros((n, 0))
    else:
        Zc = np.ascontiguousarray(Z, dtype=float)
        r_in = Zc.shape[1]
        if r_in == 0:
            return Zc
    out = np.empty((n, r_in))
    r = kernel.null_basis(J, Zc, Z is not None, float(rank_tol), out)
    return out[:, :r]


def solve_small(H: Vec, b: Vec) -> Vec:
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


def qp_1d(H: Vec, g: Vec, C: Vec, d: Vec) -> Vec:
    """argmin 1/2 H y^2 + g y s.t. C y <= d (one variable, d >= 0): exact, closed form
    (`kernel.qp1`)."""
    C = np.ascontiguousarray(C, dtype=float).reshape(-1, 1)
    return np.array(
        [kernel.qp1(np.ascontiguousarray(H, dtype=float), np.ascontiguousarray(g, dtype=float),
                    C, np.ascontiguousarray(d, dtype=float))]
    )  # fmt: skip


def qp_2d(H: Vec, g: Vec, C: Vec, d: Vec, tol: float = 1e-12) -> Vec:
    """argmin 1/2 y^T H y + g^T y s.t. C y <= d (two variables, H > 0, d >= 0): exact
    (`kernel.qp2`).

    The unconstrained minimiser y0 if it is feasible. Otherwise some row active at the
    optimum is violated by y0 (were all of them met at y0, the segment from the optimum
    toward y0 would be a feasible descent direction), so the optimum is the best of the
    1-D optima on the lines C_i y = d_i of the rows y0 violates, each within the other
    rows; y = 0 is feasible (d >= 0), the fallback if rounding leaves no candidate.
    """
    y = np.empty(2)
    kernel.qp2(
        np.ascontiguousarray(H, dtype=float), np.ascontiguousarray(g, dtype=float),
        np.ascontiguousarray(C, dtype=float).reshape(-1, 2),
        np.ascontiguousarray(d, dtype=float), float(tol), y,
    )  # fmt: skip
    return y


def scatter_table(cols: NDArray[np.intp], use: NDArray[np.bool_], n: int, pad: int):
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
