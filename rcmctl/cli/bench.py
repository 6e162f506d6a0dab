"""`rcmctl bench`: timings printed as median, p99 and worst (library loops in rcmctl.bench)."""

from __future__ import annotations

import argparse
import platform

from rcmctl.cli._types import int_at_least

# --problem's default per benchmark: control compares the bundled robots side by side
DEFAULT_PROBLEMS = {
    "kinematics": ("panda",),
    "solve-init": ("panda",),
    "control": ("panda", "xarm7"),
}


def problem_list(text: str) -> tuple[str, ...]:
    """ "panda,xarm7" -> ("panda", "xarm7"): problem files or bundled names, in order. An
    empty item or one given twice is refused (argparse's exit 2 naming --problem); whether
    each names a problem is checked when it is loaded, before anything is timed."""
    items = tuple(item.strip() for item in text.split(","))
    if not all(items):
        raise argparse.ArgumentTypeError(
            f"expected problem files or bundled names separated by commas, with none empty, "
            f"got {text!r}"
        )
    twice = sorted({item for item in items if items.count(item) > 1})
    if twice:
        raise argparse.ArgumentTypeError(
            f"{', '.join(map(repr, twice))} given more than once in {text!r}"
        )
    return items


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "what", choices=["kinematics", "solve-init", "control"], help="what to benchmark"
    )
    p.add_argument(
        "--problem",
        type=problem_list,
        default=None,
        metavar="NAME[,NAME...]",
        help="problem TOML file or bundled name, or several separated by commas, benched one "
        "after the other (default panda; control: panda,xarm7)",
    )
    p.add_argument(
        "--repeat",
        type=int_at_least(1),
        default=None,
        help="timed runs (default 20000 kinematics, 5 solve-init, 5000 control ticks)",
    )


def run(args: argparse.Namespace) -> int:
    from rcmctl.bench.control import bench_control, check_bench_control
    from rcmctl.bench.kinematics import bench_kinematics, bench_solve_init
    from rcmctl.errors import InvalidValue
    from rcmctl.problem import Problem

    items = args.problem or DEFAULT_PROBLEMS[args.what]
    # every problem is loaded (and, for control, checked) before the first is timed
    problems = [Problem.load(item) for item in items]
    seen: dict[object, str] = {}
    for item, problem in zip(items, problems, strict=True):
        key = problem.source.resolve() if problem.source else item
        if key in seen:
            raise InvalidValue(
                f"--problem: {seen[key]!r} and {item!r} are the same problem ({key}); "
                "give each once"
            )
        seen[key] = item
    if args.what == "control":
        for problem in problems:
            check_bench_control(problem)
    for i, (item, problem) in enumerate(zip(items, problems, strict=True)):
        header = (
            f"# rcmctl bench {args.what} --problem {problem.name}  "
            f"({platform.processor() or platform.machine()}, "
            f"python {platform.python_version()})"
        )
        if i:
            print(flush=True)
        if args.what == "kinematics":
            print(header)
            for line in bench_kinematics(problem, args.repeat or 20000):
                print(line)
        elif args.what == "solve-init":
            print(header)
            for line in bench_solve_init(item, args.repeat or 5):
                print(line)
        elif args.what == "control":
            # the lines come at the end of the run (a problem it cannot start from was
            # refused above, with the error alone on the terminal)
            lines = bench_control(problem, args.repeat or 5000)
            print(header)
            for line in lines:
                print(line)
        print(end="", flush=True)  # this problem's lines out before the next one runs
    return 0
