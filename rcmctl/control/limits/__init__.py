"""Inequality limits G xi_dot <= h: one class per module (joint, velocity, insertion,
collision)."""

from rcmctl.control.limits.base import (
    INACTIVE,
    Limit,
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
    "LimitRows",
    "LimitSet",
    "VelocityLimit",
    "active_rows",
    "stack_limits",
]
