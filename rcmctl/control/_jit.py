"""The compiler of the control kernel (`rcmctl.control.kernel`): numba, or none.

`njit` is numba's `njit(cache=True, error_model="numpy")` when numba imports and
RCMCTL_NO_JIT is unset (or "0"); otherwise it returns the function unchanged, so the
same kernel code runs as plain Python (the documented, much slower fallback: tested
lockstep against the compiled path in tests/test_kernel.py).

Compiled code is cached per user, not in site-packages: in $NUMBA_CACHE_DIR when the
user set it, else in `cache_dir()` ($XDG_CACHE_HOME/rcmctl/numba, default
~/.cache/rcmctl/numba), through a cache locator of its own (`_KernelCacheLocator`) that
numba consults for the functions compiled by `njit` only: the host process's numba
settings and its other cached functions are left alone. numba keys each cached function
on its argument types, the CPU, numba's version and a source stamp; numba's own stamp
is the content of the function's file only, so a function that calls kernel functions
from another module (`solvers.active_set` calls `kernel`'s, and numba compiles them in)
would keep running the old callee after an upgrade or an edit of that module. The stamp
here is the hash of the function's file and of every kernel module (`KERNEL_SOURCES`):
any change to any of them recompiles everything. Where that directory cannot be
written (a read-only home), a per-user folder in the system's temporary directory is
used; where neither can, or `NUMBA_CACHE_LOCATOR_CLASSES` replaces numba's locators, the
kernels are compiled in each process without a cache (never cached by numba's own
locators, whose stamp is the function's file only). The robot is data passed as arrays,
so nothing is compiled per URDF. numba writes a cache file under a temporary name and
renames it into place (`numba.core.caching.IndexDataCacheFile`), so two processes
compiling at once both succeed (tests/test_kernel.py runs two).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

KERNEL_SOURCES = ("control/_jit.py", "control/kernel.py", "control/solvers/active_set.py")
"""The package's modules (relative to rcmctl/) that hold `njit` functions: every cached
function's source stamp covers all of them (tests/test_kernel.py checks the list)."""
_PACKAGE = Path(__file__).resolve().parent.parent


def cache_dir() -> Path:
    """The per-user directory of rcmctl's compiled kernels (`NUMBA_CACHE_DIR` wins)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rcmctl" / "numba"


def kernel_stamp() -> str:
    """sha256 of the kernel modules' contents (`KERNEL_SOURCES`), part of every cached
    function's source stamp (hashed again only when a file's modification time or size
    changed, as numba does for its own stamp)."""
    files = [_PACKAGE / rel for rel in KERNEL_SOURCES]
    key = tuple((str(f), f.stat().st_mtime_ns, f.stat().st_size) for f in files)
    if key not in _STAMPS:
        h = hashlib.sha256()
        for rel, f in zip(KERNEL_SOURCES, files, strict=True):
            h.update(rel.encode())
            h.update(f.read_bytes())
        _STAMPS[key] = h.hexdigest()
    return _STAMPS[key]


_STAMPS: dict[tuple, str] = {}


_OURS: set[Any] = set()  # the Python functions `njit` compiled (the locator's to cache)
_ROOT: list[Path | None] = []  # the cache root in use, once chosen (`_cache_root`)


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
    except OSError:
        return False
    return True


def _cache_root() -> Path | None:
    """`cache_dir()` if it can be written, else a per-user folder in the temporary
    directory, else None (no cache); chosen once per process."""
    if not _ROOT:
        uid = os.getuid() if hasattr(os, "getuid") else os.getlogin()
        fallback = Path(tempfile.gettempdir()) / f"rcmctl-numba-{uid}"
        _ROOT.append(next((p for p in (cache_dir(), fallback) if _writable(p)), None))
    return _ROOT[0]


def _load() -> Any:
    if os.environ.get("RCMCTL_NO_JIT", "0") not in ("", "0"):
        return None
    try:
        import numba
        from numba.core import caching
    except ImportError:
        return None

    class _KernelCacheLocator(caching.UserProvidedCacheLocator):
        """numba's locator for a user-provided directory, for `njit`'s functions only,
        in `cache_dir()` and with the kernel modules' hash in the source stamp."""

        def __init__(self, py_func: Any, py_file: str):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            sub = self.get_suitable_cache_subpath(py_file)
            self._cache_path = str(_cache_root() / sub)  # type: ignore[operator]

        def get_source_stamp(self) -> Any:
            return (super().get_source_stamp(), kernel_stamp())

        @classmethod
        def from_function(cls, py_func: Any, py_file: str) -> Any:
            if py_func not in _OURS:
                return None  # another library's function: numba's own locators
            return super(caching.UserProvidedCacheLocator, cls).from_function(py_func, py_file)

    impl = caching.CacheImpl
    impl._locator_classes = [_KernelCacheLocator] + [
        c for c in impl._locator_classes if c.__name__ != "_KernelCacheLocator"
    ]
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
    _OURS.add(fn)
    # numba's own locators would cache it stamped with its file only: no cache instead
    cache = _cache_root() is not None and not _numba.config.CACHE_LOCATOR_CLASSES
    dispatcher = _numba.njit(cache=cache, error_model="numpy")(fn)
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
