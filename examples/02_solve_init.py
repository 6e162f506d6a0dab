"""02 - Initial configuration: maximise the rotation score over the self-motion at q0.

The scope pose at q0 fixes the camera; a redundant arm can still move in its null space.
`solve_initial_configuration` seeds that null space on a grid, projects every seed back
onto the constraint and refines the best with IPOPT (paper Sec. IV-A).

    python examples/02_solve_init.py [--problem panda|xarm7|FILE.toml] [--grid 9]
"""

from __future__ import annotations

import argparse

from rcmctl import Problem
from rcmctl.initconf import InitConfig, solve_initial_configuration


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="panda")
    ap.add_argument("--grid", type=int, default=9, help="seeds per null-space direction")
    args = ap.parse_args()

    problem = Problem.load(args.problem)
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    result = solve_initial_configuration(kin, q0, problem.p_trocar, InitConfig(grid=args.grid))
    for name, cand in (("q0", result.q0), ("q*", result.q_star)):
        m = cand.metrics
        print(
            f"{name:<3s} score {m.score:.4f}  sigma_min+ {m.sigma_min:.4f}  "
            f"kappa {m.kappa:.4f}  margin {m.margin:.4f}"
        )
    print(f"q* = {[round(a, 4) for a in result.q_star.angles]} (one value per joint)")
    if not result.q_star.metrics.score >= result.q0.metrics.score:
        raise SystemExit("q* scores below q0")


if __name__ == "__main__":
    main()
