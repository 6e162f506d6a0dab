"""ProxQP from proxsuite's baseline (SSE2) build, for bit-repeatable HQP results.

proxsuite's `__init__` loads the widest SIMD build the CPU has (AVX-512, AVX2). In those
builds (0.8.0) the storage of the LDL^T factor is only 16-byte aligned:
`SimdAlignedSystemAlloc::min_align` (linalg/dense/ldlt.hpp) takes the *smaller* of
alignof(max_align_t) and the vector width. Whether the factor then lands on a 32- or
64-byte boundary is up to malloc, i.e. up to the heap layout of the process, and the
vectorised kernels sum in a different order: a fresh dense QP returned an x differing in
the last bits (1.6e-12 on panda) from one QP object to the next, which the closed loop
amplified into different `rcmctl compare` hqp rows from run to run (0.4 px of centring).
The baseline build's vectors are 16 bytes, the alignment malloc guarantees, so it gives
the same result every time, on every x86-64 CPU; on the QPs of this project it is as fast
(about 14 us an update + solve either way).

The SIMD builds are hidden while `proxsuite` is first imported, so proxsuite's own
loader falls back to its baseline module; nothing of proxsuite is patched. If proxsuite
was imported before (with a SIMD build), that build is used, with a warning.
"""

from __future__ import annotations

import importlib.abc
import sys
import warnings
from types import ModuleType


class _HideSimdBuilds(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.startswith("proxsuite.proxsuite_pywrap_"):  # _avx512, _avx2
            raise ModuleNotFoundError(f"{name} hidden by rcmctl (repeatable results)", name=name)
        return None


def _load() -> ModuleType:
    if "proxsuite" not in sys.modules:
        hide = _HideSimdBuilds()
        sys.meta_path.insert(0, hide)
        try:
            import proxsuite
        finally:
            sys.meta_path.remove(hide)
    import proxsuite

    build = getattr(getattr(proxsuite, "_submodule", None), "__name__", "")
    if build.rsplit(".", 1)[-1].startswith("proxsuite_pywrap_"):
        warnings.warn(
            f"proxsuite was imported before rcmctl's hqp solver and uses {build}: hqp results "
            "may differ in the last bits from run to run (import rcmctl.control first)",
            RuntimeWarning,
            stacklevel=3,
        )
    return proxsuite.proxqp


proxqp = _load()
