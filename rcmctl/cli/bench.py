"""`rcmctl bench`: timings printed as median, p99 and worst (library loops in rcmctl.bench)."""

from __future__ import annotations

import argparse
import platform

from rcmctl.cli._types import int_at_least


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "what", choices=["kinematics", "solve-init", "control"], help="what to benchmark"
    )
    p.add_argument("--problem", default="panda", help="problem TOML file or bundled name")
    p.add_argument(
        "--repeat",
        type=int_at_least(1),
        default=None,
        help="timed runs (default 20000 kinematics, 5 solve-init, 5000 control ticks)",
    )


def run(args: argparse.Namespace) -> int:
    from rcmctl.bench.control import bench_control
    from rcmctl.bench.kinematics import bench_kinematics, bench_solve_init
    from rcmctl.problem import Problem

    problem = Problem.load(args.problem)
    header = (
        f"# rcmctl bench {args.what} --problem {problem.name}  "
        f"({platform.processor() or platform.machine()}, "
        f"python {platform.python_version()})"
    )
    if args.what == "kinematics":
        print(header)
        for line in bench_kinematics(problem, args.repeat or 20000):
            print(line)
    elif args.what == "solve-init":
        print(header)
        for line in bench_solve_init(args.problem, args.repeat or 5):
            print(line)
    elif args.what == "control":
        # the lines come at the end of the run; a q0 it cannot start from is refused
        # before then, with the error alone on the terminal
        lines = bench_control(problem, args.repeat or 5000)
        print(header)
        for line in lines:
            print(line)
    return 0
