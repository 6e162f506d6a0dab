"""The initial-configuration problem, numerically: e_ini, J_ini, J_rot, the score, projection.

    e_ini(q) = [p_ee(q) - p_ee0 ; u(q) x u0]               (6,)
    J_ini    = d e_ini / d theta = [J_p_ee ; -[u0]x J_u]   (6, nv)
    J_rot    = [J_u 0] N_rcm                               (3, nv - 2)
    score(q) = sigma_min+(J_rot) - w_kappa kappa(J_rot) + w_m m(q)

(definitions in `rcmctl.initconf`). The CasADi formulation of the same score, for IPOPT,
is `rcmctl.initconf.nlp`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl import _validate
from rcmctl.errors import InfeasibleProblem, InvalidValue
from rcmctl.initconf.config import InitConfig
from rcmctl.initconf.result import Metrics
from rcmctl.kinematics.rcm import KinematicState, RcmKinematics, skew
from rcmctl.kinematics.tolerances import (
    POSE_RANK_RTOL,
    PROJECTION_RCOND,
    SVD_RANK_RTOL,
    numerical_rank,
)

Vec = NDArray[np.float64]


def tangent_basis(u: Vec) -> tuple[Vec, Vec]:
    """Two unit vectors orthogonal to unit u and to each other."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(u, ref)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(u, t1)


class InitConfProblem:
    """e_ini, J_ini, J_rot and the score for one robot, scope, q0 and trocar.

    Numeric methods take joint angles theta (nv,) (see `Robot.configuration`); `nlp()`
    builds the smooth CasADi formulation (`rcmctl.initconf.nlp`).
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
        rank = numerical_rank(sv, SVD_RANK_RTOL)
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
        rank = numerical_rank(sv, POSE_RANK_RTOL)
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
            th = np.clip(th - np.linalg.lstsq(J, e, rcond=PROJECTION_RCOND)[0], lo, hi)
        return th, bool(np.linalg.norm(self.e_ini(th)) < c.projection_tol)

    def coordinates(self, theta: Vec, basis: Vec) -> tuple[float, float]:
        """(alpha, beta) of theta - theta0 in the null-space basis (beta = 0 for 1-D)."""
        ab = basis.T @ (np.asarray(theta) - self.theta0)
        return float(ab[0]), float(ab[1]) if ab.size > 1 else 0.0

    def nlp(self) -> dict[str, Any]:
        """The smooth NLP in x = [theta; t] (`rcmctl.initconf.nlp.build_nlp`)."""
        from rcmctl.initconf.nlp import build_nlp  # CasADi only when a solve needs it

        return build_nlp(self)
