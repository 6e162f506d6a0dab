"""Control layer: the 1 kHz hierarchy and the camera-rate references.

- `controller`: `LaparoscopeController` (initialize / track / step), its config and targets;
- `command`: what a tick returns (`Command`, `Diagnostics`);
- `state`: `ControlState`, the one forward-kinematics evaluation per tick (and any robot
  frame's pose and Jacobian, for a user task);
- `references`: the reference generator and its Ruckig shaping; `alignment` (IPOPT,
  camera rate); `axial`;
- `safety`: the safety monitor (RCM error, non-finite input, latched stops, the stop
  command);
- `tasks/`, `limits/`, `solvers/`: the composition protocol (`Task`: error, jacobian;
  `Limit`: a `LimitKind` and rows G xi_dot <= h; `Solver`) and its built-in pieces. User
  tasks and limits join a controller through `extra_tasks` / `extra_limits`
  (docs/embedding.md).
"""

from rcmctl.control.command import Command, Diagnostics
from rcmctl.control.controller import (
    MODES,
    ControllerConfig,
    ExtraTask,
    LaparoscopeController,
    Target,
)
from rcmctl.control.limits import Limit, LimitKind, LimitRows
from rcmctl.control.references import References
from rcmctl.control.solvers import HqpSolver, PinvSolver, Solution, Solver
from rcmctl.control.state import ControlState
from rcmctl.control.tasks import Task

__all__ = [
    "MODES",
    "Command",
    "ControlState",
    "ControllerConfig",
    "Diagnostics",
    "ExtraTask",
    "HqpSolver",
    "LaparoscopeController",
    "Limit",
    "LimitKind",
    "LimitRows",
    "PinvSolver",
    "References",
    "Solution",
    "Solver",
    "Target",
    "Task",
]
