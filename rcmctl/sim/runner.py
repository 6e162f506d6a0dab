"""The closed loop under MuJoCo dynamics: scenario -> oracle perception -> controller -> servos.

Rates: the physics and the controller's `step` run every timestep (1 ms); the
scenario moves the scene, the oracle observes and the controller's `track`
runs at the camera rate (default 30 Hz). Nothing is rendered unless an
`on_frame` callback asks for it (the oracle needs no image).

Per tick k (time t_k = k dt):
    q_k   = measured joint configuration (MuJoCo qpos)
    cmd   = method.step(q_k, lam_k)          (timed: the tick time)
    servo set points <- (cmd.q_next, cmd.qdot); physics step; lam_{k+1} = cmd.lam_next
lambda is virtual (no sensor measures it): it is fed back from the command.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from rcmctl.errors import PointBehindCamera, SimError
from rcmctl.kinematics.camera import project
from rcmctl.sim.log import EpisodeLog
from rcmctl.sim.oracle import REASONS, Observation, OraclePerception
from rcmctl.sim.scenarios import Scenario, WorldState
from rcmctl.sim.scene import Scene

Vec = NDArray[np.float64]


class ClosedLoopMethod(Protocol):
    """What the runner drives: the controller's camera-rate and control-rate calls."""

    def track(self, target: Any, q: Vec, lam: float) -> object: ...

    def step(self, q: Vec, lam: float) -> Any: ...


FrameCallback = Callable[[Scene, WorldState, Observation, int], None]


def default_target_factory() -> Callable[[Observation], Any]:
    """Observation -> rcmctl.Target (imported here: the controller is optional for the scene)."""
    from rcmctl.control.controller import Target

    def make(obs: Observation) -> Any:
        return Target(
            pixel=tuple(float(x) for x in obs.pixel),
            depth=obs.depth,
            depth_error=obs.depth_error,
            valid=obs.valid,
            stamp=obs.stamp,
        )

    return make


def run_episode(
    scene: Scene,
    scenario: Scenario,
    method: ClosedLoopMethod,
    oracle: OraclePerception,
    *,
    method_name: str = "controller",
    camera_rate: float = 30.0,
    target_factory: Callable[[Observation], Any] | None = None,
    on_frame: FrameCallback | None = None,
    record_distance: bool = True,
) -> EpisodeLog:
    """Run `scenario` for its duration with `method` in the loop; return the log.

    Args:
        scene: the MuJoCo scene (reset here to q0 at rest).
        scenario: what happens in the scene.
        method: the controller (or a peer wrapped to the same calls).
        oracle: perception; reset here.
        method_name: label stored in the log.
        camera_rate: [Hz] frames per second, at most the physics rate.
        target_factory: Observation -> the controller's target type (default rcmctl.Target).
        on_frame: called after each camera frame's observation (e.g. to render a video).
        record_distance: measure the robot-obstacle distance at each frame.
    """
    dt = float(scene.model.opt.timestep)
    if not (np.isfinite(camera_rate) and 0 < camera_rate <= 1.0 / dt):
        raise SimError(
            f"camera_rate must be in (0, {1.0 / dt:.6g}] Hz (the physics rate), got {camera_rate}"
        )
    make_target = target_factory or default_target_factory()
    kin, robot = scene.kin, scene.robot
    p_trocar = np.asarray(scene.problem.p_trocar, dtype=float)
    n_ticks = round(scenario.duration / dt)
    if n_ticks < 1:
        raise SimError(
            f"scenario duration {scenario.duration:g} s is shorter than one physics step ({dt:g} s)"
        )
    # frame f is taken at the tick nearest to f / camera_rate
    frame_ticks = np.unique(np.round(np.arange(0.0, n_ticks * dt, 1.0 / camera_rate) / dt))
    frame_ticks = frame_ticks[frame_ticks < n_ticks].astype(int)
    is_frame = np.zeros(n_ticks, dtype=bool)
    is_frame[frame_ticks] = True
    n_frames = int(frame_ticks.size)
    K = oracle.intrinsics
    meta = {
        "problem": str(scene.problem.source) if scene.problem.source else scene.problem.name,
        "problem_name": scene.problem.name,
        "scenario": scenario.name,
        "method": method_name,
        "seed": scenario.seed,
        "duration": scenario.duration,
        "dt": dt,
        "camera_rate": camera_rate,
        "joint_names": list(robot.joint_names),
        "p_trocar": p_trocar.tolist(),
        "working_distance": oracle.working_distance,
        "intrinsics": [K.fx, K.fy, K.cx, K.cy, K.width, K.height],
        "position_limits": dict(scene.problem.robot_spec.get("position_limits", {})),
        "lower": robot.lower.tolist(),
        "upper": robot.upper.tolist(),
    }
    log = EpisodeLog.allocate(meta, n_ticks, n_frames, robot.nq, robot.nv)
    scene.reset()
    oracle.reset()
    q = scene.q()
    lam = float(kin.lambda_at(q, p_trocar).lam)
    clock = time.perf_counter
    frame = 0
    last_reason: str | None = None
    for k in range(n_ticks):
        t = k * dt
        q = scene.q()
        if is_frame[k]:
            world = scenario.world(t)
            scenario.apply(scene, world)
            scene.forward_kinematics()
            T_cam = scene.camera_pose()
            target_body = int(scene.instrument_bodies[world.target_instrument])
            visible = scene.line_of_sight(world.target, ignore_body=target_body)
            obs = oracle.observe(
                t,
                world.target,
                T_cam,
                visible=visible,
                noise_scale=world.perception_scale,
                depth_regulation=world.depth_regulation,
            )
            log.frame_t[frame] = t
            log.target_world[frame] = world.target
            try:
                pixel, z = project(world.target, T_cam, K)
                log.pixel_gt[frame], log.depth_gt[frame] = pixel, z
            except PointBehindCamera:
                pass  # stays NaN: the target is behind the camera
            log.pixel_obs[frame] = obs.pixel
            log.obs_valid[frame] = obs.valid
            log.obs_reason[frame] = REASONS.index(obs.reason)
            log.p_cam[frame] = T_cam.translation
            log.min_distance[frame] = (
                scene.min_collision_distance()[0] if record_distance else np.nan
            )
            t0 = clock()
            method.track(make_target(obs), q, lam)
            log.track_time[frame] = clock() - t0
            if on_frame is not None:
                on_frame(scene, world, obs, frame)
            frame += 1
        t0 = clock()
        cmd = method.step(q, lam)
        log.tick_time[k] = clock() - t0
        d = cmd.diagnostics
        log.t[k], log.q[k], log.lam[k] = t, q, lam
        log.q_cmd[k], log.qdot_cmd[k], log.lam_cmd[k] = cmd.q_next, cmd.qdot, cmd.lam_next
        log.rcm_error_ctrl[k] = d.rcm_error
        log.solve_time[k] = d.step_time  # the log keeps its column name
        log.stopped[k] = d.stopped
        if d.stopped and d.reason != last_reason:
            log.stop_reasons.append(f"t={t:.3f}s: {d.reason}")
        last_reason = d.reason if d.stopped else None
        scene.command(cmd.q_next, cmd.qdot)
        scene.step()
        lam = float(cmd.lam_next)
    log.truncate(n_ticks, frame)
    return log
