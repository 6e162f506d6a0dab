"""Typed errors of rcmctl.

Every error names the offending value and what was expected, so that a user
reading the message alone can fix the input. All derive from `RcmctlError`;
input errors also derive from `ValueError` (or `LookupError` for names) so
that generic handlers keep working.
"""

from __future__ import annotations

from collections.abc import Iterable


class RcmctlError(Exception):
    """Base class of every error raised by rcmctl."""


class InvalidShape(RcmctlError, ValueError):
    """An array has the wrong shape."""

    def __init__(self, name: str, expected: tuple[int, ...] | str, got: tuple[int, ...]):
        self.name = name
        self.expected = expected
        self.got = got
        super().__init__(f"{name}: expected shape {expected}, got {got}")


class NonFiniteInput(RcmctlError, ValueError):
    """An array contains NaN or infinity."""

    def __init__(self, name: str, value: object):
        self.name = name
        self.value = value
        super().__init__(f"{name} must be finite, got {value}")


class InvalidValue(RcmctlError, ValueError):
    """A scalar or setting is outside its admissible range."""


def _listing(items: Iterable[str], limit: int = 60) -> str:
    items = list(items)
    shown = ", ".join(items[:limit])
    if len(items) > limit:
        shown += f", ... ({len(items) - limit} more)"
    return shown


class FrameNotFound(RcmctlError, LookupError):
    """A frame name is not in the model; the message lists the frames that exist."""

    def __init__(self, name: str, available: Iterable[str]):
        self.name = name
        self.available = list(available)
        super().__init__(f"frame {name!r} not found; available frames: {_listing(self.available)}")

    def __str__(self) -> str:  # LookupError would quote the message otherwise
        return self.args[0]


class JointNotFound(RcmctlError, LookupError):
    """A joint name is not in the model; the message lists the joints that exist."""

    def __init__(self, name: str, available: Iterable[str]):
        self.name = name
        self.available = list(available)
        super().__init__(f"joint {name!r} not found; available joints: {_listing(self.available)}")

    def __str__(self) -> str:
        return self.args[0]


class UnknownRobot(RcmctlError, LookupError):
    """A bundled robot name is unknown; the message lists the bundled names."""

    def __init__(self, name: str, available: Iterable[str]):
        self.name = name
        self.available = list(available)
        super().__init__(
            f"unknown robot {name!r}: not a bundled name ({_listing(self.available)}) "
            "and not an existing URDF file"
        )

    def __str__(self) -> str:
        return self.args[0]


class UrdfError(RcmctlError, ValueError):
    """A URDF file is missing or cannot be parsed."""


class ProblemError(RcmctlError, ValueError):
    """A problem file has a missing, unknown or ill-typed key."""


class PointBehindCamera(RcmctlError, ValueError):
    """A point to project lies behind (or on) the camera's image plane."""


class InfeasibleProblem(RcmctlError):
    """No configuration satisfying the constraints was found."""


class SimError(RcmctlError):
    """The MuJoCo testbed cannot build or run a scene (bad scene setting, unreadable mesh)."""


class RenderUnavailable(SimError):
    """No OpenGL context can be made for offscreen rendering (MUJOCO_GL, drivers)."""
