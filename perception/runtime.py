"""Process-level settings for streaming CPU inference.

`keep_freed_memory()`: the SurgLAT heads allocate and free about 10 MB of temporaries per
frame at the paper configuration (attention over 32 x 32 tokens, the FFN). With glibc's
default malloc settings those pages go back to the operating system after every frame
(blocks above the mmap threshold are unmapped, the heap top is trimmed) and are faulted
in again on the next one: about 2,400 page faults, 3.7 ms of a 21 ms frame on the 2-core
development CPU. Raising glibc's mmap and trim thresholds keeps the memory in the process
and removes the faults (docs/benchmarks.md, "Perception"). It is process-wide, so it is
the program's choice: `python -m perception ...` and `rcmctl perceive` make it at start;
a program embedding `SurgLATTracker` calls it itself (or sets
`GLIBC_TUNABLES=glibc.malloc.mmap_threshold=...:glibc.malloc.trim_threshold=...`).
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 2**20  # glibc's upper bound for M_MMAP_THRESHOLD on 64-bit
TRIM_THRESHOLD = 256 * 2**20


def keep_freed_memory(
    mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD
) -> bool:
    """Ask glibc's malloc to serve blocks below `mmap_threshold` bytes from the heap and to
    keep up to `trim_threshold` bytes of freed heap instead of returning them to the OS.

    Returns True if both settings took effect, False where there is no glibc `mallopt`
    (macOS, Windows, musl) or it refused a value; nothing else changes then.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok_mmap = mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok_trim = mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1
    return ok_mmap and ok_trim
