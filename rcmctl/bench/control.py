"""`rcmctl bench control`: tick time of the hierarchies and of PlaCo, side by side.

One closed-loop tracking run (targets changing at camera rate, alignment outside the
timed region) steps every solver once per tick, round-robin, so that all of them see
the same machine load. A tick, the unit the 1 ms budget (p99 < 1 ms at 1 kHz) applies
to, is `step(q, lam)` without its reference shaping: state update (FK + Jacobians),
tasks, every limit (joint position, joint and lambda velocity, insertion range, Coal
collision distances to the problem's obstacles) and the solve. PlaCo solves the
equivalent RCM problem (hard position task on a frame carried by a virtual prismatic
joint along the shaft) fed with the same references, which an rcmctl controller shapes
itself (Ruckig step, `Diagnostics.reference_time`); the whole step
(`Diagnostics.step_time`), references included, is reported too. PlaCo's tick is what its
authors' loop does (`PlacoRcmSolver.step`: the state vector written in one array
operation, the targets, `update_kinematics()` + `solve(True)`, the state read back); its
wall and CPU times stop before the adapter builds its `Diagnostics`.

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
from rcmctl.problem import Problem

CAMERA_PERIOD = 33  # ticks between camera frames (~30 Hz at 1 kHz)


def _targets(intr, n: int, rng: np.random.Generator) -> list[tuple[float, float]]:
    """A slow random walk of target pixels within the central half of the image."""
    c = np.array([intr.cx, intr.cy])
    half = 0.25 * np.array([intr.width, intr.height])
    out, p = [], c.copy()
    for _ in range(n):
        p = np.clip(p + rng.normal(scale=6.0, size=2), c - half, c + half)
        out.append((float(p[0]), float(p[1])))
    return out


def bench_control(problem: Problem, ticks: int, with_placo: bool = True) -> list[str]:
    """Run the comparison; returns the report lines."""
    kin = problem.kinematics()
    intr = problem.intrinsics()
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
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, np.asarray(problem.p_trocar)).lam
    states = {name: (q0.copy(), lam0) for name in ctrls}
    times = {name: np.empty(ticks) for name in ctrls}
    steps = {name: np.empty(ticks) for name in ctrls}
    cpu = {name: np.empty(ticks) for name in ctrls}
    active = {name: np.zeros(ticks, dtype=bool) for name in ctrls}  # a limit row active
    peer = ref_ctrl = None
    if with_placo:
        from rcmctl.peers.placo_rcm import PlacoRcmSolver

        peer = PlacoRcmSolver(
            kin, problem.p_trocar, lambda_range=(problem.lambda_min, problem.lambda_max)
        )
        ref_ctrl = LaparoscopeController.from_problem(problem, hierarchy="hqp", kinematics=kin)
        states["PlaCo (hard RCM task)"] = (q0.copy(), lam0)
        states["_ref"] = (q0.copy(), lam0)
        times["PlaCo (hard RCM task)"] = np.empty(ticks)
        steps["PlaCo (hard RCM task)"] = times["PlaCo (hard RCM task)"]  # given its references
        cpu["PlaCo (hard RCM task)"] = np.empty(ticks)
    pixels = _targets(intr, ticks // CAMERA_PERIOD + 1, np.random.default_rng(0))
    rcm_max = dict.fromkeys(times, 0.0)
    gc_was_enabled = gc.isenabled()
    gc.disable()  # like timeit: a collection pause is not the solver's (run one per frame)
    try:
        _loop(ticks, ctrls, ref_ctrl, peer, states, times, steps, cpu, rcm_max, pixels, active)
    finally:
        if gc_was_enabled:
            gc.enable()
    return _lines(ctrls, times, steps, cpu, rcm_max, ticks, with_placo, active)


def _loop(ticks, ctrls, ref_ctrl, peer, states, times, steps, cpu, rcm_max, pixels, active) -> None:
    """The timed closed loop (every solver steps once per tick, round-robin)."""
    for i in range(ticks):
        if i % CAMERA_PERIOD == CAMERA_PERIOD - 1:
            gc.collect(0)  # young generation only, outside the timed region
        if i % CAMERA_PERIOD == 0:
            target = Target(pixel=pixels[i // CAMERA_PERIOD], stamp=i * 1e-3)
            for name, ctrl in ctrls.items():
                ctrl.track(target, *states[name])
            if ref_ctrl is not None:
                ref_ctrl.track(target, *states["_ref"])
        for name, ctrl in ctrls.items():
            c0 = time.thread_time()
            cmd = ctrl.step(*states[name])
            cpu[name][i] = time.thread_time() - c0
            states[name] = (cmd.q_next, cmd.lam_next)
            d = cmd.diagnostics
            steps[name][i] = d.step_time
            times[name][i] = d.step_time - d.reference_time
            rcm_max[name] = max(rcm_max[name], d.rcm_error)
            active[name][i] = bool(d.active_limits)
        if peer is not None and ref_ctrl is not None:
            cmd = ref_ctrl.step(*states["_ref"])
            states["_ref"] = (cmd.q_next, cmd.lam_next)
            name = "PlaCo (hard RCM task)"
            pc = peer.step(*states[name], ref_ctrl.references)
            cpu[name][i] = peer.last_cpu_time  # the timed part only, like step_time
            states[name] = (pc.q_next, pc.lam_next)
            times[name][i] = pc.diagnostics.step_time
            rcm_max[name] = max(rcm_max[name], pc.diagnostics.rcm_error)


# goals: tick median / lean PlaCo's median, and the whole step's p99 [s]
RATIO_GOALS = {"pinv 2 levels": 0.5, "hqp 3 levels": 1.5}
WHOLE_STEP_P99_GOAL = 3e-4


def _lines(ctrls, times, steps, cpu, rcm_max, ticks: int, with_placo: bool, active) -> list[str]:
    warm = min(200, ticks // 10)
    lines = []
    base = np.median(times["PlaCo (hard RCM task)"][warm:]) if with_placo else None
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
    if base is not None:
        for name, goal in RATIO_GOALS.items():
            ratio = np.median(times[name][warm:]) / base
            verdict = "met" if ratio <= goal else "missed"
            lines.append(
                f"goal {name:<14s} tick median <= {goal:g}x lean PlaCo: {ratio:.2f}x ({verdict})"
            )
    for name in ctrls:
        p99 = np.percentile(steps[name][warm:], 99)
        verdict = "met" if p99 < WHOLE_STEP_P99_GOAL else "missed"
        lines.append(
            f"goal {name:<14s} whole-step p99 < {WHOLE_STEP_P99_GOAL * 1e6:.0f} us: "
            f"{p99 * 1e6:.0f} us ({verdict})"
        )
    return lines
