"""Files written whole or not at all (checkpoints, result files)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def replace_file(path: str | os.PathLike[str], write: Callable[[Path], object]) -> None:
    """Write `path` whole or not at all: `write(tmp)` fills a temporary file beside it (the
    same file system), which is then renamed over `path`; when `write` or the rename fails
    (an exception, Ctrl-C included) the temporary file is removed and `path` is as it was."""
    path = Path(path)
    tmp = path.with_name(f".{path.name[:200]}.{os.getpid()}.partial")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
