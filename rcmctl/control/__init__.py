"""Control layer: the 1 kHz hierarchy and the camera-rate references.

- `controller`: `LaparoscopeController` (initialize / track / step), its config and I/O types;
- `state`: `ControlState`, the one forward-kinematics evaluation per tick;
- `references`: Ruckig reference shaping; `alignment` (IPOPT, camera rate); `axial`;
- `safety`: the safety monitor (RCM error, non-finite input, latched stops);
- `tasks/`, `limits/`, `solvers/`: the composition protocol and its built-in pieces.
"""

from rcmctl.control.controller import (
    Command,
    ControllerConfig,
    Diagnostics,
    LaparoscopeController,
    References,
    Target,
)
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
