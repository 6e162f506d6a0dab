"""SurgLAT model components, one per file (paper Sec. III-B)."""

from perception.model.center import axis_soft_argmax, full_soft_argmax
from perception.model.memory import MemoryState
from perception.model.surglat import SequenceOutput, StepOutput, SurgLAT, SurgLATHeads

__all__ = [
    "MemoryState",
    "SequenceOutput",
    "StepOutput",
    "SurgLAT",
    "SurgLATHeads",
    "axis_soft_argmax",
    "full_soft_argmax",
]
