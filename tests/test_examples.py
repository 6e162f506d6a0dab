"""The numbered scripts in examples/ run as documented (short durations, generated inputs):
each exits 0 after checking its own result (a Jacobian against finite differences, q*
scoring above q0, the loop recentring the target, no stop, every frame read)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rcmctl.kinematics.robot import example_robot_data_share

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


# example-robot-data is a dependency (pyproject.toml): its arms are URDF paths that rcmctl
# does not bundle, so they have no default mount frame
URDF_ARMS = ["ur_description/urdf/ur10_robot.urdf", "z1_description/urdf/z1.urdf"]


def _run_01(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(EXAMPLES / "01_kinematics.py"), *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.parametrize("urdf", URDF_ARMS)
def test_example_01_on_a_urdf_path(urdf: str) -> None:
    """`--robot PATH.urdf` as advertised: the scope goes on the model's last link (it
    crashed with a Boost.Python.ArgumentError on `default_mount_frame` None)."""
    path = example_robot_data_share() / "example-robot-data" / "robots" / urdf
    proc = _run_01("--robot", str(path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "mount frame:" in proc.stdout and "max |J - J_fd|" in proc.stdout


def test_example_01_mount_frame_option() -> None:
    proc = _run_01("--robot", "panda", "--mount-frame", "panda_hand")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "scope on panda_hand" in proc.stdout
    proc = _run_01("--robot", "panda", "--mount-frame", "no_such_link")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "--mount-frame 'no_such_link' is not a frame of panda" in proc.stderr
    assert "Traceback" not in proc.stderr
