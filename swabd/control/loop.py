"""The clocks that drive the cycle: the real-time scheduler and the stepped simulation clock.

:class:`RealTimeLoop` runs a callable at a fixed period on absolute deadlines of the monotonic
clock: it sleeps until shortly before the deadline, then spins; a cycle that ends after the
next deadline makes the loop skip the missed deadlines (counted, never caught up), as
ros2_control's loop does. :class:`SteppedClock` is the same contract in simulated time.

:func:`prepare_process` does the start-up work that must not happen while moving: a full
garbage collection then ``gc.freeze()`` (and automatic collection off while moving),
``SCHED_FIFO`` (at ``helper_priority`` for the threads started afterwards; the loop raises its
own thread to ``realtime_priority``) and ``mlockall`` where the process is permitted, and a
one-line status saying what was granted; OpenCV's worker pool sized (``[loop]
opencv_threads``).

:class:`RunningStats` keeps fixed-size statistics (count, mean, max, and a fixed histogram for
percentiles): no list grows while the loop runs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2

from swabd.core.config import ConfigError, param, settings_class


@settings_class
class LoopSettings:
    """[loop]: the real-time scheduler."""

    spin_margin_s: float = param(
        "sleep until this long before a deadline, then spin", min=0.0, max=0.01
    )
    realtime_priority: int = param(
        "SCHED_FIFO priority of the cycle's thread when permitted", min=2, max=99
    )
    helper_priority: int = param(
        "SCHED_FIFO priority of the helper threads (below realtime_priority)", min=1, max=98
    )
    lock_memory: bool = param("mlockall(MCL_CURRENT | MCL_FUTURE) when permitted")
    require_realtime: bool = param(
        "refuse to enable motion unless SCHED_FIFO and mlockall were granted"
    )
    helper_work_s: float = param(
        "longest unit of helper-thread work (one log record): helpers stop this long before "
        "the spin margin",
        min=0.0,
        max=0.005,
    )
    switch_interval_s: float = param(
        "sys.setswitchinterval: how long a helper thread may hold the GIL", min=1e-5, max=0.01
    )
    opencv_threads: int = param(
        "cv2.setNumThreads: OpenCV's worker pool for the cycle's image work (1: none)",
        min=1,
        max=64,
    )
    stats_max_us: float = param(
        "timing histograms: top of the binned range (beyond: the last bin), us",
        min=100.0,
        max=1e6,
    )
    stats_bin_us: float = param("timing histograms: bin width, us", min=0.1, max=1000.0)

    def validate(self) -> None:
        if self.helper_priority >= self.realtime_priority:
            raise ConfigError(
                f"helper_priority = {self.helper_priority}: must be below realtime_priority = "
                f"{self.realtime_priority} (the cycle preempts its helpers, never the reverse)"
            )
        if self.stats_bin_us >= self.stats_max_us:
            raise ConfigError(
                f"stats_bin_us = {self.stats_bin_us}: must be below stats_max_us = "
                f"{self.stats_max_us}"
            )


class RunningStats:
    """Count, mean, max and percentiles from a fixed histogram of ``bin_us`` bins up to
    ``max_us`` (``[loop] stats_max_us``, ``stats_bin_us``); larger values count in the last."""

    def __init__(self, max_us: float, bin_us: float) -> None:
        self.bin_us = bin_us
        self.bins = [0] * (int(max_us / bin_us) + 1)
        self.count = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, value_us: float) -> None:
        self.count += 1
        self.total += value_us
        if value_us > self.max:
            self.max = value_us
        index = int(value_us / self.bin_us)
        self.bins[min(max(index, 0), len(self.bins) - 1)] += 1

    def percentile(self, q: float) -> float:
        """The upper edge of the bin holding the q-th percentile (NaN when empty)."""
        if self.count == 0:
            return math.nan
        rank = q / 100.0 * self.count
        seen = 0
        for i, n in enumerate(self.bins):
            seen += n
            if seen >= rank and n:
                return min((i + 1) * self.bin_us, self.max)
        return self.max

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def summary(self) -> dict[str, float]:
        return {
            "count": self.count,
            "median": self.percentile(50),
            "p99": self.percentile(99),
            "p999": self.percentile(99.9),
            "max": self.max if self.count else math.nan,
            "mean": self.mean,
        }


@dataclass(frozen=True)
class ProcessStatus:
    gc_frozen: bool
    sched_fifo: bool
    mlockall: bool
    detail: str

    @property
    def realtime(self) -> bool:
        return self.sched_fifo and self.mlockall

    def line(self) -> str:
        def yes(flag: bool) -> str:
            return "granted" if flag else "not granted"

        return (
            f"real-time: SCHED_FIFO {yes(self.sched_fifo)}, mlockall {yes(self.mlockall)}, "
            f"gc {'frozen' if self.gc_frozen else 'active'}"
            + (f" ({self.detail})" if self.detail else "")
        )


MCL_CURRENT, MCL_FUTURE = 1, 2


def prepare_process(settings: LoopSettings) -> ProcessStatus:
    """Once at start-up: collect and freeze the heap, then ask for real-time scheduling."""
    gc.collect()
    gc.freeze()
    gc.disable()  # no collections while moving; the cycle allocates little and frees it
    sys.setswitchinterval(settings.switch_interval_s)
    cv2.setNumThreads(settings.opencv_threads)
    notes = []
    fifo = False
    try:
        # helper_priority first: the threads started from here on (log writer, the drivers'
        # readers and senders, control socket) inherit it; RealTimeLoop.run raises the cycle's
        # own thread to realtime_priority. Helpers must be real-time too: they share the GIL
        # with the cycle, and one preempted by a normal process while holding it stalls the
        # cycle (`swabd bench loop` beside two busy processes: max period error 2.6-5.0 ms
        # with SCHED_OTHER helpers, 0.24-3.3 ms with real-time ones; docs/daemon.md)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.helper_priority))
        fifo = True
    except (PermissionError, OSError, AttributeError) as exc:
        notes.append(f"SCHED_FIFO: {getattr(exc, 'strerror', None) or exc}")
    locked = False
    if settings.lock_memory:
        libc_name = ctypes.util.find_library("c")
        try:
            libc = ctypes.CDLL(libc_name, use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                locked = True
            else:
                notes.append(f"mlockall: {os.strerror(ctypes.get_errno())}")
        except OSError as exc:
            notes.append(f"mlockall: {exc}")
    return ProcessStatus(True, fifo, locked, "; ".join(notes))


def set_fifo_priority(priority: int) -> bool:
    """The calling thread's SCHED_FIFO priority, if it is SCHED_FIFO (prepare_process was
    granted it); True if set."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return False
        os.sched_setparam(0, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError):
        return False
    return True


@dataclass
class LoopStats:
    """What the loop measured: period error and overruns (fixed size)."""

    period_error_us: RunningStats
    compute_us: RunningStats
    missed_deadlines: int = 0
    consecutive_misses: int = 0
    cycles: int = 0


class RealTimeLoop:
    """Calls ``body(time_s)`` every ``period_s`` on absolute monotonic deadlines.

    ``time_s`` is the cycle's deadline on the monotonic clock (the time the cycle is for): after
    skipped deadlines it has moved on by as many periods, so the step between cycle times (the
    cycle's Δt, clamped by the AVF for eq. 6) counts them, while the wake-up jitter stays out
    of the control (it is the period error, measured here). ``body`` returns False to stop the
    loop.
    """

    def __init__(
        self,
        period_s: float,
        settings: LoopSettings,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.period_s = period_s
        self.settings = settings
        self.clock = clock
        self.sleep = sleep
        self.stats = LoopStats(
            RunningStats(settings.stats_max_us, settings.stats_bin_us),
            RunningStats(settings.stats_max_us, settings.stats_bin_us),
        )
        # the quiet window helpers keep out of (wait_for_slack): from guard_s before a deadline
        # until the cycle body has finished
        self.guard_s = settings.spin_margin_s + settings.helper_work_s
        self._deadline = math.inf
        self._in_body = False
        self._body_done = threading.Event()
        # the cycle's own timing, for the body to log: how late this cycle woke after its
        # deadline, and how long the previous body took (NaN before the first)
        self.late_s = math.nan
        self.last_body_s = math.nan

    def run(self, body: Callable[[float], bool], cycles: int = 0) -> LoopStats:
        """Run ``body`` every period; this thread at ``realtime_priority`` meanwhile (when
        SCHED_FIFO was granted), back at ``helper_priority`` after: threads it starts later
        must not share the cycle's priority."""
        raised = set_fifo_priority(self.settings.realtime_priority)
        try:
            return self._run(body, cycles)
        finally:
            if raised:
                set_fifo_priority(self.settings.helper_priority)

    def _run(self, body: Callable[[float], bool], cycles: int) -> LoopStats:
        s, period, clock = self.settings, self.period_s, self.clock
        deadline = clock() + period
        stats = self.stats
        while cycles == 0 or stats.cycles < cycles:
            # sleep until shortly before the deadline, then spin: sleep alone wakes late
            self._deadline = deadline
            remaining = deadline - clock() - s.spin_margin_s
            if remaining > 0.0:
                self.sleep(remaining)
            now = clock()
            while now < deadline:
                now = clock()
            stats.period_error_us.add((now - deadline) * 1e6)
            self.late_s = now - deadline
            self._in_body = True
            self._body_done.clear()
            keep_going = body(deadline)
            self._in_body = False
            self._body_done.set()
            end = clock()
            stats.compute_us.add((end - now) * 1e6)
            self.last_body_s = end - now
            stats.cycles += 1
            deadline += period
            if end > deadline:  # overran: skip the deadlines already missed, never catch up
                missed = int((end - deadline) / period) + 1
                stats.missed_deadlines += missed
                stats.consecutive_misses += missed
                deadline += missed * period
            else:
                stats.consecutive_misses = 0
            if not keep_going:
                break
        self._deadline = math.inf
        self._body_done.set()
        return stats

    def wait_for_slack(self) -> None:
        """For helper threads (the log writer), before a unit of GIL-holding work: returns
        at once outside the quiet window, else sleeps (GIL released) until the cycle is done.

        Python threads share one GIL: a helper holding it when the deadline comes delays the
        cycle by up to the switch interval. The window starts ``guard_s`` before each deadline
        (the spin margin plus the longest unit of helper work) and ends with the cycle body.
        Bounded: never waits longer than two periods."""
        give_up = self.clock() + 2 * self.period_s
        while self.clock() < give_up:
            if self._in_body:
                self._body_done.wait(self.period_s)
                continue
            until_window = self._deadline - self.guard_s - self.clock()
            if until_window > 0.0:
                return
            # inside the window before the deadline: let the cycle start, then wait for it
            time.sleep(max(self._deadline - self.clock(), 0.0) + 1e-4)


class SteppedClock:
    """Simulated time: the same contract as :class:`RealTimeLoop`, as fast as possible."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.cycles = 0

    def run(self, body: Callable[[float], bool], cycles: int = 0) -> int:
        while cycles == 0 or self.cycles < cycles:
            time_s = self.cycles * self.period_s
            self.cycles += 1
            if not body(time_s):
                break
        return self.cycles
