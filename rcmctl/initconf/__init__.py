"""Redundancy-aware initial-configuration optimization (paper Sec. IV-B, Eq. init_opt).

With the scope pose relaxed to 5 DoF (shaft-base position and shaft axis; the roll
about the shaft is free), a 7-DoF arm keeps a 2-D self-motion manifold. On it we
maximise the rotation score

    score(q) = sigma_min+(J_rot) - w_kappa kappa(J_rot) + w_m m(q)
    s.t.  e_ini(q) = [p_ee(q) - p_ee0 ; u(q) x u0] = 0,   q_min <= q <= q_max

where
    J_rot = [J_u 0] N_rcm  (3 x (nv - 2)), N_rcm an orthonormal basis of null(J_rcm(q, lambda0)),
    sigma_min+ = smallest nonzero singular value of J_rot: J_rot has rank <= 2 because u
                 is a unit vector, so it is the second singular value; when that is below
                 `sigma_tol` the pose is singular: sigma_min+ = 0 and kappa = inf,
    kappa      = sigma_max / sigma_min+ (>= 1),
    m(q)       = min_i min(q_i - lo_i, hi_i - q_i) / ((hi_i - lo_i) / 2)  over joints with
                 finite limits: 1 at mid-range, 0 on a limit, negative outside.

Pipeline: seeds q0 + alpha n1 + beta n2 on a grid (n1, n2 an orthonormal basis of
null(J_ini(q0)); a 1-D grid when nv = 6), each projected back onto e_ini = 0 by
q <- clip(q - J_ini^# e_ini, q_min, q_max); the best projected seed warm-starts an
IPOPT solve with exact (CasADi AD) derivatives of a smooth formulation (when IPOPT
fails, q* is the best projected seed):

- J_rot J_rot^T = J_u P J_u^T with P = I - J_rcm^T (J_rcm J_rcm^T)^-1 J_rcm (basis-free);
  with T(q) = [t1 t2] a tangent basis of u (u-dependent, via a fixed reference
  direction) the 2 x 2 Gram G = T^T J_u' P J_u'^T T has the same nonzero eigenvalues,
  given in closed form (a smoothed square root keeps the gradient finite when they meet);
- m(q) by its epigraph: maximise t subject to t <= each normalised limit distance;
- the 5 independent equalities p_ee - p_ee0 = 0 and t0_i^T u = 0 (t0_i a tangent basis of
  u0) plus u0^T u > 0, instead of the rank-2 cross product.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import InfeasibleProblem, InvalidValue
from rcmctl.kinematics.rcm import KinematicState, RcmKinematics, skew
from rcmctl.kinematics.symbolic import SymbolicKinematics

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class InitConfig:
    """Settings of the initial-configuration search (defaults: see docs/theory.md)."""

    w_kappa: float = 0.05  # weight of kappa in the score
    w_m: float = 1.0  # weight of the joint-limit margin in the score
    grid: int = 9  # seeds per null-space direction (grid x grid for nv >= 7)
    radius: float = 2.0  # r: alpha, beta in [-r, r] [rad]; reaches the panda/xarm7 optimum
    sigma_tol: float = 1e-9  # singular values below this count as zero
    projection_tol: float = 1e-10  # ||e_ini|| accepted after projection
    projection_iters: int = 50  # cap on projection iterations per seed
    rcm_tol: float = 1e-3  # [m] trocar-to-shaft distance accepted at q0
    ipopt_max_iter: int = 200
    ipopt_tol: float = 1e-10

    def __post_init__(self) -> None:
        for name in ("grid", "projection_iters", "ipopt_max_iter"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise InvalidValue(f"{name} must be an integer >= 0, got {value!r}")
        if self.grid < 1 or self.projection_iters < 1:
            raise InvalidValue(
                f"grid and projection_iters must be >= 1, got {self.grid}, {self.projection_iters}"
            )
        for name in ("w_kappa", "w_m"):
            if not np.isfinite(getattr(self, name)):
                raise InvalidValue(f"{name} must be finite, got {getattr(self, name)}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise InvalidValue(f"radius must be > 0 [rad], got {self.radius}")
        for name in ("sigma_tol", "projection_tol", "rcm_tol", "ipopt_tol"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise InvalidValue(f"{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Metrics:
    """The score and its parts at one configuration."""

    score: float
    sigma_min: float  # sigma_min+ of J_rot
    kappa: float  # sigma_max / sigma_min+
    margin: float  # m(q)
    e_ini: float  # ||e_ini(q)||
    singular_values: tuple[float, ...]  # of J_rot, descending


@dataclass(frozen=True)
class Candidate:
    """A configuration with its metrics and its (alpha, beta) null-space coordinates."""

    angles: tuple[float, ...]  # one value per joint [rad or m]
    metrics: Metrics
    alpha: float
    beta: float


@dataclass
class InitResult:
    """Result of `solve_initial_configuration`."""

    joint_names: list[str]
    q0: Candidate
    best_seed: Candidate
    q_star: Candidate
    lambda_trocar: float  # lambda of the trocar on the shaft (constant on e_ini = 0)
    insertion_depth: float  # [m]
    solver_status: str  # IPOPT's return status
    solver_success: bool
    used: str  # "ipopt" or "best_seed" (IPOPT failed or did not improve)
    iterations: int
    seeds_total: int
    seeds_failed: int  # projections that did not reach projection_tol within the cap
    timings: dict[str, float]  # [s] per phase
    grid_alpha: list[float]
    grid_beta: list[float]
    grid_score: list[list[float | None]]  # score of each projected seed, None if it failed
    config: InitConfig = field(default_factory=InitConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def tangent_basis(u: Vec) -> tuple[Vec, Vec]:
    """Two unit vectors orthogonal to unit u and to each other."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(u, ref)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(u, t1)


class InitConfProblem:
    """e_ini, J_ini, J_rot and the score for one robot, scope, q0 and trocar.

    Numeric methods take joint angles theta (nv,) (see `Robot.configuration`).
    """

    def __init__(
        self,
        kin: RcmKinematics,
        q0: ArrayLike,
        p_trocar: ArrayLike,
        config: InitConfig | None = None,
    ):
        self.kin = kin
        self.robot = kin.robot
        self.config = config or InitConfig()
        if self.robot.nv < 6:
            raise InvalidValue(
                f"robot {self.robot.name!r} has {self.robot.nv} joints; the initial-configuration "
                "search needs at least 6 (5 pose constraints + 1 redundant DoF)"
            )
        self.q0 = self.robot.check_q(q0, "q0")
        self.theta0 = self.robot.angles(self.q0)
        self.p_trocar = _validate.vector("p_trocar", p_trocar, 3)
        s0 = kin.state(self.q0)
        self.p_ee0 = s0.p_ee.copy()
        self.u0 = s0.u.copy()
        self.t0 = np.stack(tangent_basis(self.u0))  # (2, 3)
        at = s0.lambda_at(self.p_trocar)
        if at.distance > self.config.rcm_tol:
            raise InfeasibleProblem(
                f"the trocar {self.p_trocar.tolist()} is {at.distance * 1e3:.2f} mm from the shaft "
                f"at q0 (expected <= {self.config.rcm_tol * 1e3:.2f} mm): q0 does not pass the "
                "scope through the trocar"
            )
        if not 0.0 <= at.lam <= 1.0:
            raise InfeasibleProblem(
                f"the trocar lies beyond the shaft at q0 (lambda = {at.lam:.3f}, "
                "expected in [0, 1])"
            )
        self.lam0 = at.lam
        self.insertion_depth = at.insertion_depth
        finite = ~self.robot.continuous
        self.finite = finite
        self.lo, self.hi = self.robot.lower, self.robot.upper
        self.half_range = np.where(finite, 0.5 * (self.hi - self.lo), 1.0)

    # -- numeric ------------------------------------------------------------------------
    def state(self, theta: Vec) -> KinematicState:
        return self.kin.state(self.robot.configuration(theta))

    def e_ini(self, theta: Vec, state: KinematicState | None = None) -> Vec:
        """[p_ee - p_ee0 ; u x u0] (6,)."""
        s = state or self.state(theta)
        return np.concatenate([s.p_ee - self.p_ee0, np.cross(s.u, self.u0)])

    def J_ini(self, theta: Vec, state: KinematicState | None = None) -> Vec:
        """d e_ini / d theta (6, nv): [J_p_ee ; -[u0]x J_u]."""
        s = state or self.state(theta)
        return np.vstack([s.J_p_ee, -skew(self.u0) @ s.J_u])

    def J_rot(self, theta: Vec, state: KinematicState | None = None) -> Vec:
        """[J_u 0] N_rcm (3, nv - 2), N_rcm an orthonormal null-space basis of J_rcm."""
        s = state or self.state(theta)
        J_rcm = s.jacobian(self.lam0)
        _, sv, Vt = np.linalg.svd(J_rcm)
        rank = int(np.sum(sv > 1e-12 * max(sv[0], 1.0)))
        N = Vt[rank:].T  # (nv + 1, nv + 1 - rank)
        J_u_xi = np.hstack([s.J_u, np.zeros((3, 1))])
        return J_u_xi @ N

    def margin(self, theta: Vec) -> float:
        """m(q): smallest normalised distance to a joint limit (1 mid-range, < 0 outside)."""
        if not np.any(self.finite):
            return 1.0
        d = np.minimum(theta - self.lo, self.hi - theta) / self.half_range
        return float(np.min(d[self.finite]))

    def metrics(self, theta: Vec) -> Metrics:
        theta = np.asarray(theta, dtype=float)
        s = self.state(theta)
        sv = np.linalg.svd(self.J_rot(theta, s), compute_uv=False)
        # J_rot has rank <= 2 (u is a unit vector): sigma_min+ is its second singular
        # value; below sigma_tol the pose has lost a rotation direction (0, kappa = inf),
        # which is also the limit of the smooth IPOPT formulation.
        if sv.size >= 2 and sv[1] > self.config.sigma_tol:
            sigma_min, kappa = float(sv[1]), float(sv[0] / sv[1])
        else:
            sigma_min, kappa = 0.0, float("inf")
        m = self.margin(theta)
        c = self.config
        score = sigma_min - c.w_kappa * kappa + c.w_m * m
        return Metrics(
            float(score),
            sigma_min,
            kappa,
            m,
            float(np.linalg.norm(self.e_ini(theta, s))),
            tuple(float(x) for x in sv),
        )

    def null_basis(self) -> Vec:
        """Orthonormal basis (nv, k) of null(J_ini(q0)), k = min(2, nv - rank)."""
        J = self.J_ini(self.theta0)
        _, sv, Vt = np.linalg.svd(J)
        rank = int(np.sum(sv > 1e-9 * max(sv[0], 1.0)))
        k = self.robot.nv - rank
        if k < 1:
            raise InfeasibleProblem(
                f"J_ini(q0) has full column rank {rank}: no self-motion keeps the scope pose "
                "(the robot is singular at q0)"
            )
        return Vt[rank : rank + min(k, 2)].T

    def project(self, theta: Vec) -> tuple[Vec, bool]:
        """q <- clip(q - J_ini^# e_ini, q_min, q_max) until ||e_ini|| < tol or the cap."""
        c = self.config
        lo = np.where(self.finite, self.lo, -np.inf)
        hi = np.where(self.finite, self.hi, np.inf)
        th = np.clip(theta, lo, hi)
        for _ in range(c.projection_iters):
            s = self.state(th)
            e = self.e_ini(th, s)
            if np.linalg.norm(e) < c.projection_tol:
                return th, True
            J = self.J_ini(th, s)
            th = np.clip(th - np.linalg.lstsq(J, e, rcond=1e-10)[0], lo, hi)
        return th, bool(np.linalg.norm(self.e_ini(th)) < c.projection_tol)

    def coordinates(self, theta: Vec, basis: Vec) -> tuple[float, float]:
        """(alpha, beta) of theta - theta0 in the null-space basis (beta = 0 for 1-D)."""
        ab = basis.T @ (np.asarray(theta) - self.theta0)
        return float(ab[0]), float(ab[1]) if ab.size > 1 else 0.0

    # -- symbolic -----------------------------------------------------------------------
    def nlp(self) -> dict[str, Any]:
        """The smooth NLP in x = [theta; t]: f = -score, g = [5 equalities; u0.u; margins]."""
        nv = self.robot.nv
        sym = SymbolicKinematics(self.kin)
        theta = ca.SX.sym("theta", nv)
        t = ca.SX.sym("t")
        q = sym.configuration_from_angles(theta)
        p_ee = sym.p_ee(q)
        u = sym.u(q)
        J_u = sym.J_u(q)
        J_rcm = sym.J_rcm(q, self.lam0)
        A = J_rcm @ J_rcm.T
        P = ca.SX.eye(nv + 1) - J_rcm.T @ ca.solve(A, J_rcm)
        J_u_xi = ca.horzcat(J_u, ca.SX.zeros(3, 1))
        M = J_u_xi @ P @ J_u_xi.T  # = J_rot J_rot^T, 3 x 3, rank 2, u in its kernel
        # tangent basis of u, smooth near u0: Gram-Schmidt of the fixed t0 against u
        t1 = self.t0[0] - ca.dot(u, self.t0[0]) * u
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
        cfg = self.config
        has_limits = bool(np.any(self.finite))
        score = sigma_min - cfg.w_kappa * kappa + (cfg.w_m * t if has_limits else cfg.w_m)
        eq = ca.vertcat(p_ee - self.p_ee0, ca.mtimes(ca.DM(self.t0), u))
        idx = np.flatnonzero(self.finite)
        dists = [(theta[i] - self.lo[i]) / self.half_range[i] - t for i in idx] + [
            (self.hi[i] - theta[i]) / self.half_range[i] - t for i in idx
        ]
        g = ca.vertcat(eq, ca.dot(ca.DM(self.u0), u), *dists)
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


def solve_initial_configuration(
    kin: RcmKinematics,
    q0: ArrayLike,
    p_trocar: ArrayLike,
    config: InitConfig | None = None,
) -> InitResult:
    """Seed, project and solve for q* (see the module docstring).

    Raises:
        InvalidValue: fewer than 6 joints, or a bad setting.
        InfeasibleProblem: q0 does not pass the shaft through the trocar, no seed
            (q0 included) could be projected onto e_ini = 0 within the joint limits, or
            every candidate is singular (sigma_min+ = 0).
    """
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    prob = InitConfProblem(kin, q0, p_trocar, config)
    cfg = prob.config
    basis = prob.null_basis()
    timings["setup"] = time.perf_counter() - t_start

    # 1. seeds on the null-space grid, projected onto e_ini = 0
    t0 = time.perf_counter()
    ticks = np.linspace(-cfg.radius, cfg.radius, cfg.grid) if cfg.grid > 1 else np.zeros(1)
    betas = ticks if basis.shape[1] > 1 else np.zeros(1)
    grid_score: list[list[float | None]] = []
    feasible: list[tuple[float, Vec, float, float]] = []
    failed = 0
    for beta in betas:
        row: list[float | None] = []
        for alpha in ticks:
            step = alpha * basis[:, 0] + (beta * basis[:, 1] if basis.shape[1] > 1 else 0.0)
            theta, ok = prob.project(prob.theta0 + step)
            if not ok:
                failed += 1
                row.append(None)
                continue
            score = prob.metrics(theta).score
            row.append(score)
            feasible.append((score, theta, float(alpha), float(beta)))
        grid_score.append(row)
    timings["seeds"] = time.perf_counter() - t0

    q0_metrics = prob.metrics(prob.theta0)
    q0_feasible = q0_metrics.e_ini < cfg.projection_tol and not kin.robot.limit_violations(prob.q0)
    if q0_feasible:
        feasible.append((q0_metrics.score, prob.theta0.copy(), 0.0, 0.0))
    if not feasible:
        raise InfeasibleProblem(
            f"none of the {len(ticks) * len(betas)} seeds could be projected onto the scope pose "
            f"within the joint limits (||e_ini|| < {cfg.projection_tol:g}), and q0 is not "
            "feasible either: the scope pose at q0 is not reachable within the limits"
        )
    _, best_theta, best_alpha, best_beta = max(feasible, key=lambda c: c[0])
    best = Candidate(tuple(best_theta.tolist()), prob.metrics(best_theta), best_alpha, best_beta)

    # 2. IPOPT from the best seed
    t0 = time.perf_counter()
    nlp = prob.nlp()
    timings["build"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    nv = kin.robot.nv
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
    x0 = np.r_[best_theta, prob.margin(best_theta)]
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    timings["ipopt"] = time.perf_counter() - t0

    # 3. polish onto e_ini = 0 exactly (IPOPT stops at its own tolerance) and accept
    t0 = time.perf_counter()
    theta_ip = np.asarray(sol["x"]).ravel()[:nv]
    theta_ip, ok = prob.project(theta_ip)
    used = "best_seed"
    star = best
    status = str(stats.get("return_status", "unknown"))
    success = bool(stats.get("success", False))
    # The rule: a failed IPOPT solve is not trusted, q* is then the best seed.
    if success and ok and not kin.robot.limit_violations(kin.robot.configuration(theta_ip)):
        m = prob.metrics(theta_ip)
        if np.isfinite(m.score) and m.score >= best.metrics.score:
            a, b = prob.coordinates(theta_ip, basis)
            star = Candidate(tuple(theta_ip.tolist()), m, a, b)
            used = "ipopt"
    timings["polish"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    if star.metrics.sigma_min == 0.0:
        raise InfeasibleProblem(
            "every candidate configuration is singular for scope rotation (sigma_min+ of J_rot "
            f"below {cfg.sigma_tol:g}): the scope pose at q0 cannot be rotated about the trocar "
            "in two directions; choose another q0"
        )

    return InitResult(
        joint_names=list(kin.robot.joint_names),
        q0=Candidate(tuple(prob.theta0.tolist()), q0_metrics, 0.0, 0.0),
        best_seed=best,
        q_star=star,
        lambda_trocar=prob.lam0,
        insertion_depth=prob.insertion_depth,
        solver_status=status,
        solver_success=success,
        used=used,
        iterations=int(stats.get("iter_count", 0)),
        seeds_total=len(ticks) * len(betas),
        seeds_failed=failed,
        timings=timings,
        grid_alpha=[float(x) for x in ticks],
        grid_beta=[float(x) for x in betas],
        grid_score=grid_score,
        config=cfg,
    )
