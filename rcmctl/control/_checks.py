"""Checks of what user code returns at a tick: the rows of extra tasks and limits.

Two kinds of bad output, told apart as everywhere in rcmctl (docs/embedding.md, "Safety
monitor"):

- a *programming error* (an output of the wrong type, dtype or shape: None, a string
  array, a ragged list, a Jacobian with 7 columns; a task's lists of numbers are taken
  as arrays): `InvalidValue` / `InvalidShape` naming the task or limit and what was
  expected;
- bad *data* (a NaN, an infinity, or entries so large that their squares overflow, which
  the solvers form: J J^T, row norms; a limit's h may be +inf, a row that does not
  bind): `NonFiniteRows`, a `NonFiniteInput` naming the task or limit, which the
  controller's tick turns into a latched stop with that message as its reason (never a
  silently dropped row or level, never a LinAlgError).

Only the checked path (controllers with extra tasks or limits) runs these checks; the
built-in tasks and limits are computed by the kernel from an admitted state.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput

Vec = NDArray[np.float64]
_REAL = "fiu"  # dtype kinds of real numbers (float, int, unsigned)


class NonFiniteRows(NonFiniteInput):
    """An extra task's or limit's output at a tick is non-finite, or too large for its
    squares to be representable. `LaparoscopeController.step` latches a stop whose
    reason is this message (it names the task or limit)."""

    def __init__(self, name: str, value: object, squares: bool = False, bound: bool = False):
        self.name = name
        self.value = value
        if squares:
            rule = "finite, with representable squares (|entries| below about 1e154)"
        elif bound:
            rule = "finite or +inf (a row that does not bind)"
        else:
            rule = "finite"
        Exception.__init__(self, f"{name} must be {rule}, got {_brief(value)}")


def _brief(value: object) -> str:
    if isinstance(value, np.ndarray):
        return np.array2string(value.ravel(), threshold=8, precision=4)
    return repr(value)


def real_ok(value: object, ndim: int) -> bool:
    """Whether `value` is a numpy array of real numbers with `ndim` dimensions (the
    tick's cheap test; `real_array` raises the error that names what is wrong)."""
    return isinstance(value, np.ndarray) and value.dtype.kind in _REAL and value.ndim == ndim


def real_array(name: str, value: object, expected: tuple) -> np.ndarray:
    """`value` if it is a numpy array of real numbers with as many dimensions as the
    `expected` shape (e.g. ("m", 8): the number of columns is checked by the caller), else
    `InvalidValue` (no array, not real numbers) or `InvalidShape` (dimensions)."""
    ndim = len(expected)
    if not isinstance(value, np.ndarray):
        raise InvalidValue(
            f"{name} must be a numpy array (or a list of numbers) of {ndim} dimension(s), "
            f"got {type(value).__name__} {_brief(value)}"
        )
    if value.dtype.kind not in _REAL:
        raise InvalidValue(f"{name} must hold real numbers, got dtype {value.dtype}")
    if value.ndim != ndim:
        raise InvalidShape(name, expected, value.shape)
    return value


def as_array(value: object) -> object:
    """A list or tuple (of numbers, as a task may return one) as a numpy array; anything
    else as it is, for `real_ok` / `real_array` to judge (a ragged list stays a list)."""
    if isinstance(value, (list, tuple)):
        try:
            return np.asarray(value)
        except (TypeError, ValueError):
            return value
    return value


def finite_ok(value: np.ndarray) -> bool:
    """Whether every entry is finite."""
    return bool(np.isfinite(value).all())


def bound_ok(h: np.ndarray) -> bool:
    """Whether every entry of a limit's h is a bound: finite, or +inf (a row that does not
    bind, which the solvers take as such); NaN and -inf are not."""
    return bool((h > -math.inf).all())


def squares_ok(value: np.ndarray) -> bool:
    """Whether size x max |entry|^2, a bound of the sum of the squares, is finite (every
    entry finite and below about 1e154 / sqrt(size): what the solvers square stays
    representable). Without an overflow warning (the product is of Python floats)."""
    if not value.size:
        return True
    m = float(np.abs(value).max())  # NaN if an entry is NaN
    return m * m * value.size < math.inf


def finite(name: str, value: np.ndarray) -> None:
    """`NonFiniteRows` unless every entry is finite."""
    if not finite_ok(value):
        raise NonFiniteRows(name, value)


def bound(name: str, h: np.ndarray) -> None:
    """`NonFiniteRows` unless `bound_ok` (a NaN or -inf in a limit's h)."""
    if not bound_ok(h):
        raise NonFiniteRows(name, h, bound=True)


def squares_finite(name: str, value: np.ndarray) -> None:
    """`NonFiniteRows` unless `squares_ok`."""
    if not squares_ok(value):
        raise NonFiniteRows(name, value, squares=finite_ok(value))
