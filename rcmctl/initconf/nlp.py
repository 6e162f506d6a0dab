"""The smooth CasADi formulation of the initial-configuration score, and its IPOPT solve.

In x = [theta; t] (t: the joint-limit margin's epigraph variable):

    min_x  -(sigma_min+ - w_kappa kappa + w_m t)
    s.t.   p_ee(q) - p_ee0 = 0,  t0_i^T u(q) = 0 (i = 1, 2)      5 independent equalities
           u0^T u(q) >= 1e-3                                     (the same, not the opposite, axis)
           (theta_i - lo_i) / h_i - t >= 0, (hi_i - theta_i) / h_i - t >= 0   (finite limits)

with J_rot J_rot^T = J_u' P J_u'^T, P = I - J_rcm^T (J_rcm J_rcm^T)^-1 J_rcm (basis-free),
T(q) = [t1 t2] a tangent basis of u, G = T^T J_u' P J_u'^T T (2 x 2) with eigenvalues
lam_min <= lam_max in closed form (a smoothed square root keeps the gradient finite when
they meet): sigma_min+ = sqrt(lam_min), kappa = sqrt(lam_max / lam_min).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from rcmctl.kinematics.symbolic import SymbolicKinematics

if TYPE_CHECKING:
    from rcmctl.initconf.problem import InitConfProblem

Vec = NDArray[np.float64]


def build_nlp(prob: InitConfProblem) -> dict[str, Any]:
    """The smooth NLP in x = [theta; t]: f = -score, g = [5 equalities; u0.u; margins].

    Returns {x, f, g (CasADi SX), n_eq, n_ineq, and the Functions sigma_min(theta),
    kappa(theta), objective(x), gradient(x)}.
    """
    nv = prob.robot.nv
    sym = SymbolicKinematics(prob.kin)
    theta = ca.SX.sym("theta", nv)
    t = ca.SX.sym("t")
    q = sym.configuration_from_angles(theta)
    p_ee = sym.p_ee(q)
    u = sym.u(q)
    J_u = sym.J_u(q)
    J_rcm = sym.J_rcm(q, prob.lam0)
    A = J_rcm @ J_rcm.T
    P = ca.SX.eye(nv + 1) - J_rcm.T @ ca.solve(A, J_rcm)
    J_u_xi = ca.horzcat(J_u, ca.SX.zeros(3, 1))
    M = J_u_xi @ P @ J_u_xi.T  # = J_rot J_rot^T, 3 x 3, rank 2, u in its kernel
    # tangent basis of u, smooth near u0: Gram-Schmidt of the fixed t0 against u
    t1 = prob.t0[0] - ca.dot(u, prob.t0[0]) * u
    t1 = t1 / ca.norm_2(t1)
    t2 = ca.cross(u, t1)
    T = ca.horzcat(t1, t2)
    G = T.T @ M @ T
    a, b, c = G[0, 0], G[0, 1], G[1, 1]
    disc = ca.sqrt((a - c) ** 2 + 4 * b**2 + 1e-16)
    lam_min = 0.5 * (a + c - disc)
    lam_max = 0.5 * (a + c + disc)
    sigma_min = ca.sqrt(ca.fmax(lam_min, 1e-16))
    kappa = ca.sqrt(lam_max / ca.fmax(lam_min, 1e-16))
    cfg = prob.config
    has_limits = bool(np.any(prob.finite))
    score = sigma_min - cfg.w_kappa * kappa + (cfg.w_m * t if has_limits else cfg.w_m)
    eq = ca.vertcat(p_ee - prob.p_ee0, ca.mtimes(ca.DM(prob.t0), u))
    idx = np.flatnonzero(prob.finite)
    dists = [(theta[i] - prob.lo[i]) / prob.half_range[i] - t for i in idx] + [
        (prob.hi[i] - theta[i]) / prob.half_range[i] - t for i in idx
    ]
    g = ca.vertcat(eq, ca.dot(ca.DM(prob.u0), u), *dists)
    x = ca.vertcat(theta, t)
    return {
        "x": x,
        "f": -score,
        "g": g,
        "n_eq": 5,
        "n_ineq": 1 + len(dists),
        "sigma_min": ca.Function("sigma_min", [theta], [sigma_min]),
        "kappa": ca.Function("kappa", [theta], [kappa]),
        "objective": ca.Function("objective", [x], [-score]),
        "gradient": ca.Function("gradient", [x], [ca.gradient(-score, x)]),
    }


@dataclass(frozen=True)
class IpoptOutcome:
    """What one IPOPT solve of the NLP returned."""

    theta: Vec  # (nv,) joint angles of IPOPT's final iterate
    status: str  # IPOPT's return status
    success: bool
    iterations: int


def solve_nlp(prob: InitConfProblem, nlp: dict[str, Any], theta_start: Vec) -> IpoptOutcome:
    """IPOPT (limited-memory Hessian) on `nlp` from theta_start, t = m(theta_start)."""
    cfg = prob.config
    nv = prob.robot.nv
    lbx = np.r_[np.where(prob.finite, prob.lo, -np.inf), -np.inf]
    ubx = np.r_[np.where(prob.finite, prob.hi, np.inf), np.inf]
    lbg = np.r_[np.zeros(5), 1e-3, np.zeros(nlp["n_ineq"] - 1)]
    ubg = np.r_[np.zeros(5), np.inf, np.full(nlp["n_ineq"] - 1, np.inf)]
    solver = ca.nlpsol(
        "initconf",
        "ipopt",
        {"x": nlp["x"], "f": nlp["f"], "g": nlp["g"]},
        {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.max_iter": cfg.ipopt_max_iter,
            "ipopt.tol": cfg.ipopt_tol,
            "ipopt.constr_viol_tol": 1e-12,
            "ipopt.hessian_approximation": "limited-memory",
            "error_on_fail": False,
        },
    )
    x0 = np.r_[theta_start, prob.margin(theta_start)]
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    return IpoptOutcome(
        theta=np.asarray(sol["x"]).ravel()[:nv],
        status=str(stats.get("return_status", "unknown")),
        success=bool(stats.get("success", False)),
        iterations=int(stats.get("iter_count", 0)),
    )
