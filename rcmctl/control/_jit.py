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


_DISPATCHERS: list[Any] = []  # every compiled kernel function, for `preload`
_n_preloaded = 0  # _DISPATCHERS[:_n_preloaded] were preloaded


def njit(fn: F) -> F:
    """numba.njit(cache=True, error_model="numpy") of `fn`, or `fn` itself without numba."""
    if _numba is None:
        return fn
    dispatcher = _numba.njit(cache=True, error_model="numpy")(fn)
    _DISPATCHERS.append(dispatcher)
    return dispatcher  # type: ignore[no-any-return]


def preload() -> int:
    """Load every kernel function the per-user cache holds, now, once per process.

    numba loads (or compiles) a function at its first call, so a code path first taken
    in the middle of a control loop (the checked tick when a collision pair first comes
    within d_influence, a rare solver branch) would stall that tick by 20-40 ms while
    its functions load. `LaparoscopeController` calls this when it is built (each kernel
    module's functions once per process), so every function some earlier process
    compiled is ready before the loop starts; only a function never compiled on this
    machine (the first process after an install or an upgrade) still compiles at its
    first call. Returns the number
    of signatures loaded; a cache numba cannot read is skipped (the functions then load
    lazily, as without this).
    """
    global _n_preloaded
    if _numba is None:
        return 0
    todo, _n_preloaded = _DISPATCHERS[_n_preloaded:], len(_DISPATCHERS)
    loaded = 0
    for dispatcher in todo:
        try:
            # numba's cache index maps (signature, codegen magic, code hash) to a data file
            index = dispatcher._cache._cache_file._load_index()
            magic = dispatcher.targetctx.codegen().magic_tuple()
            for key in index:
                sig = key[0]
                if key[1] == magic and sig not in dispatcher.overloads:
                    dispatcher.compile(sig)  # a cache hit: loads, does not compile
                    loaded += 1
        except Exception:  # an unreadable cache entry only means a lazy load
            continue
    return loaded


def python_function(fn: Callable[..., Any]) -> Callable[..., Any]:
    """The plain-Python function behind a kernel function (itself without numba)."""
    return getattr(fn, "py_func", fn)
