"""MuJoCo laparoscope testbed: scene, scenarios, oracle perception, closed-loop runner.

Requires the `sim` extra (mujoco, matplotlib). Rendering needs an OpenGL
context: set MUJOCO_GL=egl for offscreen rendering without a display.
"""

from rcmctl.sim.log import EpisodeLog
from rcmctl.sim.metrics import center_reference_iou, centering_error, episode_summary, smoothness
from rcmctl.sim.oracle import Observation, OracleConfig, OraclePerception
from rcmctl.sim.runner import ClosedLoopMethod, run_episode
from rcmctl.sim.scenarios import SCENARIOS, Scenario, WorldState, make_scenario
from rcmctl.sim.scene import Anatomy, Scene, SceneConfig, ServoConfig

__all__ = [
    "SCENARIOS",
    "Anatomy",
    "ClosedLoopMethod",
    "EpisodeLog",
    "Observation",
    "OracleConfig",
    "OraclePerception",
    "Scenario",
    "Scene",
    "SceneConfig",
    "ServoConfig",
    "WorldState",
    "center_reference_iou",
    "centering_error",
    "episode_summary",
    "make_scenario",
    "run_episode",
    "smoothness",
]
