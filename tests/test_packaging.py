"""The wheel is complete: it holds every module, the bundled problems and the checkpoints,
and (slow) installs into a fresh environment where the documented commands run."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_PIP_WHEEL = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q"]


def _build_wheel(out: Path) -> Path:
    """Build from a copy of the sources: setuptools' build/ folder would otherwise stay in
    the checkout, and stale files in it could reach later wheels."""
    src = out / "src"
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__", "out"),
    )
    subprocess.run(
        [*_PIP_WHEEL, "-w", str(out), str(src)],
        check=True,
        capture_output=True,
    )
    (wheel,) = out.glob("rcmctl-*.whl")
    return wheel


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _build_wheel(tmp_path_factory.mktemp("wheel"))


def test_wheel_holds_every_module_the_problems_and_the_checkpoints(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in ("rcmctl", "perception"):
        for src in (ROOT / pkg).rglob("*.py"):
            rel = src.relative_to(ROOT).as_posix()
            assert rel in names, f"{rel} missing from {wheel.name}"
    for toml in (ROOT / "problems").glob("*.toml"):
        assert f"rcmctl/_problems/{toml.name}" in names
    checkpoints = sorted((ROOT / "perception" / "checkpoints").glob("*.pt"))
    assert checkpoints
    for ckpt in checkpoints:
        assert f"perception/checkpoints/{ckpt.name}" in names


@pytest.mark.slow
def test_wheel_installs_in_a_fresh_venv_and_runs_the_documented_commands(
    wheel: Path, tmp_path: Path
) -> None:
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)  # no system site-packages: nothing hidden
    py = str(env_dir / "bin" / "python")
    torch_req = os.environ.get("TORCH", "torch==2.13.0")
    pip = [py, "-m", "pip", "install", "-q"]
    subprocess.run([*pip, torch_req], check=True)
    subprocess.run([*pip, f"{wheel}[perception]"], check=True)
    work = tmp_path / "work"  # outside the checkout: the installed package, not ./rcmctl
    work.mkdir()
    rcmctl = str(env_dir / "bin" / "rcmctl")
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    out = _run([rcmctl, "solve-init", "--problem", "panda"], work, env)
    assert "rotation score" in out and "IPOPT               Solve_Succeeded" in out, out
    _run([py, "-c", _WRITE_VIDEO, str(work / "clip.mp4")], work, env)
    _run([rcmctl, "perceive", "--video", "clip.mp4", "--out", "targets.jsonl"], work, env)
    lines = (work / "targets.jsonl").read_text().splitlines()
    assert len(lines) == 12


def _run(cmd: list[str], cwd: Path, env: dict[str, str]) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, f"{cmd} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


_WRITE_VIDEO = """
import sys, cv2, numpy as np
w = cv2.VideoWriter(sys.argv[1], cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (160, 120))
for i in range(12):
    f = np.full((120, 160, 3), (60, 60, 170), np.uint8)
    cv2.line(f, (0, 120), (40 + 5 * i, 50), (200, 200, 200), 8)
    w.write(f)
w.release()
"""
