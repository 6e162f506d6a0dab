"""The layers of docs/architecture.md hold in the code: imports point down, never up, and
`import rcmctl` loads none of the heavy dependencies."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "rcmctl"

# rank of each layer; a module may import its own layer and the layers ranked below it.
# Shared utilities (errors, _validate, _json) sit below everything.
LAYERS: dict[str, float] = {
    "errors": 0,
    "_validate": 0.5,  # imports errors
    "_json": 0.5,
    "_io": 0.5,
    "_progress": 0.5,
    "_lazy": 0.5,
    "kinematics": 1,
    "control": 2,
    "initconf": 2,
    "problem": 3,
    "peers": 4,
    "sim": 5,
    "bench": 6,
    "cli": 7,
}
HEAVY = ("casadi", "proxsuite", "coal", "ruckig", "mujoco", "placo", "torch", "cv2")


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "rcmctl" or len(parts) < 2:
        return None
    return parts[1]


def _runtime_imports(path: Path) -> list[tuple[int, str]]:
    """rcmctl modules imported by a file at run time (not under `if TYPE_CHECKING:`)."""
    tree = ast.parse(path.read_text())
    typing_only: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            typing_only.update(id(n) for n in ast.walk(node))
    out = []
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "rcmctl":  # from rcmctl import _validate / a public name
                from rcmctl import _LAZY

                out += [(node.lineno, _LAZY.get(a.name, f"rcmctl.{a.name}")) for a in node.names]
            else:
                out.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
    return out


def test_every_module_belongs_to_a_layer() -> None:
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).with_suffix("").parts
        if rel in (("__init__",),):
            continue
        name = rel[0]
        if name.startswith("_") and name not in LAYERS and name != "_problems":
            pytest.fail(f"{path}: private top-level module {name} not in LAYERS")
        assert name in LAYERS, f"{path}: layer {name!r} not in docs/architecture.md's list"


def test_imports_point_down_the_layers() -> None:
    bad = []
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).with_suffix("").parts
        if rel == ("__init__",):
            continue  # the lazy public names of `rcmctl` reach into every layer on purpose
        own = LAYERS[rel[0]]
        for line, module in _runtime_imports(path):
            layer = _layer(module)
            if layer is None or layer not in LAYERS:
                continue
            if LAYERS[layer] > own or (LAYERS[layer] == own and layer != rel[0]):
                bad.append(f"{path.relative_to(PKG.parent)}:{line} imports {module}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_the_layer_check_sees_an_upward_import(tmp_path: Path) -> None:
    f = tmp_path / "m.py"
    f.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from rcmctl.problem import P\n"
        "def g():\n    from rcmctl.sim.scene import Scene\n"
    )
    assert [m for _, m in _runtime_imports(f)] == ["typing", "rcmctl.sim.scene"]


def test_import_rcmctl_loads_no_heavy_dependency() -> None:
    code = (
        "import sys, json, rcmctl; "
        f"print(json.dumps([m for m in {list(HEAVY)!r} if m in sys.modules]))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert json.loads(out) == []


def test_public_names_resolve_lazily() -> None:
    import rcmctl

    for name in rcmctl.__all__:
        assert getattr(rcmctl, name) is not None
    with pytest.raises(AttributeError, match="no_such_name"):
        rcmctl.no_such_name  # noqa: B018
