"""Kinematics and solve-init timings (`rcmctl bench kinematics`, `rcmctl bench solve-init`)."""

from __future__ import annotations

import time

import numpy as np

from rcmctl.bench.timing import report, time_calls
from rcmctl.problem import Problem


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
