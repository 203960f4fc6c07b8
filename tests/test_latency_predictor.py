"""The tactile offset carried from a frame's exposure to the cycle by the arm's measured motion
(swabd/sensing/latency.py): the displacement it reads, the gain's sign, and the two rules that
keep a wrong gain harmless (no prediction out of contact, never across zero)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from swabd.core.hal import ArmState
from swabd.sensing.latency import HISTORY, ArmMotionPredictor

ZERO = np.zeros(3)


def arm(t_s: float, x_m: float, rotvec: np.ndarray = ZERO) -> ArmState:
    return ArmState(np.array([x_m, 0.0, 0.3]), rotvec, ZERO, True, t_s)


def moving(predictor: ArmMotionPredictor, speed_mps: float, until_s: float) -> None:
    """The arm moving along world x at ``speed_mps``, sampled every 8 ms up to ``until_s``."""
    for k in range(round(until_s / 0.008) + 1):
        t = k * 0.008
        predictor.observe(arm(t, 0.1 + speed_mps * t))


def test_the_displacement_since_an_exposure_is_interpolated_between_samples() -> None:
    p = ArmMotionPredictor((1.0, 1.0, 1.2), 0.5)
    moving(p, 0.02, 0.2)
    moved = p.displacement_tool_m(0.2 - 0.045)  # between two samples
    assert moved == pytest.approx([0.02 * 0.045, 0.0, 0.0], abs=1e-12)


def test_the_displacement_is_in_the_newest_tool_frame() -> None:
    p = ArmMotionPredictor((1.0, 1.0, 1.2), 0.5)
    turned = np.array([0.0, 0.0, math.pi / 2])  # tool x along world y, tool y along -world x
    for k in range(10):
        p.observe(arm(k * 0.008, 0.1 + 0.01 * k, turned))
    moved = p.displacement_tool_m(0.0)
    assert moved == pytest.approx([0.0, -0.09, 0.0], abs=1e-12)


def test_moving_into_a_contact_raises_it_and_away_lowers_it() -> None:
    """Δt = -G Δp: a tool moving +x presses a wall on +x, whose t_x is negative."""
    p = ArmMotionPredictor((1.0, 1.0, 1.2), 0.5)
    moving(p, 0.02, 0.2)  # +x at 20 mm/s: 0.9 mm in 45 ms
    t = np.array([-5.0, 0.0, 0.0])
    assert p.predict(t, 0.2 - 0.045) == pytest.approx([-5.9, 0.0, 0.0])
    assert p.predict(-t, 0.2 - 0.045) == pytest.approx([4.1, 0.0, 0.0])


def test_an_axis_out_of_contact_is_not_predicted() -> None:
    p = ArmMotionPredictor((1.0, 1.0, 1.2), 0.5)
    moving(p, 0.02, 0.2)
    t = np.array([-0.3, 0.0, math.nan])  # a free tip's noise, and an axis without a value
    out = p.predict(t, 0.1)
    assert out[0] == -0.3 and out[1] == 0.0 and math.isnan(out[2])


def test_a_prediction_never_crosses_zero() -> None:
    """A contact the arm leaves faster than the frames show ends; it does not turn into a pull
    (the constant-velocity filter predicted 0.29 N for a contact that had ended)."""
    p = ArmMotionPredictor((1.0, 1.0, 1.2), 0.5)
    moving(p, -0.06, 0.2)  # away from a +x wall at 60 mm/s: 3 mm in 50 ms
    assert p.predict(np.array([-2.0, 0.0, 0.0]), 0.15)[0] == 0.0


def test_no_history_spanning_the_exposure_predicts_nothing() -> None:
    p = ArmMotionPredictor((1.0, 1.0, 1.2), 0.5)
    t = np.array([-5.0, 0.0, 0.0])
    assert p.predict(t, 0.0) is t  # no samples
    moving(p, 0.02, 8 * 0.008 * HISTORY)  # a long run: the ring keeps the newest HISTORY
    assert p.displacement_tool_m(0.0) is None  # older than the history
    assert p.displacement_tool_m(math.nan) is None
    p.forget()
    assert p.displacement_tool_m(1.0) is None


def test_a_stale_repeated_or_non_finite_arm_sample_is_ignored() -> None:
    p = ArmMotionPredictor((1.0, 1.0, 1.2), 0.5)
    p.observe(arm(0.0, 0.1))
    p.observe(arm(0.008, 0.1002))
    p.observe(arm(0.008, 0.5))  # the same stamp again (no new feedback this cycle)
    p.observe(arm(0.004, 0.5))  # older
    p.observe(arm(0.016, math.nan))
    p.observe(ArmState(np.array([0.5, 0.0, 0.3]), ZERO, ZERO, True, math.inf))
    p.observe(None)
    assert p.displacement_tool_m(0.0) == pytest.approx([0.0002, 0.0, 0.0], abs=1e-12)
