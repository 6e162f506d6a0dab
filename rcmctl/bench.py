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


def main(args: argparse.Namespace) -> int:
    problem = Problem.load(args.problem)
    print(
        f"# rcmctl bench {args.what} --problem {problem.name}  "
        f"({platform.processor() or platform.machine()}, "
        f"python {platform.python_version()})"
    )
    if args.what == "kinematics":
        for line in bench_kinematics(problem, args.repeat):
            print(line)
    return 0
