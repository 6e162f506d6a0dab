"""`rcmctl bench control`: the problem list (both bundled robots by default, refused up
front when malformed), the line saying which of rcmctl's limit rows PlaCo's problem lacks,
and goal lines left unjudged by a run without limit-active ticks. Small tick counts: these
check the report, not the timings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from rcmctl import Problem
from rcmctl.cli import EXIT_BAD_INPUT, build_parser, main
from rcmctl.problem import PROBLEMS_DIR

NOT_JUDGED = "(not judged: no limit-active ticks in this run; run more ticks)"
NAMES = ["pinv 2 levels", "pinv 3 levels", "hqp 2 levels", "hqp 3 levels"]


def _no_timing(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if a benchmark starts: bad input must be refused before that."""
    import rcmctl.bench.control as control
    import rcmctl.bench.kinematics as kinematics

    def timed(*args, **kwargs):
        raise AssertionError("a benchmark ran before the bad --problem was refused")

    monkeypatch.setattr(control, "bench_control", timed)
    monkeypatch.setattr(kinematics, "bench_kinematics", timed)


# -- the problem list ---------------------------------------------------------------------
def test_problem_list_parses_names_and_files_in_order() -> None:
    from rcmctl.cli.bench import DEFAULT_PROBLEMS, problem_list

    assert problem_list("panda") == ("panda",)
    assert problem_list("xarm7,panda") == ("xarm7", "panda")
    assert problem_list(" panda , problems/xarm7.toml") == ("panda", "problems/xarm7.toml")
    args = build_parser().parse_args(["bench", "control"])
    assert args.problem is None and DEFAULT_PROBLEMS["control"] == ("panda", "xarm7")
    assert DEFAULT_PROBLEMS["kinematics"] == DEFAULT_PROBLEMS["solve-init"] == ("panda",)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("panda,,xarm7", "with none empty, got 'panda,,xarm7'"),
        ("panda,", "with none empty, got 'panda,'"),
        ("", "with none empty, got ''"),
        ("panda,xarm7,panda", "'panda' given more than once in 'panda,xarm7,panda'"),
    ],
)
def test_a_malformed_problem_list_is_argparse_exit_2_naming_it(
    value: str, message: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    _no_timing(monkeypatch)
    with pytest.raises(SystemExit) as exc:
        main(["bench", "control", "--problem", value, "--repeat", "10"])
    assert exc.value.code == EXIT_BAD_INPUT
    out, err = capsys.readouterr()
    assert out == "" and "argument --problem: " in err and message in err
    assert "Traceback" not in err


def test_an_unknown_or_repeated_problem_is_exit_2_before_any_problem_is_timed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    _no_timing(monkeypatch)
    # the bad item comes second: the first is not benched before it is refused
    assert main(["bench", "control", "--problem", "panda,no_such_problem"]) == EXIT_BAD_INPUT
    out, err = capsys.readouterr()
    assert out == "" and "problem file not found: 'no_such_problem'" in err
    assert err.count("\n") == 1 and "internal error" not in err
    same = str(PROBLEMS_DIR / "panda.toml")  # the bundled name and its file: one problem
    assert main(["bench", "kinematics", "--problem", f"panda,{same}"]) == EXIT_BAD_INPUT
    out, err = capsys.readouterr()
    assert out == "" and f"--problem: 'panda' and '{same}' are the same problem" in err
    # a second problem no closed-loop run can start from: refused before the first is timed
    bad = tmp_path / "far.toml"
    panda = (PROBLEMS_DIR / "panda.toml").read_text()
    bad.write_text(panda.replace("position = [0.5, 0.05, 0.25]", "position = [9.0, 9.0, 9.0]"))
    assert main(["bench", "control", "--problem", f"panda,{bad}"]) == EXIT_BAD_INPUT
    out, err = capsys.readouterr()
    assert out == "" and str(bad) in err and "does not put the shaft through the trocar" in err


def test_the_default_benches_panda_then_xarm7_each_under_its_header(
    capsys: pytest.CaptureFixture[str],
) -> None:
    pytest.importorskip("placo")
    assert main(["bench", "control", "--repeat", "20"]) == 0
    lines = capsys.readouterr().out.splitlines()
    heads = [i for i, line in enumerate(lines) if line.startswith("# rcmctl bench control")]
    assert [lines[i].split("  (")[0] for i in heads] == [
        "# rcmctl bench control --problem panda",
        "# rcmctl bench control --problem xarm7",
    ]
    assert lines[heads[1] - 1] == ""  # one blank line between the problems
    for i in heads:  # each problem's report opens with the PlaCo rows line
        assert lines[i + 1].startswith("PlaCo lacks: collision distance rows")
        assert lines[i + 2] == "schedule: interleaved (every method one tick in turn)"


def test_a_single_problem_prints_one_report_as_before(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("placo")
    from rcmctl.bench.control import SCHEDULES

    assert main(["bench", "control", "--problem", "panda", "--repeat", "20"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("# rcmctl bench control --problem panda  (")
    assert lines[1].startswith("PlaCo lacks: ")
    assert "" not in lines and sum(line.startswith("# ") for line in lines) == 1
    heads = [line[len("schedule: ") :] for line in lines if line.startswith("schedule: ")]
    assert heads == list(SCHEDULES)


# -- what PlaCo's problem lacks -----------------------------------------------------------
def _rows_line(problem: Problem, **peer_kwargs) -> tuple[str, dict[str, str]]:
    pytest.importorskip("placo")
    from rcmctl.bench.control import placo_rows_line
    from rcmctl.control.controller import LaparoscopeController
    from rcmctl.peers.placo_rcm import PlacoRcmSolver

    kin = problem.kinematics()
    ctrl = LaparoscopeController.from_problem(problem, hierarchy="hqp", kinematics=kin)
    lam_range = (problem.lambda_min, problem.lambda_max)
    peer = PlacoRcmSolver(kin, problem.p_trocar, lambda_range=lam_range, **peer_kwargs)
    return placo_rows_line(ctrl, peer), peer.limit_rows()


@pytest.mark.parametrize(("name", "geoms"), [("panda", 16), ("xarm7", 7)])
def test_the_rows_line_says_placo_lacks_the_collision_rows(name: str, geoms: int) -> None:
    line, rows = _rows_line(Problem.load(name))
    assert set(rows) == {"joint_position", "velocity", "insertion"}  # never "collision"
    assert line == (
        f"PlaCo lacks: collision distance rows (rcmctl's: {geoms} robot geometries x 2 "
        "obstacles, table, patient, d_safe 0.02 m; PlaCo's model has 0 collision geometries); "
        "PlaCo has: joint position (7 joints), velocity (joints 0.5x URDF, insertion 0.3/s), "
        "insertion range [0.35, 0.9]"
    )


def test_the_rows_line_follows_the_adapters_and_the_problems_setup() -> None:
    """Read from PlaCo's model and the controller's limits, not a fixed sentence."""
    panda = Problem.load("panda")
    line, _ = _rows_line(panda, velocity_scale=0.25, lambda_rate=0.2)
    assert "velocity (joints 0.25x URDF, insertion 0.2/s)" in line
    bare = dataclasses.replace(panda, obstacles=())  # no obstacles: no collision rows at all
    line, _ = _rows_line(bare)
    assert line.startswith("PlaCo lacks: none of rcmctl's limit rows; PlaCo has: joint position")
    margin = dataclasses.replace(panda, limits={**panda.limits, "joint_margin": 0.05})
    line, _ = _rows_line(margin)
    assert "joint position (7 joints), without rcmctl's 0.05 rad margin, velocity" in line


# -- goals not judged on a run without limit-active ticks ---------------------------------
def test_a_short_run_prints_its_goal_lines_unjudged() -> None:
    """100 ticks stay away from the limits: the ratios print, the verdicts do not."""
    pytest.importorskip("placo")
    from rcmctl.bench.control import RATIO_GOALS, SCHEDULES, bench_control

    lines = bench_control(Problem.load("panda"), ticks=100)
    assert sum("limit-active none" in line for line in lines) == len(NAMES) * len(SCHEDULES)
    goals = [line for line in lines if line.startswith("goal ")]
    assert len(goals) == (len(RATIO_GOALS) + len(NAMES)) * len(SCHEDULES)
    assert all(line.endswith(NOT_JUDGED) for line in goals), goals
    assert not any(line.endswith(("(met)", "(missed)")) for line in goals)


def _report(active: dict[str, np.ndarray], tick: float = 10e-6) -> list[str]:
    """`_lines` on made-up times: every rcmctl tick `tick`, PlaCo's 20 us, steps 100 us."""
    from rcmctl.bench.control import PLACO, _lines

    n = 100
    times = {name: np.full(n, tick) for name in NAMES}
    times[PLACO] = np.full(n, 20e-6)
    steps = {name: np.full(n, 100e-6) for name in NAMES}
    steps[PLACO] = times[PLACO]
    cpu = {name: t.copy() for name, t in times.items()}
    rcm_max = dict.fromkeys(times, 0.0)
    return _lines(dict.fromkeys(NAMES), times, steps, cpu, rcm_max, n, True, active)


def test_goal_verdicts_need_free_and_limit_active_ticks_for_every_method() -> None:
    mixed = np.arange(100) % 2 == 0
    both = _report({name: mixed for name in NAMES})
    goals = [line for line in both if line.startswith("goal ")]
    assert goals[0] == "goal pinv 2 levels  tick median <= 0.5x lean PlaCo: 0.50x (met)"
    assert all(line.endswith("(met)") for line in goals)  # the verdicts as before
    slow = [line for line in _report({n: mixed for n in NAMES}, 40e-6) if "lean PlaCo" in line]
    assert len(slow) == 2 and all(line.endswith("2.00x (missed)") for line in slow)
    # one method without a limit-active tick is enough to leave every goal unjudged
    one = {name: mixed for name in NAMES} | {"hqp 2 levels": np.zeros(100, dtype=bool)}
    goals = [line for line in _report(one) if line.startswith("goal ")]
    assert all(line.endswith(NOT_JUDGED) for line in goals)
    busy = {name: mixed for name in NAMES} | {"pinv 3 levels": np.ones(100, dtype=bool)}
    goals = [line for line in _report(busy) if line.startswith("goal ")]
    assert all(
        line.endswith("(not judged: no free ticks in this run; run more ticks)") for line in goals
    )
