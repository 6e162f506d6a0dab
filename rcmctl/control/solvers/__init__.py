"""Prioritised velocity solvers, one interface: `solver.solve(levels, limits, state)`.

- `PinvSolver` (pinv.py): the paper's damped pseudo-inverse null-space projection.
- `HqpSolver` (hqp.py): strict lexicographic QP cascade (exact active-set level 1,
  `active_set.py`; ProxQP as its fallback), every limit hard.
"""

from rcmctl.control.solvers.base import HierarchyProblem, Solution, Solver, build
from rcmctl.control.solvers.hqp import HqpSolver
from rcmctl.control.solvers.linalg import damped_pinv
from rcmctl.control.solvers.pinv import PinvSolver
from rcmctl.errors import InvalidValue

__all__ = [
    "HierarchyProblem",
    "HqpSolver",
    "PinvSolver",
    "Solution",
    "Solver",
    "build",
    "damped_pinv",
    "make_solver",
]


def make_solver(name: str, **options) -> Solver:
    """`"pinv"` -> PinvSolver(**options), `"hqp"` -> HqpSolver(**options)."""
    if name == "pinv":
        return PinvSolver(**options)
    if name == "hqp":
        return HqpSolver(**options)
    raise InvalidValue(f"hierarchy must be 'hqp' or 'pinv', got {name!r}")
