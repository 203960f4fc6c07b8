"""drivers/feedback_clock.py: the Piper's pose sample times recovered from their receptions."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.feedback_clock import FeedbackClock

PERIOD_S = 0.005


def recovered(receptions: np.ndarray, gain: float = 0.05, max_lag_s: float = 0.05) -> np.ndarray:
    clock = FeedbackClock(PERIOD_S, gain, max_lag_s)
    return np.array([clock.sample_time(float(r)) for r in receptions])


def test_regular_receptions_are_their_own_sample_times() -> None:
    samples = 10.0 + PERIOD_S * np.arange(200)
    assert np.allclose(recovered(samples + 0.0012), samples + 0.0012, atol=1e-12)


def test_delays_are_removed_and_only_the_least_delay_remains() -> None:
    """Positive, varying delays (the GIL, the scheduler, chunked reads: up to 6 ms here, one
    spike of 20 ms) are the jitter of the receptions; the recovered times keep a period's
    spacing (the velocity's differences see ~none of it)."""
    rng = np.random.default_rng(3)
    samples = PERIOD_S * np.arange(2000)
    delays = 0.0005 + rng.exponential(0.0015, samples.size).clip(0.0, 0.006)
    delays[700:704] = [0.02, 0.016, 0.011, 0.006]  # a stall: four samples arrive bunched
    received = samples + delays
    times = recovered(received)
    raw_error = np.diff(received) - PERIOD_S
    error = np.diff(times) - PERIOD_S
    assert np.abs(raw_error).max() > 0.01
    assert np.abs(error[20:]).max() < 0.15 * np.abs(raw_error).max()
    assert np.std(error[20:]) < 0.2 * np.std(raw_error)
    assert np.all(times <= received)  # never later than the reception


def test_a_slower_clock_is_followed() -> None:
    """The sender's period 1 % above nominal: the lag behind the receptions stays bounded."""
    samples = 0.00505 * np.arange(4000)
    lag = samples - recovered(samples)
    assert lag.max() < 0.002
    assert abs(np.diff(recovered(samples))[-100:].mean() - 0.00505) < 1e-6


def test_a_known_lost_sample_keeps_the_spacing() -> None:
    clock = FeedbackClock(PERIOD_S, 0.05, 0.05)
    assert clock.sample_time(1.0) == 1.0
    clock.skip()  # an incomplete pose: dropped
    assert clock.sample_time(1.0 + 2 * PERIOD_S) == pytest.approx(1.0 + 2 * PERIOD_S)


def test_a_gap_never_lags_more_than_the_limit() -> None:
    clock = FeedbackClock(PERIOD_S, 0.05, 0.05)
    clock.sample_time(0.0)
    assert clock.sample_time(1.0) == pytest.approx(0.95)


@pytest.mark.parametrize(
    ("period_s", "gain", "max_lag_s"), [(0.0, 0.05, 0.05), (0.005, 0.0, 0.05), (0.005, 0.05, -1)]
)
def test_bad_settings_are_refused(period_s: float, gain: float, max_lag_s: float) -> None:
    with pytest.raises(ValueError, match="must be"):
        FeedbackClock(period_s, gain, max_lag_s)
