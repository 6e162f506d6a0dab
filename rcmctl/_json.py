"""Strict JSON output: non-finite floats become null (JSON has no NaN or infinity)."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def finite(obj: Any) -> Any:
    """A copy of `obj` (dicts, lists, tuples, numpy scalars and arrays) with NaN/inf as None."""
    if isinstance(obj, np.ndarray):
        return finite(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def dumps(obj: Any) -> str:
    """Indented strict JSON (NaN/inf written as null)."""
    return json.dumps(finite(obj), indent=2, allow_nan=False)
