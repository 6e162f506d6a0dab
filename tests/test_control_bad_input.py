"""Bad input to the controller: typed errors for arguments and user code of the wrong
type or shape, latched stops naming the source for non-finite data at run time, and
nothing non-finite (or silently zero) leaving the control path (docs/embedding.md,
"Safety monitor: inputs that raise and inputs that stop").
"""

from __future__ import annotations

import math
from decimal import Decimal
from fractions import Fraction

import numpy as np
import pytest

from rcmctl import ControllerConfig, LaparoscopeController, Target
from rcmctl.control import Limit, LimitKind, LimitRows, Task
from rcmctl.errors import InvalidShape, InvalidValue, NonFiniteInput
from tests.conftest import command_is_finite

N = 8  # panda: nv + 1


@pytest.fixture(scope="module")
def panda(panda_start):
    return panda_start


def _make(panda, hierarchy="hqp", **kw):
    problem, kin, _, _ = panda
    return LaparoscopeController.from_problem(problem, hierarchy=hierarchy, kinematics=kin, **kw)


def _explicit(panda, config, hierarchy="hqp", **kw):
    """A controller built with `config` as given (from_problem overrides d_safe and
    joint_margin with the problem's)."""
    problem, kin, _, _ = panda
    return LaparoscopeController(
        kin,
        problem.p_trocar,
        hierarchy=hierarchy,
        intrinsics=problem.intrinsics(),
        config=config,
        obstacles=problem.obstacles,
        lambda_range=(problem.lambda_min, problem.lambda_max),
        **kw,
    )


def _run(ctrl, q, lam, ticks):
    cmds = []
    for _ in range(ticks):
        cmd = ctrl.step(q, lam)
        cmds.append(cmd)
        q, lam = cmd.q_next, cmd.lam_next
    return q, lam, cmds


_finite = command_is_finite


# -- construction -------------------------------------------------------------------------
@pytest.mark.parametrize("margin", [-1.0, -1e-9])
def test_a_negative_joint_margin_is_rejected(panda, margin):
    """A negative margin would move the joint position limits outward, past the URDF's
    (hqp then commands joint 7 to 3.70 rad, upper limit 2.90)."""
    with pytest.raises(InvalidValue, match=r"joint_margin.*>= 0"):
        _explicit(panda, ControllerConfig(joint_margin=margin))
    _explicit(panda, ControllerConfig(joint_margin=0.0))  # the bound itself is fine
    from rcmctl.control.limits import JointPositionLimit

    with pytest.raises(InvalidValue, match=r"joint_margin must be >= 0"):
        JointPositionLimit(panda[1].robot, 1e-3, margin)


@pytest.mark.parametrize("d_safe", [0.3, 0.05])
def test_a_d_safe_at_or_beyond_d_influence_is_rejected(panda, d_safe):
    """Pairs farther than d_influence are no rows: with d_safe >= d_influence the collision
    distance would never be enforced (the arm went to 0.091 m < d_safe = 0.3 m with no
    active row)."""
    with pytest.raises(InvalidValue, match=r"d_safe.*d_influence"):
        _explicit(panda, ControllerConfig(d_safe=d_safe))
    ctrl = _explicit(panda, ControllerConfig(d_safe=d_safe, d_influence=d_safe + 0.03))
    assert ctrl.collision.d_safe == d_safe
    from rcmctl.control.limits import CollisionChecker, CollisionLimit

    checker = CollisionChecker(panda[1].robot, panda[0].obstacles, d_influence=0.05)
    with pytest.raises(InvalidValue, match=r"d_safe.*d_influence"):
        CollisionLimit(checker, d_safe, 1e-3)


class _Ok(Task):
    name = "ok_task"

    def error(self, state):
        return np.zeros(1)

    def jacobian(self, state):
        return np.eye(1, N, 0)


class _OkLimit(Limit):
    name = "ok_limit"
    kind = LimitKind.VELOCITY

    def rows(self, state):
        return LimitRows(np.eye(1, N, 0), np.ones(1), ("ok_limit:0",))


def test_none_extras_mean_none(panda):
    """extra_tasks=None / extra_limits=None are the defaults' "none" (they raised
    TypeError 'not iterable')."""
    default = _make(panda)
    ctrl = _make(panda, extra_tasks=None, extra_limits=None)
    assert ctrl.extra_tasks == () and len(ctrl.limits) == len(default.limits)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"extra_tasks": 5}, "extra_tasks"),
        ({"extra_limits": 5}, "extra_limits"),
        ({"extra_limits": _OkLimit()}, "extra_limits"),  # one limit, not a sequence of them
        ({"config": {"d_safe": 0.02}}, "config must be a ControllerConfig"),
        ({"extra_tasks": [(_Ok(1.0), 0, None)]}, r"ok_task.*modes"),
        ({"extra_tasks": [(_Ok(1.0), 0, 5)]}, r"ok_task.*modes"),
        ({"extra_tasks": [(_Ok(1.0), 0, ("hold", 5))]}, r"ok_task.*modes"),
    ],
)
def test_malformed_extras_are_invalid_values_naming_the_argument(panda, kw, match):
    with pytest.raises(InvalidValue, match=match):
        _make(panda, **kw)


def test_a_task_that_skips_super_init_is_named(panda):
    class NoSuper(_Ok):
        name = "no_super"

        def __init__(self):  # no super().__init__(gain): no gain, weight, feedforward
            self.note = "forgot super().__init__"

    with pytest.raises(InvalidValue, match=r"no_super.*super\(\).__init__"):
        _make(panda, extra_tasks=[(NoSuper(), 0)])
    bad_gain = _Ok(1.0)
    bad_gain.gain = "5"  # set after the constructor validated it
    with pytest.raises(InvalidValue, match=r"ok_task.*gain"):
        _make(panda, extra_tasks=[(bad_gain, 0)])


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("k_orientation", "5"),  # TypeError: can't multiply sequence by non-int
        ("velocity_scale", "0.5"),  # float() would parse it
        ("d_safe", "0.02"),
        ("k_posture", None),
        ("max_angular_speed", True),
        ("smoothing", "False"),  # a truthy string: smoothing would silently stay on
        ("track_posture", None),
        ("max_collision_pairs", 2.5),
        ("max_collision_pairs", True),
        ("pinv_limit_mode", None),
        ("k_d", float("nan")),
    ],
)
def test_config_fields_of_the_wrong_type_are_invalid_values_naming_the_field(panda, field, value):
    with pytest.raises(InvalidValue, match=rf"ControllerConfig\.{field}"):
        _explicit(panda, ControllerConfig(**{field: value}))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("max_collision_pairs", 8.0),  # an integral float, as CollisionLimit takes it
        ("max_collision_pairs", np.int32(8)),
        ("smoothing", 1),
        ("track_posture", np.bool_(False)),
        ("rcm_stop", np.array(2e-3)),  # a 0-d array stands for its number
        ("k_orientation", np.float32(5.0)),
        ("k_orientation", Fraction(5)),
        ("d_safe", Decimal("0.02")),
        ("k_posture", 1),  # an int where the default is a float
    ],
)
def test_config_fields_given_as_other_kinds_of_the_same_number_are_taken(panda, field, value):
    """What worked before the type checks keeps working: a number is a number."""
    ctrl = _explicit(panda, ControllerConfig(**{field: value}))
    _, _, q0, lam0 = panda
    assert _finite(ctrl.step(q0, lam0))


@pytest.mark.parametrize("dt", ["0.001", b"0.001"])
def test_a_dt_that_is_no_number_is_rejected(panda, dt):
    with pytest.raises(InvalidValue, match="dt"):
        _make(panda, dt=dt)


# -- user limits --------------------------------------------------------------------------
class _Pull(Task):
    """Asks joint 0 to move at 0.5 rad/s (a velocity cap on it must bind)."""

    name = "pull"

    def error(self, state):
        return np.array([0.5])

    def jacobian(self, state):
        return np.eye(1, N, 0)


class _Cap(Limit):
    """|qdot_0| <= cap (velocity kind); `rows` returns what `make(self)` builds."""

    name = "cap"
    kind = LimitKind.VELOCITY

    def __init__(self, make):
        self.make = make
        self.ticks = 0

    def rows(self, state):
        self.ticks += 1
        return self.make(self)


def _cap_rows(h=1e-3, G=None):
    G = np.vstack([np.eye(1, N, 0), -np.eye(1, N, 0)]) if G is None else G
    return LimitRows(G, np.array([h, h]), ("cap:up", "cap:lo"))


NAN, INF = float("nan"), float("inf")
BAD_LIMIT_VALUES = {
    "nan h": lambda lim: _cap_rows(h=NAN),
    "-inf h": lambda lim: _cap_rows(h=-INF),
    "nan G": lambda lim: _cap_rows(G=np.full((2, N), NAN)),
    "huge G": lambda lim: _cap_rows(G=np.full((2, N), 1e300)),  # its squares overflow
    "nan h later": lambda lim: _cap_rows(h=NAN if lim.ticks > 5 else 1e-3),
}


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
@pytest.mark.parametrize("case", list(BAD_LIMIT_VALUES))
def test_a_non_finite_user_limit_is_a_latched_stop_naming_it(panda, hierarchy, case):
    """A velocity cap whose h is NaN was silently dropped: the task drove qdot_0 = 0.5 with
    every level 'solved', nothing active and no stop."""
    _, _, q0, lam0 = panda
    ctrl = _make(
        panda, hierarchy, extra_tasks=[(_Pull(1.0), 1)],
        extra_limits=[_Cap(BAD_LIMIT_VALUES[case])],
    )  # fmt: skip
    _, _, cmds = _run(ctrl, q0, lam0, 12)
    stopped = [c.diagnostics.stopped for c in cmds]
    assert any(stopped), case
    first = stopped.index(True)
    stops = cmds[first:]
    assert all(stopped[first:])  # latched
    assert "limit 'cap'" in stops[0].diagnostics.reason
    assert all(_finite(c) for c in cmds)
    assert all(np.all(c.qdot == 0.0) and c.lam_dot == 0.0 for c in stops)
    assert max(abs(c.qdot[0]) for c in cmds) <= 1e-3 + 1e-9  # the cap held until the stop
    ctrl.reset()  # the latch clears; the limit is still bad: stops again
    assert ctrl.step(q0, lam0).diagnostics.stopped or case == "nan h later"


BAD_LIMIT_TYPES = {
    "G list": (lambda lim: LimitRows([[1.0] + [0.0] * 7] * 2, np.ones(2), ("a", "b")), "G"),
    "h list": (lambda lim: LimitRows(np.eye(2, N), [1.0, 1.0], ("a", "b")), "h"),
    "h str": (lambda lim: LimitRows(np.eye(2, N), np.array(["1", "1"]), ("a", "b")), "h"),
    "G complex": (lambda lim: LimitRows(np.eye(2, N) + 0j, np.ones(2), ("a", "b")), "G"),
    "rows None": (lambda lim: None, "LimitRows"),
    "rows tuple": (lambda lim: (np.eye(2, N), np.ones(2), ("a", "b")), "LimitRows"),
    "labels None": (lambda lim: LimitRows(np.eye(2, N), np.ones(2), None), "labels"),
    "labels not str": (lambda lim: LimitRows(np.eye(2, N), np.ones(2), (1, 2)), "labels"),
    "G 1d": (lambda lim: LimitRows(np.eye(2, N)[0], np.ones(1), ("a",)), "G"),
    "G 7 columns": (lambda lim: LimitRows(np.eye(2, N - 1), np.ones(2), ("a", "b")), "G"),
    "rows change": (
        lambda lim: LimitRows(
            np.eye(1 + (lim.ticks > 3), N),
            np.ones(1 + (lim.ticks > 3)),
            ("a", "b")[: 1 + (lim.ticks > 3)],
        ),
        "h",
    ),
}


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
@pytest.mark.parametrize("case", list(BAD_LIMIT_TYPES))
def test_malformed_user_limit_rows_are_typed_errors_naming_the_limit(panda, hierarchy, case):
    _, _, q0, lam0 = panda
    make, what = BAD_LIMIT_TYPES[case]
    ctrl = _make(panda, hierarchy, extra_limits=[_Cap(make)])
    with pytest.raises((InvalidShape, InvalidValue), match=rf"cap.*{what}") as info:
        _run(ctrl, q0, lam0, 6)
    assert not isinstance(info.value, NonFiniteInput)  # a programming error, not data


# -- user tasks ---------------------------------------------------------------------------
class _Evil(Task):
    """error() and jacobian() from the functions given (each gets the task: `ticks`)."""

    name = "evil"

    def __init__(self, err, jac, gain=1.0):
        super().__init__(gain)
        self.err, self.jac, self.ticks = err, jac, 0

    def error(self, state):
        self.ticks += 1
        return self.err(self)

    def jacobian(self, state):
        return self.jac(self)


def _e0(task):
    return np.zeros(1)


def _j0(task):
    return np.eye(1, N, 7)  # the lambda column: a row the hierarchy can meet


BAD_TASK_VALUES = {
    "nan error": (lambda t: np.array([NAN]), _j0, "error"),
    "inf error": (lambda t: np.array([INF]), _j0, "error"),
    "nan later": (lambda t: np.array([NAN if t.ticks > 5 else 0.0]), _j0, "error"),
    "nan jacobian": (_e0, lambda t: np.full((1, N), NAN), "jacobian"),
    "inf jacobian": (_e0, lambda t: np.full((1, N), INF), "jacobian"),
    "huge jacobian": (_e0, lambda t: np.full((1, N), 1e300), "jacobian"),  # LinAlgError
    "huge error": (lambda t: np.array([1e300]), _j0, "velocity"),  # its square overflows
}


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
@pytest.mark.parametrize("level", [0, 5])
@pytest.mark.parametrize("case", list(BAD_TASK_VALUES))
def test_a_non_finite_user_task_is_a_latched_stop_naming_it(panda, hierarchy, level, case):
    """A NaN error dropped its whole level silently (pinv: qdot = 0 forever with
    stopped=False; hqp at level 5: 'solved' with residual NaN); a NaN Jacobian at level 0
    (pinv) or a 1e300 one (both) raised numpy's LinAlgError."""
    _, _, q0, lam0 = panda
    err, jac, what = BAD_TASK_VALUES[case]
    ctrl = _make(panda, hierarchy, extra_tasks=[(_Evil(err, jac), level)])
    _, _, cmds = _run(ctrl, q0, lam0, 12)
    stopped = [c.diagnostics.stopped for c in cmds]
    assert any(stopped), case
    first = stopped.index(True)
    assert all(stopped[first:])  # latched
    reason = cmds[first].diagnostics.reason
    assert "task 'evil'" in reason and what in reason, reason
    assert all(_finite(c) for c in cmds)
    assert all(np.all(c.qdot == 0.0) and c.lam_dot == 0.0 for c in cmds[first:])
    # the ticks before the stop solved every level (nothing dropped)
    assert all(math.isfinite(r) for c in cmds[:first] for r in c.diagnostics.residuals)


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
def test_a_limit_h_of_plus_inf_is_a_row_that_does_not_bind(panda, hierarchy):
    """h = +inf is an unbounded row ("no limit on this side" or "inactive now"): solved as
    a large finite h is, no stop (only NaN and -inf are bad data)."""
    _, _, q0, lam0 = panda
    runs = []
    for h in (INF, 1e9):
        ctrl = _make(panda, hierarchy, extra_tasks=[(_Pull(1.0), 1)],
                     extra_limits=[_Cap(lambda lim, h=h: _cap_rows(h=h))])  # fmt: skip
        runs.append(_run(ctrl, q0, lam0, 12)[2])
    for a, b in zip(*runs, strict=True):
        assert not a.diagnostics.stopped
        np.testing.assert_array_equal(a.q_next, b.q_next)
        np.testing.assert_array_equal(a.qdot, b.qdot)
    assert max(abs(c.qdot[0]) for c in runs[0]) > 0.1  # the cap does not bind


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
@pytest.mark.parametrize("level", [0, 5])
def test_a_user_task_may_return_lists_of_numbers(panda, hierarchy, level):
    """error(), jacobian() and feedforward as lists (as they worked before the checks): the
    same commands, bit for bit, as with numpy arrays."""
    _, _, q0, lam0 = panda
    runs = []
    for wrap in (np.array, lambda a: np.asarray(a).tolist()):
        task = _Evil(lambda t, w=wrap: w([0.01]), lambda t, w=wrap: w(np.eye(1, N, 0)))
        task.feedforward = wrap([0.002])
        runs.append(_run(_make(panda, hierarchy, extra_tasks=[(task, level)]), q0, lam0, 8)[2])
    for a, b in zip(*runs, strict=True):
        assert not a.diagnostics.stopped
        np.testing.assert_array_equal(a.q_next, b.q_next)
        np.testing.assert_array_equal(a.qdot, b.qdot)


BAD_TASK_TYPES = {
    "error None": (lambda t: None, _j0, InvalidValue, "error"),
    "jacobian None": (_e0, lambda t: None, InvalidValue, "jacobian"),
    "error str": (lambda t: np.array(["a"]), _j0, InvalidValue, "error"),  # ValueError
    "error complex": (lambda t: np.array([1j]), _j0, InvalidValue, "error"),
    "error ragged list": (lambda t: [0.0, [1.0]], _j0, InvalidValue, "error"),
    "error list of str": (lambda t: ["a"], _j0, InvalidValue, "error"),
    "error scalar": (lambda t: 0.0, _j0, InvalidValue, "error"),
    "jacobian ragged list": (_e0, lambda t: [[0.0] * 7 + [1.0], [0.0]], InvalidValue, "jacobian"),
    "error 2-d": (lambda t: np.zeros((1, 1)), _j0, InvalidShape, "error"),  # TypingError
    "jacobian 1-d": (_e0, lambda t: np.eye(1, N, 7)[0], InvalidShape, "jacobian"),
    "jacobian 7 columns": (_e0, lambda t: np.zeros((1, N - 1)), InvalidShape, "jacobian"),
    "jacobian 2 rows": (_e0, lambda t: np.zeros((2, N)), InvalidShape, "error"),  # 16 J, 15 v
    "error 2 rows": (lambda t: np.zeros(2), _j0, InvalidShape, "error"),
}


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
@pytest.mark.parametrize("level", [0, 5])
@pytest.mark.parametrize("case", list(BAD_TASK_TYPES))
def test_malformed_user_task_output_is_a_typed_error_naming_it(panda, hierarchy, level, case):
    """error() must be a 1-D numpy array (k,) of real numbers, jacobian() one (k, nv + 1):
    mismatches were stacked silently (a (2, 8) Jacobian with a 1-row error: 16 rows of J
    against 15 of v) or escaped as numba's TypingError, numpy's ValueError or
    AttributeError."""
    _, _, q0, lam0 = panda
    err, jac, exc, what = BAD_TASK_TYPES[case]
    ctrl = _make(panda, hierarchy, extra_tasks=[(_Evil(err, jac), level)])
    with pytest.raises(exc, match=rf"task 'evil'.*{what}") as info:
        ctrl.step(q0, lam0)
    assert not isinstance(info.value, NonFiniteInput)


def test_a_user_task_feedforward_of_the_wrong_shape_is_named(panda):
    _, _, q0, lam0 = panda
    task = _Evil(_e0, _j0)
    task.feedforward = np.zeros(3)
    ctrl = _make(panda, extra_tasks=[(task, 1)])
    with pytest.raises(InvalidShape, match=r"task 'evil'.*feedforward"):
        ctrl.step(q0, lam0)
    task.feedforward = np.array([NAN])
    assert "feedforward" in ctrl.step(q0, lam0).diagnostics.reason


# -- a step that raises changes nothing ---------------------------------------------------
class _Boom(Exception):
    """What a user task or limit raises in these tests."""


class _Flaky(Task):
    """A well-behaved task on the lambda column whose error() raises at call `boom_at`."""

    name = "flaky"

    def __init__(self, boom_at=None):
        super().__init__(1.0)
        self.calls, self.boom_at = 0, boom_at

    def error(self, state):
        self.calls += 1
        if self.calls == self.boom_at:
            raise _Boom("user code failed")
        return np.array([0.0])

    def jacobian(self, state):
        return np.eye(1, N, 7)


class _FlakyLimit(Limit):
    """A joint 0 speed cap whose rows() raises at call `boom_at` (`wrong`: returns one row
    too many there, the limit set's own InvalidShape)."""

    name = "flaky_limit"
    kind = LimitKind.VELOCITY

    def __init__(self, boom_at=None, wrong=False):
        self.calls, self.boom_at, self.wrong = 0, boom_at, wrong

    def rows(self, state):
        self.calls += 1
        m = 2
        if self.calls == self.boom_at:
            if not self.wrong:
                raise _Boom("user code failed")
            m = 3
        G = np.zeros((m, N))
        G[0, 0], G[1, 0] = 1.0, -1.0
        return LimitRows(G, np.full(m, 0.2), ("cap:up", "cap:lo", "cap:extra")[:m])


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
@pytest.mark.parametrize(
    ("what", "boom_at"),  # 1: the anchoring tick; 40: a tick in the motion
    [("task", 1), ("task", 40), ("limit", 1), ("limit", 40), ("limit rows", 40)],
)
def test_a_step_that_raises_changes_nothing(panda, hierarchy, boom_at, what):
    """An exception in the checked path (a user task or limit raising, the limit set's
    InvalidShape for a limit whose row count changes) left the references advanced: the
    retried tick's q_ref was 3.0e-4 ahead of an identical controller that did not fail."""
    _, _, q0, lam0 = panda

    def make(boom):
        if what == "task":
            extras = {"extra_tasks": [(_Flaky(boom), 2)], "extra_limits": [_FlakyLimit()]}
        else:
            extras = {
                "extra_tasks": [(_Flaky(), 2)],
                "extra_limits": [_FlakyLimit(boom, wrong=what == "limit rows")],
            }
        ctrl = _make(panda, hierarchy, **extras)
        ctrl.initialize(q0 + np.r_[0.3, 0, 0, 0, 0, 0, 0])  # references that move
        return ctrl

    a, b = make(boom_at), make(None)
    qa, la, qb, lb = q0, lam0, q0, lam0
    raised = 0
    for _ in range(60):
        try:
            ca = a.step(qa, la)
        except (_Boom, InvalidShape):
            raised += 1
            ca = a.step(qa, la)  # the same input again
        cb = b.step(qb, lb)
        np.testing.assert_array_equal(ca.q_next, cb.q_next)
        np.testing.assert_array_equal(ca.qdot, cb.qdot)
        assert ca.lam_next == cb.lam_next
        np.testing.assert_array_equal(a.references.q_ref, b.references.q_ref)
        np.testing.assert_array_equal(a.references.v_ff, b.references.v_ff)
        qa, la, qb, lb = ca.q_next, ca.lam_next, cb.q_next, cb.lam_next
    assert raised == 1 and not ca.diagnostics.stopped
    assert np.abs(b.references.q_ref - q0).max() > 1e-3  # the references did move


# -- step's arguments ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad",
    [
        lambda q: [str(x) for x in q],  # parsed as numbers
        lambda q: q.astype(str),
        lambda q: [*q[:6].tolist(), "x"],
        lambda q: q.astype(complex) + 1j,  # the imaginary part dropped with a warning
        lambda q: q.astype(complex),
        lambda q: np.array([*q[:6].tolist(), 1j], dtype=object),
    ],
    ids=["str list", "str array", "one str", "complex", "complex, zero imag", "object"],
)
@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
def test_a_q_of_strings_or_complex_numbers_is_rejected(panda, hierarchy, bad):
    _, _, q0, lam0 = panda
    ctrl = _make(panda, hierarchy)
    ctrl.step(q0, lam0)
    with pytest.raises(InvalidValue, match=r"q has non-numeric entries"):
        ctrl.step(bad(q0), lam0)
    assert not ctrl.step(q0, lam0).diagnostics.stopped  # nothing changed


@pytest.mark.parametrize("lam", [np.complex128(0.5), complex(0.5, 0.0)])
def test_a_complex_lam_is_rejected(panda, lam):
    _, _, q0, _ = panda
    with pytest.raises(InvalidValue, match="lam must be a"):
        _make(panda).step(q0, lam)


# -- track's measurement ------------------------------------------------------------------
def _camera_angle(kin, qa, qb) -> float:
    Ra, Rb = kin.camera_pose(qa).rotation, kin.camera_pose(qb).rotation
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("hierarchy", ["hqp", "pinv"])
def test_track_applies_the_monitors_rules_to_its_q(panda, hierarchy):
    """A glitched q (joint 0 + 0.5 rad, a jump step() stops on) given to track anchored
    the references: the camera then turned 28.6 deg toward a centre-pixel target and
    nothing stopped. Now the same stop is latched, track returns None and changes
    nothing (mode, anchor, targets), and the next steps hold."""
    _, kin, q0, lam0 = panda
    ctrl = _make(panda, hierarchy)
    q, lam, _ = _run(ctrl, q0, lam0, 5)
    glitch = q.copy()
    glitch[0] += 0.5
    target = Target(pixel=(320.0, 240.0), stamp=0.0)
    assert ctrl.track(target, glitch, lam) is None
    assert "track" in ctrl.safety.latched and "jumped" in ctrl.safety.latched
    assert ctrl.mode == "hold" and ctrl.last_alignment is None
    q_end, _, cmds = _run(ctrl, q, lam, 300)
    assert all(c.diagnostics.stopped for c in cmds)
    assert "panda_joint1" in cmds[0].diagnostics.reason
    np.testing.assert_array_equal(q_end, q)  # held where it was
    assert _camera_angle(kin, q, q_end) < 1e-3  # (was 28.6 deg)


@pytest.mark.parametrize(
    ("fault", "reason"),
    [("nan q", "non-finite"), ("nan lam", "non-finite"), ("rcm", "RCM error")],
)
def test_track_latches_the_stop_step_would_for_its_q(panda, fault, reason):
    _, _, q0, lam0 = panda
    ctrl = _make(panda)
    q, lam, _ = _run(ctrl, q0, lam0, 3)
    if fault == "nan q":
        q = np.full_like(q, np.nan)
    elif fault == "nan lam":
        lam = float("nan")
    else:
        lam = lam + 0.05  # the shaft slid 17 mm through the trocar: an RCM error
    assert ctrl.track(Target(pixel=(400.0, 260.0)), q, lam) is None
    assert reason in ctrl.safety.latched and ctrl.mode == "hold"
    cmd = ctrl.step(q0, lam0)
    assert cmd.diagnostics.stopped and reason in cmd.diagnostics.reason


def test_track_before_any_step_raises_for_a_non_finite_q(panda):
    """With nothing finite seen there is nothing to hold: NonFiniteInput, as step."""
    _, _, q0, lam0 = panda
    ctrl = _make(panda)
    with pytest.raises(NonFiniteInput):
        ctrl.track(Target(pixel=(400.0, 260.0)), np.full_like(q0, np.nan), lam0)
    assert ctrl.safety.latched is None and ctrl.mode == "hold"


@pytest.mark.parametrize(
    ("q", "lam", "match"),
    [
        (None, "0.5", "lam must be a number"),
        (None, np.complex128(0.5), "lam must be a real number"),
        (lambda q: [str(x) for x in q], None, "q has non-numeric entries"),
        (lambda q: q.astype(complex), None, "q has non-numeric entries"),
    ],
)
def test_track_validates_q_and_lam_as_step_does(panda, q, lam, match):
    _, _, q0, lam0 = panda
    ctrl = _make(panda)
    ctrl.step(q0, lam0)
    with pytest.raises(InvalidValue, match=match):
        ctrl.track(Target(pixel=(400.0, 260.0)), q0 if q is None else q(q0),
                   lam0 if lam is None else lam)  # fmt: skip
    assert ctrl.mode == "hold" and ctrl.safety.latched is None


# -- camera-rate inputs -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("far", "reference"),
    [
        ((1e160, 260.0), (1e150, 260.0)),
        ((-1e300, 260.0), (-1e150, 260.0)),
        ((400.0, 1e300), (400.0, 1e150)),
        ((1e300, 1e300), (1e150, 1e150)),
    ],
)
def test_a_huge_pixel_aligns_to_its_direction(panda, far, reference):
    """Beyond about 1e154 px the back-projected point's squared distance overflowed, its
    direction became 0 and the alignment reported success with omega = 0 and
    misalignment 0 (a false success)."""
    _, _, q0, lam0 = panda
    out = {}
    for pixel in (far, reference):
        ctrl = _make(panda)
        ctrl.step(q0, lam0)
        out[pixel] = ctrl.track(Target(pixel=pixel), q0, lam0)
    a, b = out[far], out[reference]
    assert a.success and np.linalg.norm(b.omega) > 0.5  # a large turn toward the target
    np.testing.assert_allclose(a.omega, b.omega, atol=1e-6)
    assert abs(a.misalignment - b.misalignment) < 1e-6


@pytest.mark.parametrize(
    ("line", "field"),
    [
        ('{"x": 1' + "0" * 400 + ', "y": 2}', "x"),  # OverflowError: int too large
        ({"x": 1, "y": -(10**400)}, "y"),
        ({"x": 1, "y": 2, "D": 10**400}, "D"),
        ({"x": 1, "y": 2, "stamp": 10**400}, "stamp"),
        ({"x": 10**5000, "y": 2}, "x"),  # (str() of it raises ValueError)
    ],
)
def test_from_perception_names_a_number_too_large_for_a_float(line, field):
    with pytest.raises(InvalidValue, match=rf"'{field}'"):
        Target.from_perception(line)


def test_the_limit_and_extra_task_lists_cannot_be_reassigned(panda):
    # a reassigned `limits` was silently ignored (the stacked rows are laid out for the
    # constructor's limits): it is an error now
    ctrl = _make(panda)
    n = len(ctrl.limits)
    with pytest.raises(AttributeError):
        ctrl.limits = ctrl.limits + ctrl.limits[:1]
    with pytest.raises(AttributeError):
        ctrl.extra_tasks = ()
    with pytest.raises(AttributeError):
        ctrl._limit_set.limits = ()
    assert len(ctrl.limits) == n and isinstance(ctrl.limits, tuple)


class _CapView(Limit):
    """v_0 <= cap, returned as read-only views of buffers the limit refills each tick."""

    kind = LimitKind.VELOCITY
    name = "cap_view"

    def __init__(self, caps):
        self._G, self._h = np.zeros((1, N)), np.zeros(1)
        self._G[0, 0] = 1.0
        G, h = self._G.view(), self._h.view()
        G.flags.writeable = h.flags.writeable = False
        self.out, self.caps, self.k = LimitRows(G, h, ("cap_view",)), caps, 0

    def rows(self, state):
        self._h[0] = self.caps[min(self.k, len(self.caps) - 1)]
        self.k += 1
        return self.out


def test_a_user_limit_refilling_read_only_views_is_read_every_tick(panda):
    # the same read-only LimitRows object each tick used to be taken as constant: the cap
    # dropping to 0 at tick 5 was never seen, and qdot[0] kept rising (reported as nothing)
    _, _, q0, lam0 = panda
    lim = _CapView([1.0] * 5 + [0.0])
    ctrl = _make(panda, extra_limits=[lim])
    target = q0.copy()
    target[0] += 0.5
    ctrl.initialize(target)
    q, lam = q0.copy(), lam0
    for i in range(12):
        cmd = ctrl.step(q, lam)
        if i >= 5:
            assert cmd.qdot[0] <= 1e-9  # hqp holds the refilled cap
        q, lam = cmd.q_next, cmd.lam_next
