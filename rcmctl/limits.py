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

from rcmctl import _validate
from rcmctl.collision import CollisionChecker
from rcmctl.errors import InvalidValue
from rcmctl.robot import Robot
from rcmctl.state import ControlState

Vec = NDArray[np.float64]
INACTIVE = 1e9  # right-hand side of a padding row (0 <= INACTIVE)


def _in_range(name: str, value: float, lo: float, hi: float) -> float:
    value = _validate.scalar(name, value)
    if not lo < value <= hi:
        raise InvalidValue(f"{name} must be in ({lo}, {hi}], got {value}")
    return value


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


class JointPositionLimit(Limit):
    """Velocity damper on the joint position limits (continuous joints have none).

    Rows: v_i <= gain (q_max,i - margin - q_i) / dt and -v_i <= gain (q_i - q_min,i - margin)
    / dt for every joint with finite limits.
    """

    name = "joint_position"

    def __init__(self, robot: Robot, dt: float, margin: float = 0.0, gain: float = 0.5):
        self.dt = _in_range("dt", dt, 0.0, 1.0)
        self.gain = _in_range("joint position gain", gain, 0.0, 1.0)
        self.margin = _validate.scalar("joint_margin", margin)
        finite = np.flatnonzero(~robot.continuous)
        span = robot.upper[finite] - robot.lower[finite]
        if np.any(2 * self.margin >= span):
            raise InvalidValue(
                f"joint_margin {self.margin} leaves no room in the joint ranges {span.tolist()}"
            )
        self.v_idx = finite
        model = robot.model
        q_of_v = np.empty(robot.nv, dtype=int)
        for j in range(1, model.njoints):
            q_of_v[model.joints[j].idx_v] = model.joints[j].idx_q
        self.q_idx = q_of_v[finite]
        self.upper = robot.upper[finite] - self.margin
        self.lower = robot.lower[finite] + self.margin
        m = finite.size
        # rows as h = k (bound - sign q): upper bounds with +1, lower bounds with -1
        self._bound = np.concatenate([self.upper, -self.lower])
        self._sign = np.concatenate([np.ones(m), -np.ones(m)])
        self._q_rows = np.concatenate([self.q_idx, self.q_idx])
        self._G = np.zeros((2 * m, robot.nv + 1))
        self._G[np.arange(m), finite] = 1.0
        self._G[m + np.arange(m), finite] = -1.0
        names = [robot.joint_names[i] for i in finite]
        self.labels = tuple(f"{self.name}:{n}:upper" for n in names) + tuple(
            f"{self.name}:{n}:lower" for n in names
        )

    def rows(self, state: ControlState) -> LimitRows:
        h = (self.gain / self.dt) * (self._bound - self._sign * state.q[self._q_rows])
        return LimitRows(self._G, np.maximum(h, 0.0, out=h), self.labels)


class VelocityLimit(Limit):
    """|v_i| <= scale v_max,i (URDF velocity limits) and |lambda_dot| <= lambda_rate [1/s]."""

    name = "velocity"

    def __init__(self, robot: Robot, scale: float = 0.5, lambda_rate: float = 0.3):
        self.scale = _in_range("velocity scale", scale, 0.0, 1.0)
        self.lambda_rate = _in_range("lambda_rate", lambda_rate, 0.0, np.inf)
        n = robot.nv + 1
        vmax = np.append(self.scale * robot.velocity_limit, self.lambda_rate)
        self.vmax = vmax
        self._G = np.vstack([np.eye(n), -np.eye(n)])
        self._h = np.concatenate([vmax, vmax])
        names = [*robot.joint_names, "lambda"]
        self.labels = tuple(f"{self.name}:{n}:upper" for n in names) + tuple(
            f"{self.name}:{n}:lower" for n in names
        )

    def rows(self, state: ControlState) -> LimitRows:
        return LimitRows(self._G, self._h, self.labels)


class InsertionLimit(Limit):
    """lambda in [lambda_min, lambda_max] by a velocity damper (deeper = smaller lambda)."""

    name = "insertion"

    def __init__(self, lambda_min: float, lambda_max: float, nv: int, dt: float, gain: float = 0.5):
        lo = _validate.scalar("lambda_min", lambda_min)
        hi = _validate.scalar("lambda_max", lambda_max)
        if not lo < hi:
            raise InvalidValue(f"expected lambda_min < lambda_max, got ({lo}, {hi})")
        self.lambda_min, self.lambda_max = lo, hi
        self.dt = _in_range("dt", dt, 0.0, 1.0)
        self.gain = _in_range("insertion gain", gain, 0.0, 1.0)
        self._G = np.zeros((2, nv + 1))
        self._G[0, -1], self._G[1, -1] = 1.0, -1.0
        self.labels = (f"{self.name}:lambda_max", f"{self.name}:lambda_min")

    def rows(self, state: ControlState) -> LimitRows:
        k = self.gain / self.dt
        h = np.array([k * (self.lambda_max - state.lam), k * (state.lam - self.lambda_min)])
        return LimitRows(self._G, np.maximum(h, 0.0), self.labels)


class CollisionLimit(Limit):
    """Collision distance d >= d_safe by a velocity damper on the Coal distance.

    n^T J_p xi_dot >= -gain (d - d_safe) / dt, i.e. the row -n^T J_p xi_dot <= gain (d -
    d_safe) / dt, for the `max_pairs` closest pairs within the checker's influence
    distance; unused rows are padding (0 <= INACTIVE) so the row count is fixed.
    """

    name = "collision"

    def __init__(
        self,
        checker: CollisionChecker,
        d_safe: float,
        dt: float,
        gain: float = 0.5,
        max_pairs: int = 8,
        escape_speed: float = 0.05,
    ):
        self.checker = checker
        self.d_safe = _in_range("d_safe", d_safe, 0.0, np.inf)
        self.dt = _in_range("dt", dt, 0.0, 1.0)
        self.gain = _in_range("collision gain", gain, 0.0, 1.0)
        if int(max_pairs) != max_pairs or max_pairs < 1:
            raise InvalidValue(f"max_pairs must be a positive integer, got {max_pairs}")
        self.max_pairs = int(max_pairs)
        self.escape_speed = _in_range("escape_speed", escape_speed, 0.0, np.inf)
        self.last_distances: list = []
        self._idle: LimitRows | None = None  # all padding: the rows when no pair is near

    def rows(self, state: ControlState) -> LimitRows:
        # narrow phase on the 2 max_pairs pairs with the smallest sphere bounds, keep max_pairs
        ds = self.checker.distances(state, max_candidates=2 * self.max_pairs)[: self.max_pairs]
        self.last_distances = ds
        if not ds:  # the common case far from every obstacle: constant (read-only) rows
            if self._idle is None or self._idle.G.shape[1] != state.n:
                G = np.zeros((self.max_pairs, state.n))
                h = np.full(self.max_pairs, INACTIVE)
                G.flags.writeable = h.flags.writeable = False
                self._idle = LimitRows(G, h, (f"{self.name}:-",) * self.max_pairs)
            return self._idle
        G = np.zeros((self.max_pairs, state.n))
        h = np.full(self.max_pairs, INACTIVE)
        labels = [f"{self.name}:-"] * self.max_pairs
        k = self.gain / self.dt
        for i, d in enumerate(ds):
            G[i] = -d.jacobian[0]
            h[i] = max(k * (d.distance - self.d_safe), -self.escape_speed)
            labels[i] = f"{self.name}:{d.pair}"
        return LimitRows(G, h, tuple(labels))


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
