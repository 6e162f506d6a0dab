"""`rcmctl bench`: timings printed as median, p99 and worst, never asserted in tests."""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import numpy as np

from rcmctl.problem import Problem


def time_calls(fn: Callable[[], object], repeat: int, warmup: int = 200) -> np.ndarray:
    """Wall time of each of `repeat` calls [s], after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    clock = time.perf_counter
    for i in range(repeat):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def report(label: str, seconds: np.ndarray) -> str:
    us = seconds * 1e6
    return (
        f"{label:<38s} median {np.median(us):8.2f} us   p99 {np.percentile(us, 99):8.2f} us   "
        f"worst {np.max(us):9.2f} us   (n={us.size})"
    )


def bench_kinematics(problem: Problem, repeat: int) -> list[str]:
    kin = problem.kinematics()
    robot = kin.robot
    rng = np.random.default_rng(0)
    qs = [robot.random_configuration(rng) for _ in range(64)]
    p_t = np.asarray(problem.p_trocar)
    i = iter(range(10**12))

    def jac() -> object:
        return kin.jacobian(qs[next(i) % 64], 0.7)

    def state() -> object:
        s = kin.state(qs[next(i) % 64])
        return s.jacobian(0.7), s.J_u, s.lambda_at(p_t)

    return [
        report("RcmKinematics.jacobian(q, lam)", time_calls(jac, repeat)),
        report("state(q) + J_rcm + J_u + lambda_at", time_calls(state, repeat)),
    ]


def bench_solve_init(problem: str, repeat: int) -> list[str]:
    """Whole-process wall time of `rcmctl solve-init --problem P` (interpreter start and
    imports included), and the median share of each phase as the solver reports it."""
    import json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    walls, phases = [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [
            sys.executable,
            "-m",
            "rcmctl.cli",
            "solve-init",
            "--problem",
            problem,
            "--json",
            str(out),
        ]
        for _ in range(repeat):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            walls.append(time.perf_counter() - t0)
            phases.append(json.loads(out.read_text())["timings"])
    walls_a = np.array(walls)
    lines = [
        f"{'rcmctl solve-init (process wall time)':<38s} median {np.median(walls_a):8.3f} s    "
        f"worst {np.max(walls_a):8.3f} s    (n={repeat})"
    ]
    median_total = float(np.median(walls_a))
    for key in phases[0]:
        med = float(np.median([p[key] for p in phases]))
        lines.append(
            f"  phase {key:<10s} median {med * 1e3:8.1f} ms  ({med / median_total:6.1%} of wall)"
        )
    solve = float(np.median([p["total"] for p in phases]))
    lines.append(
        f"  start-up, imports, problem load and printing: {(median_total - solve) * 1e3:.0f} ms "
        f"({(median_total - solve) / median_total:.1%})"
    )
    return lines


def main(args: argparse.Namespace) -> int:
    problem = Problem.load(args.problem)
    print(
        f"# rcmctl bench {args.what} --problem {problem.name}  "
        f"({platform.processor() or platform.machine()}, "
        f"python {platform.python_version()})"
    )
    if args.what == "kinematics":
        for line in bench_kinematics(problem, args.repeat or 20000):
            print(line)
    elif args.what == "solve-init":
        for line in bench_solve_init(args.problem, args.repeat or 5):
            print(line)
    elif args.what == "control":
        from rcmctl.bench.control import bench_control

        for line in bench_control(problem, args.repeat or 5000):
            print(line)
    return 0
