"""The numbered scripts in examples/ run as documented (short durations, generated inputs):
each exits 0 after checking its own result (a Jacobian against finite differences, q*
scoring above q0, the loop recentring the target, no stop, every frame read)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

RUNS = {
    "01_kinematics.py": ["--robot", "xarm7"],
    "02_solve_init.py": ["--grid", "5"],
    "03_embed_controller_loop.py": ["--seconds", "1.5", "--hierarchy", "pinv"],
    "04_custom_task.py": ["--seconds", "1.5"],
    "05_compare.py": ["--duration", "0.5"],
    "06_perceive_video.py": ["--frames", "12"],
}


def test_every_example_is_run_here() -> None:
    scripts = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert scripts == sorted(RUNS)


@pytest.mark.parametrize("script", sorted(RUNS))
def test_example_runs(script: str) -> None:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *RUNS[script]],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.strip()
