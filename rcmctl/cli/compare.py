"""`rcmctl compare`: pinv vs hqp vs PlaCo on identical MuJoCo closed-loop scenarios."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from rcmctl._io import check_writable
from rcmctl._progress import Progress
from rcmctl.cli._types import (
    float_in,
    int_at_least,
    nonnegative_float,
    positive_float,
    render_size,
)
from rcmctl.errors import InvalidValue

if TYPE_CHECKING:
    from rcmctl.problem import Problem

SCENARIO_NAMES = (
    "trajectory_following, target_reaching, tissue_manipulation, bleeding, depth_change"
)


def add_episode_arguments(p: argparse.ArgumentParser, duration_help: str, rate_help: str) -> None:
    """The flags `compare` and `track` share: problem, seed, duration, rates, limits."""
    p.add_argument("--problem", default="panda", help="problem TOML file or bundled name")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="scenario and perception seed")
    p.add_argument("--duration", type=positive_float, default=10.0, help=duration_help)
    p.add_argument("--camera-rate", type=positive_float, default=30.0, help=rate_help)
    p.add_argument(
        "--servo-bandwidth", type=positive_float, default=20.0, help="joint servo bandwidth [Hz]"
    )
    p.add_argument(
        "--position-limit",
        action="append",
        default=[],
        metavar="JOINT=LO,HI",
        help="override a joint's position limits [rad] (repeatable)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help=f"run more than {MAX_SIMULATED:g} s simulated per scenario",
    )


def add_perception_arguments(p: argparse.ArgumentParser) -> None:
    """The flags that choose what perceives the target in the loop (compare and track)."""
    g = p.add_argument_group("perception in the loop")
    g.add_argument(
        "--perception",
        choices=["oracle", "surglat"],
        default="oracle",
        help="oracle: the projected ground truth with noise; surglat: the model on rendered frames",
    )
    g.add_argument("--checkpoint", type=Path, default=None, help="SurgLAT checkpoint (surglat)")
    g.add_argument(
        "--depth",
        choices=["mono", "true", "none"],
        default=None,
        help="surglat's depth for D in scenarios that regulate depth (depth_change): "
        "simulated monocular relative depth with perception's temporal depth reference "
        "(default; D from the looming of the attended surface against the first frame), "
        "the render's metric depth (the upper bound; also back-projects the target), or "
        "none (no axial regulation)",
    )
    g.add_argument(
        "--depth-weights", type=Path, default=None, help="local Depth Anything folder (surglat)"
    )
    g.add_argument(
        "--render-size",
        type=render_size,
        default=None,
        metavar="WxH",
        help="render the frames smaller (intrinsics scaled); default the problem camera's size",
    )
    g.add_argument(
        "--perception-latency-ms",
        type=nonnegative_float,
        default=None,
        help="a fixed perception latency [ms] instead of the measured one",
    )


def check_perception_arguments(args: argparse.Namespace) -> None:
    """Refuse flags that make no sense together (e.g. --perception oracle --checkpoint X)."""
    learned = ("--checkpoint", "--depth", "--depth-weights", "--render-size")
    learned += ("--perception-latency-ms",)
    given = [f for f in learned if getattr(args, f.lstrip("-").replace("-", "_")) is not None]
    if args.perception == "oracle" and given:
        raise InvalidValue(f"{', '.join(given)} apply to --perception surglat, not oracle")
    if args.depth is not None and args.depth_weights is not None:
        raise InvalidValue("--depth and --depth-weights exclude each other")
    if args.depth_weights is not None and not args.depth_weights.is_dir():
        raise InvalidValue(f"--depth-weights {str(args.depth_weights)!r} is not a folder")


def learned_perception_options(args: argparse.Namespace) -> dict[str, object]:
    """The `rcmctl.sim.learned.LearnedPerception` options the flags set. Also puts torch
    on one thread: the loop's measured perception time is then one core's, not a share of
    the cores the simulation uses too."""
    import torch

    torch.set_num_threads(1)
    return {
        "depth": "model" if args.depth_weights is not None else (args.depth or "mono"),
        "depth_weights": args.depth_weights,
        "render_size": args.render_size,
        "latency_ms": args.perception_latency_ms,
        "seed": int(args.seed),
    }


def _perception_flags(args: argparse.Namespace) -> list[str]:
    """The perception flags as typed, for the command recorded in the summary."""
    if args.perception == "oracle":
        return []
    out = ["--perception surglat"]
    if args.checkpoint is not None:
        out.append(f"--checkpoint {args.checkpoint}")
    if args.depth is not None:
        out.append(f"--depth {args.depth}")
    if args.depth_weights is not None:
        out.append(f"--depth-weights {args.depth_weights}")
    if args.render_size is not None:
        out.append(f"--render-size {args.render_size[0]}x{args.render_size[1]}")
    if args.perception_latency_ms is not None:
        out.append(f"--perception-latency-ms {args.perception_latency_ms:g}")
    return out


MAX_SIMULATED = 600.0  # [s] simulated per scenario beyond which --force is needed
WALL_PER_SIMULATED = 0.7  # [s] wall time per simulated second and method (docs/cli.md)


def load_episode_problem(args: argparse.Namespace, methods: int) -> Problem:
    """The problem with the --position-limit overrides, refused if a run cannot start from
    it (q0 outside the joint limits, the shaft not through the trocar or outside the
    insertion range: `Problem.check_closed_loop_start`) or would be longer than the cap
    without --force."""
    from rcmctl.control.controller import ControllerConfig
    from rcmctl.problem import Problem
    from rcmctl.sim.compare import with_position_limits

    if args.duration > MAX_SIMULATED and not args.force:
        raise InvalidValue(
            f"--duration {args.duration:g} s is more than {MAX_SIMULATED:g} s per scenario "
            f"(about {args.duration * WALL_PER_SIMULATED * methods / 60:.0f} min of wall time "
            "per scenario here); pass --force to run it anyway"
        )
    problem = with_position_limits(Problem.load(args.problem), args.position_limit)
    cause = " with --position-limit " + " ".join(args.position_limit) if args.position_limit else ""
    problem.check_closed_loop_start(problem.kinematics(), ControllerConfig(), cause)
    return problem


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="all", help=f"'all' or comma-separated: {SCENARIO_NAMES}")
    p.add_argument("--methods", default="pinv,hqp,placo", help="comma-separated: pinv, hqp, placo")
    add_episode_arguments(p, "seconds per scenario", "camera frames per second")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument(
        "--pixel-std", type=nonnegative_float, default=1.5, help="oracle pixel noise std [px]"
    )
    p.add_argument(
        "--dropout-rate",
        type=float_in(0.0, 1.0),
        default=0.02,
        help="oracle: P(a dropout burst starts)",
    )
    p.add_argument(
        "--dropout-length",
        type=positive_float,
        default=3.0,
        help="oracle: mean burst length [frames]",
    )
    p.add_argument(
        "--latency-frames", type=int_at_least(0), default=0, help="oracle latency [frames]"
    )
    add_perception_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Entry point of `rcmctl compare`."""
    from rcmctl.sim.compare import (
        CompareSettings,
        parse_methods,
        parse_scenarios,
        run_compare,
        summary_table,
    )
    from rcmctl.sim.oracle import OracleConfig
    from rcmctl.sim.scene import SceneConfig, ServoConfig

    check_perception_arguments(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InvalidValue(f"--out {args.out!r} is an existing file; expected a folder")
    check_writable("--out", out / "summary.json")
    scenarios, methods = parse_scenarios(args.scenario), parse_methods(args.methods)
    problem = load_episode_problem(args, len(methods))
    settings = CompareSettings(
        scenarios=scenarios,
        methods=methods,
        seed=int(args.seed),
        duration=float(args.duration),
        camera_rate=float(args.camera_rate),
        oracle=OracleConfig(
            pixel_std=args.pixel_std,
            dropout_rate=args.dropout_rate,
            dropout_length=args.dropout_length,
            latency_frames=args.latency_frames,
        ),
        scene=SceneConfig(servo=ServoConfig(bandwidth_hz=args.servo_bandwidth)),
        perception=args.perception,
        learned=(
            {"checkpoint": args.checkpoint, **learned_perception_options(args)}
            if args.perception == "surglat"
            else {}
        ),
    )
    command = " ".join(
        [
            "rcmctl compare",
            f"--problem {args.problem}",
            f"--scenario {args.scenario}",
            f"--methods {args.methods}",
            f"--seed {args.seed}",
            f"--duration {args.duration:g}",
            f"--camera-rate {args.camera_rate:g}",
            *(f"--position-limit {x}" for x in args.position_limit),
            f"--pixel-std {args.pixel_std:g}",
            f"--dropout-rate {args.dropout_rate:g}",
            f"--dropout-length {args.dropout_length:g}",
            f"--latency-frames {args.latency_frames}",
            f"--servo-bandwidth {args.servo_bandwidth:g}",
            *_perception_flags(args),
            f"--out {args.out}",
        ]
    )
    with Progress(len(scenarios) * len(methods), "compare runs") as bar:
        summary = run_compare(
            problem, settings, args.out, progress=lambda line: bar.update(1, line), command=command
        )
    print(summary_table(summary), end="")
    print(f"wrote {Path(args.out) / 'summary.json'} and {len(summary['plots'])} plots")
    return 0
