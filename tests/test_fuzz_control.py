"""Hostile inputs to the control tick (hypothesis): inputs that raise and inputs that stop.

- finite garbage (any configuration, any lambda, with the monitor's thresholds opened so
  that it reaches the hierarchy) never produces a non-finite command;
- non-finite measurements are latched stops holding the last command;
- arguments of the wrong shape or type raise a typed error and change nothing (a twin
  controller that never saw them then gives the same commands, bit for bit);
- a jump beyond jump_factor x the velocity limits is a stop naming the joint;
- a malformed target makes `track` raise without changing the mode, the anchor or the
  last alignment.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rcmctl import ControllerConfig, LaparoscopeController, Target, load_robot
from rcmctl.errors import InvalidValue, RcmctlError
from tests.conftest import command_is_finite

FUZZ = settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,
)


@pytest.fixture(scope="module")
def setup(panda_start):
    return panda_start


def _controller(setup, hierarchy="pinv", **cfg):
    problem, kin, _, _ = setup
    config = ControllerConfig(**cfg)
    return LaparoscopeController.from_problem(
        problem, hierarchy=hierarchy, config=config, kinematics=kin
    )


_finite = command_is_finite


def _same(a, b) -> bool:
    return (
        np.array_equal(a.q_next, b.q_next)
        and np.array_equal(a.qdot, b.qdot)
        and a.lam_next == b.lam_next
        and a.diagnostics.stopped == b.diagnostics.stopped
        and a.diagnostics.reason == b.diagnostics.reason
    )


magnitudes = st.sampled_from([1.0, 10.0, 1e3, 1e6, 1e12, 1e300])
finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


@pytest.fixture(scope="module", params=["pinv", "hqp"])
def open_controller(request, setup):
    # the monitor's thresholds opened: garbage reaches the tasks, limits and solver
    return _controller(setup, request.param, rcm_stop=1e300, jump_factor=1e300)


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")  # |e|^2 of a 1e300 error
@FUZZ
@given(data=st.data(), scale=magnitudes, ticks=st.integers(1, 4))
def test_finite_garbage_never_gives_a_non_finite_command(
    open_controller, setup, data, scale, ticks
):
    _, kin, _, _ = setup
    ctrl = open_controller
    ctrl.reset()
    nq = kin.robot.nq
    for _ in range(ticks):
        q = np.array(data.draw(st.lists(finite, min_size=nq, max_size=nq))) * scale
        lam = data.draw(finite) * scale
        cmd = ctrl.step(q, lam)
        assert _finite(cmd), (q, lam, cmd)


@FUZZ
@given(
    index=st.integers(0, 7),
    value=st.sampled_from([np.nan, np.inf, -np.inf]),
    warm=st.integers(1, 5),
)
def test_non_finite_measurements_are_stops_holding_the_last_command(setup, index, value, warm):
    _, kin, q0, lam0 = setup
    ctrl = _controller(setup)
    q, lam = q0.copy(), lam0
    for _ in range(warm):
        last = ctrl.step(q, lam)
        q, lam = last.q_next, last.lam_next
    bad_q, bad_lam = q.copy(), lam
    if index < kin.robot.nq:
        bad_q[index] = value
    else:
        bad_lam = value
    for _ in range(2):  # latched: the next one too
        cmd = ctrl.step(bad_q, bad_lam)
        assert cmd.diagnostics.stopped and "non-finite" in cmd.diagnostics.reason
        assert _finite(cmd) and not cmd.qdot.any() and cmd.lam_dot == 0.0
        np.testing.assert_array_equal(cmd.q_next, last.q_next)
        assert cmd.lam_next == last.lam_next


bad_q = st.one_of(
    st.integers(0, 12).filter(lambda n: n != 7).map(lambda n: np.zeros(n)),
    st.just(np.zeros((7, 2))),
    st.just(np.zeros((1, 1, 7))),
    st.just(["a"] * 7),
    st.just("q"),
    st.just(None),
    st.just({"q": 1}),
)
bad_lam = st.one_of(
    st.just(np.zeros(2)),
    st.just("0.5"),
    st.just(None),
    st.just([0.5]),
    st.just(object()),
)


@FUZZ
@given(
    which=st.sampled_from(["q", "lam"]),
    bq=bad_q,
    bl=bad_lam,
    hierarchy=st.sampled_from(["pinv", "hqp"]),
)
def test_wrong_shapes_and_types_raise_and_change_nothing(setup, which, bq, bl, hierarchy):
    _, _, q0, lam0 = setup
    ctrl, twin = _controller(setup, hierarchy), _controller(setup, hierarchy)
    q, lam = q0.copy(), lam0
    for _ in range(3):
        a, b = ctrl.step(q, lam), twin.step(q, lam)
        q, lam = a.q_next, a.lam_next
    args = (bq, lam) if which == "q" else (q, bl)
    with pytest.raises(RcmctlError):
        ctrl.step(*args)
    assert ctrl.mode == twin.mode and ctrl.safety.latched is None
    for _ in range(3):  # nothing changed: the same commands as the twin's
        a, b = ctrl.step(q, lam), twin.step(q, lam)
        assert _same(a, b)
        q, lam = a.q_next, a.lam_next


@FUZZ
@given(joint=st.integers(0, 6), excess=st.floats(1.05, 100.0), sign=st.sampled_from([-1.0, 1.0]))
def test_a_jump_is_a_stop_naming_the_joint(setup, joint, excess, sign):
    _, kin, q0, lam0 = setup
    robot = kin.robot
    ctrl = _controller(setup)
    q, lam = q0.copy(), lam0
    for _ in range(2):
        last = ctrl.step(q, lam)
        q, lam = last.q_next, last.lam_next
    glitch = q.copy()
    bound = ctrl.config.jump_factor * robot.velocity_limit[joint] * ctrl.dt
    glitch[joint] += sign * excess * bound
    cmd = ctrl.step(glitch, lam)
    d = cmd.diagnostics
    assert d.stopped and "jumped" in d.reason and repr(robot.joint_names[joint]) in d.reason
    np.testing.assert_array_equal(cmd.q_next, last.q_next)
    assert _finite(cmd) and not cmd.qdot.any()


bad_targets = st.one_of(
    st.builds(lambda: Target(pixel=(320.0, 240.0), stamp=float("nan"))),
    st.builds(lambda: Target(pixel=(320.0, 240.0), stamp=float("nan"), valid=False)),
    st.builds(lambda: Target(pixel=(320.0, 240.0), stamp=float("inf"), valid=False)),
    st.builds(lambda: Target(pixel=(320.0, 240.0), valid="yes")),
    st.builds(lambda: Target(pixel=(float("nan"), 240.0))),
    st.builds(lambda: Target(pixel=(1.0, 2.0, 3.0))),
    st.builds(lambda: Target(pixel="ab")),
    st.builds(lambda: Target(pixel=(320.0, 240.0), depth=-0.1)),
    st.builds(lambda: Target(pixel=(320.0, 240.0), depth_error=float("inf"))),
)


@FUZZ
@given(target=bad_targets, first=st.booleans())
def test_a_malformed_target_changes_nothing(setup, target, first):
    _, _, q0, lam0 = setup
    ctrl = _controller(setup)
    ctrl.step(q0, lam0)
    if not first:  # already tracking: the references must not move either
        ctrl.track(Target(pixel=(300.0, 250.0), stamp=0.0), q0, lam0)
    before = (
        ctrl.mode,
        ctrl.last_alignment,
        ctrl.reference_generator.R_anchor.copy(),
        ctrl.reference_generator.R_des.copy(),
        ctrl.reference_generator.lambda_target,
    )
    with pytest.raises(RcmctlError):
        ctrl.track(target, q0, lam0)
    after = (
        ctrl.mode,
        ctrl.last_alignment,
        ctrl.reference_generator.R_anchor,
        ctrl.reference_generator.R_des,
        ctrl.reference_generator.lambda_target,
    )
    assert before[0] == after[0] and before[1] is after[1] and before[4] == after[4]
    np.testing.assert_array_equal(before[2], after[2])
    np.testing.assert_array_equal(before[3], after[3])


def test_typed_errors_that_say_what_is_wrong(setup):
    _, _, q0, lam0 = setup
    ctrl = _controller(setup)
    with pytest.raises(InvalidValue, match="non-numeric entries"):
        ctrl.step(np.array(["a"] * 7), lam0)
    with pytest.raises(InvalidValue, match="lam must be a number"):
        ctrl.step(q0, "0.5")
    with pytest.raises(InvalidValue, match="bundled robot name or a URDF path|got None"):
        load_robot(None)  # type: ignore[arg-type]
    with pytest.raises(InvalidValue, match="'x'"):
        Target.from_perception({"x": "abc", "y": 2.0})
    with pytest.raises(InvalidValue, match="'valid'"):
        Target.from_perception('{"x": 1, "y": 2, "valid": "yes"}')
    with pytest.raises(InvalidValue, match="JSON"):
        Target.from_perception("x=1 y=2")
    line = '{"frame": 3, "x": 10.5, "y": 20.0, "D": null, "valid": true, "stamp": 0.12}'
    t = Target.from_perception(line)
    assert t.pixel == (10.5, 20.0) and t.depth_error is None and t.valid and t.stamp == 0.12
    assert Target.from_perception({"x": 1, "y": 2, "D": 0.3}).depth_error == 0.3
