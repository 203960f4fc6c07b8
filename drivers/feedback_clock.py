"""Sample times of a periodic feedback stream, recovered from the times it was received.

The Piper samples its end pose every feedback period on its own clock (docs/piper_can.md: ~200
Hz) and its frames carry no time stamp. The host receives each sample after a delay that is
never negative and varies: the reader thread waits for the interpreter lock (held by the cycle
for up to a few ms, and Python's switch interval is 5 ms), for the scheduler, or for a USB-CAN
adapter that delivers frames in chunks. A velocity from differences of reception times carries
that jitter: 5 ms over the 20 ms window at 60 mm/s is 15 mm/s (a loopback run measured 49-81
mm/s at a steady 59 mm/s and faulted arm_tracking).

:class:`FeedbackClock` recovers the sample times as the lower envelope of the receptions (the
samples least delayed mark the sender's clock): each sample is expected one period after the
previous one's estimate; one received earlier than that moves the estimate to its reception
(it was less delayed than assumed); one received later moves it up by only ``gain`` of the
excess, so a sender whose clock runs slower than nominal, or a delay that lasts, is followed
over ~1/gain samples while a one-off delay barely moves it. The estimate never lags a
reception by more than ``max_lag_s`` (beyond that the stream had a gap, not a delay).
"""

from __future__ import annotations

import math


class FeedbackClock:
    """Recovered sample times of a stream sent every ``period_s`` (see the module doc)."""

    def __init__(self, period_s: float, gain: float, max_lag_s: float) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s = {period_s}: must be > 0")
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain = {gain}: must be in (0, 1]")
        if not max_lag_s >= 0.0:
            raise ValueError(f"max_lag_s = {max_lag_s}: must be >= 0")
        self.period_s = period_s
        self.gain = gain
        self.max_lag_s = max_lag_s
        self.reset()

    def reset(self) -> None:
        """Forget the stream (a new connection): the next sample starts the clock."""
        self._last_s = math.nan
        self._missed = 0

    def skip(self) -> None:
        """A sample known lost (e.g. an incomplete pose): the next one is a period later."""
        self._missed += 1

    def sample_time(self, received_s: float) -> float:
        """The sample time of the sample received at ``received_s``."""
        if math.isnan(self._last_s):
            estimate = received_s
        else:
            expected = self._last_s + self.period_s * (1 + self._missed)
            if received_s <= expected:
                estimate = received_s
            else:
                estimate = max(
                    expected + self.gain * (received_s - expected), received_s - self.max_lag_s
                )
        self._missed = 0
        self._last_s = estimate
        return estimate
