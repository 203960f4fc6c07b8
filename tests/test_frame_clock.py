"""The tactile frame clock: frames dated by the camera's regular clock, not their arrival."""

from __future__ import annotations

import numpy as np
import pytest

from swabd.sensing.frame_clock import FrameClock

PERIOD_S = 1.0 / 60.0
LATENCY_S = 0.005


def _arrivals(spread_s: np.ndarray, late: set[int]) -> list[float]:
    """Arrivals of frames exposed at k T: the latency, a spread, late frames a period later,
    in order (a UVC stream: never before the frame before)."""
    out: list[float] = []
    for k, extra in enumerate(spread_s):
        a = k * PERIOD_S + LATENCY_S + float(extra) + (PERIOD_S if k in late else 0.0)
        out.append(max(a, out[-1]) if out else a)
    return out


def test_a_late_frame_is_dated_as_if_it_came_on_time() -> None:
    rng = np.random.default_rng(3)
    spread = 0.002 * np.abs(rng.standard_normal(200))
    late = {40, 41, 97, 150}
    clock = FrameClock(PERIOD_S, 12)
    errors = []
    for k, arrival in enumerate(_arrivals(spread, late)):
        exposure = clock.stamp(k, arrival) - LATENCY_S
        assert exposure <= arrival - LATENCY_S + 1e-12  # never after what the arrival says
        errors.append(exposure - k * PERIOD_S)
    steady = np.array(errors[12:])
    # by arrival the late frames are a whole period off; on the clock well under a ms
    assert np.max(np.abs(steady)) < 0.001
    # the rate between two frames: a late frame followed by one on time is ~T apart again
    stamps = [k * PERIOD_S + e for k, e in enumerate(errors)]
    assert min(np.diff(stamps[12:])) > 0.9 * PERIOD_S


def test_lost_frames_leave_a_gap_in_the_sequence_and_the_clock_holds() -> None:
    clock = FrameClock(PERIOD_S, 12)
    for k in (0, 1, 2, 4, 5, 8, 9):  # 3, 6 and 7 lost
        exposure = clock.stamp(k, k * PERIOD_S + LATENCY_S) - LATENCY_S
        assert exposure == pytest.approx(k * PERIOD_S, abs=1e-12)


def test_a_restart_or_a_silence_starts_the_clock_anew() -> None:
    clock = FrameClock(PERIOD_S, 12)
    for k in range(20):
        clock.stamp(k, k * PERIOD_S + LATENCY_S)
    # the stream restarts on a later phase (sequence from 0 again): not dated by the old phase
    t = 20 * PERIOD_S + 0.007
    assert clock.stamp(0, t) == t
    # a long silence, then the same sequence goes on at a new phase
    t2 = t + 10 * PERIOD_S + 0.004
    assert clock.stamp(11, t2) == t2


def test_a_camera_slower_than_nominal_is_followed() -> None:
    period = PERIOD_S * 1.001  # the camera's clock 0.1 % slow
    clock = FrameClock(PERIOD_S, 12)
    worst = 0.0
    for k in range(600):
        arrival = k * period + LATENCY_S
        worst = max(worst, arrival - clock.stamp(k, arrival))
    assert worst < 12 * 0.001 * PERIOD_S + 1e-9  # the window's bound, not a drift that grows


@pytest.mark.parametrize(("period", "frames"), [(0.0, 12), (float("nan"), 12), (PERIOD_S, 0)])
def test_bad_settings_are_refused(period: float, frames: int) -> None:
    with pytest.raises(ValueError, match="frame clock"):
        FrameClock(period, frames)


def test_a_loss_the_sequence_does_not_count_is_followed_after_three_frames() -> None:
    """OpenCV numbers the frames it retrieves: a lost frame looks like every later one late."""
    clock = FrameClock(PERIOD_S, 12)
    for k in range(20):
        clock.stamp(k, k * PERIOD_S + LATENCY_S)
    errors = []
    for k in range(20, 40):  # exposed one slot later than their number says (one frame lost)
        arrival = (k + 1) * PERIOD_S + LATENCY_S
        errors.append(arrival - clock.stamp(k, arrival))
    assert errors[0] == pytest.approx(PERIOD_S)  # the first could be a late frame
    assert max(abs(e) for e in errors[2:]) < 1e-9  # from the third on, on the new phase
