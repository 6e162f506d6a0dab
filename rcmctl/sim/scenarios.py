"""Closed-loop scenarios mirroring the paper's ex-vivo validation (plus a depth change).

A scenario is a deterministic function of time (given its seed) that places
the instruments, the tissue and the bleeding, and names the ground-truth
attention target: the contact point of an instrument's tip with the tissue.
Because `world(t)` never depends on what the robot does, every control method
sees exactly the same situation.

Positions are laid out in the tissue plane around the view centre c0 (where
the optical axis at q0 meets the tissue) along the image axes at q0, so "2 cm
to the right" means 2 cm towards image +x.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rcmctl.errors import SimError
from rcmctl.sim.scene import Anatomy, Scene

Vec = NDArray[np.float64]


@dataclass(frozen=True)
class WorldState:
    """Everything a scenario sets at one instant."""

    t: float  # [s]
    target: Vec  # (3,) ground-truth attention target, world [m]
    target_instrument: int  # instrument whose tip is the target
    instrument_tips: Vec  # (n_instruments, 3) world [m]
    tissue_offset: Vec  # (3,) displacement of the tissue slab from rest [m]
    bleeding: Vec  # (k, 3) discs (x, y, radius) in the tissue frame [m]
    perception_scale: float  # multiplies the oracle's noise (bleeding degrades perception)
    depth_regulation: bool  # the oracle reports a depth error (axial regulation on)


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class Scenario(ABC):
    """Base class: a named, seeded, timed situation. Subclasses implement `_world`."""

    name = "scenario"
    description = ""

    def __init__(self, anatomy: Anatomy, *, seed: int = 0, duration: float = 10.0):
        if not (np.isfinite(duration) and duration > 0):
            raise SimError(f"scenario duration must be > 0 [s], got {duration}")
        if int(seed) != seed or seed < 0:
            raise SimError(f"scenario seed must be an integer >= 0, got {seed}")
        self.anatomy = anatomy
        self.seed = int(seed)
        self.duration = float(duration)
        self.n_instruments = anatomy.instrument_trocars.shape[0]
        self._rng = np.random.default_rng([self.seed, sum(map(ord, self.name))])
        self._setup(self._rng)

    # -- layout helpers ------------------------------------------------------------------
    def tissue_point(self, a: float, b: float, offset: Vec | None = None) -> Vec:
        """The tissue-surface point a [m] along image x and b [m] along image y from c0."""
        an = self.anatomy
        p = an.view_center + a * an.image_x + b * an.image_y
        return p if offset is None else p + offset

    def idle_tip(self, index: int, offset: Vec) -> Vec:
        """Rest position of a non-target instrument: on the tissue near the image edge."""
        side = 1.0 if index % 2 else -1.0
        return self.tissue_point(-0.028, side * 0.03, offset)

    @property
    def eye(self) -> Vec:
        """The camera position at q0 (used to place occluders between camera and target)."""
        return self.anatomy.camera0

    # -- subclass interface --------------------------------------------------------------
    def _setup(self, rng: np.random.Generator) -> None:  # noqa: B027 (optional hook)
        """Draw the scenario's random quantities (called once, from the seed)."""

    @abstractmethod
    def _world(self, t: float) -> WorldState:
        """The situation at t in [0, duration]."""

    def world(self, t: float) -> WorldState:
        """The situation at time t [s] (clipped to [0, duration])."""
        return self._world(min(max(float(t), 0.0), self.duration))

    def apply(self, scene: Scene, world: WorldState) -> None:
        """Move the scene's mocap bodies and bleeding to `world`."""
        scene.set_tissue_offset(world.tissue_offset)
        for i in range(self.n_instruments):
            scene.set_instrument(i, world.instrument_tips[i])
        scene.set_bleeding(world.bleeding)

    def _state(
        self,
        t: float,
        target_tip: Vec,
        offset: Vec,
        *,
        others: dict[int, Vec] | None = None,
        bleeding: Vec | None = None,
        perception_scale: float = 1.0,
        depth_regulation: bool = False,
    ) -> WorldState:
        tips = np.array(
            [
                target_tip if i == 0 else (others or {}).get(i, self.idle_tip(i, offset))
                for i in range(self.n_instruments)
            ]
        )
        return WorldState(
            t,
            target_tip.copy(),
            0,
            tips,
            offset,
            np.zeros((0, 3)) if bleeding is None else bleeding,
            float(perception_scale),
            depth_regulation,
        )


class TrajectoryFollowing(Scenario):
    """The instrument traces a figure eight (4 x 2.4 cm, 12 s period) the camera follows."""

    name = "trajectory_following"
    description = "instrument tip on a figure-eight path; the view must follow it"
    amplitude = (0.02, 0.012)  # [m] along image x, y
    period = 12.0  # [s]

    def _world(self, t: float) -> WorldState:
        w = 2.0 * np.pi * t / self.period
        off = np.zeros(3)
        tip = self.tissue_point(self.amplitude[0] * np.cos(w), self.amplitude[1] * np.sin(2 * w))
        return self._state(t, tip, off)


class TargetReaching(Scenario):
    """Step changes: the target jumps to a new tissue point every `hold` seconds."""

    name = "target_reaching"
    description = "attention target jumps between tissue points (0.15 s moves, holds of 2.5 s)"
    hold = 2.5  # [s]
    move = 0.15  # [s] duration of a jump
    radius = 0.025  # [m] targets within this disc around c0
    min_jump = 0.015  # [m]

    def _setup(self, rng: np.random.Generator) -> None:
        n = int(np.ceil(self.duration / self.hold)) + 1
        pts = [np.array([0.02, -0.012])]  # the first target starts off-centre
        while len(pts) < n:
            r = self.radius * np.sqrt(rng.uniform())
            phi = rng.uniform(0, 2 * np.pi)
            p = np.array([r * np.cos(phi), r * np.sin(phi)])
            if np.linalg.norm(p - pts[-1]) >= self.min_jump:
                pts.append(p)
        self.waypoints = np.array(pts)

    def step_times(self) -> Vec:
        """Times [s] at which a new target appears (0 included)."""
        return np.arange(self.waypoints.shape[0]) * self.hold

    def _world(self, t: float) -> WorldState:
        k = min(int(t // self.hold), self.waypoints.shape[0] - 1)
        s = _smoothstep((t - k * self.hold) / self.move) if k > 0 else 1.0
        ab = (1.0 - s) * self.waypoints[max(k - 1, 0)] + s * self.waypoints[k]
        return self._state(t, self.tissue_point(*ab), np.zeros(3))


class TissueManipulation(Scenario):
    """The instrument pulls tissue (slow motion + 2.5-6 Hz jitter); a second one occludes."""

    name = "tissue_manipulation"
    description = "pulling with jitter; the second instrument crosses the line of sight"
    pull_amplitude = 0.006  # [m]
    pull_period = 4.0  # [s]
    jitter_amplitude = 0.001  # [m] per component (3 components)
    occlusion_length = 0.8  # [s]
    occlusion_every = 3.0  # [s] mean interval between occlusions

    def _setup(self, rng: np.random.Generator) -> None:
        r = 0.015 * np.sqrt(rng.uniform())
        phi = rng.uniform(0, 2 * np.pi)
        self.base = np.array([r * np.cos(phi), r * np.sin(phi)])
        d = rng.uniform(0, 2 * np.pi)
        self.pull_dir = np.array([np.cos(d), np.sin(d)])
        self.jitter_freq = rng.uniform(2.5, 6.0, size=(3, 2))  # [Hz]
        self.jitter_phase = rng.uniform(0, 2 * np.pi, size=(3, 2))
        starts, t = [], 1.0 + rng.uniform(0, 1.0)
        while t + self.occlusion_length < self.duration:
            starts.append(t)
            t += self.occlusion_length + rng.exponential(self.occlusion_every)
        self.occlusions = np.array(starts)

    def manipulation_point(self, t: float) -> Vec:
        pull = self.pull_amplitude * np.sin(2 * np.pi * t / self.pull_period) * self.pull_dir
        jitter = self.jitter_amplitude * np.sin(
            2 * np.pi * self.jitter_freq * t + self.jitter_phase
        ).sum(axis=0)
        return self.base + pull + jitter

    def occluder(self, t: float, target: Vec, offset: Vec) -> Vec | None:
        """Tip of instrument 1 while it sweeps between camera and target, else None."""
        for t0 in self.occlusions:
            x = (t - t0) / self.occlusion_length
            if 0.0 <= x <= 1.0:
                between = target + 0.45 * (self.eye - target)
                sweep = (2.0 * x - 1.0) * 0.02 * self.anatomy.image_x
                return between + sweep
        return None

    def occluded_intervals(self) -> list[tuple[float, float]]:
        return [(float(t0), float(t0 + self.occlusion_length)) for t0 in self.occlusions]

    def _world(self, t: float) -> WorldState:
        off = np.zeros(3)
        tip = self.tissue_point(*self.manipulation_point(t))
        others = {}
        occ = self.occluder(t, tip, off) if self.n_instruments > 1 else None
        if occ is not None:
            others[1] = occ
        return self._state(t, tip, off, others=others)


class Bleeding(TissueManipulation):
    """Tissue manipulation while a bleeding spreads from a source next to the target."""

    name = "bleeding"
    description = "tissue manipulation with a spreading red region occluding the texture"
    occlusion_every = 5.0
    n_discs = 8
    grow_time = 4.0  # [s] time for a disc to reach its full radius

    def _setup(self, rng: np.random.Generator) -> None:
        super()._setup(rng)
        d = rng.uniform(0, 2 * np.pi)
        self.source = self.base + rng.uniform(0.004, 0.008) * np.array([np.cos(d), np.sin(d)])
        self.start = 0.15 * self.duration
        offsets = rng.normal(0.0, 0.006, size=(self.n_discs, 2))
        offsets[0] = 0.0
        self.disc_centers = self.source + offsets
        self.disc_radii = rng.uniform(0.005, 0.012, size=self.n_discs)
        self.disc_delays = np.sort(rng.uniform(0.0, 0.5 * self.duration, size=self.n_discs))
        self.disc_delays[0] = 0.0

    def discs(self, t: float) -> Vec:
        """(k, 3) discs (a, b, radius) in image-aligned tissue coordinates [m]."""
        x = np.clip((t - self.start - self.disc_delays) / self.grow_time, 0.0, 1.0)
        return np.column_stack([self.disc_centers, self.disc_radii * np.sqrt(x)])

    def _world(self, t: float) -> WorldState:
        base = super()._world(t)
        discs = self.discs(t)
        an = self.anatomy
        # tissue-frame (x, y) of each disc: the tissue body is axis-aligned with the world
        world_xy = (
            an.view_center[:2]
            + discs[:, :1] * an.image_x[None, :2]
            + discs[:, 1:2] * an.image_y[None, :2]
        )
        local = np.column_stack([world_xy - an.view_center[:2], discs[:, 2]])
        tip_ab = np.array(
            [
                np.dot(base.target - an.view_center, an.image_x),
                np.dot(base.target - an.view_center, an.image_y),
            ]
        )
        inside = np.any(np.linalg.norm(discs[:, :2] - tip_ab, axis=1) < discs[:, 2])
        return WorldState(
            base.t,
            base.target,
            base.target_instrument,
            base.instrument_tips,
            base.tissue_offset,
            local,
            3.0 if inside else 1.0,
            False,
        )


class DepthChange(Scenario):
    """The tissue (and the target on it) rises 2.5 cm along the view direction and back."""

    name = "depth_change"
    description = "target moves along the view direction; axial regulation keeps the distance"
    amplitude = 0.025  # [m] towards the camera
    period = 6.0  # [s]

    def _world(self, t: float) -> WorldState:
        s = self.amplitude * 0.5 * (1.0 - np.cos(2 * np.pi * t / self.period))
        off = -s * self.anatomy.view_axis
        tip = self.tissue_point(0.008, -0.005, off)
        return self._state(t, tip, off, depth_regulation=True)


SCENARIOS: dict[str, type[Scenario]] = {
    cls.name: cls
    for cls in (TrajectoryFollowing, TargetReaching, TissueManipulation, Bleeding, DepthChange)
}


def make_scenario(
    name: str, anatomy: Anatomy, *, seed: int = 0, duration: float = 10.0
) -> Scenario:
    """A scenario by name (see `SCENARIOS`)."""
    try:
        cls = SCENARIOS[name]
    except KeyError:
        raise SimError(f"unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}") from None
    return cls(anatomy, seed=seed, duration=duration)
