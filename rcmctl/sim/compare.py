"""`rcmctl compare`: pseudo-inverse vs HQP vs PlaCo on identical closed-loop scenarios.

Every method runs in the same MuJoCo scene (rcmctl.sim), through the same
scenario (same seed: same instrument motion, occlusions and bleeding) and the
same oracle perception (same seed: same noise and dropouts per frame). The
output directory receives

    summary.json, summary.md       per scenario and method: the metrics of
                                   `rcmctl.sim.metrics.episode_summary`
    errors_<scenario>.png          RCM / centering error and IoU over time
    joints_<scenario>.png          joint positions against the limits
    tick_times.png                 histogram of the controller's tick time
    trajectories/<scenario>__<method>.npz   the episode logs (`EpisodeLog`)

The metrics are computed from the logged trajectories only, so anyone can
recompute them from the .npz files (RCM error from the joint logs through
`RcmKinematics`).
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rcmctl._io import staged_folder, write_text_atomic
from rcmctl._json import dumps
from rcmctl.control.safety import stop_command
from rcmctl.errors import SimError
from rcmctl.problem import Problem
from rcmctl.sim.log import EpisodeLog
from rcmctl.sim.metrics import episode_summary
from rcmctl.sim.oracle import OracleConfig, OraclePerception
from rcmctl.sim.runner import ClosedLoopMethod, run_episode
from rcmctl.sim.scenarios import SCENARIOS, make_scenario
from rcmctl.sim.scene import Scene, SceneConfig

METHODS = ("pinv", "hqp", "placo")

# (key in episode_summary, column header, format)
COLUMNS = (
    ("rcm_mean_mm", "RCM mean [mm]", "{:.4f}"),
    ("rcm_max_mm", "RCM max [mm]", "{:.4f}"),
    ("center_mean_px", "center mean [px]", "{:.1f}"),
    ("center_final_px", "center final [px]", "{:.1f}"),
    ("iou_mean", "IoU", "{:.3f}"),
    ("smoothness_mm", "smooth. [mm]", "{:.4f}"),
    ("limit_violations", "limit viol. [ticks]", "{:d}"),
    ("limit_excess_mrad", "limit excess [mrad]", "{:.2f}"),
    ("min_distance_mm", "min dist [mm]", "{:.1f}"),
    ("tick_median_us", "tick median [us]", "{:.0f}"),
    ("tick_p99_us", "tick p99 [us]", "{:.0f}"),
    ("stopped_ticks", "stops [ticks]", "{:d}"),
)


class PeerMethod:
    """A peer solver driven through the controller's references.

    The controller turns each target into references (`track`, camera rate) and
    shapes them per tick inside its `step`, which is the only public way to advance
    them; its command is discarded and the peer solves `step(q, lam, references)`
    for the same tick. The peer's own `diagnostics.step_time` is its tick time
    (the summary's tick columns); the loop's wall time (`loop_median_us`) also
    contains the reference controller's step.

    If the peer raises (e.g. PlaCo reporting an infeasible QP), the tick and every later
    one is a stop holding the measured state (`rcmctl.control.safety.stop_command`, the
    controller's own stop), with the peer's message as the reason, so that a comparison
    records the failure instead of aborting.
    """

    def __init__(self, controller: Any, peer: Any):
        self.controller = controller
        self.peer = peer
        self.failure: str | None = None

    def track(self, target: Any, q: Any, lam: float) -> object:
        return self.controller.track(target, q, lam)

    def step(self, q: Any, lam: float) -> Any:
        t0 = time.perf_counter()
        if self.failure is None:
            self.controller.step(q, lam)
            try:
                return self.peer.step(q, lam, self.controller.references)
            except (RuntimeError, ValueError) as exc:
                self.failure = f"peer {type(self.peer).__name__} failed: {exc}"
        kin = self.controller.kinematics
        q_arr = kin.robot.check_q(q)
        refs = self.controller.references
        return stop_command(
            q_arr,
            float(lam),
            kin.robot.nv,
            mode=self.controller.mode,
            reason=str(self.failure),
            rcm_error=kin.rcm_error_norm(q_arr, lam, self.controller.p_trocar),
            step_time=time.perf_counter() - t0,
            lambda_target=float(lam) if refs is None else refs.lambda_ref,
        )


def make_method(name: str, problem: Problem, dt: float) -> ClosedLoopMethod:
    """The closed-loop method `name` ("pinv", "hqp" or "placo") for `problem`."""
    if name not in METHODS:
        raise SimError(f"unknown method {name!r}; expected one of {list(METHODS)}")
    from rcmctl.control.controller import LaparoscopeController

    if name in ("pinv", "hqp"):
        return LaparoscopeController.from_problem(problem, hierarchy=name, dt=dt)
    try:
        from rcmctl.peers.placo_rcm import PlacoRcmSolver
    except ImportError as exc:
        raise SimError(
            f"method 'placo' needs PlaCo: pip install 'rcmctl[compare]' ({exc})"
        ) from exc
    # the controller only provides the references (R_des, lambda_target, posture); pinv is
    # the cheaper of the two to run alongside
    ctrl = LaparoscopeController.from_problem(problem, hierarchy="pinv", dt=dt)
    peer = PlacoRcmSolver(
        ctrl.kinematics, ctrl.p_trocar, dt, (problem.lambda_min, problem.lambda_max)
    )
    return PeerMethod(ctrl, peer)


@dataclass(frozen=True)
class CompareSettings:
    scenarios: tuple[str, ...]
    methods: tuple[str, ...] = METHODS
    seed: int = 0
    duration: float = 10.0  # [s] per scenario
    camera_rate: float = 30.0  # [Hz]
    oracle: OracleConfig = field(default_factory=OracleConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    # "oracle", or "surglat": the model on rendered frames (rcmctl.sim.learned); for
    # surglat, `learned` holds build_learned_perception's checkpoint and options
    perception: str = "oracle"
    learned: dict[str, Any] = field(default_factory=dict)


def parse_scenarios(spec: str) -> tuple[str, ...]:
    """'all' or a comma-separated list of scenario names."""
    if spec == "all":
        return tuple(SCENARIOS)
    names = tuple(s.strip() for s in spec.split(",") if s.strip())
    for n in names:
        if n not in SCENARIOS:
            raise SimError(f"unknown scenario {n!r}; expected 'all' or some of {list(SCENARIOS)}")
    if not names:
        raise SimError(f"no scenario in {spec!r}; expected 'all' or some of {list(SCENARIOS)}")
    return names


def parse_methods(spec: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in spec.split(",") if s.strip())
    bad = [n for n in names if n not in METHODS]
    if bad or not names:
        raise SimError(f"unknown methods {bad or spec!r}; expected some of {list(METHODS)}")
    return names


def _code_version() -> str:
    """rcmctl's version and, in a git checkout, the commit (provenance of the numbers)."""
    from rcmctl import __version__

    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return __version__
    return f"{__version__} ({out.stdout.strip()})"


def with_position_limits(problem: Problem, overrides: Sequence[str]) -> Problem:
    """`problem` with joint position limits overridden by "JOINT=LOWER,UPPER" strings [rad].

    Lets a lab see how each method treats a limit it would hit (e.g. a joint restricted
    around q0); the overrides reach the controllers through `Problem.robot()`.
    """
    if not overrides:
        return problem
    limits = dict(problem.robot_spec.get("position_limits", {}))
    for item in overrides:
        joint, sep, values = item.partition("=")
        parts = values.split(",")
        try:
            lo, hi = (float(x) for x in parts) if len(parts) == 2 else (np.nan, np.nan)
        except ValueError:
            lo, hi = np.nan, np.nan
        if not sep or not joint or not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise SimError(
                f"--position-limit {item!r}: expected JOINT=LOWER,UPPER with finite "
                "LOWER < UPPER [rad], e.g. panda_joint7=-2.9,1.25"
            )
        limits[joint.strip()] = [lo, hi]
    out = replace(problem, robot_spec={**problem.robot_spec, "position_limits": limits})
    out.robot()  # unknown joints raise JointNotFound (listing the joints) here
    return out


def run_compare(
    problem: Problem,
    settings: CompareSettings,
    out_dir: str | Path,
    *,
    progress: Callable[[str], None] | None = None,
    command: str = "",
) -> dict[str, Any]:
    """Run every (scenario, method) pair, write all outputs to `out_dir`; return the summary.

    The outputs are written to a temporary folder and moved into `out_dir` only once the
    whole run succeeded (`rcmctl._io.staged_folder`): a run that fails (an error, Ctrl-C)
    leaves an existing `out_dir` exactly as it was and creates no new one, so summary.json
    never describes other trajectories than those beside it."""
    with staged_folder(out_dir, "--out") as staging:
        return _run_compare_into(staging, problem, settings, progress, command)


def _run_compare_into(
    out: Path,
    problem: Problem,
    settings: CompareSettings,
    progress: Callable[[str], None] | None,
    command: str,
) -> dict[str, Any]:
    from rcmctl.sim.plots import plot_depth, plot_errors, plot_joints, plot_tick_times

    say = progress or (lambda _msg: None)
    scene = Scene(problem, settings.scene)
    dt = float(scene.model.opt.timestep)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    files: dict[str, dict[str, str]] = {}
    per_method: dict[str, list[EpisodeLog]] = {m: [] for m in settings.methods}
    plots: list[str] = []
    for sc_name in settings.scenarios:
        scenario = make_scenario(
            sc_name, scene.anatomy, seed=settings.seed, duration=settings.duration
        )
        logs: dict[str, EpisodeLog] = {}
        depth_traces: dict[str, np.ndarray] = {}
        for m in settings.methods:
            method = make_method(m, problem, dt)
            learned, factory = None, None
            if settings.perception == "surglat":
                from rcmctl.sim.learned import DelayedTracking, build_learned_perception

                options = dict(settings.learned)
                learned = build_learned_perception(
                    scene, options.pop("checkpoint", None), **options
                )
                perception: Any = learned
                factory = learned.target_factory()
                method = DelayedTracking(method, dt)
            else:
                perception = OraclePerception(
                    scene.intrinsics,
                    settings.oracle,
                    seed=settings.seed,
                    working_distance=scene.config.working_distance,
                )
            t0 = time.perf_counter()
            try:
                log = run_episode(
                    scene,
                    scenario,
                    method,
                    perception,
                    method_name=m,
                    camera_rate=settings.camera_rate,
                    target_factory=factory,
                )
            finally:
                if learned is not None:
                    learned.close()
            wall = time.perf_counter() - t0
            rel = f"trajectories/{sc_name}__{m}.npz"
            log.save(out / rel)
            summary = episode_summary(log, scene.kin)
            summary["wall_s"] = wall
            summary["stop_reasons"] = log.stop_reasons[:5]
            # camera-to-target distance along the optical axis relative to its start
            ratio = log.depth_gt / log.depth_gt[0] if len(log.depth_gt) else np.array([])
            ratio = ratio[np.isfinite(ratio)]
            summary["distance_ratio_min"] = float(ratio.min()) if ratio.size else math.nan
            summary["distance_ratio_max"] = float(ratio.max()) if ratio.size else math.nan
            if learned is not None:
                summary.update(learned.summary())
                depth_traces[m] = np.asarray(learned.depth_trace, dtype=float).reshape(-1, 5)
            results.setdefault(sc_name, {})[m] = summary
            files.setdefault(sc_name, {})[m] = rel
            logs[m] = log
            per_method[m].append(log)
            say(
                f"{sc_name:<22s} {m:<6s} RCM max {summary['rcm_max_mm']:.3f} mm, "
                f"center final {summary['center_final_px']:.1f} px, "
                f"IoU {summary['iou_mean']:.3f}, tick median {summary['tick_median_us']:.0f} us "
                f"({wall:.1f} s)"
            )
        title = f"{problem.name}: {sc_name} (seed {settings.seed})"
        plots.append(plot_errors(logs, scene.kin, out / f"errors_{sc_name}.png", title).name)
        plots.append(plot_joints(logs, scene.kin, out / f"joints_{sc_name}.png", title).name)
        if any(len(tr) for tr in depth_traces.values()):  # learned perception with depth
            length = scene.kin.scope.length
            depth_png = out / f"depth_{sc_name}.png"
            plots.append(plot_depth(logs, depth_traces, length, depth_png, title).name)
    plots.append(
        plot_tick_times(per_method, out / "tick_times.png", f"{problem.name}: tick times").name
    )
    summary_all = {
        "command": command,
        "problem": str(problem.source) if problem.source else problem.name,
        "problem_name": problem.name,
        "seed": settings.seed,
        "duration_s": settings.duration,
        "camera_rate_hz": settings.camera_rate,
        "dt_s": dt,
        "oracle": vars(settings.oracle),
        "perception": settings.perception,
        "learned": {k: str(v) if isinstance(v, Path) else v for k, v in settings.learned.items()},
        "servo": vars(settings.scene.servo),
        "scenarios": list(settings.scenarios),
        "methods": list(settings.methods),
        "code": _code_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, python "
        f"{platform.python_version()}",
        "results": results,
        "trajectories": files,
        "plots": plots,
    }
    write_text_atomic(out / "summary.json", dumps(summary_all) + "\n", "--out")
    write_text_atomic(out / "summary.md", summary_markdown(summary_all), "--out")
    return summary_all


def _fmt(value: Any, fmt: str) -> str:
    if isinstance(value, float) and value != value:  # NaN
        return "n/a"
    return fmt.format(value)


PERCEPTION_COLUMNS = (
    ("perception_ms_median", "perception median [ms]", "{:.1f}"),
    ("perception_ms_p99", "perception p99 [ms]", "{:.1f}"),
    ("frames_dropped", "frames dropped", "{:d}"),
)


def summary_table(summary: dict[str, Any]) -> str:
    """The Markdown table of a compare summary (one row per scenario and method); with
    learned perception, also its time per frame and the frames it dropped."""
    columns = COLUMNS + (PERCEPTION_COLUMNS if summary.get("perception") == "surglat" else ())
    head = "| scenario | method | " + " | ".join(c[1] for c in columns) + " |"
    sep = "|---|---|" + "---:|" * len(columns)
    rows = [head, sep]
    for sc, per in summary["results"].items():
        for m, r in per.items():
            cells = " | ".join(_fmt(r[k], f) for k, _, f in columns)
            rows.append(f"| {sc} | {m} | {cells} |")
    return "\n".join(rows) + "\n"


def _oracle_text(o: dict[str, Any]) -> str:
    return (
        f"pixel noise {o['pixel_std']:g} px, dropout bursts starting with probability "
        f"{o['dropout_rate']:g} per frame and lasting {o['dropout_length']:g} frames on "
        f"average, latency {o['latency_frames']} frames, relative depth noise {o['depth_std']:g}"
    )


def _perception_text(summary: dict[str, Any]) -> str:
    if summary.get("perception") != "surglat":
        return f"oracle, {_oracle_text(summary['oracle'])}"
    opts = summary.get("learned", {})
    latency = opts.get("latency_ms")
    return (
        f"SurgLAT on rendered frames (checkpoint {opts.get('checkpoint') or 'the simulator one'}, "
        f"depth {opts.get('depth', 'none')}, latency "
        f"{'measured' if latency is None else f'{latency:g} ms'})"
    )


def summary_markdown(summary: dict[str, Any]) -> str:
    lines = [
        f"# rcmctl compare: {summary['problem_name']}",
        "",
        f"Command: `{summary['command']}`" if summary["command"] else "",
        "",
        f"Problem `{summary['problem']}`, seed {summary['seed']}, "
        f"{summary['duration_s']:g} s per scenario, physics and control at "
        f"{1.0 / summary['dt_s']:.0f} Hz, camera {summary['camera_rate_hz']:g} Hz; "
        f"perception {_perception_text(summary)}; joint servos "
        f"{summary['servo']['bandwidth_hz']:g} Hz, damping ratio "
        f"{summary['servo']['damping_ratio']:g}; rcmctl {summary['code']}; "
        f"{summary['machine']}.",
        "",
        "RCM error: ||p_trocar - p_rcm(q, lambda)|| from the measured joints and the "
        "controller's lambda. Centering error and center-reference IoU (ROI box of 1/3 of "
        "the image) of the ground-truth target at camera frames. Smoothness: mean "
        "||p_{t+1} - 2 p_t + p_{t-1}|| of the camera position at camera frames. Limit "
        "violations: control ticks with a measured joint more than 0.1 mrad beyond its "
        "position limits; limit excess: the largest such excursion. Min dist: "
        "robot links (scope excluded) to the obstacles. Tick: the method's own time for one "
        "control step (diagnostics.step_time: state update + tasks + limits + solve).",
        "",
        summary_table(summary),
        "Plots: " + ", ".join(f"[{p}]({p})" for p in summary["plots"]),
        "",
    ]
    return "\n".join(lines)
