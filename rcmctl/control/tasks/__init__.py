"""Tasks on xi = [q; lambda]: one class per module (error, jacobian, velocity)."""

from rcmctl.control.tasks.base import Level, Task, stack
from rcmctl.control.tasks.insertion import InsertionTask
from rcmctl.control.tasks.orientation import OrientationTask
from rcmctl.control.tasks.posture import PostureTask
from rcmctl.control.tasks.rcm import RcmTask

__all__ = ["InsertionTask", "Level", "OrientationTask", "PostureTask", "RcmTask", "Task", "stack"]
