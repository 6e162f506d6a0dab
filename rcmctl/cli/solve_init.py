"""`rcmctl solve-init`: the initial-configuration optimization from a problem file or a URDF."""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rcmctl._json import dumps, finite
from rcmctl.cli._types import finite_float, int_at_least, nonnegative_float, positive_float
from rcmctl.errors import InvalidValue, ProblemError

if TYPE_CHECKING:
    from rcmctl.initconf import InitConfig, InitResult
    from rcmctl.kinematics.robot import Robot
    from rcmctl.problem import Problem

DEFAULT_INSERTION = 0.10  # [m] trocar placed this far from the tip when --trocar is omitted


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_argument_group("problem source (one of)")
    src.add_argument("--problem", help="problem TOML file or bundled name (e.g. panda)")
    src.add_argument("--urdf", help="URDF path (or a bundled robot name); flags below fill in")
    over = p.add_argument_group("setup (override the problem file)")
    over.add_argument(
        "--package-dir",
        action="append",
        default=None,
        metavar="DIR",
        help="folder for package:// URIs (repeatable)",
    )
    over.add_argument(
        "--locked-joint",
        action="append",
        default=None,
        metavar="JOINT",
        help="joint to lock, e.g. a gripper finger (repeatable)",
    )
    over.add_argument("--mount-frame", help="frame the scope is clamped to")
    over.add_argument("--scope-length", type=positive_float, help="shaft length [m] (default 0.35)")
    over.add_argument("--scope-angle", type=finite_float, help="viewing angle of the optics [deg]")
    over.add_argument(
        "--trocar",
        type=finite_float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="trocar position in the base frame [m]; default with --urdf: on the "
        f"shaft at q0, {DEFAULT_INSERTION} m from the tip",
    )
    over.add_argument(
        "--q0",
        type=finite_float,
        nargs="+",
        metavar="Q",
        help="initial joint values, one per joint [rad or m]; default with --urdf: "
        "the middle of the joint ranges",
    )
    opt = p.add_argument_group("search")
    opt.add_argument(
        "--grid", type=int_at_least(1), help="seeds per null-space direction (default 9)"
    )
    opt.add_argument(
        "--radius", type=positive_float, help="seed range r: alpha, beta in [-r, r] (default 2)"
    )
    opt.add_argument(
        "--w-kappa", type=nonnegative_float, help="weight of kappa in the score (default 0.05)"
    )
    opt.add_argument(
        "--w-m", type=nonnegative_float, help="weight of the joint margin (default 1.0)"
    )
    opt.add_argument(
        "--force", action="store_true", help=f"run a grid of more than {MAX_SEEDS} seeds"
    )
    out = p.add_argument_group("output")
    out.add_argument("--json", type=Path, metavar="FILE", help="write the full result as JSON")
    out.add_argument(
        "--plot",
        type=Path,
        metavar="FILE.png",
        help="draw the null-space search landscape (needs matplotlib)",
    )


def problem_from_args(args: argparse.Namespace) -> Problem:
    """A validated Problem from --problem and/or --urdf plus the override flags."""
    from rcmctl.problem import Problem, read_problem_file

    if (args.problem is None) == (args.urdf is None):
        raise ProblemError("give exactly one of --problem FILE or --urdf PATH")
    if args.problem is not None:
        data, source = read_problem_file(args.problem)
        data = copy.deepcopy(data)
    else:
        data, source = {"name": Path(args.urdf).stem, "robot": {}}, None
        data["robot"]["name" if Path(args.urdf).suffix == "" else "urdf"] = (
            args.urdf if Path(args.urdf).suffix == "" else str(Path(args.urdf).resolve())
        )
    robot = data.setdefault("robot", {})
    if args.urdf is not None and args.problem is not None:
        robot.pop("name", None)
        robot["urdf"] = str(Path(args.urdf).resolve())
    if args.package_dir:
        robot["package_dirs"] = [str(Path(d).resolve()) for d in args.package_dir]
    if args.locked_joint:
        robot["locked_joints"] = list(args.locked_joint)
    scope = data.setdefault("scope", {})
    if args.mount_frame:
        scope["mount_frame"] = args.mount_frame
    if args.scope_length is not None:
        scope["length"] = args.scope_length
    scope.setdefault("length", 0.35)
    if args.scope_angle is not None:
        scope["angle_deg"] = args.scope_angle
    if args.q0 is not None:
        data.setdefault("initial", {})["q0"] = list(args.q0)
    if args.trocar is not None:
        data.setdefault("trocar", {})["position"] = list(args.trocar)
    search = data.setdefault("initconf", {})
    if args.grid is not None:
        search["grid"] = args.grid
    if args.radius is not None:
        search["radius"] = args.radius
    weights = data.setdefault("weights", {})
    if args.w_kappa is not None:
        weights["w_kappa"] = args.w_kappa
    if args.w_m is not None:
        weights["w_m"] = args.w_m
    overrides = {
        key: flag
        for key, flag, value in (
            ("scope.length", "--scope-length", args.scope_length),
            ("scope.angle_deg", "--scope-angle", args.scope_angle),
            ("scope.mount_frame", "--mount-frame", args.mount_frame),
            ("initial.q0", "--q0", args.q0),
            ("trocar.position", "--trocar", args.trocar),
            ("initconf.grid", "--grid", args.grid),
            ("initconf.radius", "--radius", args.radius),
            ("weights.w_kappa", "--w-kappa", args.w_kappa),
            ("weights.w_m", "--w-m", args.w_m),
            ("robot.locked_joints", "--locked-joint", args.locked_joint),
        )
        if value is not None
    }
    try:
        if "initial" not in data or "position" not in data.get("trocar", {}):
            _fill_defaults(data, source)
        problem = Problem.from_dict(data, source=source)
        problem.kinematics()  # q0's length against the robot
    except ProblemError as exc:
        raise _blame_flags(exc, overrides, source) from exc
    return problem


def _blame_flags(exc: ProblemError, overrides: dict[str, str], source: Path | None) -> Exception:
    """The error re-worded to name the command-line flag when a flag set the bad value."""
    msg = str(exc)
    for key, flag in overrides.items():
        if key in msg:
            if source is not None:
                msg = msg.replace(f"{source}: ", "")
            return ProblemError(f"{msg.replace(key, flag, 1)} ({flag} sets the problem's {key})")
    return exc


def _fill_defaults(data: dict[str, Any], source: Path | None = None) -> None:
    """q0 = middle of the joint ranges, trocar on the shaft near the tip (--urdf only).

    The robot and scope are built by `Problem` itself (offsets and limit overrides
    included), from the data with provisional q0 and trocar values.
    """
    from rcmctl.kinematics.rcm import RcmKinematics
    from rcmctl.problem import Problem, check_q0_length

    provisional = copy.deepcopy(data)
    provisional.setdefault("initial", {}).setdefault("q0", [0.0])
    provisional.setdefault("trocar", {}).setdefault("position", [0.0, 0.0, 0.0])
    problem = Problem.from_dict(provisional, source=source)  # errors name the file
    robot = problem.robot()
    kin = RcmKinematics(robot, problem.scope(robot))
    initial = data.setdefault("initial", {})
    initial.setdefault("q0", robot.angles(robot.neutral()).tolist())
    check_q0_length(initial["q0"], robot, source)  # (`_blame_flags` names --q0 if it set q0)
    if "position" not in data.setdefault("trocar", {}):
        lam = 1.0 - DEFAULT_INSERTION / kin.scope.length
        data["trocar"]["position"] = kin.p_rcm(robot.configuration(initial["q0"]), lam).tolist()


def config_from_problem(problem: Problem) -> InitConfig:
    from rcmctl.initconf import InitConfig

    return InitConfig(
        w_kappa=problem.weights["w_kappa"],
        w_m=problem.weights["w_m"],
        grid=int(problem.initconf["grid"]),
        radius=float(problem.initconf["radius"]),
        sigma_tol=float(problem.initconf["sigma_tol"]),
    )


def format_result(problem: Problem, result: InitResult, robot: Robot) -> str:
    cols = [("q0", result.q0), ("best seed", result.best_seed), ("q*", result.q_star)]
    rows = [
        ("rotation score", "score"),
        ("sigma_min+", "sigma_min"),
        ("kappa", "kappa"),
        ("joint-limit margin", "margin"),
        ("||e_ini||", "e_ini"),
    ]
    w = result.config
    lines = [
        f"solve-init: {problem.name}  (score = sigma_min+ - {w.w_kappa:g} kappa + {w.w_m:g} m)",
        "",
        f"{'':<20s}" + "".join(f"{name:>14s}" for name, _ in cols),
    ]
    for label, key in rows:
        fmt = "{:>14.3e}" if key == "e_ini" else "{:>14.4f}"
        lines.append(
            f"{label:<20s}" + "".join(fmt.format(getattr(c.metrics, key)) for _, c in cols)
        )
    lines += ["", f"{'joint':<22s}{'lower':>9s}{'upper':>9s}{'q0':>10s}{'q*':>10s}"]
    for i, name in enumerate(result.joint_names):
        lines.append(
            f"{name:<22s}{robot.lower[i]:>9.3f}{robot.upper[i]:>9.3f}"
            f"{result.q0.angles[i]:>10.4f}{result.q_star.angles[i]:>10.4f}"
        )
    t = result.timings
    lines += [
        "",
        f"lambda at trocar    {result.lambda_trocar:.4f} (insertion depth "
        f"{result.insertion_depth * 1e3:.1f} mm)",
        f"seeds               {result.seeds_total} on a {len(result.grid_alpha)} x "
        f"{len(result.grid_beta)} grid, r = {w.radius:g}; {result.seeds_failed} failed to project",
        f"IPOPT               {result.solver_status}, {result.iterations} iterations; "
        + (
            "q* from IPOPT"
            if result.used == "ipopt"
            else "q* is the best projected seed ("
            + ("IPOPT failed" if not result.solver_success else "IPOPT did not improve on it")
            + ")"
        ),
        "time [ms]           " + ", ".join(f"{k} {v * 1e3:.1f}" for k, v in t.items()),
    ]
    return "\n".join(lines)


def result_json(problem: Problem, result: InitResult) -> dict[str, Any]:
    return finite(
        {
            "problem": problem.name,
            "source": str(problem.source) if problem.source else None,
            "robot": problem.robot_spec.get("name") or problem.robot_spec.get("urdf"),
            "p_trocar": list(problem.p_trocar),
            "scope": {k: v for k, v in problem.scope_spec.items()},
            **result.to_dict(),
        }
    )


def plot_landscape(result: InitResult, path: Path) -> None:
    """Score over the (alpha, beta) seed grid with q0, the best seed and q* marked."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - matplotlib ships with the sim extra
        raise InvalidValue("--plot needs matplotlib: pip install 'rcmctl[sim]'") from exc
    scores = np.array([[np.nan if s is None else s for s in row] for row in result.grid_score])
    fig, ax = plt.subplots(figsize=(6.0, 4.8), dpi=120)
    a = np.asarray(result.grid_alpha)
    if len(result.grid_beta) > 1:
        b = np.asarray(result.grid_beta)
        mesh = ax.pcolormesh(a, b, scores, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label="rotation score of the projected seed")
        ax.set_ylabel(r"$\beta$ [rad]")
        marks = [
            ("q0", result.q0, "o", "white"),
            ("best seed", result.best_seed, "s", "orange"),
            ("q*", result.q_star, "*", "red"),
        ]
        for label, cand, marker, color in marks:
            ax.plot(
                cand.alpha,
                cand.beta,
                marker,
                color=color,
                ms=12 if marker == "*" else 8,
                mec="black",
                label=label,
            )
    else:
        ax.plot(a, scores[0], "-o", color="tab:blue", label="projected seeds")
        for label, cand, color in [
            ("q0", result.q0, "black"),
            ("best seed", result.best_seed, "orange"),
            ("q*", result.q_star, "red"),
        ]:
            ax.axvline(
                cand.alpha, color=color, ls="--", label=f"{label} ({cand.metrics.score:.3f})"
            )
        ax.set_ylabel("rotation score")
    ax.set_xlabel(r"$\alpha$ [rad]")
    ax.set_title("null-space search of the initial configuration")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format=path.suffix.lstrip(".").lower())
    plt.close(fig)


MAX_SEEDS = 10_000  # beyond this solve-init needs --force (about 5 s at 0.5 ms a seed)
SECONDS_PER_SEED = 5e-4  # [s] one seed's projection on this class of machine (bench solve-init)


def _seed_count(grid: int, nv: int) -> int:
    """Seeds of the null-space grid: grid x grid for nv >= 7, a 1-D grid for nv = 6."""
    return grid * grid if nv >= 7 else grid


def run(args: argparse.Namespace) -> int:
    from rcmctl._io import atomic_output, check_paths
    from rcmctl.initconf import solve_initial_configuration

    inputs = [("--urdf", Path(args.urdf) if args.urdf else None)]
    if args.problem is not None:
        from rcmctl.problem import resolve_problem_path

        inputs.append(("--problem", resolve_problem_path(args.problem)))
    check_paths([("--json", args.json), ("--plot", args.plot)], inputs)
    if args.plot is not None and args.plot.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise InvalidValue(f"--plot {str(args.plot)!r}: expected a .png, .pdf or .svg file name")
    problem = problem_from_args(args)
    kin = problem.kinematics()
    cfg = config_from_problem(problem)
    seeds = _seed_count(cfg.grid, kin.robot.nv)
    estimate = seeds * SECONDS_PER_SEED
    if seeds > MAX_SEEDS and not args.force:
        raise InvalidValue(
            f"--grid {cfg.grid}: {seeds} seeds (about {estimate:.0f} s), more than the cap of "
            f"{MAX_SEEDS}; pass --force to run it anyway"
        )
    outside = problem.q0_limit_violations(kin.robot)
    if outside:
        print(
            "rcmctl: warning: q0 is outside the joint limits (the margin is negative there): "
            + "; ".join(outside),
            file=sys.stderr,
        )
    problem.check_insertion(kin)
    if estimate > 1.0:
        print(f"solve-init: {seeds} seeds, about {estimate:.0f} s", file=sys.stderr)
    result = solve_initial_configuration(
        kin, problem.q0_configuration(kin.robot), problem.p_trocar, cfg
    )
    print(format_result(problem, result, kin.robot))
    # both outputs are made in temporary files and renamed only once both are complete: a
    # failing plot leaves an existing --json as it was (not one of this run beside an old plot)
    with contextlib.ExitStack() as outputs:
        if args.json is not None:
            with outputs.enter_context(atomic_output(args.json, "--json")).open("w") as f:
                f.write(dumps(result_json(problem, result)))
                f.flush()
                os.fsync(f.fileno())
        if args.plot is not None:
            plot_landscape(result, outputs.enter_context(atomic_output(args.plot, "--plot")))
    for path in (args.json, args.plot):
        if path is not None:
            print(f"wrote {path}")
    return 0
