"""`solve_initial_configuration`: seeds -> projection -> selection -> IPOPT -> acceptance.

Steps (each a function below, timed in `InitResult.timings`):

1. `seed_grid`: alpha, beta on [-r, r] (grid points each; beta = 0 when nv = 6);
2. `project_seeds`: q0 + alpha n1 + beta n2 projected onto e_ini = 0 (`InitConfProblem.project`),
   scored where the projection converged;
3. `select_best`: the best projected seed, q0 itself included when it is feasible;
4. `refine`: IPOPT from the best seed, polished back onto e_ini = 0, accepted only if it
   succeeded, stays within the limits and scores at least as well as the best seed;
   otherwise q* is the best seed (a failed or worse IPOPT solve is never trusted).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl.errors import InfeasibleProblem
from rcmctl.initconf.config import InitConfig
from rcmctl.initconf.nlp import IpoptOutcome, solve_nlp
from rcmctl.initconf.problem import InitConfProblem
from rcmctl.initconf.result import Candidate, InitResult, Metrics
from rcmctl.kinematics.rcm import RcmKinematics

Vec = NDArray[np.float64]


@dataclass
class SeedSearch:
    """The projected seeds of the grid."""

    alphas: Vec  # grid ticks along n1 [rad]
    betas: Vec  # grid ticks along n2 [rad] ([0] for a 1-D null space)
    grid_score: list[list[float | None]]  # [beta][alpha] score, None where projection failed
    feasible: list[tuple[float, Vec, float, float]]  # (score, theta, alpha, beta)
    failed: int  # projections that did not reach projection_tol within the cap

    @property
    def total(self) -> int:
        return len(self.alphas) * len(self.betas)


def seed_grid(config: InitConfig, basis: Vec) -> tuple[Vec, Vec]:
    """(alphas, betas): `grid` ticks on [-radius, radius] per null-space direction (one
    tick at 0 for grid = 1; betas = [0] when the null-space basis has one column)."""
    r, n = config.radius, config.grid
    ticks = np.linspace(-r, r, n) if n > 1 else np.zeros(1)
    betas = ticks if basis.shape[1] > 1 else np.zeros(1)
    return ticks, betas


def project_seeds(prob: InitConfProblem, basis: Vec, alphas: Vec, betas: Vec) -> SeedSearch:
    """Project theta0 + alpha n1 + beta n2 onto e_ini = 0 for every grid point; score each."""
    grid_score: list[list[float | None]] = []
    feasible: list[tuple[float, Vec, float, float]] = []
    failed = 0
    for beta in betas:
        row: list[float | None] = []
        for alpha in alphas:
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
    return SeedSearch(alphas, betas, grid_score, feasible, failed)


SCORE_TIE_RTOL = 1e-9
"""Seeds whose scores are within this (relative) of the best tie: rotations that leave the
score unchanged (e.g. a roll joint about the shaft whose margin does not set the minimum)
give equal scores up to rounding, and the last bit of the BLAS in use would pick one."""


def select_best(prob: InitConfProblem, seeds: SeedSearch, q0_metrics: Metrics) -> Candidate:
    """The highest-scoring projected seed; among seeds tied with it (`SCORE_TIE_RTOL`) the
    one nearest theta0, so that the choice does not depend on the machine's rounding. q0
    competes when it meets e_ini = 0 and the joint limits, and wins only when it scores
    above every seed beyond the tie. Raises `InfeasibleProblem` if nothing is feasible."""
    cfg = prob.config
    feasible = list(seeds.feasible)
    q0_feasible = q0_metrics.e_ini < cfg.projection_tol and not prob.robot.limit_violations(prob.q0)
    if not feasible and not q0_feasible:
        raise InfeasibleProblem(
            f"none of the {seeds.total} seeds could be projected onto the scope pose "
            f"within the joint limits (||e_ini|| < {cfg.projection_tol:g}), and q0 is not "
            "feasible either: the scope pose at q0 is not reachable within the limits"
        )
    if feasible:
        top = max(c[0] for c in feasible)
        tol = SCORE_TIE_RTOL * max(1.0, abs(top))
        if not (q0_feasible and q0_metrics.score > top + tol):
            tied = [c for c in feasible if c[0] >= top - tol]
            _, theta, alpha, beta = min(
                tied, key=lambda c: float(np.linalg.norm(c[1] - prob.theta0))
            )
            return Candidate(tuple(theta.tolist()), prob.metrics(theta), alpha, beta)
    theta = prob.theta0.copy()
    return Candidate(tuple(theta.tolist()), prob.metrics(theta), 0.0, 0.0)


def accept(
    prob: InitConfProblem, basis: Vec, best: Candidate, outcome: IpoptOutcome
) -> tuple[Candidate, str]:
    """(q*, "ipopt" or "best_seed"): IPOPT's point polished onto e_ini = 0 (IPOPT stops at
    its own tolerance) replaces the best seed only if IPOPT succeeded, the polish converged,
    the point is within the joint limits and it scores at least as well as the seed."""
    robot = prob.robot
    theta, ok = prob.project(outcome.theta)
    if outcome.success and ok and not robot.limit_violations(robot.configuration(theta)):
        m = prob.metrics(theta)
        if np.isfinite(m.score) and m.score >= best.metrics.score:
            a, b = prob.coordinates(theta, basis)
            return Candidate(tuple(theta.tolist()), m, a, b), "ipopt"
    return best, "best_seed"


def solve_initial_configuration(
    kin: RcmKinematics,
    q0: ArrayLike,
    p_trocar: ArrayLike,
    config: InitConfig | None = None,
) -> InitResult:
    """Seed, project and solve for q* (see `rcmctl.initconf` and the steps above).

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

    t0 = time.perf_counter()
    seeds = project_seeds(prob, basis, *seed_grid(cfg, basis))
    timings["seeds"] = time.perf_counter() - t0
    q0_metrics = prob.metrics(prob.theta0)
    best = select_best(prob, seeds, q0_metrics)

    t0 = time.perf_counter()
    nlp = prob.nlp()
    timings["build"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    outcome = solve_nlp(prob, nlp, np.asarray(best.angles))
    timings["ipopt"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    star, used = accept(prob, basis, best, outcome)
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
        solver_status=outcome.status,
        solver_success=outcome.success,
        used=used,
        iterations=outcome.iterations,
        seeds_total=seeds.total,
        seeds_failed=seeds.failed,
        timings=timings,
        grid_alpha=[float(x) for x in seeds.alphas],
        grid_beta=[float(x) for x in seeds.betas],
        grid_score=seeds.grid_score,
        config=cfg,
    )
