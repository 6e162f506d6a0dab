"""Inequality limits on xi_dot = [v; lambda_dot]: each gives rows G xi_dot <= h (mink style).

The protocol: a `Limit` has a `kind` (`LimitKind`) and `rows(state) -> LimitRows(G, h,
labels)` with a fixed number of rows per instance. The kind, not the label, is what the
solvers act on:

- `box`: coordinate bounds, rows with one non-zero entry (a column and a sign that may
  change from tick to tick). hqp: box constraints l <= x <= u (exact); pinv: not held
  (`limit_mode="all"`: scaled to).
- `velocity`: bounds on velocities (h >= 0: xi_dot = 0 meets them), typically one
  non-zero entry. hqp: box constraints when the row has one non-zero entry, general rows
  otherwise (exact); pinv: each level's contribution scaled to them (the default
  `limit_mode="velocity"`).
- `general`: any rows. hqp: general inequalities (exact); pinv: not held
  (`limit_mode="all"`: scaled to, when h >= 0).
- `collision`: distance rows n^T J_p xi_dot >= -gain (d - d_safe) / dt that change with q.
  hqp: general inequalities, never box constraints (exact); pinv: not held
  (`limit_mode="all"`: scaled to, when h >= 0).

Rows pinv does not hold are reported in `Solution.active_limits` when violated.

Position-type limits are velocity dampers over one control period dt: a distance to a
bound, s >= 0, may shrink by at most a fraction `gain` of itself per tick,

    s_dot >= -gain s / dt,

so the bound is approached exponentially and never crossed by the integrated step.

- `JointPositionLimit` (box):  v_i <= gain (q_max,i - m - q_i) / dt,
                               -v_i <= gain (q_i - q_min,i - m) / dt
- `VelocityLimit` (velocity):  |v_i| <= scale v_max,i,  |lambda_dot| <= lambda_rate
- `InsertionLimit` (box):      lambda_dot <= gain (lambda_max - lambda) / dt,
                               -lambda_dot <= gain (lambda - lambda_min) / dt
- `CollisionLimit` (collision): n^T J_p xi_dot >= -gain (d - d_safe) / dt   (Coal distance d)

A bound that is already violated is clamped so that the rows stay feasible with the
velocity limits (h >= 0 for joints and insertion: "do not go further";
h >= -escape_speed for collisions: "move away at most this fast").
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from rcmctl.control import _checks, kernel
from rcmctl.control.state import ControlState
from rcmctl.errors import InvalidShape, InvalidValue

Vec = NDArray[np.float64]
INACTIVE = 1e9  # right-hand side of a padding row (0 <= INACTIVE)


class LimitKind(StrEnum):
    """What a limit's rows mean to the solvers (see the module docstring)."""

    BOX = "box"
    VELOCITY = "velocity"
    GENERAL = "general"
    COLLISION = "collision"


# kinds whose single-entry rows hqp passes as box constraints
BOX_KINDS = frozenset({LimitKind.BOX, LimitKind.VELOCITY})


@dataclass(frozen=True)
class LimitRows:
    """Rows G xi_dot <= h, G (m, nv + 1), h (m,), one label per row.

    `kinds`: one `LimitKind` per row, set by `LimitSet` / `stack_limits` from each limit's
    `kind` (a limit's own `rows` may leave it empty); rows without a kind are general.
    """

    G: Vec
    h: Vec
    labels: tuple[str, ...]
    kinds: tuple[LimitKind, ...] = ()

    @property
    def size(self) -> int:
        return int(self.h.shape[0])


class Limit(ABC):
    """Base class: a `kind` and a fixed number of rows per instance (so QPs can be
    warm-started). Subclasses set `name` (the label prefix) and `kind`, and implement
    `rows(state)`: G (m, nv + 1) and h (m,) at the tick's `ControlState`, one label per
    row. A G that stays the same read-only array from tick to tick is copied into the
    stacked rows once; any other G is copied every tick."""

    name = "limit"
    kind: LimitKind  # set by every subclass: no default, the solvers act on it

    @abstractmethod
    def rows(self, state: ControlState) -> LimitRows: ...


def limit_kind(limit: object) -> LimitKind:
    """The `LimitKind` of a limit (its `kind`, a `LimitKind` or its value), or InvalidValue."""
    kind = getattr(limit, "kind", None)
    try:
        return LimitKind(kind)
    except ValueError:
        raise InvalidValue(
            f"limit {getattr(limit, 'name', type(limit).__name__)!r} has kind {kind!r}; "
            f"expected one of {[k.value for k in LimitKind]}"
        ) from None


def check_limit(limit: object) -> LimitKind:
    """Validate a limit for a `LimitSet` (a `rows` method and a kind); returns its kind."""
    if not callable(getattr(limit, "rows", None)):
        raise InvalidValue(
            f"a limit needs a rows(state) method (see rcmctl.control.limits.Limit), "
            f"got {type(limit).__name__}"
        )
    return limit_kind(limit)


_UNSEEN = object()  # `_checked`'s labels when there were none before


def _label(limit: object) -> str:
    return f"limit {getattr(limit, 'name', type(limit).__name__)!r}: rows(state)"


def _checked(
    limit: object, part: object, n: int, rows: int | None = None, labels: object = _UNSEEN
) -> LimitRows:
    """`part` checked against the tick: a `LimitRows` of numpy arrays of real numbers, G
    (m, n), h (m,), m labels (str), m = `rows` when the row count is known; else
    `InvalidValue` / `InvalidShape` naming the limit (`labels`: the part's labels last
    time, not checked again when they are the same object). Messages are built only on
    failure."""
    if not isinstance(part, LimitRows):
        raise InvalidValue(
            f"{_label(limit)} must return a LimitRows(G, h, labels), got {type(part).__name__}"
        )
    G, h = part.G, part.h
    if not _checks.real_ok(G, 2) or G.shape[1] != n:
        _checks.real_array(f"{_label(limit)}.G", G, ("m", n))
        raise InvalidShape(f"{_label(limit)}.G", ("m", n), G.shape)
    m = G.shape[0]
    if not _checks.real_ok(h, 1) or h.shape[0] != m:
        _checks.real_array(f"{_label(limit)}.h", h, ("m",))
        raise InvalidShape(f"{_label(limit)}.h", (m,), h.shape)
    if rows is not None and m != rows:  # a limit's row count is fixed
        raise InvalidShape(f"{_label(limit)}.h", (rows,), h.shape)
    tags = part.labels
    if tags is not labels:
        if not isinstance(tags, (tuple, list)) or not all(isinstance(x, str) for x in tags):
            raise InvalidValue(f"{_label(limit)}.labels must be a tuple of str, got {tags!r}")
        if len(tags) != m:
            raise InvalidShape(f"{_label(limit)}.labels", (m,), (len(tags),))
    return part


def _finite(limit: object, part: LimitRows) -> None:
    """`NonFiniteRows` naming the limit unless G's squares are finite and h holds bounds
    (finite or +inf: a row that does not bind)."""
    if not _checks.squares_ok(part.G):
        _checks.squares_finite(f"{_label(limit)}.G", part.G)
    if not _checks.bound_ok(part.h):
        _checks.bound(f"{_label(limit)}.h", part.h)


def stack_limits(limits: Sequence[Limit], state: ControlState) -> LimitRows:
    """All limits' rows stacked: G (m, nv + 1), h (m,), labels, kinds (allocates; see
    `LimitSet`)."""
    if not limits:
        return LimitRows(np.zeros((0, state.n)), np.zeros(0), ())
    kinds = [check_limit(lim) for lim in limits]
    parts = [_checked(lim, lim.rows(state), state.n) for lim in limits]
    for lim, p in zip(limits, parts, strict=True):
        _finite(lim, p)
    return LimitRows(
        np.vstack([p.G for p in parts]),
        np.concatenate([p.h for p in parts]),
        tuple(label for p in parts for label in p.labels),
        tuple(k for k, p in zip(kinds, parts, strict=True) for _ in range(p.size)),
    )


class LimitSet:
    """A fixed tuple of limits stacked into preallocated buffers (the per-tick path).

    The tuple is immutable (`limits`): a limit cannot be appended and then silently left
    out. Every limit has a fixed row count, so G and h are laid out at the first call and
    `rows(state)` fills them in place (a limit whose row count changes raises
    `InvalidShape`); a built-in limit's G is copied once while the limit returns the same
    read-only array, every tick otherwise, and a user limit's G and h every tick. The
    per-row kinds are built once; the label tuple is rebuilt only when a limit's labels
    change (collision pairs). The returned arrays are overwritten by the next call.

    The limits from index `user_from` on (the controller's extra limits; by default all)
    are user code, checked at every call before anything is written: a malformed
    `LimitRows` raises `InvalidValue` / `InvalidShape` naming the limit, non-finite rows
    (or a G whose squares overflow) `NonFiniteRows` naming it (`rcmctl.control._checks`).
    """

    def __init__(self, limits: Sequence[Limit], user_from: int = 0):
        self._limits: tuple[Limit, ...] = tuple(limits)
        self.user_from = int(user_from)
        self._kinds_of = tuple(check_limit(lim) for lim in self.limits)
        self._G = np.zeros((0, 0))
        self._h = np.zeros(0)
        self._slices: list[slice] = []
        self._part_labels: list[tuple[str, ...]] = []
        self._part_G: list[Vec | None] = []
        self._labels: tuple[str, ...] = ()
        self._kinds: tuple[LimitKind, ...] = ()
        self._shapes: list[tuple[int]] = []
        self._last_parts: list[LimitRows | None] = []
        self._out: LimitRows | None = None  # the returned rows (its buffers are refilled)
        self._names = [getattr(lim, "name", type(lim).__name__) for lim in self.limits]

    @property
    def limits(self) -> tuple[Limit, ...]:
        """The limits, in row order (fixed: the buffers are laid out for them)."""
        return self._limits

    def __len__(self) -> int:
        return len(self.limits)

    @property
    def laid_out_for(self) -> int:
        """The n (nv + 1) the buffers are laid out for (0 before the first `rows`)."""
        return int(self._G.shape[1]) if self._slices else 0

    @property
    def h_buffer(self) -> Vec:
        """The stacked h (after the first `rows`): `rows(state, skip=k)` leaves the rows of
        the first k limits as the caller wrote them here."""
        return self._h

    def part_view(self, i: int) -> tuple[Vec, Vec]:
        """(G, h) views of limit i's rows in the buffers (after the first `rows`), for a
        caller that writes them itself and then calls `part_written`."""
        sl = self._slices[i]
        return self._G[sl], self._h[sl]

    def part_written(self, i: int, labels: tuple[str, ...], rows: LimitRows | None) -> None:
        """Limit i's rows were written into `part_view`: with these labels, equal to the
        read-only `rows` the limit returns again while nothing changes (its idle rows), or
        to rows of this tick only (None: the next `rows` copies the limit's rows again)."""
        self._last_parts[i] = rows
        self._part_G[i] = None if rows is None else rows.G
        if labels is not self._part_labels[i] and labels != self._part_labels[i]:
            self._part_labels[i] = labels
            self._labels = tuple(label for part in self._part_labels for label in part)
            self._out = LimitRows(self._G, self._h, self._labels, self._kinds)

    def rows(self, state: ControlState, skip: int = 0) -> LimitRows:
        """The stacked rows at the state. `skip` > 0 (after a first full call) leaves the
        first `skip` limits' parts as they are in the buffers: a caller that computes their
        h itself (the controller's kernel, for the constant-G built-in limits) writes it
        into `h_buffer` first."""
        laid_out = self._G.shape[1] == state.n and len(self._slices) == len(self.limits)
        if skip and laid_out:
            parts = [lim.rows(state) for lim in self.limits[skip:]]
        else:
            skip = 0
            parts = [lim.rows(state) for lim in self.limits]
        # the user limits' rows, checked before anything is written
        limits, n = self.limits, state.n
        for i in range(max(skip, self.user_from), len(limits)):
            if laid_out:
                p = _checked(limits[i], parts[i - skip], n, self._shapes[i][0],
                             self._part_labels[i])  # fmt: skip
            else:
                p = _checked(limits[i], parts[i - skip], n)
            _finite(limits[i], p)
        if not laid_out:
            self._layout(parts, n)
        changed = False
        last = self._last_parts
        user_from = self.user_from
        for i, (p, sl) in enumerate(zip(parts, self._slices[skip:], strict=True), skip):
            # a user limit's rows are copied every call: its read-only arrays may be views of
            # a buffer it refills (a read-only view of a writeable array)
            user = i >= user_from
            if not user and p is last[i] and not (p.G.flags.writeable or p.h.flags.writeable):
                continue  # the same read-only rows as last time: the buffers hold them
            last[i] = p
            if p.h.shape != self._shapes[i]:  # a limit's row count is fixed
                raise InvalidShape(f"{self._names[i]} rows h", self._shapes[i], p.h.shape)
            if user or p.G is not self._part_G[i]:
                # the built-in limits' constant read-only rows (joint, velocity, insertion)
                # are copied once; a writeable G or a user limit's is kept as None: copied
                # again every tick
                if p.G.shape != (sl.stop - sl.start, state.n):
                    raise InvalidShape(
                        f"{self._names[i]} rows G", (sl.stop - sl.start, state.n), p.G.shape
                    )
                self._G[sl] = p.G
                self._part_G[i] = None if (user or p.G.flags.writeable) else p.G
            self._h[sl] = p.h
            if p.labels is not self._part_labels[i] and p.labels != self._part_labels[i]:
                if len(p.labels) != sl.stop - sl.start:
                    raise InvalidShape(
                        f"{self._names[i]} row labels", self._shapes[i], (len(p.labels),)
                    )
                self._part_labels[i] = p.labels
                changed = True
        if changed:
            self._labels = tuple(label for labels in self._part_labels for label in labels)
        out = self._out
        if out is None or out.labels is not self._labels or out.G is not self._G:
            out = self._out = LimitRows(self._G, self._h, self._labels, self._kinds)
        return out

    def _layout(self, parts: list[LimitRows], n: int) -> None:
        """Lay out the buffers for the parts' row counts (the first call)."""
        for lim, p in zip(self.limits, parts, strict=True):
            _checked(lim, p, n)
        m = sum(p.size for p in parts)
        self._G = np.zeros((m, n))
        self._h = np.zeros(m)
        self._slices, start = [], 0
        for p in parts:
            self._slices.append(slice(start, start + p.size))
            start += p.size
        self._shapes = [(p.size,) for p in parts]
        self._part_labels = [()] * len(parts)
        self._part_G = [None] * len(parts)
        self._last_parts = [None] * len(parts)
        self._kinds = tuple(
            k for k, p in zip(self._kinds_of, parts, strict=True) for _ in range(p.size)
        )


def active_rows(
    rows: LimitRows, xi_dot: Vec, Gx: Vec | None = None, tol: float = 1e-6
) -> tuple[str, ...]:
    """Labels of the rows active (G xi_dot >= h - tol (1 + |h|)) or violated at xi_dot.

    `Gx`: G xi_dot if the caller has it already."""
    if rows.size == 0:
        return ()
    if Gx is None:
        Gx = rows.G @ xi_dot
    # a padding row (G = 0) cannot be active: 0 <= h (`kernel.active_rows`)
    idx = np.empty(rows.size, dtype=np.int64)
    k = kernel.active_rows(
        np.ascontiguousarray(rows.G, dtype=float),
        np.ascontiguousarray(rows.h, dtype=float),
        np.ascontiguousarray(Gx, dtype=float),
        float(tol),
        idx,
    )
    labels = rows.labels
    return tuple([labels[i] for i in idx[:k].tolist()])
