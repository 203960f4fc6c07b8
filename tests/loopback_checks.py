"""What a loopback sampling that a stall ended must show: the stall's fault codes and the fault
table's reaction (tests/test_loopback.py, test_loopback_kill.py, test_internal_fault.py).

Codes, never the reasons' words: the old checks accepted any reason containing "stale" and
skipped the tip check whenever the arm had stopped in place.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from swabd.app.loopback import (
    FIELD_INDEX,
    Trace,
    escalation_codes,
    get_json,
    read_cycles,
    resumed_retracts,
    samplings,
    stop_in_place,
    stopped_in_place,
    tip_depth,
)
from swabd.app.registry import Config
from swabd.app.stalls import fault_after_stall, stale_limits
from swabd.core.faults import (
    FAULT_TABLE,
    SAFE_RETRACT,
    FaultCode,
    code_of,
    escalates_during_retract,
    resumes_after_stop,
    stops_at_once,
)

#: What a stall of this shared VM's threads (~30-120 ms: the daemon's loop, its drivers' reader
#: threads, or ``swabd sim-serve``'s emulators) makes the daemon fault on: its own missed
#: deadlines, an input older than its limit (the known caveat: arm feedback 31-38 ms old
#: against 30 ms on a loaded machine), or a driver that saw its link go quiet (the Piper's "no
#: frame for", the camera's "no new frame", the pumps' telemetry timeout).
STALL_CODES = frozenset(
    {
        FaultCode.DEADLINE,
        FaultCode.ARM_STALE,
        FaultCode.PUMP_STALE,
        FaultCode.FRAME_STALE,
        FaultCode.ARM_LINK,
        FaultCode.CAMERA_LINK,
        FaultCode.PUMP_LINK,
    }
)


def braking_distance_m(config: Config, stop: dict[str, Any]) -> float:
    """The farthest the arm may go after a stop (the loopback's ``stop``): from the newest
    measured TCP the stopping cycle had (``arm_age_s`` old) at the fastest the supervisor lets
    it move there (the phase's speed limit x speed_tolerance; the outside one when the tip is
    unknown), through the arm's response (delay, then its slower lag) and the smoother's
    braking (the jerk ramp, then the deceleration), plus the measurement's noise."""
    s, m = config.safety, config.motion
    depth = stop["tip_depth_m"]
    inside = depth is not None and depth > 0.0
    limit = s.speed_limit_inside_mps if inside else s.speed_limit_outside_mps
    speed = limit * s.speed_tolerance
    a, j = m.max_linear_acceleration_mps2, m.max_linear_jerk_mps3
    lag_s = max(s.arm_velocity_time_constant_s, s.arm_pose_time_constant_s)
    reaction_s = stop["arm_age_s"] + s.arm_response_delay_s + lag_s + a / j
    noise_m = 4.0 * config.sim.arm.feedback_position_noise_m
    return speed * reaction_s + speed * speed / (2.0 * a) + noise_m


def assert_the_fault_tables_reaction(config: Config, result: dict[str, Any]) -> None:
    """A loopback sampling (``run_loopback``'s result) that latched a fault ended as the fault
    table says: HOLD; a "safe retract" code with the true tip out of the mouth; a "stop" code
    (or a stop-class fault new during the retract) with the arm held where it was when that
    latched: it moved no more than a braking distance after it, unless its cause cleared and the
    retract resumed (item 8: then out of the mouth too)."""
    code = code_of(result["fault_code"])
    assert code is not None, result
    assert result["final_phase"] == "hold", result
    stop = result["stop"]
    assert result["stopped_in_place"] == (stop is not None), result
    if stop is None:
        if result["resumed_retracts"]:  # a stop whose cause cleared: the retract resumed
            stops = [code, *(FaultCode(c) for c in result["escalation_codes"])]
            assert any(resumes_after_stop(c) for c in stops), result
        else:
            assert FAULT_TABLE[code].reaction == SAFE_RETRACT, result
            assert not result["escalation_codes"], result
        assert result["tip_depth_m"] is not None and result["tip_depth_m"] < 0.0, result
        return
    stopped_by = FaultCode(stop["code"])
    if stop["escalation"]:
        # the retract it stopped was a "safe retract" code's, or one that resumed after a
        # stop whose cause cleared (item 8: a stall in it stops it again; at most
        # max_stop_resumes resumes, then it stays stopped)
        resumed = result["resumed_retracts"] > 0
        assert FAULT_TABLE[code].reaction == SAFE_RETRACT or resumed, result
        assert escalates_during_retract(stopped_by), result
        assert stop["code"] == result["escalation_codes"][0], result
    else:
        assert stopped_by is code and stops_at_once(code), result
    assert stop["travel_m"] is not None, result  # a measured TCP before the stop, and the truth
    assert stop["travel_m"] <= braking_distance_m(config, stop), result


def assert_stalled_safely(
    config: Config, result: dict[str, Any], also_first: frozenset[FaultCode] = frozenset()
) -> None:
    """An attempt a stall spoiled: its first fault a stall's, or any fault right after a
    stall the log or the simulator's trace measured (``after_stall``, the soak's rule: e.g.
    the world thread caught up after 26 ms and the arm's feedback moved at 94 mm/s), or one of
    ``also_first`` (e.g. the operator's SIGTERM, then a stall's fault stopped its retract);
    every fault that stopped the retract a stall's; and the fault table's reaction to them."""
    first = code_of(result["fault_code"])
    escalated = [FaultCode(code) for code in result["escalation_codes"]]
    after_stall = bool(result["after_stall"])
    assert first in STALL_CODES or after_stall or (first in also_first and escalated), result
    assert all(code in STALL_CODES for code in escalated), result
    assert_the_fault_tables_reaction(config, result)


def held_window(log_path: str | Path, sampling: int) -> list[tuple] | None:
    """The records of the log's ``sampling``-th sampling (1 the first), a log still being
    written, once its HOLD record is on disk (None before: the writer flushes every [log]
    flush_interval_s, so the newest sampling on disk may still be an earlier one)."""
    records = read_cycles(log_path)
    windows = samplings(records)
    if len(windows) < sampling:
        return None
    first, last = windows[sampling - 1]
    window = records[first : last + 1]
    return window if window[-1][FIELD_INDEX["phase"]] == "hold" else None


def held_outcome(
    config: Config, window: list[tuple], truth: dict[str, Any], trace: Trace | None
) -> dict[str, Any]:
    """What :func:`assert_stalled_safely` reads, for a sampling that ended in HOLD (a daemon
    that holds, not stopped: ``truth`` and ``trace`` read once it holds)."""
    return {
        "fault_code": window[-1][FIELD_INDEX["latched_code"]] or "",
        "final_phase": "hold",
        "tip_depth_m": tip_depth(truth),
        "stop": stop_in_place(window, truth),
        "stopped_in_place": stopped_in_place(window),
        "escalation_codes": escalation_codes(window),
        "resumed_retracts": resumed_retracts(window),
        "after_stall": fault_after_stall(window, trace, stale_limits(config)),
    }


def wait_held_outcome(
    config: Config,
    log_path: str | Path,
    paths: dict[str, str],
    sampling: int = 1,
    timeout_s: float = 10.0,
) -> dict:
    """:func:`held_outcome` of the log's ``sampling``-th sampling once its HOLD record is on
    disk (``paths``: ``swabd sim-serve``'s URLs). The simulator's truth and trace are fetched
    once, then: the whole trace on every poll would load the simulator during the very timing
    these tests judge."""
    deadline = time.monotonic() + timeout_s
    while (window := held_window(log_path, sampling)) is None:
        assert time.monotonic() < deadline, f"{log_path}: no HOLD record after {timeout_s} s"
        time.sleep(0.1)
    trace = Trace.from_json(get_json(paths["trace_url"]), config.sim.camera.fps)
    return held_outcome(config, window, get_json(paths["truth_url"]), trace)
