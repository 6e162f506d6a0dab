"""`rcmctl track`: one MuJoCo closed-loop run recorded as a laparoscope video."""

from __future__ import annotations

import argparse
from pathlib import Path

from rcmctl._progress import Progress
from rcmctl.cli._types import int_at_least
from rcmctl.cli.compare import (
    SCENARIO_NAMES,
    add_episode_arguments,
    add_perception_arguments,
    check_perception_arguments,
    learned_perception_options,
    load_episode_problem,
)
from rcmctl.errors import InvalidValue, SimError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="trajectory_following", help=SCENARIO_NAMES)
    p.add_argument("--method", default="hqp", choices=["pinv", "hqp", "placo"])
    p.add_argument("--video", required=True, help="output video file (.mp4, mp4v codec)")
    add_episode_arguments(p, "seconds", "camera (and video) fps")
    p.add_argument("--width", type=int_at_least(16), default=320, help="video width [px]")
    p.add_argument("--height", type=int_at_least(16), default=240, help="video height [px]")
    p.add_argument("--log", default=None, help="also save the episode log (.npz)")
    p.add_argument(
        "--snapshot", default=None, metavar="PNG", help="also save the last video frame as an image"
    )
    add_perception_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Entry point of `rcmctl track`: one closed-loop run recorded as a video."""
    from rcmctl._io import atomic_output, check_paths
    from rcmctl.sim.compare import make_method
    from rcmctl.sim.metrics import episode_summary
    from rcmctl.sim.oracle import OraclePerception
    from rcmctl.sim.runner import run_episode
    from rcmctl.sim.scenarios import SCENARIOS, make_scenario
    from rcmctl.sim.scene import Scene, SceneConfig, ServoConfig
    from rcmctl.sim.video import VideoRecorder

    if args.scenario not in SCENARIOS:
        raise SimError(f"unknown scenario {args.scenario!r}; expected one of {list(SCENARIOS)}")
    video, log_path = Path(args.video), None if args.log is None else Path(args.log)
    snapshot = None if args.snapshot is None else Path(args.snapshot)
    if video.suffix.lower() not in (".mp4", ".m4v", ".mov", ".avi"):
        raise InvalidValue(f"--video {args.video!r}: expected a .mp4, .m4v, .mov or .avi file name")
    if snapshot is not None and snapshot.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise InvalidValue(f"--snapshot {args.snapshot!r}: expected a .png or .jpg file name")
    if log_path is not None and log_path.suffix != ".npz":
        raise InvalidValue(f"--log {args.log!r}: expected a file name ending in .npz")
    check_perception_arguments(args)
    check_paths(
        [("--video", video), ("--log", log_path), ("--snapshot", snapshot)],
        [("--checkpoint", args.checkpoint)],
    )
    problem = load_episode_problem(args, 1)
    scene = Scene(problem, SceneConfig(servo=ServoConfig(bandwidth_hz=args.servo_bandwidth)))
    dt = float(scene.model.opt.timestep)
    scenario = make_scenario(
        args.scenario, scene.anatomy, seed=int(args.seed), duration=float(args.duration)
    )
    method = make_method(args.method, problem, dt)
    learned = None
    target_factory = None
    if args.perception == "surglat":
        from rcmctl.sim.learned import DelayedTracking, build_learned_perception

        learned = build_learned_perception(
            scene, args.checkpoint, **learned_perception_options(args)
        )
        perception = learned
        target_factory = learned.target_factory()
        method = DelayedTracking(method, dt)
    else:
        perception = OraclePerception(
            scene.intrinsics, seed=int(args.seed), working_distance=scene.config.working_distance
        )
    try:
        with (
            atomic_output(video, "--video") as tmp_video,
            VideoRecorder(
                scene,
                tmp_video,
                fps=args.camera_rate,
                width=args.width,
                height=args.height,
                label=f"{args.method} {args.scenario} {args.perception}",
                annotate=None if learned is None else learned.draw_overlay,
            ) as recorder,
            Progress(1, "track run") as bar,
        ):
            log = run_episode(
                scene,
                scenario,
                method,
                perception,
                method_name=args.method,
                camera_rate=args.camera_rate,
                target_factory=target_factory,
                on_frame=recorder,
            )
            bar.update(1, f"{args.scenario} {args.method}")
    finally:
        if learned is not None:
            learned.close()
    if snapshot is not None:  # the video is whole by now, whatever happens to the image
        recorder.save_last_frame(snapshot)
    if log_path is not None:
        log.save(log_path)
    s = episode_summary(log, scene.kin)
    print(
        f"{args.scenario} {args.method}: RCM max {s['rcm_max_mm']:.3f} mm, center mean "
        f"{s['center_mean_px']:.1f} px, final {s['center_final_px']:.1f} px, IoU "
        f"{s['iou_mean']:.3f}, smoothness {s['smoothness_mm']:.4f} mm"
    )
    if learned is not None:
        p = learned.summary()
        print(
            f"perception surglat, depth {p['depth']}: {p['perception_ms_median']:.1f} ms per "
            f"frame median, p99 {p['perception_ms_p99']:.1f} ms; latency {p['latency_ms']}"
            f"{'' if isinstance(p['latency_ms'], str) else ' ms'}; "
            f"{p['frames_dropped']} of {p['frames_perceived'] + p['frames_dropped']} frames dropped"
        )
    print(f"wrote {recorder.frames} frames to {args.video}")
    return 0
