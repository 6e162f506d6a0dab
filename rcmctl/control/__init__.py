"""Control layer: the 1 kHz hierarchy and the camera-rate references.

- `controller`: `LaparoscopeController` (initialize / track / step), its config and targets;
- `command`: what a tick returns (`Command`, `Diagnostics`);
- `state`: `ControlState`, the one forward-kinematics evaluation per tick;
- `references`: the reference generator and its Ruckig shaping; `alignment` (IPOPT,
  camera rate); `axial`;
- `safety`: the safety monitor (RCM error, non-finite input, latched stops, the stop
  command);
- `tasks/`, `limits/`, `solvers/`: the composition protocol and its built-in pieces.
"""

from rcmctl.control.command import Command, Diagnostics
from rcmctl.control.controller import ControllerConfig, LaparoscopeController, Target
from rcmctl.control.references import References
from rcmctl.control.state import ControlState

__all__ = [
    "Command",
    "ControlState",
    "ControllerConfig",
    "Diagnostics",
    "LaparoscopeController",
    "References",
    "Target",
]
