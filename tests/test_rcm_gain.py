"""The RCM held as tightly as a hard task: a deadbeat per-tick gain, and the dt rule.

The RCM task corrects K_rcm dt = `rcm_gain_per_tick` (default 1: the whole error, to first
order) of its error per tick; what remains after a tick is the second-order (curvature)
term of the shaft's motion, O(dt^2). Every first-order task gain must have K dt <= 1: a dt
beyond 1 / K is rejected, naming the gain, and so is a dt beyond `MAX_DT` (50 Hz). The
orientation task is deadbeat by default too: the commanded orientation is the reference's.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rcmctl import ControllerConfig, LaparoscopeController, Problem, Target
from rcmctl.control.controller import MAX_DT
from rcmctl.errors import InvalidValue
from rcmctl.kinematics.rotation import rotation_angle


@pytest.fixture(scope="module")
def panda():
    problem = Problem.load("panda")
    kin = problem.kinematics()
    return problem, kin


def _closed_loop(problem, kin, hierarchy, dt, seconds=1.5, seed=0):
    """Kinematic closed loop (q <- q_next, lam <- lam_next) tracking a target that jumps
    every camera frame (30 Hz) with depth errors; returns per tick the RCM error at the
    input, at the commanded (q_next, lam_next), whether it stopped, and the level-0
    residual."""
    ctrl = LaparoscopeController.from_problem(problem, hierarchy=hierarchy, dt=dt, kinematics=kin)
    q = problem.q0_configuration(kin.robot)
    lam = kin.lambda_at(q, problem.p_trocar).lam
    rng = np.random.default_rng(seed)
    cam = max(1, round(1 / 30 / dt))
    out = []
    for i in range(round(seconds / dt)):
        if i % cam == 0:
            pixel = (float(rng.uniform(200, 440)), float(rng.uniform(150, 330)))
            target = Target(pixel=pixel, depth_error=float(rng.normal(0, 0.2)), stamp=i * dt)
            ctrl.track(target, q, lam)
        cmd = ctrl.step(q, lam)
        d = cmd.diagnostics
        assert np.all(np.isfinite(cmd.q_next)) and np.isfinite(cmd.lam_next)
        at_cmd = kin.rcm_error_norm(cmd.q_next, cmd.lam_next, problem.p_trocar)
        out.append((d.rcm_error, at_cmd, d.stopped, d.residuals[0] if d.residuals else 0.0))
        q, lam = cmd.q_next, cmd.lam_next
    return np.array(out), ctrl


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
@pytest.mark.parametrize("dt", [0.001, 0.002, 0.004, 0.01, 0.02])
def test_kinematic_loop_holds_the_rcm_at_every_accepted_dt(panda, hierarchy, dt):
    problem, kin = panda
    log, ctrl = _closed_loop(problem, kin, hierarchy, dt)
    rcm_in, rcm_cmd, stopped, res0 = log.T
    stopped = stopped.astype(bool)
    assert not stopped.any()
    # no command that is not a stop leaves the trocar beyond rcm_stop
    assert np.all(rcm_cmd[~stopped] <= ctrl.config.rcm_stop)
    # the top level is met at every tick (hqp: its weighted residual is the regularisation's,
    # reg / c_1 ~ 1e-5 with the RCM rows weighted 100, i.e. ~1e-7 m/s on the RCM)
    assert np.all(res0 < 1e-4)
    # one tick's curvature term: ~0.12 um at 1 ms, growing as dt^2 (1.8 um at 4 ms, 45 at 20)
    bound = 1e-6 * (dt / 1e-3) ** 2
    assert rcm_in[1:].max() <= bound and rcm_cmd.max() <= bound
    if dt == 0.001:
        assert rcm_cmd.max() <= 1e-6  # the goal at the control rate: 1 um


def test_deadbeat_corrects_an_rcm_offset_in_one_tick(panda):
    """Started 0.05 mm off the trocar along the shaft's normal, the first command is back on
    it to second order; with rcm_gain_per_tick = 0.1 (the former 100/s at 1 kHz) only 10 %
    of the offset is corrected per tick."""
    problem, kin = panda
    q = problem.q0_configuration(kin.robot)
    st = kin.state(q)
    lam = kin.lambda_at(q, problem.p_trocar).lam
    u = st.p_cam - st.p_ee
    n = np.cross(u, [0.0, 0.0, 1.0])
    p_trocar = st.p_rcm(lam) + 5e-5 * n / np.linalg.norm(n)
    for gain, expected in ((1.0, 0.0), (0.1, 0.9 * 5e-5)):
        ctrl = LaparoscopeController(
            kin, p_trocar, dt=1e-3, config=ControllerConfig(rcm_gain_per_tick=gain)
        )
        cmd = ctrl.step(q, lam)
        assert ctrl._rcm.gain == pytest.approx(gain / 1e-3)
        after = kin.rcm_error_norm(cmd.q_next, cmd.lam_next, p_trocar)
        assert after == pytest.approx(expected, abs=2e-8)


@pytest.mark.parametrize(
    ("config", "dt", "name", "bound"),
    [
        (ControllerConfig(k_orientation=100.0), 0.02, "k_orientation = 100", "0.01"),
        (ControllerConfig(k_posture=60.0), 0.02, "k_posture = 60", "0.0166667"),
        (
            ControllerConfig(k_orientation=5.0, k_insertion=100.0),
            0.015,
            "k_insertion = 100",
            "0.01",
        ),
        (ControllerConfig(k_insertion=1000.0), 0.0011, "k_insertion = 1000", "0.001"),
    ],
)
def test_a_dt_beyond_one_over_a_gain_is_rejected_naming_it(panda, config, dt, name, bound):
    problem, kin = panda
    with pytest.raises(InvalidValue, match=rf"{name}.*dt = {dt:g} s.*dt <= 1 / K = {bound} s"):
        LaparoscopeController.from_problem(problem, dt=dt, config=config, kinematics=kin)


def test_the_largest_accepted_dt_is_one_over_the_largest_gain(panda):
    problem, kin = panda
    cfg = ControllerConfig(k_orientation=100.0)
    LaparoscopeController.from_problem(problem, dt=0.01, config=cfg, kinematics=kin)  # K dt = 1
    with pytest.raises(InvalidValue, match="k_orientation"):
        LaparoscopeController.from_problem(problem, dt=0.0101, config=cfg, kinematics=kin)


@pytest.mark.parametrize("dt", [MAX_DT * 1.001, 0.05, 0.25])
def test_a_dt_beyond_the_longest_period_is_rejected(panda, dt):
    # what a tick leaves of the RCM error grows as dt^2: 0.36-1.5 mm at 0.05 s, stops at 0.1
    problem, kin = panda
    with pytest.raises(InvalidValue, match=rf"dt = {dt:g} s is above the longest control period"):
        LaparoscopeController.from_problem(problem, dt=dt, kinematics=kin)
    LaparoscopeController.from_problem(problem, dt=MAX_DT, kinematics=kin)


def test_the_deadbeat_orientation_commands_the_shaped_reference(panda):
    # k_orientation None (default): K = 1 / dt, so the commanded camera orientation is the
    # reference one tick on, exp(omega_ff dt) R_ref, to first order; a first-order K = 5 /s
    # integrates the reference's rate from the measured orientation instead and trails it
    problem, kin = panda
    worst = {}
    for k in (None, 5.0):
        ctrl = LaparoscopeController.from_problem(
            problem, hierarchy="pinv", config=ControllerConfig(k_orientation=k), kinematics=kin
        )
        assert ctrl._orient.gain == pytest.approx(1e3 if k is None else 5.0)
        q = problem.q0_configuration(kin.robot)
        lam = kin.lambda_at(q, problem.p_trocar).lam
        ctrl.track(Target(pixel=(400.0, 300.0), stamp=0.0), q, lam)
        errs = []
        for _ in range(300):
            q_meas = q + 1e-5 * np.sin(np.arange(q.size) + len(errs))  # a servo's small lag
            cmd = ctrl.step(q_meas, lam)
            R_cmd = kin.state(cmd.q_next).R_cam_world
            refs = ctrl.references
            R_next = pin.exp3(refs.omega_ff * ctrl.dt) @ refs.R_ref
            errs.append(rotation_angle(R_cmd, R_next))
            q, lam = cmd.q_next, cmd.lam_next
        worst[k] = max(errs)
    assert worst[None] < 1e-6  # second order: a tick's rotation squared
    assert worst[5.0] > 10 * worst[None]


@pytest.mark.parametrize("gain", [0.0, -0.5, 1.5, float("nan")])
def test_rcm_gain_per_tick_must_be_in_0_1(panda, gain):
    problem, kin = panda
    with pytest.raises((InvalidValue, ValueError), match="rcm_gain_per_tick"):
        LaparoscopeController.from_problem(
            problem, config=ControllerConfig(rcm_gain_per_tick=gain), kinematics=kin
        )


@pytest.mark.parametrize("dt", [0.0, -1e-3, float("inf"), float("nan")])
def test_a_dt_that_is_no_period_is_rejected(panda, dt):
    problem, kin = panda
    with pytest.raises((InvalidValue, ValueError), match="dt"):
        LaparoscopeController.from_problem(problem, dt=dt, kinematics=kin)


@pytest.mark.parametrize("k", [0.0, -5.0])
def test_a_non_positive_orientation_gain_is_rejected_naming_the_field(panda, k):
    problem, kin = panda
    with pytest.raises(InvalidValue, match=r"ControllerConfig.k_orientation must be > 0"):
        LaparoscopeController.from_problem(
            problem, config=ControllerConfig(k_orientation=k), kinematics=kin
        )


def test_the_deadbeat_gain_given_as_a_number_saturates_as_none_does(panda):
    # K = 1 / dt is the deadbeat gain whichever way it is given: its task saturation is
    # twice max_angular_speed (at 1x it engaged in normal tracking)
    problem, kin = panda
    caps = []
    for k in (None, 1e3, 500.0):
        ctrl = LaparoscopeController.from_problem(
            problem, config=ControllerConfig(k_orientation=k), kinematics=kin
        )
        caps.append(ctrl._orient.max_speed)
    assert caps == [1.0, 1.0, 0.5]
