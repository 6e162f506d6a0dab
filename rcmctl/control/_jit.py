"""The compiler of the control kernel (`rcmctl.control.kernel`): numba, or none.

`njit` is numba's `njit(cache=True, error_model="numpy")` when numba imports and
RCMCTL_NO_JIT is unset (or "0"); otherwise it returns the function unchanged, so the
same kernel code runs as plain Python (the documented, much slower fallback: tested
lockstep against the compiled path in tests/test_kernel.py).

Compiled code is cached per user, not in site-packages: in $NUMBA_CACHE_DIR when the
user set it, else in `cache_dir()` ($XDG_CACHE_HOME/rcmctl/numba, default
~/.cache/rcmctl/numba). numba keys each cached function on its source file (path,
modification time and size), its argument types, the CPU and numba's version; the robot
is data passed as arrays, so nothing is compiled per URDF. numba writes a cache file
under a temporary name and renames it into place (`numba.core.caching._CacheFile`), so
two processes compiling at once both succeed (tests/test_kernel.py runs two).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])


def cache_dir() -> Path:
    """The per-user directory of rcmctl's compiled kernels (`NUMBA_CACHE_DIR` wins)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rcmctl" / "numba"


def _load() -> Any:
    if os.environ.get("RCMCTL_NO_JIT", "0") not in ("", "0"):
        return None
    os.environ.setdefault("NUMBA_CACHE_DIR", str(cache_dir()))
    try:
        import numba
    except ImportError:
        return None
    # numba read NUMBA_CACHE_DIR when it was first imported; a process that imported it
    # before rcmctl gets the same directory through its config (read when a cached
    # function is decorated, below)
    numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]
    return numba


_numba = _load()
ENABLED: bool = _numba is not None
"""Whether the kernel is compiled (numba present and RCMCTL_NO_JIT unset)."""


def njit(fn: F) -> F:
    """numba.njit(cache=True, error_model="numpy") of `fn`, or `fn` itself without numba."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, error_model="numpy")(fn)  # type: ignore[no-any-return]


def python_function(fn: Callable[..., Any]) -> Callable[..., Any]:
    """The plain-Python function behind a kernel function (itself without numba)."""
    return getattr(fn, "py_func", fn)
