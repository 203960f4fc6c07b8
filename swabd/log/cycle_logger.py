"""Hands each cycle's record to the one log writer: what every command that runs the cycle uses.

Per cycle: the flat ``swabd.Cycle`` message, the arm pose, the tactile image when a new frame
arrived (the writer rate-limits and encodes it in its own thread), and ``foxglove.Log``
events for phase transitions, faults and soft-limit back-offs. The flat dict is built by the
writer thread from the (immutable) record; nothing here serialises, compresses or touches
disk.

With a live feed attached (:attr:`CycleLogger.feed`, the daemon's ``[live]``), the same
record, the same message builder and the same events are handed to it too (a deque append each:
:mod:`swabd.log.live`).
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any

from swabd.control.cycle import CycleRecord
from swabd.log.cycle_record import NO_TIMING, cycle_message
from swabd.log.live import LiveFeed
from swabd.log.schemas import ERROR, INFO, WARNING
from swabd.log.topics import TOPIC_CYCLE, TOPIC_INPUT
from swabd.log.writer import LogWriter


class CycleLogger:
    def __init__(self, writer: LogWriter, start_epoch_ns: int, limits_n: tuple[float, float]):
        self.writer = writer
        self.start_epoch_ns = start_epoch_ns  # log_time = this + the cycle clock
        self.limits_n = limits_n
        self.lossless_frames = writer.settings.lossless_frames
        self._backoff = False
        self.feed: LiveFeed | None = None  # the live feed beside the log (None: off)

    def log_time_ns(self, time_s: float) -> int:
        return self.start_epoch_ns + round(time_s * 1e9)

    def record(self, r: CycleRecord, timing: tuple[float, float] = NO_TIMING) -> None:
        """Log cycle ``r``; ``timing``: the real-time loop's (:func:`cycle_message`)."""
        w = self.writer
        t_ns = self.log_time_ns(r.time_s)
        seq = r.cycle
        # flattened in the writer thread: the record and everything it holds are immutable;
        # it keeps the cycle's new frame alive until then (counted against the byte bound)
        message = partial(cycle_message, r, w.dropped, w.dropped_bytes, self.limits_n, timing)
        pinned = r.frame.image.nbytes if r.frame is not None else 0
        w.log(TOPIC_CYCLE, t_ns, seq, message, pinned_bytes=pinned)
        if r.arm is not None:
            w.pose(t_ns, seq, r.arm.position_m, r.arm.rotvec_rad)
        feed = self.feed
        if feed is not None:
            pose = None if r.arm is None else (r.arm.position_m, r.arm.rotvec_rad)
            feed.offer(t_ns, seq, message, None if r.frame is None else r.frame.image, pose)
        if r.frame is not None:
            w.image(t_ns, seq, r.frame.image)
            if self.lossless_frames:
                w.frame(t_ns, r.frame.sequence, r.frame.capture_time_s, r.frame.image)
        d = r.decision
        if d.event:
            self.event(t_ns, INFO, f"{d.phase.value}: {d.event}")
        if r.verdict.fault:
            self.event(t_ns, ERROR, f"fault: {r.verdict.fault}")
        if r.internal_error:  # the INTERNAL fault's traceback (a repeat is not logged again)
            self.event(t_ns, ERROR, f"internal error: {r.internal_error}")
        if r.verdict.backoff != self._backoff:
            self._backoff = r.verdict.backoff
            if not self._backoff:
                state = "back in range"
            elif r.verdict.surge:  # the hard limit within the reaction horizon (issue 13)
                state = "rising fast towards the hard limit: backing off along the axis"
            else:
                state = "above the soft force limit: backing off"
            self.event(
                t_ns, WARNING, f"contact force {state} ({r.percept.force.magnitude_n:.3f} N)"
            )

    def event(self, log_time_ns: int, level: int, text: str) -> None:
        """A ``foxglove.Log`` event: to the log, and to the live feed when one is attached."""
        self.writer.event(log_time_ns, level, text)
        if self.feed is not None:
            self.feed.event(log_time_ns, level, text)

    def input(self, cycle: int, time_s: float, call: str, **fields: Any) -> None:
        """Log one call the daemon made on the cycle outside its step (``swabd.Input``,
        docs/logging.md) at ``time_s`` on the cycle's clock: replay makes it again before cycle
        ``cycle``. Never blocks."""
        message = {
            "cycle": cycle,
            "time_s": _finite(time_s),
            "call": call,
            "mode": str(fields.get("mode", "")),
            "reason": str(fields.get("reason", "")),
            "code": str(fields.get("code", "")),
            "result": str(fields.get("result", "")),
        }
        for key in ("arm_time_s", "pump_time_s", "frame_time_s"):
            message[key] = _finite(fields.get(key, math.nan))
        self.writer.log(TOPIC_INPUT, self.log_time_ns(time_s), cycle, message)


def _finite(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
