"""`rcmctl info`: a problem's kinematic summary at q0."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from rcmctl.problem import Problem


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--problem", default="panda", help="problem TOML file or bundled name")


def _fmt(v: np.ndarray, digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:+.{digits}f}" for x in np.asarray(v).ravel()) + "]"


def kinematic_summary(problem: Problem) -> str:
    """A human-readable summary of a problem's kinematics at q0."""
    from rcmctl.kinematics.tolerances import SVD_RANK_RTOL, numerical_rank

    kin = problem.kinematics()
    robot = kin.robot
    q0 = problem.q0_configuration(robot)
    state = kin.state(q0)
    p_t = np.asarray(problem.p_trocar)
    at = state.lambda_at(p_t)
    J = state.jacobian(at.lam)
    sv = np.linalg.svd(J, compute_uv=False)
    rank = numerical_rank(sv, SVD_RANK_RTOL)
    viol = robot.limit_violations(q0)
    scope = kin.scope
    lines = [
        f"problem      {problem.name}: {problem.description}",
        f"robot        {robot.name} ({robot.urdf_path.name}), nq={robot.nq}, nv={robot.nv}",
        f"joints       {', '.join(robot.joint_names)}",
        f"scope        mount {scope.mount_frame}, L = {scope.length:.3f} m, "
        f"angle = {np.rad2deg(scope.angle):.1f} deg",
        f"trocar       {_fmt(p_t)} m",
        f"q0           {_fmt(robot.angles(q0))} rad",
        f"limits at q0 {'within' if not viol else '; '.join(map(str, viol))}",
        f"p_ee (q0)    {_fmt(state.p_ee)} m",
        f"p_cam (q0)   {_fmt(state.p_cam)} m",
        f"axis u (q0)  {_fmt(state.u)}",
        f"lambda       {at.lam:.6f} at the trocar "
        f"(insertion depth {at.insertion_depth * 1e3:.2f} mm, "
        f"range [{problem.lambda_min}, {problem.lambda_max}])",
        f"RCM error    {at.distance * 1e3:.4f} mm (trocar to shaft line)",
        f"J_rcm        3 x {J.shape[1]}, rank {rank}, singular values {_fmt(sv)}",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from rcmctl.problem import Problem

    print(kinematic_summary(Problem.load(args.problem)))
    return 0
