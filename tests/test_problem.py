"""Problem files: the bundled problems are physically sensible; bad keys are named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rcmctl import Problem
from rcmctl.errors import ProblemError
from rcmctl.problem import PROBLEMS_DIR


@pytest.mark.parametrize("name", ["panda", "xarm7"])
def test_bundled_problem_has_shaft_through_trocar(name: str) -> None:
    problem = Problem.load(PROBLEMS_DIR / f"{name}.toml")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    at = kin.lambda_at(q0, problem.p_trocar)
    assert at.distance <= 1e-3  # shaft through the trocar within 1 mm
    assert problem.lambda_min < at.lam < problem.lambda_max
    assert kin.robot.limit_violations(q0) == []
    assert 0.4 <= np.linalg.norm(problem.p_trocar) <= 0.6  # trocar about 0.5 m from the base
    assert kin.scope.length == pytest.approx(0.35)
    # the scope points down into the patient; the optical centre is below the abdominal wall
    s = kin.state(q0)
    assert s.u[2] < -0.5 and s.p_cam[2] < problem.p_trocar[2]
    top_of = {o.name: o.position[2] + o.size[2] / 2 for o in problem.obstacles}
    assert top_of["patient"] == pytest.approx(problem.p_trocar[2])
    assert top_of["table"] < top_of["patient"]


def test_load_by_bundled_name() -> None:
    assert Problem.load("panda").name == "panda"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "p.toml"
    path.write_text(text)
    return path


BASE = """
name = "t"
[robot]
name = "panda"
[scope]
length = 0.3
[trocar]
position = [0.5, 0.0, 0.2]
[initial]
q0 = [0, 0, 0, -1.5, 0, 1.5, 0]
"""


def test_minimal_problem_takes_defaults(tmp_path: Path) -> None:
    p = Problem.load(_write(tmp_path, BASE))
    assert p.lambda_min == 0.3 and p.weights["w_kappa"] == 0.05
    kin = p.kinematics()
    assert kin.scope.mount_frame == "panda_link8"  # bundled default mount


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("[scope]\nlength = 0.3", "[scope]\nlenght = 0.3"), "unknown key scope.'lenght'"),
        (
            ("[trocar]\nposition = [0.5, 0.0, 0.2]", "[trocar]"),
            "missing required key trocar.position",
        ),
        (
            ("position = [0.5, 0.0, 0.2]", "position = [0.5, 0.0]"),
            "trocar.position: expected a list of 3",
        ),
        (
            ("length = 0.3", "length = -0.3"),
            "scope.length: expected a number in [0.001, 5]",
        ),
        (('name = "t"', 'name = "t"\ncolour = 3'), "unknown key 'colour'"),
        (
            ("[initial]", "[insertion]\nlambda_min = 0.9\nlambda_max = 0.2\n[initial]"),
            "lambda_min < lambda_max",
        ),
        (
            ('[robot]\nname = "panda"', '[robot]\nname = "panda"\nurdf = "x.urdf"'),
            "exactly one of 'name' or 'urdf'",
        ),
    ],
)
def test_bad_keys_are_named(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    text = BASE.replace(*edit)
    assert text != BASE
    with pytest.raises(ProblemError, match=message.replace("[", r"\[").replace("(", r"\(")):
        Problem.load(_write(tmp_path, text))


def test_bad_obstacle_and_q0_length(tmp_path: Path) -> None:
    text = BASE + '[[obstacles]]\nname = "x"\nshape = "cone"\nsize = [1]\nposition = [0, 0, 0]\n'
    with pytest.raises(ProblemError, match=r"obstacles\[0\].shape: expected one of"):
        Problem.load(_write(tmp_path, text))
    p = Problem.load(
        _write(tmp_path, BASE.replace("q0 = [0, 0, 0, -1.5, 0, 1.5, 0]", "q0 = [0, 0]"))
    )
    with pytest.raises(ProblemError, match="initial.q0 has 2 values.*7 joints"):
        p.kinematics()


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ProblemError, match="not found.*'nothere.toml'.*panda"):
        Problem.load("nothere.toml")
    with pytest.raises(ProblemError, match="not valid TOML"):
        Problem.load(_write(tmp_path, "name = \n"))
