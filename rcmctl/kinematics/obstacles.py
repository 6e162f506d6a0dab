"""Environment obstacles (patient body, table): one home for their shapes.

An `Obstacle` is a primitive fixed in the world frame. The problem file declares them
(`[[obstacles]]`), the collision limit turns them into Coal geometry (`coal_geometry`) and
the MuJoCo testbed into distance-only geoms; all three read the shape vocabulary here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from rcmctl.errors import InvalidValue

if TYPE_CHECKING:
    import coal

# shape -> number of sizes: box (x, y, z), sphere (radius), cylinder / capsule (radius, length)
SHAPE_SIZES = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2}


@dataclass(frozen=True)
class Obstacle:
    """An environment object for collision limits, fixed in the world (robot base) frame."""

    name: str
    shape: str  # one of SHAPE_SIZES
    size: tuple[float, ...]  # [m], see SHAPE_SIZES
    position: tuple[float, float, float]  # [m], world
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [rad]

    def __post_init__(self) -> None:
        if self.shape not in SHAPE_SIZES:
            raise InvalidValue(
                f"obstacle {self.name!r}: shape {self.shape!r} not one of {', '.join(SHAPE_SIZES)}"
            )
        n = SHAPE_SIZES[self.shape]
        if len(self.size) != n or not all(math.isfinite(s) and s > 0 for s in self.size):
            raise InvalidValue(
                f"obstacle {self.name!r}: a {self.shape} takes {n} positive sizes [m], "
                f"got {self.size!r}"
            )

    @property
    def half_extents(self) -> tuple[float, ...]:
        """Half sizes along the shape's axes (box: x, y, z; cylinder/capsule: r, length/2)."""
        if self.shape == "box":
            return tuple(0.5 * s for s in self.size)
        if self.shape == "sphere":
            return (self.size[0],)
        return (self.size[0], 0.5 * self.size[1])


def coal_geometry(obstacle: Obstacle) -> coal.CollisionGeometry:
    """The Coal shape of an obstacle (full sizes, as Coal takes them)."""
    import coal

    s = obstacle.size
    return {
        "box": lambda: coal.Box(*s),
        "sphere": lambda: coal.Sphere(s[0]),
        "cylinder": lambda: coal.Cylinder(s[0], s[1]),
        "capsule": lambda: coal.Capsule(s[0], s[1]),
    }[obstacle.shape]()
