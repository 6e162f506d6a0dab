"""Inequality limits G xi_dot <= h: the `Limit` protocol (a `LimitKind` and `rows(state)`)
and one built-in limit per module (joint, velocity, insertion, collision)."""

from rcmctl.control.limits.base import (
    INACTIVE,
    Limit,
    LimitKind,
    LimitRows,
    LimitSet,
    active_rows,
    stack_limits,
)
from rcmctl.control.limits.collision import CollisionChecker, CollisionLimit, Distance
from rcmctl.control.limits.insertion import InsertionLimit
from rcmctl.control.limits.joint import JointPositionLimit
from rcmctl.control.limits.velocity import VelocityLimit

__all__ = [
    "INACTIVE",
    "CollisionChecker",
    "CollisionLimit",
    "Distance",
    "InsertionLimit",
    "JointPositionLimit",
    "Limit",
    "LimitKind",
    "LimitRows",
    "LimitSet",
    "VelocityLimit",
    "active_rows",
    "stack_limits",
]
