"""Inequality limits on xi_dot = [v; lambda_dot]: each gives rows G xi_dot <= h (mink style).

Position-type limits are velocity dampers over one control period dt: a distance to a
bound, s >= 0, may shrink by at most a fraction `gain` of itself per tick,

    s_dot >= -gain s / dt,

so the bound is approached exponentially and never crossed by the integrated step.

- `JointPositionLimit`:  v_i <= gain (q_max,i - m - q_i) / dt,
                         -v_i <= gain (q_i - q_min,i - m) / dt
- `VelocityLimit`:       |v_i| <= scale v_max,i,  |lambda_dot| <= lambda_rate
- `InsertionLimit`:      lambda_dot <= gain (lambda_max - lambda) / dt,
                         -lambda_dot <= gain (lambda - lambda_min) / dt
- `CollisionLimit`:      n^T J_p xi_dot >= -gain (d - d_safe) / dt   (Coal distance d)

A bound that is already violated is clamped so that the rows stay feasible with the
velocity limits (h >= 0 for joints and insertion: "do not go further";
h >= -escape_speed for collisions: "move away at most this fast").
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rcmctl.control.state import ControlState

Vec = NDArray[np.float64]
INACTIVE = 1e9  # right-hand side of a padding row (0 <= INACTIVE)


@dataclass(frozen=True)
class LimitRows:
    """Rows G xi_dot <= h, G (m, nv + 1), h (m,), one label per row."""

    G: Vec
    h: Vec
    labels: tuple[str, ...]

    @property
    def size(self) -> int:
        return int(self.h.shape[0])


class Limit(ABC):
    """Base class: a fixed number of rows per instance (so QPs can be warm-started)."""

    name = "limit"

    @abstractmethod
    def rows(self, state: ControlState) -> LimitRows: ...


def stack_limits(limits: Sequence[Limit], state: ControlState) -> LimitRows:
    """All limits' rows stacked: G (m, nv + 1), h (m,), labels (allocates; see `LimitSet`)."""
    if not limits:
        return LimitRows(np.zeros((0, state.n)), np.zeros(0), ())
    parts = [lim.rows(state) for lim in limits]
    return LimitRows(
        np.vstack([p.G for p in parts]),
        np.concatenate([p.h for p in parts]),
        tuple(label for p in parts for label in p.labels),
    )


class LimitSet:
    """A fixed list of limits stacked into preallocated buffers (the per-tick path).

    Every `Limit` has a fixed row count, so G and h are laid out once and `rows(state)`
    fills them in place; the label tuple is rebuilt only when a limit's labels change
    (collision pairs). The returned arrays are overwritten by the next call.
    """

    def __init__(self, limits: Sequence[Limit]):
        self.limits = list(limits)
        self._G = np.zeros((0, 0))
        self._h = np.zeros(0)
        self._slices: list[slice] = []
        self._part_labels: list[tuple[str, ...]] = []
        self._part_G: list[Vec | None] = []
        self._labels: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.limits)

    def rows(self, state: ControlState) -> LimitRows:
        parts = [lim.rows(state) for lim in self.limits]
        if self._G.shape[1] != state.n or len(self._slices) != len(parts):
            m = sum(p.size for p in parts)
            self._G = np.zeros((m, state.n))
            self._h = np.zeros(m)
            self._slices, start = [], 0
            for p in parts:
                self._slices.append(slice(start, start + p.size))
                start += p.size
            self._part_labels = [()] * len(parts)
            self._part_G = [None] * len(parts)
        changed = False
        for i, (p, sl) in enumerate(zip(parts, self._slices, strict=True)):
            if p.G is not self._part_G[i]:  # constant rows (joint, velocity) are copied once
                self._G[sl] = p.G
                self._part_G[i] = p.G
            self._h[sl] = p.h
            if p.labels is not self._part_labels[i] and p.labels != self._part_labels[i]:
                self._part_labels[i] = p.labels
                changed = True
        if changed:
            self._labels = tuple(label for labels in self._part_labels for label in labels)
        return LimitRows(self._G, self._h, self._labels)


def active_rows(
    rows: LimitRows, xi_dot: Vec, Gx: Vec | None = None, tol: float = 1e-6
) -> tuple[str, ...]:
    """Labels of the rows active (G xi_dot >= h - tol (1 + |h|)) or violated at xi_dot.

    `Gx`: G xi_dot if the caller has it already."""
    if rows.size == 0:
        return ()
    if Gx is None:
        Gx = rows.G @ xi_dot
    hit = np.flatnonzero(Gx - rows.h >= -tol * (1.0 + np.abs(rows.h)))
    # a padding row (G = 0) cannot be active: 0 <= h
    return tuple(rows.labels[i] for i in hit if rows.G[i].any())
