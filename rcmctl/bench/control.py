"""`rcmctl bench control`: tick time of the hierarchies and of PlaCo, side by side.

Every method runs its own closed-loop tracking run (targets changing at camera rate,
alignment outside the timed region), and the runs advance in turn in one process, so
that all of them see the same machine load. Two schedules, each a fresh run:

- interleaved: every method one tick in turn. Between two ticks of a method the four
  others run, which evicts the caches it left; this costs PlaCo's C++ more than
  rcmctl's ticks (the interpreter and the numba kernels are shared by the four rcmctl
  controllers and stay warm), so it flatters rcmctl's ratios.
- blocked: BLOCK (50) ticks of a method in turn, as on a robot, where one controller
  runs every tick; each tick finds the caches its own loop left.

A tick, the unit the 1 ms budget (p99 < 1 ms at 1 kHz) applies to, is `step(q, lam)`
without its reference shaping: state update (FK + Jacobians), tasks, every limit (joint
position, joint and lambda velocity, insertion range, Coal collision distances to the
problem's obstacles) and the solve. PlaCo solves the equivalent RCM problem (hard
position task on a frame carried by a virtual prismatic joint along the shaft) fed with
the references an rcmctl hqp controller shapes for itself (Ruckig step,
`Diagnostics.reference_time`) in its own closed loop on the same targets, computed once
before the timed runs; the whole step (`Diagnostics.step_time`), references included, is
reported too. PlaCo's tick is what its authors' loop does (`PlacoRcmSolver.step`: the
state vector written in one array operation, the targets, `update_kinematics()` +
`solve(True)`, the state read back); its wall and CPU times stop before the adapter
builds its `Diagnostics`.

The report opens with one line on what PlaCo's problem lacks of rcmctl's limit rows and
what it holds (`placo_rows_line`, from the controllers' limits and the adapter's
`PlacoRcmSolver.limit_rows`): PlaCo is given no collision geometry, so its tick has no
Coal distance rows. The goals are judged only on a run whose every rcmctl method had both
free and limit-active ticks after the warm-up; a short run (1000 ticks on panda or xarm7
stays away from the limits) prints its goal lines as not judged.

Wall time is what a real-time loop sees; on a shared machine its p99 is dominated by
the scheduler (another process running for a few ms), so each line also gives the p99
of the thread's CPU time (`time.thread_time`), which excludes the time it was not
scheduled.
"""

from __future__ import annotations

import gc
import time

import numpy as np

from rcmctl.bench.timing import report
from rcmctl.control.controller import ControllerConfig, LaparoscopeController, Target
from rcmctl.errors import InvalidValue
from rcmctl.problem import Problem

CAMERA_PERIOD = 33  # ticks between camera frames (~30 Hz at 1 kHz)
PLACO = "PlaCo (hard RCM task)"


def _targets(intr, n: int, rng: np.random.Generator) -> list[tuple[float, float]]:
    """A slow random walk of target pixels within the central half of the image."""
    c = np.array([intr.cx, intr.cy])
    half = 0.25 * np.array([intr.width, intr.height])
    out, p = [], c.copy()
    for _ in range(n):
        p = np.clip(p + rng.normal(scale=6.0, size=2), c - half, c + half)
        out.append((float(p[0]), float(p[1])))
    return out


# the schedules: every method one tick in turn, or blocks of BLOCK ticks per method in turn
BLOCK = 50
SCHEDULES = {
    "interleaved (every method one tick in turn)": 1,
    f"blocked ({BLOCK} ticks per method in turn)": BLOCK,
}


def bench_control(problem: Problem, ticks: int, with_placo: bool = True) -> list[str]:
    """Run the comparison under both schedules (`SCHEDULES`); returns the report lines.

    A q0 no closed-loop run can start from is refused first (`ProblemError`, see
    `Problem.check_closed_loop_start`), before anything is built or timed."""
    kin = problem.kinematics()
    problem.check_closed_loop_start(kin, ControllerConfig())
    intr = problem.intrinsics()
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, np.asarray(problem.p_trocar)).lam
    pixels = _targets(intr, ticks // CAMERA_PERIOD + 1, np.random.default_rng(0))
    lines: list[str] = []
    if with_placo:  # untimed, before the timed runs: what PlaCo's problem holds and lacks
        rows_ctrl = LaparoscopeController.from_problem(problem, hierarchy="hqp", kinematics=kin)
        lines.append(placo_rows_line(rows_ctrl, _placo_peer(problem, kin)))
    refs = _placo_references(problem, kin, q0, lam0, pixels, ticks) if with_placo else None
    for title, block in SCHEDULES.items():
        lines.append(f"schedule: {title}")
        lines += _run(problem, kin, q0, lam0, pixels, refs, ticks, block)
    return lines


def check_bench_control(problem: Problem, with_placo: bool = True) -> None:
    """Refuse what `bench_control` would refuse before its first timed tick, without
    timing anything: a q0 no closed-loop run can start from (`ProblemError`) and, with
    PlaCo, a robot the PlaCo adapter cannot load (`InvalidValue`, e.g. a joint locked at a
    value other than 0). `rcmctl bench control` checks every problem of its list this way
    before it times the first."""
    kin = problem.kinematics()
    problem.check_closed_loop_start(kin, ControllerConfig())
    if with_placo:
        _placo_peer(problem, kin)


def _placo_peer(problem: Problem, kin):
    """The PlaCo peer of a timed run (and of the rows line: the same setup)."""
    from rcmctl.peers.placo_rcm import PlacoRcmSolver

    return PlacoRcmSolver(
        kin, problem.p_trocar, lambda_range=(problem.lambda_min, problem.lambda_max)
    )


def placo_rows_line(ctrl: LaparoscopeController, peer) -> str:
    """One line: the limit rows of rcmctl's problem (`ctrl.limits`, by `Limit.name`) that
    PlaCo's lacks, and those it holds, as the adapter reads them back from PlaCo
    (`PlacoRcmSolver.limit_rows`)."""
    placo = peer.limit_rows()
    ours = [lim.name for lim in ctrl.limits]
    lacks = [_rcmctl_rows(ctrl, lim, peer) for lim in ctrl.limits if lim.name not in placo]
    has = [placo[name] for name in ours if name in placo]
    has += [placo[name] for name in placo if name not in ours]  # none of rcmctl's
    joint = next((lim for lim in ctrl.limits if lim.name == "joint_position"), None)
    margin = getattr(joint, "margin", 0.0)
    if "joint_position" in placo and margin > 0:
        has[has.index(placo["joint_position"])] += f", without rcmctl's {margin:g} rad margin"
    lacked = "; ".join(lacks) if lacks else "none of rcmctl's limit rows"
    return f"PlaCo lacks: {lacked}; PlaCo has: {', '.join(has) or 'no limit rows'}"


def _rcmctl_rows(ctrl: LaparoscopeController, limit, peer) -> str:
    """rcmctl's rows of one limit, in words, for the rows PlaCo lacks."""
    if ctrl.collision is not None and limit is ctrl.collision:
        checker = ctrl.collision.checker
        return (
            f"collision distance rows (rcmctl's: {len(checker.geoms)} robot geometries x "
            f"{len(checker.obstacles)} obstacles, {', '.join(o.name for o in checker.obstacles)}, "
            f"d_safe {ctrl.collision.d_safe:g} m; PlaCo's model has "
            f"{peer.collision_geometries} collision geometries)"
        )
    return f"{limit.name} rows"


def _placo_references(problem, kin, q0, lam0, pixels, ticks: int) -> list:
    """The references PlaCo is given, tick by tick: those of an rcmctl hqp controller's
    own closed loop on the same targets (computed once, untimed, before the timed runs:
    PlaCo's loop then runs with nothing but PlaCo in it)."""
    ref_ctrl = LaparoscopeController.from_problem(problem, hierarchy="hqp", kinematics=kin)
    q, lam = q0.copy(), lam0
    out = []
    for i in range(ticks):
        if i % CAMERA_PERIOD == 0:
            ref_ctrl.track(Target(pixel=pixels[i // CAMERA_PERIOD], stamp=i * 1e-3), q, lam)
        cmd = ref_ctrl.step(q, lam)
        q, lam = cmd.q_next, cmd.lam_next
        if ref_ctrl.references is None:  # stopped before shaping any: nothing to give PlaCo
            raise InvalidValue(
                f"{problem.name}: the hqp reference controller stopped at tick {i} "
                f"({cmd.diagnostics.reason}) before shaping references for PlaCo"
            )
        out.append(ref_ctrl.references)
    return out


def _run(problem, kin, q0, lam0, pixels, refs, ticks: int, block: int) -> list[str]:
    """One timed run: fresh controllers and peer, every method's own closed loop advanced
    `block` ticks at a time, round-robin, until each has run `ticks` ticks."""
    variants = {
        "pinv 2 levels": ("pinv", False),
        "pinv 3 levels": ("pinv", True),
        "hqp 2 levels": ("hqp", False),
        "hqp 3 levels": ("hqp", True),
    }
    ctrls = {
        name: LaparoscopeController.from_problem(
            problem, hierarchy=h, config=ControllerConfig(track_posture=post), kinematics=kin
        )
        for name, (h, post) in variants.items()
    }
    names: list[str] = list(ctrls)
    peer = None
    if refs is not None:
        peer = _placo_peer(problem, kin)
        names.append(PLACO)
    times = {name: np.empty(ticks) for name in names}
    steps = {name: np.empty(ticks) for name in ctrls}
    if peer is not None:
        steps[PLACO] = times[PLACO]  # PlaCo is given its references
    cpu = {name: np.empty(ticks) for name in names}
    active = {name: np.zeros(ticks, dtype=bool) for name in ctrls}  # a limit row active
    rcm_max = dict.fromkeys(names, 0.0)
    gc_was_enabled = gc.isenabled()
    gc.disable()  # like timeit: a collection pause is not the solver's (run between blocks)
    try:
        states = {name: (q0.copy(), lam0) for name in names}
        for start in range(0, ticks, block):
            stop = min(start + block, ticks)
            for name in names:
                if name == PLACO:
                    _placo_block(peer, refs, states, times, cpu, rcm_max, start, stop)
                else:
                    _block(ctrls[name], name, pixels, states, times, steps, cpu, rcm_max,
                           active, start, stop)  # fmt: skip
                if block > 1:
                    gc.collect(0)  # young generation only, outside the timed region
            if block == 1 and start % CAMERA_PERIOD == CAMERA_PERIOD - 1:
                gc.collect(0)
    finally:
        if gc_was_enabled:
            gc.enable()
    return _lines(ctrls, times, steps, cpu, rcm_max, ticks, peer is not None, active)


def _block(ctrl, name, pixels, states, times, steps, cpu, rcm_max, active, start, stop):
    """Ticks start..stop of one rcmctl controller's closed loop (targets at camera rate)."""
    q, lam = states[name]
    t_tick, t_step, t_cpu, act = times[name], steps[name], cpu[name], active[name]
    for i in range(start, stop):
        if i % CAMERA_PERIOD == 0:
            ctrl.track(Target(pixel=pixels[i // CAMERA_PERIOD], stamp=i * 1e-3), q, lam)
        c0 = time.thread_time()
        cmd = ctrl.step(q, lam)
        t_cpu[i] = time.thread_time() - c0
        q, lam = cmd.q_next, cmd.lam_next
        d = cmd.diagnostics
        t_step[i] = d.step_time
        t_tick[i] = d.step_time - d.reference_time
        rcm_max[name] = max(rcm_max[name], d.rcm_error)
        act[i] = bool(d.active_limits)
    states[name] = (q, lam)


def _placo_block(peer, refs, states, times, cpu, rcm_max, start, stop):
    """Ticks start..stop of PlaCo's closed loop, given the reference controller's
    references of each tick."""
    q, lam = states[PLACO]
    for i in range(start, stop):
        try:
            pc = peer.step(q, lam, refs[i])
        except (RuntimeError, ValueError) as exc:  # e.g. QPError: Infeasible QP
            raise InvalidValue(
                f"PlaCo's solve failed at tick {i} ({exc}): with this problem's limits (its "
                "velocity and position limits, its insertion range) PlaCo's hard RCM task has "
                "no solution, so the methods cannot be timed side by side (rcmctl compare "
                "records such a failure as stops instead)"
            ) from exc
        cpu[PLACO][i] = peer.last_cpu_time  # the timed part only, like step_time
        q, lam = pc.q_next, pc.lam_next
        times[PLACO][i] = pc.diagnostics.step_time
        rcm_max[PLACO] = max(rcm_max[PLACO], pc.diagnostics.rcm_error)
    states[PLACO] = (q, lam)


# goals: tick median / lean PlaCo's median, and the whole step's p99 [s]
RATIO_GOALS = {"pinv 2 levels": 0.5, "hqp 3 levels": 1.5}
WHOLE_STEP_P99_GOAL = 3e-4


def _lines(ctrls, times, steps, cpu, rcm_max, ticks: int, with_placo: bool, active) -> list[str]:
    warm = min(200, ticks // 10)
    lines = []
    base = np.median(times[PLACO][warm:]) if with_placo else None
    for name, t in times.items():
        t = t[warm:]
        line = report(name, t)
        if base is not None:
            line += f"   x{np.median(t) / base:5.2f} PlaCo"
        c_p99 = np.percentile(cpu[name][warm:], 99)
        line += f"   p99<1ms {'yes' if np.percentile(t, 99) < 1e-3 else 'NO'}"
        line += f"   cpu p99 {c_p99 * 1e6:7.1f} us"
        line += f"   max RCM {rcm_max[name] * 1e3:.4f} mm"
        lines.append(line)
    lines.append("whole step (tick + the Ruckig reference shaping PlaCo is given; cpu p99 above):")
    for name, t in steps.items():
        t = t[warm:]
        line = report(f"  {name}", t)
        if base is not None:
            line += f"   x{np.median(t) / base:5.2f} PlaCo"
        line += f"   p99<1ms {'yes' if np.percentile(t, 99) < 1e-3 else 'NO'}"
        lines.append(line)
    lines.append("free ticks (no limit row active) and limit-active ticks, tick medians:")
    for name in ctrls:
        t, a = times[name][warm:], active[name][warm:]
        free = f"{np.median(t[~a]) * 1e6:8.2f} us (n={int((~a).sum())})" if (~a).any() else "none"
        busy = f"{np.median(t[a]) * 1e6:8.2f} us (n={int(a.sum())})" if a.any() else "none"
        lines.append(f"  {name:<14s} free {free}   limit-active {busy}")
    unjudged = _not_judged({name: active[name][warm:] for name in ctrls})
    if base is not None:
        for name, goal in RATIO_GOALS.items():
            ratio = np.median(times[name][warm:]) / base
            verdict = unjudged or ("met" if ratio <= goal else "missed")
            lines.append(
                f"goal {name:<14s} tick median <= {goal:g}x lean PlaCo: {ratio:.2f}x ({verdict})"
            )
    for name in ctrls:
        p99 = np.percentile(steps[name][warm:], 99)
        verdict = unjudged or ("met" if p99 < WHOLE_STEP_P99_GOAL else "missed")
        lines.append(
            f"goal {name:<14s} whole-step p99 < {WHOLE_STEP_P99_GOAL * 1e6:.0f} us: "
            f"{p99 * 1e6:.0f} us ({verdict})"
        )
    return lines


def _not_judged(active: dict[str, np.ndarray]) -> str | None:
    """The goal lines' note instead of a verdict when a timed rcmctl method's run (after
    the warm-up) had no limit-active tick or no free tick: a median of free ticks alone
    (a short run stays away from the limits) says nothing about the goals. None: judge."""
    missing = []
    if any(not a.any() for a in active.values()):
        missing.append("no limit-active ticks")
    if any(a.all() for a in active.values()):
        missing.append("no free ticks")
    if not missing:
        return None
    return f"not judged: {' and '.join(missing)} in this run; run more ticks"
