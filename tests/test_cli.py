"""The rcmctl command line: exit codes and the kinematic summary."""

from __future__ import annotations

import subprocess
import sys

import pytest

from rcmctl.cli import EXIT_BAD_INPUT, main


def test_info_prints_the_kinematic_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", "--problem", "panda"]) == 0
    out = capsys.readouterr().out
    assert "lambda       0.714" in out
    assert "J_rcm        3 x 8, rank 3" in out


def test_bad_problem_gives_exit_code_2_naming_it(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", "--problem", "no_such_problem"]) == EXIT_BAD_INPUT
    assert "no_such_problem" in capsys.readouterr().err


def test_console_entry_point_runs_without_torch() -> None:
    code = "import sys, rcmctl.cli; rcmctl.cli.main(['info']); assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
