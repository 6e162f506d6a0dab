"""Input checks shared by the public API (shape and finiteness), returning copies."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput


def vector(name: str, value: ArrayLike, size: int) -> NDArray[np.float64]:
    """Return `value` as a new float64 vector of length `size`, finite, or raise."""
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        shape = np.shape(value) if _has_shape(value) else None
        if shape is not None and math.prod(shape) == size and len(shape) <= 2:
            # the shape is right: the entries are what is wrong
            raise InvalidValue(
                f"{name} has non-numeric entries (expected {size} numbers), got {value!r}"
            ) from exc
        raise InvalidShape(name, (size,), () if shape is None else shape) from exc
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.shape != (size,):
        raise InvalidShape(name, (size,), arr.shape)
    # a finite sum means every entry is finite (one sum is cheaper than isfinite + all);
    # an overflowing sum of finite entries falls through to the exact check
    if not math.isfinite(arr.sum()) and not np.all(np.isfinite(arr)):
        raise NonFiniteInput(name, arr)
    return arr


def scalar(name: str, value: object) -> float:
    """Return `value` as a finite float, or raise."""
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        shape = np.shape(value) if _has_shape(value) else ()
        if shape == ():
            raise InvalidValue(f"{name} must be a number, got {value!r}") from exc
        raise InvalidShape(name, (), shape) from exc
    if not math.isfinite(out):
        raise NonFiniteInput(name, out)
    return out


def positive(name: str, value: object) -> float:
    """Return `value` as a finite float > 0, or raise."""
    out = scalar(name, value)
    if out <= 0:
        raise InvalidValue(f"{name} must be > 0, got {out}")
    return out


def in_range(name: str, value: object, lo: float, hi: float) -> float:
    """Return `value` as a finite float in (lo, hi], or raise."""
    out = scalar(name, value)
    if not lo < out <= hi:
        raise InvalidValue(f"{name} must be in ({lo}, {hi}], got {out}")
    return out


def positive_vector(name: str, value: ArrayLike, size: int) -> NDArray[np.float64]:
    """Return `value` (a scalar, broadcast, or `size` entries) as a new float64 vector of
    length `size`, finite, every entry > 0, or raise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None  # `vector` names the bad value
    if arr is not None and arr.size == 1 and arr.ndim <= 1:
        value = np.full(size, arr.reshape(()))
    out = vector(name, value, size)
    if np.any(out <= 0):
        raise InvalidValue(f"{name} must be > 0 for every entry, got {out.tolist()}")
    return out


def integer(name: str, value: object, minimum: int = 0) -> int:
    """Return `value` as an int >= `minimum` (an int or numpy integer, not a bool), or raise."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InvalidValue(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def interval(
    lo_name: str,
    lo: object,
    hi_name: str,
    hi: object,
    within: tuple[float, float] | None = None,
    label: str = "",
) -> tuple[float, float]:
    """Return (lo, hi) as finite floats with lo < hi (and within[0] <= lo, hi <= within[1]
    when `within` is given), or raise; `label` prefixes the message (e.g. the argument)."""
    a = scalar(lo_name, lo)
    b = scalar(hi_name, hi)
    ok = a < b and (within is None or (within[0] <= a and b <= within[1]))
    if not ok:
        rule = f"{lo_name} < {hi_name}"
        if within is not None:
            rule = f"{within[0]} <= {rule} <= {within[1]}"
        prefix = f"{label}: " if label else ""
        raise InvalidValue(f"{prefix}expected {rule}, got ({a}, {b})")
    return a, b


def point_rows(name: str, value: ArrayLike, dim: int) -> NDArray[np.float64]:
    """Return `value` as a float64 array (n, dim) of points, one per row (a single (dim,)
    point becomes (1, dim)); NaN entries are kept (a point not seen), or raise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        got = np.shape(value) if _has_shape(value) else ()
        raise InvalidShape(name, f"(n, {dim})", got) from exc
    if arr.shape == (dim,):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise InvalidShape(name, f"(n, {dim})", arr.shape)
    return arr


def rotation_matrix(name: str, R: ArrayLike) -> NDArray[np.float64]:
    """Return a copy of R (3, 3), finite, orthonormal, det +1, or raise."""
    try:
        M = np.array(R, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise InvalidShape(name, (3, 3), np.shape(R) if _has_shape(R) else ()) from exc
    if M.shape != (3, 3):
        raise InvalidShape(name, (3, 3), M.shape)
    if not np.all(np.isfinite(M)):
        raise InvalidValue(f"{name} must be finite, got {M.tolist()}")
    if np.linalg.norm(M.T @ M - np.eye(3)) > 1e-6 or np.linalg.det(M) < 0:
        raise InvalidValue(f"{name} must be a rotation matrix (R^T R = I, det R = 1), got {M}")
    return M


def _has_shape(value: object) -> bool:
    try:
        np.shape(value)
    except Exception:
        return False
    return True
