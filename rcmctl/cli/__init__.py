"""`rcmctl` command-line entry point.

Exit codes: 0 success, 2 bad input (the message names the bad value), 3 no
feasible result.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

import numpy as np

from rcmctl.errors import InfeasibleProblem, RcmctlError
from rcmctl.problem import Problem

EXIT_OK, EXIT_BAD_INPUT, EXIT_INFEASIBLE = 0, 2, 3


def _fmt(v: np.ndarray, digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:+.{digits}f}" for x in np.asarray(v).ravel()) + "]"


def kinematic_summary(problem: Problem) -> str:
    """A human-readable summary of a problem's kinematics at q0."""
    kin = problem.kinematics()
    robot = kin.robot
    q0 = problem.q0_configuration(robot)
    state = kin.state(q0)
    p_t = np.asarray(problem.p_trocar)
    at = state.lambda_at(p_t)
    J = state.jacobian(at.lam)
    sv = np.linalg.svd(J, compute_uv=False)
    rank = int(np.sum(sv > 1e-9 * max(sv[0], 1.0)))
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


def _cmd_info(args: argparse.Namespace) -> int:
    print(kinematic_summary(Problem.load(args.problem)))
    return EXIT_OK


def _cmd_solve_init(args: argparse.Namespace) -> int:
    from rcmctl.cli import solve_init as solve_init_cli

    return solve_init_cli.run(args)


def _cmd_perceive(args: argparse.Namespace) -> int:
    from rcmctl.cli import perceive as perceive_cli

    return perceive_cli.run(args)


def _cmd_bench(args: argparse.Namespace) -> int:
    from rcmctl import bench

    return bench.main(args)


def _cmd_compare(args: argparse.Namespace) -> int:
    from rcmctl.sim import compare

    return compare.main(args)


def _cmd_track(args: argparse.Namespace) -> int:
    from rcmctl.sim import compare

    return compare.track_main(args)


_SCENARIO_NAMES = (
    "trajectory_following, target_reaching, tissue_manipulation, bleeding, depth_change"
)


def _add_episode_arguments(p: argparse.ArgumentParser, duration_help: str, rate_help: str) -> None:
    """The flags `compare` and `track` share: problem, seed, duration, rates, limits."""
    p.add_argument("--problem", default="panda", help="problem TOML file or bundled name")
    p.add_argument("--seed", type=int, default=0, help="scenario and perception seed")
    p.add_argument("--duration", type=float, default=10.0, help=duration_help)
    p.add_argument("--camera-rate", type=float, default=30.0, help=rate_help)
    p.add_argument("--servo-bandwidth", type=float, default=20.0, help="joint servo bandwidth [Hz]")
    p.add_argument(
        "--position-limit",
        action="append",
        default=[],
        metavar="JOINT=LO,HI",
        help="override a joint's position limits [rad] (repeatable)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rcmctl", description="Laparoscope control under the trocar's RCM constraint."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="kinematic summary of a problem at q0")
    p.add_argument("--problem", default="panda", help="problem TOML file or bundled name")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser(
        "solve-init",
        help="redundancy-aware initial configuration (what `make demo` runs)",
        description="Maximise the rotation score over the self-motion of the scope pose at q0.",
    )
    from rcmctl.cli.solve_init import add_arguments

    add_arguments(p)
    p.set_defaults(func=_cmd_solve_init)

    p = sub.add_parser(
        "perceive",
        help="run the SurgLAT perception adapter on a video and write (x, y, D) targets",
        description="Stream a video through the SurgLAT tracker (and depth branch) and "
        "write one target per frame as JSON lines.",
    )
    from rcmctl.cli.perceive import add_arguments as add_perceive_arguments

    add_perceive_arguments(p)
    p.set_defaults(func=_cmd_perceive)

    p = sub.add_parser("bench", help="benchmarks printing median and worst times")
    p.add_argument(
        "what", choices=["kinematics", "solve-init", "control"], help="what to benchmark"
    )
    p.add_argument("--problem", default="panda", help="problem TOML file or bundled name")
    p.add_argument(
        "--repeat",
        type=int,
        default=None,
        help="timed runs (default 20000 kinematics, 5 solve-init, 5000 control ticks)",
    )
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser(
        "compare",
        help="pinv vs hqp vs PlaCo on identical MuJoCo closed-loop scenarios",
        description="Writes summary.json, summary.md, PNG plots and the episode logs to --out.",
    )
    p.add_argument("--scenario", default="all", help=f"'all' or comma-separated: {_SCENARIO_NAMES}")
    p.add_argument("--methods", default="pinv,hqp,placo", help="comma-separated: pinv, hqp, placo")
    _add_episode_arguments(p, "seconds per scenario", "camera frames per second")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--pixel-std", type=float, default=1.5, help="oracle pixel noise std [px]")
    p.add_argument(
        "--dropout-rate", type=float, default=0.02, help="oracle: P(a dropout burst starts)"
    )
    p.add_argument(
        "--dropout-length", type=float, default=3.0, help="oracle: mean burst length [frames]"
    )
    p.add_argument("--latency-frames", type=int, default=0, help="oracle latency [frames]")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser(
        "track",
        help="one MuJoCo closed-loop run recorded as a laparoscope video",
        description="Renders the laparoscope view with the target and the image centre drawn.",
    )
    p.add_argument("--scenario", default="trajectory_following", help=_SCENARIO_NAMES)
    p.add_argument("--method", default="hqp", choices=["pinv", "hqp", "placo"])
    p.add_argument("--video", required=True, help="output video file (.mp4, mp4v codec)")
    _add_episode_arguments(p, "seconds", "camera (and video) fps")
    p.add_argument("--width", type=int, default=320, help="video width [px]")
    p.add_argument("--height", type=int, default=240, help="video height [px]")
    p.add_argument("--log", default=None, help="also save the episode log (.npz)")
    p.set_defaults(func=_cmd_track)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return func(args)
    except InfeasibleProblem as exc:
        print(f"rcmctl: infeasible: {exc}", file=sys.stderr)
        return EXIT_INFEASIBLE
    except RcmctlError as exc:
        print(f"rcmctl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:  # output piped into `head` and the like: not an error
        sys.stderr.close()
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
