"""The real-time scheduler's logic on a fake clock (no wall-clock thresholds)."""

from __future__ import annotations

import itertools
import tomllib
from pathlib import Path

import pytest

from swabd.control.loop import LoopSettings, RealTimeLoop, RunningStats, SteppedClock
from swabd.core.config import ConfigError, parse_section

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def settings() -> LoopSettings:
    raw = tomllib.loads((ROOT / "config.toml").read_text())["loop"]
    return parse_section(LoopSettings, raw, "loop")


class FakeClock:
    """Time advances only when the loop sleeps, spins (1 us per read) or the body works."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        self.now += 1e-6
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds + 50e-6  # the kernel wakes a little late


def test_deadlines_are_absolute_and_met(settings: LoopSettings) -> None:
    clock = FakeClock()
    loop = RealTimeLoop(0.008, settings, clock, clock.sleep)
    times: list[float] = []

    def body(time_s: float) -> bool:
        times.append(time_s)
        clock.now += 0.0003  # 0.3 ms of work
        return True

    stats = loop.run(body, cycles=100)
    assert stats.cycles == 100 and stats.missed_deadlines == 0
    steps = [b - a for a, b in itertools.pairwise(times)]
    assert all(s == pytest.approx(0.008, abs=1e-12) for s in steps)  # no drift
    # woken early by the spin margin, then spun to the deadline: lateness of a few us
    assert stats.period_error_us.max < 20.0


def test_overruns_skip_missed_cycles_and_are_counted(settings: LoopSettings) -> None:
    clock = FakeClock()
    loop = RealTimeLoop(0.008, settings, clock, clock.sleep)
    times: list[float] = []

    def body(time_s: float) -> bool:
        times.append(time_s)
        if len(times) == 10:
            clock.now += 0.030  # one cycle takes 30 ms: deadlines 11..13 are gone
        return True

    stats = loop.run(body, cycles=20)
    assert stats.missed_deadlines == 3
    gap = times[10] - times[9]
    # skipped, never caught up: the cycle time moves on by the missed periods (its Δt counts them)
    assert gap == pytest.approx(4 * 0.008, abs=1e-9)


def test_body_can_stop_the_loop(settings: LoopSettings) -> None:
    clock = FakeClock()
    loop = RealTimeLoop(0.008, settings, clock, clock.sleep)
    stats = loop.run(lambda t: False)
    assert stats.cycles == 1


def test_stepped_clock_is_the_same_contract() -> None:
    times: list[float] = []
    SteppedClock(0.008).run(lambda t: times.append(t) or len(times) < 5)
    assert times == pytest.approx([0.0, 0.008, 0.016, 0.024, 0.032])


def test_running_stats_are_fixed_size_percentiles() -> None:
    stats = RunningStats(max_us=1000.0, bin_us=1.0)
    size = len(stats.bins)
    for v in range(1, 1001):
        stats.add(float(v))
    stats.add(5000.0)  # beyond the histogram: counted in the last bin, max kept exactly
    assert len(stats.bins) == size
    assert stats.percentile(50) == pytest.approx(501, abs=2)
    assert stats.percentile(99) == pytest.approx(991, abs=2)
    assert stats.max == 5000.0 and stats.count == 1001


def test_the_loop_s_histograms_take_their_range_from_loop_settings(settings: LoopSettings) -> None:
    loop = RealTimeLoop(0.008, settings)
    for stats in (loop.stats.period_error_us, loop.stats.compute_us):
        assert stats.bin_us == settings.stats_bin_us
        assert len(stats.bins) == int(settings.stats_max_us / settings.stats_bin_us) + 1
    raw = tomllib.loads((ROOT / "config.toml").read_text())["loop"]
    raw["stats_max_us"], raw["stats_bin_us"] = 100.0, 200.0  # each within its bounds
    with pytest.raises(ConfigError, match=r"stats_bin_us = 200\.0: must be below stats_max_us"):
        parse_section(LoopSettings, raw, "loop")


def test_helpers_pass_the_gate_outside_the_quiet_window_only(settings: LoopSettings) -> None:
    """wait_for_slack: at once far from a deadline; past the deadline when inside the window."""
    import time

    loop = RealTimeLoop(0.008, settings)
    loop._deadline = time.monotonic() + 1.0  # far away: no wait
    start = time.monotonic()
    loop.wait_for_slack()
    assert time.monotonic() - start < loop._deadline - start - loop.guard_s
    loop._deadline = deadline = time.monotonic() + loop.guard_s / 2  # inside the window
    loop.wait_for_slack()
    assert time.monotonic() >= deadline  # let the cycle have its deadline first


def test_the_gate_is_open_while_no_loop_runs(settings: LoopSettings) -> None:
    clock = FakeClock()
    loop = RealTimeLoop(0.008, settings, clock, clock.sleep)
    loop.run(lambda t: False)
    loop.wait_for_slack()  # returns: the deadline is gone once the loop has stopped


def test_helpers_are_real_time_below_the_cycle() -> None:
    """prepare_process: SCHED_FIFO at helper_priority, inherited by every thread started
    afterwards (they share the GIL with the cycle: a helper preempted by a normal process while
    holding it would stall the cycle); RealTimeLoop.run raises its own thread to
    realtime_priority, so the cycle preempts a busy helper. In a child process: the test
    runner must stay as it is."""
    import subprocess
    import sys

    script = f"""
import os, threading, tomllib
from swabd.core.config import ConfigError, parse_section
from swabd.control.loop import LoopSettings, RealTimeLoop, prepare_process
raw = tomllib.loads(open({str(ROOT / "config.toml")!r}).read())["loop"]
settings = parse_section(LoopSettings, raw, "loop")
status = prepare_process(settings)
def scheduling():
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
helper = []
thread = threading.Thread(target=lambda: helper.append(scheduling()))
thread.start(); thread.join()
cycle = []
RealTimeLoop(0.001, settings).run(lambda t: cycle.append(scheduling()) is None, cycles=2)
after = scheduling()  # back at helper_priority: threads started now must not share the cycle's
want = settings.helper_priority, settings.realtime_priority
print(status.sched_fifo, *helper[0], *cycle[-1], *want, *after)
"""
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=ROOT
    ).stdout.split()
    import os

    if out[0] != "True":
        pytest.skip("SCHED_FIFO not permitted here")
    helper_policy, helper_priority, cycle_policy, cycle_priority = map(int, out[1:5])
    want_helper, want_cycle, after_policy, after_priority = map(int, out[5:])
    assert helper_policy == cycle_policy == after_policy == os.SCHED_FIFO
    assert (helper_priority, cycle_priority) == (want_helper, want_cycle)
    assert helper_priority < cycle_priority and after_priority == helper_priority


def test_helper_priority_must_be_below_the_cycle_s(settings: LoopSettings) -> None:
    raw = tomllib.loads((ROOT / "config.toml").read_text())["loop"]
    raw["helper_priority"] = raw["realtime_priority"]
    with pytest.raises(ConfigError, match="helper_priority = 80: must be below realtime_priority"):
        parse_section(LoopSettings, raw, "loop")
