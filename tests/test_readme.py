"""The README's Python example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def test_readme_python_example_runs(capsys) -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README has no python example"
    for code in blocks:
        assert len(code.strip().splitlines()) <= 10
        exec(compile(code, str(README), "exec"), {})
    out = capsys.readouterr().out
    assert "lambda 0.714, RCM error 0.000 mm" in out
