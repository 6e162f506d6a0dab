"""Ruckig streaming smoother: limits respected, streamed velocity, fallback."""

from __future__ import annotations

import numpy as np
import pytest
import ruckig

from rcmctl.control.references import RuckigSmoother
from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput


def _run(sm, targets, velocities=None):
    out = []
    for i, p in enumerate(targets):
        out.append(sm.step(p, None if velocities is None else velocities[i]))
    return out


def test_limits_are_respected_and_the_target_is_reached():
    dt = 1e-3
    sm = RuckigSmoother(2, dt, [1.0, 0.5], [4.0, 4.0], [80.0, 80.0])
    sm.reset([0.0, 0.0])
    out = _run(sm, [np.array([0.5, -0.3])] * 2000)
    v = np.array([o.velocity for o in out])
    a = np.array([o.acceleration for o in out])
    assert np.all(np.abs(v) <= np.array([1.0, 0.5]) + 1e-9)
    assert np.all(np.abs(a) <= 4.0 + 1e-9)
    jerk = np.diff(a, axis=0) / dt
    assert np.all(np.abs(jerk) <= 80.0 + 1e-6)
    np.testing.assert_allclose(out[-1].position, [0.5, -0.3], atol=1e-9)
    assert not any(o.fallback for o in out)


def test_streaming_the_target_velocity_tracks_without_stop_and_go():
    """A ramp sampled at camera rate (held 33 ticks): with its velocity streamed the output
    never slows below the target speed and lags far less than with zero target velocity."""
    dt, speed = 1e-3, 0.2
    lags, vmins = {}, {}
    for stream in (True, False):
        sm = RuckigSmoother(1, dt, 1.0, 4.0, 80.0)
        sm.reset([0.0])
        lag, vel = [], []
        for i in range(3000):
            sample = speed * (i // 33) * 33 * dt
            out = sm.step([sample], [speed] if stream else None)
            lag.append(speed * i * dt - out.position[0])
            vel.append(out.velocity[0])
        lags[stream] = float(np.mean(lag[1500:]))
        vmins[stream] = float(np.min(vel[1500:]))
    assert vmins[True] >= speed - 1e-9
    assert vmins[False] < speed - 1e-3
    assert lags[True] < 0.5 * lags[False]


def test_fallback_on_ruckig_error_is_rate_limited_and_finite():
    sm = RuckigSmoother(1, 1e-3, 1.0, 4.0, 80.0)
    sm.reset([0.0])

    class Failing:
        def update(self, inp, out):
            raise ruckig.RuckigError("calculation failed")

        def reset(self):
            pass

    sm._otg = Failing()  # a Ruckig failure (e.g. ErrorExecutionTimeCalculation)
    out = sm.step([1.0])
    assert out.fallback
    assert np.all(np.isfinite(out.position)) and abs(out.position[0]) <= 1.0e-3 + 1e-12
    assert abs(out.velocity[0]) <= 1.0 + 1e-12


def test_bad_inputs():
    with pytest.raises(InvalidValue, match="max_velocity"):
        RuckigSmoother(2, 1e-3, [1.0, -1.0], 1.0, 1.0)
    sm = RuckigSmoother(2, 1e-3, 1.0, 1.0, 1.0)
    with pytest.raises(InvalidValue, match="reset"):
        sm.step([0.0, 0.0])
    sm.reset([0.0, 0.0])
    with pytest.raises(NonFiniteInput, match="target_position"):
        sm.step([np.nan, 0.0])


def test_limits_broadcast_a_scalar_and_name_a_bad_shape_or_count():
    sm = RuckigSmoother(3, 1e-3, 2.0, [1.0, 2.0, 3.0], np.array([5.0]))
    np.testing.assert_array_equal(sm.max_velocity, [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(sm.max_jerk, [5.0, 5.0, 5.0])
    with pytest.raises(InvalidShape, match="max_acceleration"):
        RuckigSmoother(3, 1e-3, 1.0, [1.0, 2.0], 1.0)
    with pytest.raises(NonFiniteInput, match="max_jerk"):
        RuckigSmoother(2, 1e-3, 1.0, 1.0, [1.0, np.inf])
    for dofs in (0, 2.0, True):
        with pytest.raises(InvalidValue, match="dofs must be an integer >= 1"):
            RuckigSmoother(dofs, 1e-3, 1.0, 1.0, 1.0)
    with pytest.raises(InvalidValue, match="dt"):
        RuckigSmoother(2, 0.0, 1.0, 1.0, 1.0)


def test_state_kept_inside_ruckig_equals_writing_it_every_step():
    """The smoother feeds its output back inside Ruckig (pass_to_input) and writes the state
    from Python only after a reset or a fallback: bit for bit the same samples as a plain
    Ruckig loop that writes the current state every step, through target changes, a
    rejected input (fallback) and a reset with velocity."""
    dt, n = 1e-3, 3
    vmax, amax, jmax = np.array([1.0, 0.5, 2.0]), np.array([4.0, 3.0, 5.0]), 80.0
    sm = RuckigSmoother(n, dt, vmax, amax, jmax)
    otg, inp, out = ruckig.Ruckig(n, dt), ruckig.InputParameter(n), ruckig.OutputParameter(n)
    inp.max_velocity, inp.max_acceleration = vmax.tolist(), amax.tolist()
    inp.max_jerk, inp.target_acceleration = [jmax] * n, [0.0] * n
    inp.synchronization = ruckig.Synchronization.No
    p, v, a = np.zeros(n), np.zeros(n), np.zeros(n)
    sm.reset(p)
    rng = np.random.default_rng(3)
    real = sm._otg

    class RejectOnce:
        calls = 0

        def update(self, i, o):
            RejectOnce.calls += 1
            return ruckig.Result.ErrorInvalidInput if RejectOnce.calls == 150 else real.update(i, o)

        def reset(self):
            real.reset()

    sm._otg = RejectOnce()
    target, tv = rng.uniform(-1, 1, n), np.zeros(n)
    for k in range(600):
        if k % 33 == 0:
            target, tv = rng.uniform(-1, 1, n), rng.uniform(-0.2, 0.2, n)
        if k == 400:  # a reset with a velocity, as a re-anchoring does
            p, v, a = p + 0.1, 0.5 * v, np.zeros(n)
            sm.reset(p, v, a)
            otg.reset()
        got = sm.step(target, tv)
        if k + 1 == 150:  # the rejected input: the documented rate-limited move
            step = np.clip(target - p, -vmax * dt, vmax * dt)
            p, v, a = p + step, step / dt, np.zeros(n)
            assert got.fallback
        else:
            inp.current_position, inp.current_velocity = p.tolist(), v.tolist()
            inp.current_acceleration = a.tolist()
            inp.target_position, inp.target_velocity = target.tolist(), tv.tolist()
            assert otg.update(inp, out) in (ruckig.Result.Working, ruckig.Result.Finished)
            p, v = np.array(out.new_position), np.array(out.new_velocity)
            a = np.array(out.new_acceleration)
            assert not got.fallback
        assert got.position.tobytes() == p.tobytes(), k
        assert got.velocity.tobytes() == v.tobytes(), k
        assert got.acceleration.tobytes() == a.tobytes(), k


def test_reference_generator_targets_follow_every_change():
    """The generator builds the smoother's targets once per change (set_targets, anchor,
    re-anchoring, an assigned r_target): each change reaches the next advance, and two
    generators fed the same calls give the same references bit for bit."""
    import pinocchio as pin

    from rcmctl.control.axial import AxialRegulator
    from rcmctl.control.references import ReferenceGenerator
    from rcmctl.control.state import ControlState
    from rcmctl.problem import Problem

    problem = Problem.load("panda")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, np.asarray(problem.p_trocar)).lam
    kw = dict(joint_speed=0.25, lambda_speed=0.02, angular_speed=0.5, max_acceleration=2.0)
    gens = [
        ReferenceGenerator(kin.robot, 1e-3, AxialRegulator(0.0, 1.0), max_jerk=40.0, **kw)
        for _ in range(2)
    ]
    state = ControlState(kin, q0, lam0)
    for g in gens:
        g.anchor(state, q0 + 0.05)
    R0 = state.kinematics.R_cam_world
    for g in gens:
        g.set_targets(0.0, np.asarray(pin.exp3(np.array([0.0, 0.3, 0.0]))) @ R0, 0.01)
        g.advance("track")
    # an assigned r_target is streamed from the next advance on
    gens[0].r_target = np.array([0.2, 0.0, 0.0])
    gens[0].advance("track")
    assert gens[0].smoother._last_target[-3:].tolist() == [0.2, 0.0, 0.0]
    gens[1].r_target = np.array([0.2, 0.0, 0.0])
    gens[1].advance("track")
    for k in range(300):
        for g in gens:
            if k % 33 == 0:
                g.set_targets(
                    1e-3 * (k + 1), np.asarray(pin.exp3(np.array([0.0, 0.3, 0.01 * k]))) @ R0, 0.0
                )
            if k == 150:
                g.reanchor_orientation()
        (a, fa), (b, fb) = (g.advance("track") for g in gens)
        assert fa == fb and a.mode == b.mode and a.axis_only == b.axis_only
        for f in ("R_ref", "q_ref", "omega_ff", "v_ff"):
            assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (k, f)
        assert (a.lambda_ref, a.lambda_dot_ff) == (b.lambda_ref, b.lambda_dot_ff)
    # the streamed target is the latest one: lambda_target and r_target about the anchor
    g = gens[0]
    assert g.smoother._last_target[g.robot.nv] == g.lambda_target
    np.testing.assert_array_equal(g.smoother._last_target[-3:], g.r_target)


def test_the_step_taken_at_the_new_targets_equals_the_tick_s_own_step():
    """`set_targets` takes the next tick's smoother step (Ruckig's profile recomputed at
    camera rate, on the smoother's spare Ruckig): the references equal, bit for bit,
    those of a generator that steps only in `advance`, also when the targets change twice
    before a tick, frames change nothing (the same frame again, r_target assigned its own
    value, failed alignments), r_target is assigned, the orientation is re-anchored, a
    tick is skipped (a rejected measurement), or the generator anchors or resets between
    the new targets and the tick."""
    import pinocchio as pin

    from rcmctl.control.axial import AxialRegulator
    from rcmctl.control.references import ReferenceGenerator
    from rcmctl.control.state import ControlState
    from rcmctl.problem import Problem

    problem = Problem.load("panda")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, np.asarray(problem.p_trocar)).lam
    kw = dict(joint_speed=0.25, lambda_speed=0.02, angular_speed=0.5, max_acceleration=2.0)
    ahead, plain = (
        ReferenceGenerator(kin.robot, 1e-3, AxialRegulator(0.0, 1.0), max_jerk=40.0, **kw)
        for _ in range(2)
    )
    plain._step_ahead = lambda: None  # steps in `advance` only
    state = ControlState(kin, q0, lam0)
    R0 = state.kinematics.R_cam_world
    taken = 0
    for g in (ahead, plain):
        g.anchor(state, q0 + 0.05)
    for k in range(600):
        events = []
        if k % 33 == 0:
            events.append("targets")
        if k % 99 == 5:
            events += ["targets", "targets", "depth"]  # targets again before a tick
        if k == 140:
            events += ["targets", "r_target"]
        if k == 200:
            events += ["targets", "reanchor"]
        if k == 330:
            events += ["targets", "anchor"]
        if k == 430:
            events += ["targets", "reset", "anchor", "targets"]
        for g in (ahead, plain):
            for e in events:
                if e == "targets":
                    w = np.array([0.0, 0.3, 0.002 * k + 0.01 * len(events)])
                    g.set_targets(1e-3 * k, np.asarray(pin.exp3(w)) @ R0, 0.002 * np.sin(k))
                elif e == "depth":  # the alignment failed: the depth target only
                    g.set_targets(1e-3 * k + 5e-4, None, 0.004)

                elif e == "r_target":
                    g.r_target = np.array([0.2, 0.0, 0.1])
                elif e == "reanchor":
                    g.reanchor_orientation()
                elif e == "anchor":
                    g.anchor(state, q0 - 0.03)
                elif e == "reset":
                    g.reset()
        taken += ahead._next is not None
        if k % 50 == 17:  # a rejected measurement: no tick
            continue
        (a, fa), (b, fb) = ahead.advance("track"), plain.advance("track")
        assert fa == fb and a.mode == b.mode and a.axis_only == b.axis_only
        for f in ("R_ref", "q_ref", "omega_ff", "v_ff"):
            assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (k, f)
        assert (a.lambda_ref, a.lambda_dot_ff) == (b.lambda_ref, b.lambda_dot_ff), k
    assert taken > 20  # steps were taken at the new targets
    # frames without stamps whose target changes every other frame, each followed by
    # something that changes nothing: the same frame again, r_target given its own
    # value, a failed alignment without depth (the live Ruckig keeps sampling its profile)
    for event in ("same", "r_same", "failed"):
        ahead, plain = (
            ReferenceGenerator(kin.robot, 1e-3, AxialRegulator(0.0, 1.0), max_jerk=40.0, **kw)
            for _ in range(2)
        )
        plain._step_ahead = lambda: None
        for g in (ahead, plain):
            g.anchor(state, q0 + 0.05)
        for k in range(300):
            for g in (ahead, plain):
                if k % 33 == 0:
                    R = np.asarray(pin.exp3(np.array([0.0, 0.3, 0.002 * (k // 66)]))) @ R0
                    g.set_targets(None, R, None)
                    if event == "same":
                        g.set_targets(None, R, None)
                    elif event == "r_same":
                        g.r_target = g.r_target.copy()
                    else:
                        g.set_targets(None, None, None)
            (a, _), (b, _) = ahead.advance("track"), plain.advance("track")
            for f in ("R_ref", "q_ref", "omega_ff", "v_ff"):
                assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (event, k, f)
            assert (a.lambda_ref, a.lambda_dot_ff) == (b.lambda_ref, b.lambda_dot_ff)


def _assert_same_references(a, b, key) -> None:
    """Two `References` equal bit for bit."""
    for f in ("R_ref", "q_ref", "omega_ff", "v_ff"):
        assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (key, f)
    assert (a.lambda_ref, a.lambda_dot_ff) == (b.lambda_ref, b.lambda_dot_ff), key


def test_an_undone_advance_is_a_tick_not_taken():
    """The controller's common tick shapes its references before the input's admission
    and undoes that on a rejected input (`ReferenceGenerator.undo_advance`): a generator
    that advances and undoes equals, bit for bit, one that skipped the tick, whether the
    undone step was the one `set_targets` took on the spare Ruckig or one that sampled the
    live Ruckig's profile, and when the next step's targets change (new frames, an
    assigned r_target) or not."""
    import pinocchio as pin

    from rcmctl.control.axial import AxialRegulator
    from rcmctl.control.references import ReferenceGenerator
    from rcmctl.control.state import ControlState
    from rcmctl.problem import Problem

    problem = Problem.load("panda")
    kin = problem.kinematics()
    q0 = problem.q0_configuration(kin.robot)
    lam0 = kin.lambda_at(q0, np.asarray(problem.p_trocar)).lam
    kw = dict(joint_speed=0.25, lambda_speed=0.02, angular_speed=0.5, max_acceleration=2.0)
    state = ControlState(kin, q0, lam0)
    R0 = state.kinematics.R_cam_world

    def started():
        """Two generators anchored at q0 and given the same first targets."""
        gens = [
            ReferenceGenerator(kin.robot, 1e-3, AxialRegulator(0.0, 1.0), max_jerk=40.0, **kw)
            for _ in range(2)
        ]
        for g in gens:
            g.anchor(state, q0 + 0.05)
            g.set_targets(0.0, np.asarray(pin.exp3(np.array([0.0, 0.3, 0.0]))) @ R0, 0.001)
        return gens

    for live_too in (False, True):
        undo, plain = (
            ReferenceGenerator(kin.robot, 1e-3, AxialRegulator(0.0, 1.0), max_jerk=40.0, **kw)
            for _ in range(2)
        )
        for g in (undo, plain):
            g.anchor(state, q0 + 0.05)
        undone = 0
        for k in range(400):
            if k % 33 == 0:
                for g in (undo, plain):
                    w = np.array([0.0, 0.3, 0.002 * k])
                    g.set_targets(1e-3 * k, np.asarray(pin.exp3(w)) @ R0, 0.002 * np.sin(k))
            if live_too and k % 100 == 51:  # an undone live step, then other targets
                for g in (undo, plain):
                    g.r_target = g.r_target + 0.01
            rejected = k % 66 == 0 or (live_too and k % 50 in (17, 18, 0))
            if rejected:  # a rejected input: advanced, then undone; the other skips it
                spare = undo._next is not None
                before = undo.smoother.state
                undo.advance("track")
                undo.undo_advance()
                after = undo.smoother.state
                for f in ("position", "velocity", "acceleration"):
                    assert getattr(after, f).tobytes() == getattr(before, f).tobytes()
                assert (undo._next is not None) == spare
                undone += 1
                continue
            (a, fa), (b, fb) = undo.advance("track"), plain.advance("track")
            assert fa == fb and a.mode == b.mode and a.axis_only == b.axis_only
            _assert_same_references(a, b, k)
        assert undone >= (12 if live_too else 6)
    # a new profile for changed targets (an assigned r_target), that tick undone, then the
    # targets of before again: the undone profile is gone, the one of before samples on
    undo, plain = started()
    for k in range(120):
        old = undo.r_target
        if k % 20 == 10:
            for g in (undo, plain):
                g.r_target = old + 0.01
            undo.advance("track")
            undo.undo_advance()
            for g in (undo, plain):
                g.r_target = old.copy()
        _assert_same_references(undo.advance("track")[0], plain.advance("track")[0], k)
    # an undo after the targets changed, or after an anchor, would undo into a state that
    # no longer exists: the generator forgets the last advance then (a no-op undo)
    for change in ("targets", "anchor", "r_target", "reanchor"):
        undo, plain = started()
        for g in (undo, plain):
            for _ in range(30):
                g.advance("track")
            if change == "targets":
                g.set_targets(0.1, np.asarray(pin.exp3(np.array([0.0, 0.2, 0.1]))) @ R0, 0.0)
            elif change == "anchor":
                g.anchor(state, q0)
            elif change == "r_target":
                g.r_target = g.r_target + 0.02
            else:
                g.reanchor_orientation()
        undo.undo_advance()
        for k in range(40):
            _assert_same_references(
                undo.advance("track")[0], plain.advance("track")[0], (change, k)
            )
    # nothing to undo: a no-op (a second undo, or before any advance)
    g = ReferenceGenerator(kin.robot, 1e-3, AxialRegulator(0.0, 1.0), max_jerk=40.0, **kw)
    g.undo_advance()
    g.anchor(state, q0)
    g.advance("track")
    g.undo_advance()
    s0 = g.smoother.state
    g.undo_advance()
    assert g.smoother.state.position.tobytes() == s0.position.tobytes()
