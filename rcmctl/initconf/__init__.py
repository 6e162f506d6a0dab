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

Modules: `config` (InitConfig), `result` (Metrics, Candidate, InitResult), `problem`
(InitConfProblem: the numeric e_ini, J_ini, J_rot, score and projection), `nlp` (the CasADi
formulation and its IPOPT solve), `solve` (solve_initial_configuration, step by step).
The names below load on first use, so `import rcmctl.initconf.config` loads no CasADi.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rcmctl._lazy import lazy_attributes

# public name -> module that defines it
_LAZY = {
    "InitConfig": "rcmctl.initconf.config",
    "Metrics": "rcmctl.initconf.result",
    "Candidate": "rcmctl.initconf.result",
    "InitResult": "rcmctl.initconf.result",
    "InitConfProblem": "rcmctl.initconf.problem",
    "tangent_basis": "rcmctl.initconf.problem",
    "solve_initial_configuration": "rcmctl.initconf.solve",
}

__all__ = [
    "Candidate",
    "InitConfProblem",
    "InitConfig",
    "InitResult",
    "Metrics",
    "solve_initial_configuration",
    "tangent_basis",
]


__getattr__, __dir__ = lazy_attributes("rcmctl.initconf", _LAZY, globals())


if TYPE_CHECKING:
    from rcmctl.initconf.config import InitConfig
    from rcmctl.initconf.problem import InitConfProblem, tangent_basis
    from rcmctl.initconf.result import Candidate, InitResult, Metrics
    from rcmctl.initconf.solve import solve_initial_configuration
