"""Timing helpers: per-call wall times and the one-line median / p99 / worst report."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def time_calls(fn: Callable[[], object], repeat: int, warmup: int = 200) -> np.ndarray:
    """Wall time of each of `repeat` calls [s], after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    clock = time.perf_counter
    for i in range(repeat):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def report(label: str, seconds: np.ndarray) -> str:
    us = seconds * 1e6
    return (
        f"{label:<38s} median {np.median(us):8.2f} us   p99 {np.percentile(us, 99):8.2f} us   "
        f"worst {np.max(us):9.2f} us   (n={us.size})"
    )
