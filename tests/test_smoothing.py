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
