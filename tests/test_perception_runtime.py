"""perception.runtime.keep_freed_memory: freed per-frame temporaries stay in the process."""

from __future__ import annotations

import subprocess
import sys

import pytest

_PROBE = """
import resource, sys
import numpy as np
from perception.runtime import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
def frame():  # eight 4 MB temporaries alive at once, then freed, as in a heads step
    tmp = [np.ones(500_000) for _ in range(8)]
    del tmp
for _ in range(5):  # warm up
    frame()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    frame()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True
    )
    return int(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt only")
def test_keep_freed_memory_removes_the_per_frame_page_faults():
    default, kept = _faults("default"), _faults("keep")
    assert default > 50 * 1000  # the temporaries faulted in again every frame (4 KiB pages)
    assert kept < default / 20
