"""The tactile camera's frame clock: when a frame was exposed, from its arrival and sequence.

A UVC camera exposes its frames on its own regular clock (60 fps, a fraction of a ms of
jitter), but the driver only has each frame's arrival (V4L2's buffer stamp: the last byte in),
and the path from the sensor to the driver varies: a spread of a few ms, and now and then a
frame a whole period late (a busy USB host, a decoder stall). Dating a frame by its arrival
puts that spread into every rate computed between two frames: a late frame followed by one on
time looks like the same film ~1 ms apart, and a 0.005 N step over 1 ms is a 5 N/s "surge"
(measured: `swabd sim`, episode 1 of seed 1, a false surge back-off out of the mouth).

The exposures lie on a grid ``t0 + n T`` (``T`` the nominal period, ``n`` the frame's sequence
number, which counts lost frames too). Each arrival is that grid point plus a latency of at
least the fastest path, so the grid point of frame ``k`` is bounded by every recent arrival:
``arrival_j + (n_k - n_j) T`` for the last ``frames`` frames ``j``. Their least is the frame's
arrival on the fastest path: a late frame is dated as if it came on time, and the spread drops
to the least of ``frames`` draws. The caller subtracts that fastest latency ([tactile]
camera_latency_s). The window follows a camera clock a little off the nominal rate (an error of
``frames`` x the rate error x T: 0.2 ms at 0.1 % over 12 frames) and forgets a restart or a
silence (a sequence that goes back, or no frame for ``_SILENCE_PERIODS`` periods: a new phase).
A driver whose sequence does not count the frames lost before it (OpenCV's, drivers/camera.py,
numbers the frames it retrieves) sees a loss as every later frame arriving a period late: after
``_SLIP_FRAMES`` such frames in a row (a late frame is a single one) the clock keeps only them.
"""

from __future__ import annotations

import collections
import math

#: no frame for this many nominal periods: the stream may have restarted on a new phase
_SILENCE_PERIODS = 4.0
#: this many frames in a row half a period or more later than the clock: the clock slipped
_SLIP_FRAMES = 3


class FrameClock:
    """Dates frames by the camera's regular clock (see the module's docstring)."""

    def __init__(self, period_s: float, frames: int) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"frame clock: period {period_s!r} s: must be a positive number")
        if frames < 1:
            raise ValueError(f"frame clock: window of {frames!r} frames: must be at least 1")
        self.period_s = period_s
        self._recent: collections.deque[tuple[int, float]] = collections.deque(maxlen=frames)
        self._late = 0  # frames in a row half a period or more later than the clock

    def reset(self) -> None:
        self._recent.clear()
        self._late = 0

    def stamp(self, sequence: int, arrival_s: float) -> float:
        """The arrival ``sequence`` would have had on the fastest path (<= ``arrival_s``)."""
        recent = self._recent
        if recent:
            last_sequence, last_arrival = recent[-1]
            silent = arrival_s - last_arrival > _SILENCE_PERIODS * self.period_s
            if sequence <= last_sequence or silent or not math.isfinite(arrival_s):
                self.reset()
        recent.append((sequence, arrival_s))
        period = self.period_s
        stamp = min(a + (sequence - n) * period for n, a in recent)
        self._late = self._late + 1 if arrival_s - stamp >= 0.5 * period else 0
        if self._late >= _SLIP_FRAMES:
            kept = list(recent)[-_SLIP_FRAMES:]
            self.reset()
            recent.extend(kept)
            stamp = min(a + (sequence - n) * period for n, a in recent)
        return stamp
