"""Absurd but parseable problem files: every one is a `ProblemError` (or an exit-2 message
naming the problem) before any work starts, never an internal error, and a run that fails
leaves its output folder as it was."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from rcmctl import Problem
from rcmctl.cli import EXIT_BAD_INPUT, main
from rcmctl.errors import ProblemError
from rcmctl.problem import PROBLEMS_DIR

PANDA = (PROBLEMS_DIR / "panda.toml").read_text()
HUGE_INT = "9" * 400  # a TOML integer far beyond float range (1.8e308)


def _variant(tmp_path: Path, old: str, new: str, name: str = "bad.toml") -> Path:
    """panda.toml with one edit (`old` must occur in it)."""
    assert old in PANDA, old
    path = tmp_path / name
    path.write_text(PANDA.replace(old, new, 1))
    return path


Q0 = "q0 = [0.895058,"
TROCAR = "position = [0.5, 0.05, 0.25]"
ROBOT = 'name = "panda"          # bundled: fingers locked at 0'


# -- integers beyond float range ---------------------------------------------------------
@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        (Q0, f"q0 = [{HUGE_INT},", "initial.q0"),
        (TROCAR, f"position = [{HUGE_INT}, 0.05, 0.25]", "trocar.position"),
        ("length = 0.35", f"length = {HUGE_INT}", "scope.length"),
        ("angle_deg = 0.0", f"angle_deg = -{HUGE_INT}", "scope.angle_deg"),
        (
            ROBOT,
            f'name = "panda"\nvelocity_limits = {{ panda_joint1 = {HUGE_INT} }}',
            "robot.velocity_limits.panda_joint1",
        ),
        (
            ROBOT,
            f'name = "panda"\nposition_limits = {{ panda_joint1 = [0, {HUGE_INT}] }}',
            "robot.position_limits.panda_joint1",
        ),
    ],
)
def test_an_integer_beyond_float_range_is_a_problem_error_naming_the_key(
    tmp_path: Path, old: str, new: str, key: str
) -> None:
    with pytest.raises(ProblemError, match=re.escape(key)) as info:
        Problem.load(_variant(tmp_path, old, new))
    assert len(str(info.value)) < 600  # the 400 digits are not pasted whole into the message


def test_an_integer_too_long_for_python_to_read_is_a_problem_error(tmp_path: Path) -> None:
    # tomllib raises a plain ValueError (Python's 4300-digit limit), not TOMLDecodeError
    path = _variant(tmp_path, Q0, f"q0 = [{'9' * 5000},")
    with pytest.raises(ProblemError, match="not valid TOML"):
        Problem.load(path)


@pytest.mark.parametrize("command", ["solve-init", "bench", "compare"])
def test_cli_refuses_a_huge_integer_with_exit_2_not_an_internal_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    path = _variant(tmp_path, Q0, f"q0 = [{HUGE_INT},")
    argv = {
        "solve-init": ["solve-init", "--problem", str(path)],
        "bench": _bench(path),
        "compare": _compare(path, tmp_path / "out"),
    }[command]
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "initial.q0" in err and "internal error" not in err and err.count("\n") == 1
    assert not (tmp_path / "out").exists()


# -- camera size -------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("width = 640", "width = 999999999999999999999999999999", "camera.width"),
        ("width = 640", "width = 1000000", "camera.width"),
        ("height = 480", "height = 8", "camera.height"),
        ("height = 480", "height = 480.0", "camera.height"),
    ],
)
def test_camera_size_is_a_bounded_integer(tmp_path: Path, old: str, new: str, key: str) -> None:
    with pytest.raises(ProblemError, match=re.escape(key) + r": expected an integer in \[16, "):
        Problem.load(_variant(tmp_path, old, new))


def test_a_large_but_sane_camera_is_accepted(tmp_path: Path) -> None:
    p = Problem.load(_variant(tmp_path, "width = 640", "width = 7680"))
    assert p.intrinsics().width == 7680


# -- names: printable, obstacle names unique ---------------------------------------------
@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ('name = "panda"\n', 'name = "pa\\u0000nda"\n', "name: expected a non-empty string of"),
        ('name = "panda"\n', 'name = "panda\\n2"\n', "name: expected a non-empty string of"),
        ('description = "', 'description = "\\u001b[31m', "description: expected one line of"),
    ],
)
def test_names_with_control_characters_are_refused(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    """A NUL made MuJoCo cut an obstacle's name (compare: internal error, KeyError); in the
    problem's name it reached plot titles and one-line messages."""
    with pytest.raises(ProblemError, match=re.escape(message)):
        Problem.load(_variant(tmp_path, old, new))


def test_duplicate_obstacle_names_are_a_problem_error(tmp_path: Path) -> None:
    path = _variant(tmp_path, 'name = "patient"', 'name = "table"')
    with pytest.raises(
        ProblemError,
        match=r"obstacles\[1\]\.name: 'table' is already the name of "
        r"obstacles\[0\]",
    ):
        Problem.load(path)


# -- physically absurd magnitudes --------------------------------------------------------
@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("length = 0.35", "length = 1e300", r"scope.length: expected a number in [0.001, 5]"),
        ("length = 0.35", "length = 1e-300", r"scope.length: expected a number in [0.001, 5]"),
        ("length = 0.35", "length = 5.5", r"scope.length: expected a number in [0.001, 5]"),
        (
            "offset_xyz = [0.0, 0.0, 0.0]",
            "offset_xyz = [1e300, 0.0, 0.0]",
            "scope.offset_xyz: expected a list of 3 finite numbers within +-100",
        ),
        (
            "offset_rpy = [0.0, 0.0, 0.0]",
            "offset_rpy = [1e300, 0.0, 0.0]",
            "scope.offset_rpy: expected a list of 3 finite numbers within +-1000",
        ),
        (
            TROCAR,
            "position = [1e300, 0.05, 0.25]",
            "trocar.position: expected a list of 3 finite numbers within +-100",
        ),
        (
            "size = [1.2, 0.8, 0.05]",
            "size = [1e300, 0.8, 0.05]",
            "obstacles[0].size: a box takes 3 sizes in (0, 100]",
        ),
        (
            "position = [0.6, 0.0, 0.025]",
            "position = [0.6, -1e300, 0.025]",
            "obstacles[0].position: expected a list of 3 finite numbers within +-100",
        ),
        (
            "position = [0.6, 0.0, 0.025]",
            "position = [0.6, 0.0, 0.025]\nrpy = [0, 1e300, 0]",
            "obstacles[0].rpy: expected a list of 3 finite numbers within +-1000",
        ),
        ("d_safe = 0.02", "d_safe = 1e300", "limits.d_safe: expected a number in (0, 100]"),
        (
            "joint_margin = 0.0",
            "joint_margin = -1e300",
            "limits.joint_margin: expected a number in [0, 1000]",
        ),
        # negative: the controller's rule (it would move the limits past the URDF's)
        ("joint_margin = 0.0", "joint_margin = -1", "limits.joint_margin: expected a number in [0"),
        (
            ROBOT,
            'name = "panda"\nvelocity_limits = { panda_joint1 = 1e-300 }',
            "robot.velocity_limits.panda_joint1: expected a number in [0.001, 1000]",
        ),
        (
            ROBOT,
            'name = "panda"\nvelocity_limits = { panda_joint1 = 1e300 }',
            "robot.velocity_limits.panda_joint1: expected a number in [0.001, 1000]",
        ),
        ("grid = 9", f"grid = {HUGE_INT}", "initconf.grid: expected an integer in [1, 10000]"),
        ("grid = 9", "grid = 10001", "initconf.grid: expected an integer in [1, 10000]"),
        (
            'name = "table"',
            'name = "ta\\u0000ble"',
            "obstacles[0].name: expected a non-empty string of printable characters",
        ),
    ],
)
def test_absurd_magnitudes_are_refused_at_load_naming_the_key_and_the_range(
    tmp_path: Path, old: str, new: str, message: str
) -> None:
    with pytest.raises(ProblemError, match=re.escape(message)):
        Problem.load(_variant(tmp_path, old, new))


def test_the_bounds_accept_every_bundled_problem() -> None:
    for path in sorted(PROBLEMS_DIR.glob("*.toml")):
        Problem.load(path)


# -- weights, grid, integers in range ----------------------------------------------------
@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ("w_kappa = 0.05", "w_kappa = -1e300", "weights.w_kappa"),
        ("w_m = 1.0", "w_m = -1", "weights.w_m"),
        ("w_kappa = 0.05", "w_kappa = 1e300", "weights.w_kappa"),  # IPOPT fails on it
        ("w_m = 1.0", f"w_m = {HUGE_INT}", "weights.w_m"),
    ],
)
def test_negative_or_absurd_weights_are_refused_like_the_flags(
    tmp_path: Path, old: str, new: str, key: str
) -> None:
    with pytest.raises(ProblemError, match=re.escape(key + ": expected a number in [0, 1e+06]")):
        Problem.load(_variant(tmp_path, old, new))


def test_solve_init_refuses_a_weight_beyond_the_bound_set_by_a_flag_naming_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["solve-init", "--problem", "panda", "--w-kappa", "1e300"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "--w-kappa: expected a number in [0, 1e+06]" in err and err.count("\n") == 1


def test_a_grid_too_large_to_allocate_is_exit_2_even_with_force(
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["solve-init", "--problem", "panda", "--grid", "99999999999999999999", "--force"]
    assert main(argv) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "--grid: expected an integer in [1, 10000]" in err and "internal error" not in err


def test_large_integers_in_range_reach_the_robot_as_floats(tmp_path: Path) -> None:
    """A TOML integer within float range stays a Python int; numpy made an object array of
    one beyond int64 and np.isfinite raised TypeError in the robot's limits."""
    new = f'name = "panda"\nposition_limits = {{ panda_joint1 = [-3, {"9" * 30}] }}'
    p = Problem.load(_variant(tmp_path, ROBOT, new))
    assert p.robot().upper[0] == pytest.approx(1e30)


# -- a problem a closed-loop run cannot start from ---------------------------------------
def _bench(path: Path) -> list[str]:
    return ["bench", "control", "--problem", str(path), "--repeat", "10"]


def _compare(path: Path, out: Path) -> list[str]:
    return [
        "compare",
        "--problem",
        str(path),
        "--duration",
        "0.05",
        "--scenario",
        "trajectory_following",
        "--out",
        str(out),
    ]


@pytest.mark.parametrize(
    ("old", "new"),
    [
        (TROCAR, "position = [10.0, 10.0, 10.0]"),  # far from the shaft
        (Q0, "q0 = [0.2,"),  # within the joint limits, the shaft elsewhere
        ("offset_rpy = [0.0, 0.0, 0.0]", "offset_rpy = [1.0, 0.0, 0.0]"),
    ],
)
def test_a_shaft_that_misses_the_trocar_is_exit_2_before_any_timing_or_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str
) -> None:
    path = _variant(tmp_path, old, new)
    assert main(_bench(path)) == EXIT_BAD_INPUT
    out, err = capsys.readouterr()
    assert out == ""  # no header of a benchmark that does not run
    assert "does not put the shaft through the trocar" in err and "mm from the shaft" in err
    assert str(path) in err and "internal error" not in err and err.count("\n") == 1
    out = tmp_path / "cmp"
    assert main(_compare(path, out)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "does not put the shaft through the trocar" in err and err.count("\n") == 1
    assert not out.exists()


def test_a_shaft_through_the_trocar_outside_the_insertion_range_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the trocar on the shaft line at q0 but at lambda = 1.2 (beyond the camera tip)
    p = Problem.load("panda")
    kin = p.kinematics()
    point = kin.state(p.q0_configuration(kin.robot)).p_rcm(1.2)
    path = _variant(tmp_path, TROCAR, f"position = [{', '.join(repr(float(x)) for x in point)}]")
    assert main(_bench(path)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "lambda = 1.2000" in err and "insertion range [0.35, 0.9]" in err
    assert "internal error" not in err and err.count("\n") == 1


def test_bench_control_refuses_a_q0_outside_the_joint_limits_like_compare(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _variant(
        tmp_path, ROBOT, 'name = "panda"\nposition_limits = { panda_joint1 = [0.0, 1e-300] }'
    )
    assert main(_bench(path)) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "q0 of panda is outside the joint limits: panda_joint1 = 0.895058 outside" in err
    assert "internal error" not in err and err.count("\n") == 1


def test_the_placo_peer_refuses_missing_references_with_a_typed_error() -> None:
    """A controller that stopped before shaping references gives None; `PeerMethod`
    records an `InvalidValue` (a ValueError) as a stop, where an AttributeError crashed."""
    pytest.importorskip("placo")
    from rcmctl.errors import InvalidValue
    from rcmctl.peers.placo_rcm import PlacoRcmSolver

    problem = Problem.load("panda")
    kin = problem.kinematics()
    peer = PlacoRcmSolver(kin, problem.p_trocar)
    with pytest.raises(InvalidValue, match="no references"):
        peer.step(problem.q0_configuration(kin.robot), 0.7, None)  # type: ignore[arg-type]


def test_a_d_safe_beyond_the_default_influence_distance_widens_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A problem's d_safe at or beyond d_influence (0.05 m) keeps the default 0.03 m band of
    collision rows above it (the rows start at d_influence: without the band a d_safe of
    0.06 m would never be a row, and the constructor refuses that), so the file runs."""
    from rcmctl.control.controller import ControllerConfig, LaparoscopeController

    path = _variant(tmp_path, "d_safe = 0.02", "d_safe = 0.06")
    problem = Problem.load(path)
    for cfg in (None, ControllerConfig(d_influence=0.04), ControllerConfig(d_influence=0.2)):
        ctrl = LaparoscopeController.from_problem(problem, hierarchy="pinv", config=cfg)
        assert ctrl.collision.d_safe == 0.06
        want = 0.2 if cfg is not None and cfg.d_influence == 0.2 else 0.06 + 0.03
        assert ctrl.collision.checker.d_influence == pytest.approx(want)
    # below d_influence a config's own value stands
    narrow = LaparoscopeController.from_problem(
        Problem.load("panda"), config=ControllerConfig(d_influence=0.04)
    )
    assert narrow.collision.checker.d_influence == 0.04
    assert main(_bench(path)) == 0
    assert "pinv 2 levels" in capsys.readouterr().out


def test_a_placo_failure_in_bench_control_is_a_message_not_an_internal_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("placo")
    from rcmctl.peers.placo_rcm import PlacoRcmSolver

    real = PlacoRcmSolver.step
    calls = {"n": 0}

    def step(self, q, lam, references):
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("QPError: Problem: Infeasible QP")
        return real(self, q, lam, references)

    monkeypatch.setattr(PlacoRcmSolver, "step", step)
    assert main(["bench", "control", "--problem", "panda", "--repeat", "10"]) == EXIT_BAD_INPUT
    out, err = capsys.readouterr()
    assert "PlaCo's solve failed at tick 4 (QPError: Problem: Infeasible QP)" in err
    assert out == "" and err.count("\n") == 1


# -- a failed run leaves its output folder as it was -------------------------------------
def _tree(root: Path) -> dict[str, bytes | None]:
    """Every entry under `root` (hidden ones included): a file's bytes, None for a folder."""
    return {
        str(p.relative_to(root)): None if p.is_dir() else p.read_bytes()
        for p in sorted(root.rglob("*"))
    }


def _disk_full(*args: object, **kwargs: object) -> None:
    raise OSError(28, "No space left on device")


def _quick_compare(out: Path, seed: int) -> list[str]:
    return [
        "compare",
        "--problem",
        "panda",
        "--methods",
        "hqp",
        "--duration",
        "0.05",
        "--scenario",
        "trajectory_following",
        "--seed",
        str(seed),
        "--out",
        str(out),
    ]


def test_a_failed_compare_leaves_an_existing_out_exactly_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    import rcmctl.sim.plots as plots

    out = tmp_path / "D"
    assert main(_quick_compare(out, seed=0)) == 0
    (out / "notes.txt").write_text("the lab's own file\n")
    before = _tree(out)
    with monkeypatch.context() as m:  # the run fails after its episode log is written
        m.setattr(plots, "plot_tick_times", _disk_full)
        assert main(_quick_compare(out, seed=1)) == EXIT_BAD_INPUT
    assert "No space left on device" in capsys.readouterr().err
    assert _tree(out) == before  # the old run's npz, plots and summary, and nothing more
    # a run that succeeds replaces the run's files and keeps the others
    assert main(_quick_compare(out, seed=1)) == 0
    assert json.loads((out / "summary.json").read_text())["seed"] == 1
    assert (out / "notes.txt").read_text() == "the lab's own file\n"
    after = _tree(out)
    assert set(after) == set(before)  # no temporary folder left behind
    assert (
        after["trajectories/trajectory_following__hqp.npz"]
        != before["trajectories/trajectory_following__hqp.npz"]
    )


def _ctrl_c(*args: object, **kwargs: object) -> None:
    raise KeyboardInterrupt


@pytest.mark.parametrize(("fail", "code"), [(_disk_full, EXIT_BAD_INPUT), (_ctrl_c, 130)])
def test_a_failed_compare_into_a_new_folder_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fail, code: int
) -> None:
    import rcmctl.sim.plots as plots

    monkeypatch.setattr(plots, "plot_tick_times", fail)
    assert main(_quick_compare(tmp_path / "a" / "b" / "D", seed=0)) == code
    assert list(tmp_path.iterdir()) == []  # neither D nor the parents made for it


def _fake_videos(fail_at: int | None):
    """A stand-in for `rcmctl.sim.dataset.write_video` (no rendering): writes one frame
    file per video, and fails (a full disk) at video `fail_at`."""
    calls = []

    def write_video(root: Path, split: str, seed: int, **kwargs: object) -> dict[str, object]:
        calls.append(seed)
        if len(calls) == fail_at:
            raise OSError(28, "No space left on device")
        frame = root / "images" / split / f"v{seed}" / f"v{seed}_frame_0000.jpg"
        frame.parent.mkdir(parents=True, exist_ok=True)
        frame.write_bytes(b"jpeg")
        return {"video": f"v{seed}", "scenario": "x", "frames": 1, "boxes": 1}

    return write_video


@pytest.mark.parametrize("existing", [False, True])
def test_a_failed_sim_dataset_leaves_out_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, existing: bool
) -> None:
    import rcmctl.sim.dataset as dataset

    out = tmp_path / "data"
    if existing:
        out.mkdir()
        (out / "README").write_text("mine\n")
    before = _tree(tmp_path)
    argv = ["sim-dataset", "--out", str(out), "--videos", "3", "--frames", "2"]
    monkeypatch.setattr(dataset, "write_video", _fake_videos(fail_at=2))
    assert main(argv) == EXIT_BAD_INPUT
    assert _tree(tmp_path) == before  # no partial dataset for the next run to refuse
    monkeypatch.setattr(dataset, "write_video", _fake_videos(fail_at=None))
    assert main(argv) == 0
    names = sorted(p.name for p in (out / "images" / "train").iterdir())
    assert names == ["v1000", "v1001", "v1002"] and (out / "videos.json").is_file()
    assert (out / "README").is_file() == existing
    assert not [p for p in tmp_path.rglob(".*")]  # no temporary folder left behind


def test_a_failed_plot_leaves_an_existing_solve_init_json_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import rcmctl.cli.solve_init as solve_init

    out_json = tmp_path / "r.json"
    out_json.write_text('{"an earlier run": true}\n')
    monkeypatch.setattr(solve_init, "plot_landscape", _disk_full)
    argv = ["solve-init", "--problem", "panda", "--grid", "3"]
    assert main([*argv, "--json", str(out_json), "--plot", str(tmp_path / "p.png")]) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert out_json.read_text() == '{"an earlier run": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]


def test_staged_folder_moves_nothing_when_one_file_of_the_run_has_no_place(
    tmp_path: Path,
) -> None:
    """The check runs before the first move: a run whose output needs a folder where the
    existing one holds a file changes none of the existing files."""
    from rcmctl._io import staged_folder
    from rcmctl.errors import InvalidValue

    out = tmp_path / "D"
    out.mkdir()
    (out / "a.txt").write_text("old\n")
    (out / "sub").write_text("a file, where the run writes a folder\n")
    before = _tree(out)
    with pytest.raises(InvalidValue, match="is a file; the run writes a folder there"):
        with staged_folder(out) as tmp:
            (tmp / "a.txt").write_text("new\n")
            (tmp / "sub").mkdir()
            (tmp / "sub" / "b.txt").write_text("new\n")
    assert _tree(out) == before


@pytest.mark.parametrize("existed", [False, True])
def test_staged_folder_lets_the_runs_own_errors_through(tmp_path: Path, existed: bool) -> None:
    """Only writing the output is reported as a --out problem: an input the run cannot
    read propagates as itself (it was an InvalidValue blaming --out), and nothing is left
    behind either way."""
    import os

    from rcmctl._io import _umask, staged_folder
    from rcmctl.errors import InvalidValue

    out = tmp_path / "new" / "D"
    if existed:
        out.mkdir(parents=True)
    missing = tmp_path / "no_such_input.txt"
    with pytest.raises(FileNotFoundError, match="no_such_input"):
        with staged_folder(out):
            missing.read_text()
    assert out.is_dir() == existed and (existed or not out.parent.exists())
    with pytest.raises(InvalidValue, match=r"--out .*cannot write: No space left"):
        with staged_folder(out) as tmp:
            (tmp / "a.txt").write_text("partial")
            raise OSError(28, "No space left on device")  # a write with no file name
    with pytest.raises(InvalidValue, match=r"--out .*cannot write"):
        with staged_folder(out) as tmp:
            raise PermissionError(13, "Permission denied", str(tmp / "a.txt"))
    assert not out.exists() or _tree(out) == {}
    # the umask is read without being changed (os.umask(0) would be seen by other threads)
    mask = os.umask(0o027)
    try:
        assert _umask() == 0o027
    finally:
        os.umask(mask)


def test_staged_folder_takes_a_name_as_long_as_the_file_system_allows(tmp_path: Path) -> None:
    """The hidden sibling is named after the folder, shortened: a 250-character name (the
    limit is 255) is no reason to fail."""
    from rcmctl._io import staged_folder

    out = tmp_path / ("d" * 250)
    with staged_folder(out) as tmp:
        (tmp / "a.txt").write_text("x")
    assert (out / "a.txt").read_text() == "x"


def test_a_description_may_hold_a_tab(tmp_path: Path) -> None:
    """Descriptions are one line of printable text; a tab is whitespace, not a control."""
    path = _variant(tmp_path, 'description = "', 'description = "a\\tb ')
    assert "\t" in Problem.load(path).description
