"""Axial regulation: the update law, its bounds and its sign."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rcmctl.control.axial import AxialRegulator
from rcmctl.errors import InvalidValue, NonFiniteInput


def test_update_law_and_clip():
    reg = AxialRegulator(0.35, 0.9, k_d=-0.1, lambda_target=0.7)
    assert reg.update(0.5) == pytest.approx(0.65)  # too far -> deeper -> smaller lambda
    assert reg.update(-1.0) == pytest.approx(0.75)
    for _ in range(100):
        reg.update(1.0)
    assert reg.lambda_target == 0.35
    reg.reset(2.0)
    assert reg.lambda_target == 0.9


@given(st.lists(st.floats(-5, 5), min_size=1, max_size=30))
def test_target_stays_in_range(errors):
    reg = AxialRegulator(0.3, 0.95, k_d=-0.05, lambda_target=0.6)
    for e in errors:
        lam = reg.update(e)
        assert 0.3 <= lam <= 0.95


def test_deadband():
    reg = AxialRegulator(0.3, 0.95, k_d=-0.05, lambda_target=0.6, deadband=0.1)
    assert reg.update(0.05) == 0.6
    assert reg.update(0.2) == pytest.approx(0.59)


def test_wrong_sign_and_bad_values_raise():
    with pytest.raises(InvalidValue, match="k_d must be < 0"):
        AxialRegulator(0.3, 0.9, k_d=0.05)
    with pytest.raises(InvalidValue, match="lambda_min < lambda_max"):
        AxialRegulator(0.9, 0.3)
    reg = AxialRegulator(0.3, 0.9)
    with pytest.raises(NonFiniteInput, match="depth_error"):
        reg.update(np.nan)
