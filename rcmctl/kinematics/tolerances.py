"""Numerical-rank tolerances: every rank decision of the package, named, in one place.

A singular value s of a matrix counts as zero when

    s <= rtol * max(1, s_max)

(relative to the largest singular value, but never below rtol itself, so that a matrix of
tiny entries is not declared full rank on rounding noise). Each tolerance sits where the
singular values it separates stop being trustworthy, with margin on both sides. They live
in the kinematics layer because the control solvers and the initial-configuration search
(two layers that do not import each other) both decide ranks of kinematic Jacobians.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

# Singular values taken from the eigenvalues of the Gram matrix A A^T (the solvers' `eigh`
# path): the eigenvalues carry an absolute error of about eps s_max^2, so s itself is only
# meaningful above sqrt(eps) s_max ~ 1.5e-8 s_max; 1e-7 keeps a factor of ~7 above that.
GRAM_RANK_RTOL = 1e-7

# Singular values from a direct SVD of J_rcm (3, nv + 1) in the initial-configuration
# score: accurate to about eps s_max ~ 2e-16 s_max, and J_rcm has full row rank at every
# pose with the shaft through the trocar, so only an exactly degenerate J_rcm loses a row.
SVD_RANK_RTOL = 1e-12

# Rank of J_ini(q0) = [J_p_ee; -[u0]x J_u] (6, nv) by a direct SVD: its u x u0 rows have
# rank 2 by construction (u is a unit vector), so one singular value is rounding noise
# (~1e-16) while the genuine ones are O(0.1 .. 1); 1e-9 splits the two with seven decades
# of margin either way, and equals the score's own zero (`InitConfig.sigma_tol`).
POSE_RANK_RTOL = 1e-9

# rcond of numpy's lstsq (singular values below rcond * s_max are dropped, no max(1, .))
# in the Gauss-Newton step that projects a seed onto e_ini = 0, on the same J_ini: it
# drops the rounding-noise direction and keeps every genuine one; a nearly singular
# direction above it gives a long step, which the clip to the joint limits bounds.
PROJECTION_RCOND = 1e-10

# A limit row G_i stays in a reduced QP (variables y, xi = x + Z y) only if
# ||G_i Z||^2 > ROW_RTOL^2 (1 + ||G_i||^2): a row orthogonal to the remaining null space
# up to rounding (relative 1e-12, well above eps ~ 2e-16) cannot be moved by y.
ROW_RTOL = 1e-12


def numerical_rank(singular_values: NDArray[np.float64], rtol: float) -> int:
    """Number of singular values (descending) above rtol * max(1, s_max)."""
    sv = singular_values
    if sv.size == 0:
        return 0
    return int(np.sum(sv > rtol * max(sv[0], 1.0)))
