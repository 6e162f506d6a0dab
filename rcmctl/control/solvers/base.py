"""Prioritised velocity solvers on xi_dot = [v; lambda_dot], one interface:

    solver.solve(levels, limits, state) -> Solution

`levels` is a sequence of priority levels (each a sequence of tasks, highest first),
`limits` a sequence of `Limit` objects (rows G xi_dot <= h). Building (J_k, v_k, G, h)
and solving are separate (`build`, `solve_problem`) so tests can inspect the matrices
and benchmarks can time each half.

- `PinvSolver`: the paper's damped pseudo-inverse null-space projection (Sec. IV-C),
  recursive for N levels; limits only by scaling each level's contribution, top-down.
- `HqpSolver`: a strict lexicographic QP cascade; every limit is a hard inequality at
  every level; level 1 is a warm-started ProxQP dense QP, each lower level a small QP on
  the null space of the levels above it (the higher optima kept exactly).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rcmctl.control.limits import Limit, LimitRows, LimitSet, stack_limits
from rcmctl.control.state import ControlState
from rcmctl.control.tasks import Level, stack
from rcmctl.errors import InvalidValue

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class HierarchyProblem:
    """The matrices of one tick: per level J_k (m_k, n) and v_k (m_k,), and the limits."""

    jacobians: tuple[Vec, ...]
    velocities: tuple[Vec, ...]
    limits: LimitRows
    n: int  # nv + 1


@dataclass(frozen=True)
class Solution:
    """Result of one solve.

    Attributes:
        xi_dot: (nv + 1,) [v; lambda_dot], always finite.
        residuals: one ||J_k xi_dot - v_k|| per level.
        active_limits: labels of the limit rows active or violated at xi_dot.
        status: one status string per level ("solved", "closest_feasible", "failed", ...).
        solve_time: [s] wall time of `solve_problem`.
        scales: per level, the scale applied to its contribution (pinv; empty for hqp).
    """

    xi_dot: Vec
    residuals: tuple[float, ...]
    active_limits: tuple[str, ...]
    status: tuple[str, ...]
    solve_time: float
    scales: tuple[float, ...] = ()

    @classmethod
    def _new(cls, xi_dot, residuals, active_limits, status, solve_time, scales=()) -> Solution:
        """`Solution(...)` without the frozen `__init__`'s per-field cost (the tick's path;
        the same object, see `rcmctl.control.command`)."""
        out = object.__new__(cls)
        out.__dict__.update(
            xi_dot=xi_dot, residuals=residuals, active_limits=active_limits, status=status,
            solve_time=solve_time, scales=scales,
        )  # fmt: skip
        return out


def build(
    levels: Sequence[Level], limits: Sequence[Limit], state: ControlState
) -> HierarchyProblem:
    """Evaluate every task (J_k, v_k = K e_k) and limit (G, h) at the state."""
    if not levels:
        raise InvalidValue("a hierarchy needs at least one level, got none")
    Js, vs = [], []
    for level in levels:
        J, v = stack(level, state)
        Js.append(J)
        vs.append(v)
    rows = limits.rows(state) if isinstance(limits, LimitSet) else stack_limits(limits, state)
    return HierarchyProblem(tuple(Js), tuple(vs), rows, state.n)


def level_residuals(problem: HierarchyProblem, xi: Vec) -> tuple[float, ...]:
    out = []
    for J, v in zip(problem.jacobians, problem.velocities, strict=True):
        r = J @ xi - v
        out.append(math.sqrt(r @ r))
    return tuple(out)


class Solver(ABC):
    """Common interface of the hierarchical solvers."""

    name = "solver"

    def solve(
        self, levels: Sequence[Level], limits: Sequence[Limit] | LimitSet, state: ControlState
    ) -> Solution:
        return self.solve_problem(build(levels, limits, state))

    @abstractmethod
    def solve_problem(self, problem: HierarchyProblem) -> Solution: ...

    def reset(self) -> None:  # noqa: B027 (optional hook, not abstract)
        """Forget warm-start data (no-op for stateless solvers)."""
