"""Real time, real drivers, real process boundaries: `swabd sim-serve` + `swabd run` (~25 s each).

The loopback prints the summary of `swabd sim` (swabd/evaluation/simulate.py's EpisodeScore)
from the
daemon's log joined with `swabd sim-serve`'s truth trace; behaviour only (no timing thresholds:
this VM is shared and load-sensitive).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swabd.app.loopback import (
    EXTRAS,
    FIELDS,
    _plain,
    area_strokes,
    pressure_figures,
    run_loopback,
    samplings,
    stop_in_place,
)
from swabd.app.registry import load, loads
from swabd.calibration.common import sha256_file
from swabd.calibration.files import grip_file, load_force, reference_file
from swabd.core.faults import FaultCode
from swabd.evaluation.simulate import Episode, summarise
from swabd.log.reader import LogReader
from swabd.log.replay import replay

from .loopback_checks import (
    assert_stalled_safely,
    assert_the_fault_tables_reaction,
    braking_distance_m,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def config(tmp_path: Path):
    return load(ROOT / "config.toml").replace("daemon", log_dir=str(tmp_path / "logs"))


def test_a_full_sampling_in_real_time_through_the_drivers(config) -> None:
    """Up to three attempts: this shared VM sometimes stalls every thread for ~70 ms, and the
    supervisor must then fault (deadline misses, stale inputs). An attempt may fail only that
    way (a stall's fault code), and only as the fault table says (latched in HOLD; out of the
    mouth after a "safe retract" code; after a "stop" code, or a stop-class fault new during
    the retract, held where the arm was: no further than a braking distance); one must
    succeed."""
    for _attempt in range(3):
        result = run_loopback(config, seed=3, timeout_s=60.0)
        if result["success"]:
            break
        assert_stalled_safely(config, result)
    assert result["success"], result
    assert result["fault_code"] == "" and result["stop"] is None
    assert result["daemon_exit"] == 0
    assert set(result["surfaces_touched"]) == {"left", "right", "posterior"}
    assert result["peak_force_n"] <= config.safety.soft_force_limit_n
    assert result["log_status"] == "finished" and result["dropped_records"] == 0
    assert result["dropped_bytes"] == 0
    assert result["tip_depth_m"] < 0.0 and not result["stopped_in_place"]  # retracted
    # the daemon's log replays bit-identically: its inputs, the operator's start and SIGTERM too
    report = replay(result["log"], loads)
    assert report.identical, report.first
    assert report.inputs >= 3  # the start-up preparation, the start, SIGTERM
    # the same summary as `swabd sim`, every field measured
    summary = result["summary"]
    sim = summarise([Episode(config, load_force(config), seed=3, index=0).run()])
    assert set(summary) == set(sim)
    assert summary["episodes"] == 1 and summary["successes"] == 1 and summary["faults"] == {}
    for key in ("peak_force_n", "mean_sampling_force_n", "force_estimate_mae_n"):
        assert summary[key] is not None and summary[key] > 0.0, key
    assert summary["blob_centre_error_px"] is not None  # frames matched to the rendered truth
    assert summary["cycle_compute_ms"]["median"] is not None
    assert 0.5 < summary["realtime_factor"] < 2.0  # the world keeps up with the wall clock
    assert summary["duration_s"]["median"] < summary["task_duration_s"]["median"]
    r = result["result"]
    for area in config.sequencer.areas:
        assert r.area_strokes[area] == config.sequencer.strokes_per_area
    assert result["trace_complete"]
    # the log says which calibrations the daemon ran with (replay needs the grip's)
    metadata = LogReader(result["log"]).metadata
    reference = metadata["reference_calibration"]
    assert reference["sha256"] == sha256_file(reference_file(config))
    assert json.loads(reference["provenance"])["tool"] == "swabd calibrate reference"
    assert metadata["grip_calibration"]["path"] == str(grip_file(config))
    assert result["peak_force_world_n"] >= r.peak_force_n - 1e-9  # between cycles too
    assert result["loop_cycles"] > 0 and result["missed_deadlines"] is not None
    assert set(result["period_error_ms"]) >= {"p50", "p99", "p999", "max"}
    # `swabd loopback --json` prints these: every value must be plain JSON
    line = json.dumps(
        {**summary, **{k: result[k] for k in EXTRAS}}, allow_nan=False, default=_plain
    )
    assert json.loads(line)["trace_complete"] is True


def test_sigterm_during_sampling_retracts_and_exits_cleanly(config) -> None:
    """Up to three attempts, as above: a stall's fault (before the SIGTERM, or during its
    retract) may spoil one, and only as the fault table says; one must be the SIGTERM's own
    clean retract."""
    for _attempt in range(3):
        result = run_loopback(config, seed=4, timeout_s=60.0, sigterm_in="sample")
        assert result["daemon_exit"] == 0
        assert result["final_phase"] == "hold"  # SAFE_RETRACT, then HOLD: nothing moves
        assert result["log_status"] == "finished"
        assert result["summary"]["successes"] == 0
        assert_the_fault_tables_reaction(config, result)
        if result["fault_code"] == FaultCode.OPERATOR.value and not result["escalation_codes"]:
            break
        assert_stalled_safely(config, result, also_first=frozenset({FaultCode.OPERATOR}))
    assert result["fault_code"] == FaultCode.OPERATOR.value, result
    assert not result["escalation_codes"] and result["stop"] is None, result
    assert result["tip_depth_m"] < 0.0 and not result["stopped_in_place"]  # retracted
    # the daemon's log replays bit-identically: its inputs, the operator's start and SIGTERM too
    report = replay(result["log"], loads)
    assert report.identical, report.first
    assert report.inputs >= 3  # the start-up preparation, the start, SIGTERM


# -- the log side of the scoring, on synthetic records -----------------------------------------


def _record(time_s: float, phase: str, area: str = "", stroke: int = 0, step: str = "") -> tuple:
    values = dict.fromkeys(FIELDS)
    values.update(time_s=time_s, phase=phase, area=area, stroke=stroke, step=step, fault="")
    return tuple(values[name] for name in FIELDS)


def test_samplings_start_at_an_accepted_start_and_end_at_done_or_hold() -> None:
    phases = ["prepare", "idle", "idle", "grip", "sample", "done", "prepare", "idle", "hold"]
    phases += ["idle", "prepare", "grip"]  # the last one never ended (a timeout)
    records = [_record(0.008 * k, p) for k, p in enumerate(phases)]
    # the start-up preparation and a fault while idle (idle -> hold) are not samplings
    assert samplings(records) == [(3, 5), (10, 11)]


def test_area_strokes_count_the_stroke_decided_in_the_cycle_that_moves_on() -> None:
    window = [_record(0.0, "sample", "left", s, "strokes") for s in (0, 1, 2)]
    window += [_record(0.1, "sample", "right", s, "strokes") for s in (0, 1, 2)]
    window += [_record(0.2, "sample", "middle", s, "strokes") for s in (0, 1, 2)]
    window.append(_record(0.3, "retract"))
    assert area_strokes(window, 3) == {"left": 3, "right": 3, "middle": 3}
    # a fault in the middle area: it keeps what it had counted
    faulted = [*window[:-4], _record(0.2, "sample", "middle", 1), _record(0.3, "safe_retract")]
    assert area_strokes(faulted, 3) == {"left": 3, "right": 3, "middle": 1}


def _moving(k: int, phase: str, **fields: object) -> tuple:
    """Record k of an arm moving 1 mm per cycle along x, feedback 4 ms old, tip 30 mm deep."""
    values = dict.fromkeys(FIELDS, "")
    values.update(time_s=0.008 * k, phase=phase, arm_x_m=0.3 + 0.001 * k, arm_y_m=0.0)
    values.update(arm_z_m=0.3, arm_time_s=0.008 * k - 0.004, tip_z_m=0.03, **fields)
    return tuple(values[name] for name in FIELDS)


def test_the_stop_is_found_by_its_code_with_the_travel_after_it() -> None:
    truth = {"tcp_position_world_m": [0.3 + 0.001 * 10 + 0.004, 0.0, 0.3]}
    window = [_moving(k, "sample") for k in range(10)]
    stop = [*window, _moving(10, "sample", fault_code="arm_stale"), _moving(11, "hold")]
    found = stop_in_place(stop, truth)
    assert found is not None and found["code"] == "arm_stale" and not found["escalation"]
    assert found["phase"] == "sample" and found["tip_depth_m"] == 0.03
    assert found["travel_m"] == pytest.approx(0.004) and found["arm_age_s"] == pytest.approx(0.004)
    # a "safe retract" code is no stop; a stop-class fault new during the retract is one
    retract = [*window, _moving(10, "sample", fault_code="pump_stale"), _moving(11, "safe_retract")]
    assert stop_in_place(retract, truth) is None
    escalated = [*retract, _moving(12, "safe_retract", escalation="x", escalation_code="deadline")]
    found = stop_in_place(escalated, truth)
    assert found is not None and found["code"] == "deadline" and found["escalation"]
    # NaN feedback (null in the log): the travel from the last finite measurement
    blind = [*window, _moving(10, "sample", fault_code="non_finite", arm_x_m=None)]
    found = stop_in_place(blind, truth)
    assert found is not None and found["travel_m"] == pytest.approx(0.005)
    assert found["arm_age_s"] == pytest.approx(0.008 + 0.004)


def _outcome(
    fault_code: str,
    tip_depth_m: float,
    stop: dict | None,
    escalations=(),
    resumed: int = 0,
    after_stall: str = "",
) -> dict:
    return {
        "after_stall": after_stall,
        "fault_code": fault_code,
        "final_phase": "hold",
        "tip_depth_m": tip_depth_m,
        "stop": stop,
        "stopped_in_place": stop is not None,
        "escalation_codes": list(escalations),
        "resumed_retracts": resumed,
    }


def _stop(config, code: str, travel_m: float, escalation: bool = False) -> dict:
    stop = {"code": code, "escalation": escalation, "phase": "sample", "tip_depth_m": 0.03}
    stop.update(arm_age_s=config.safety.max_arm_age_s, travel_m=travel_m)
    return stop


def test_a_stall_attempt_must_end_as_the_fault_table_says(config) -> None:
    """The checks the loopback tests apply to an attempt a stall spoiled, on made-up outcomes:
    what the old word checks let pass (any "stale" reason; no tip check after a stop) fails."""
    braking = braking_distance_m(config, _stop(config, "arm_stale", 0.0))
    good = [
        _outcome("pump_stale", -0.05, None),  # retracted out of the mouth
        _outcome("arm_stale", 0.03, _stop(config, "arm_stale", braking)),  # held where it was
        _outcome("pump_stale", 0.03, _stop(config, "deadline", 0.001, True), ["deadline"]),
        _outcome("arm_stale", -0.05, None, resumed=1),  # the stall cleared: retracted (item 8)
        # any fault right after a measured stall (the world caught up: feedback at 94 mm/s)
        _outcome("arm_speed", -0.05, None, after_stall="arm feedback"),
        # a stop that resumed its retract twice, then a stall in the retract stopped it (CI)
        _outcome("arm_stale", 0.09, _stop(config, "arm_stale", 0.0, True), ["arm_stale"], 2),
    ]
    for outcome in good:
        assert_stalled_safely(config, outcome)
    bad = [
        _outcome("pump_stale", 0.03, None),  # a safe retract that left the swab in
        _outcome("arm_stale", 0.03, _stop(config, "arm_stale", braking + 0.001)),  # moved on
        _outcome("force_hard", -0.05, None),  # not a stall's fault
        _outcome("force_hard", 0.03, _stop(config, "deadline", 0.0, True), ["deadline"]),
        _outcome("arm_stale", 0.03, _stop(config, "arm_stale", None)),  # travel unknown
        _outcome("arm_stale", 0.03, None, resumed=1),  # resumed, but the swab left in
        _outcome("arm_stale", -0.05, None),  # a stop that neither held nor resumed
        # a stop-class first fault whose retract never resumed cannot have been escalated
        _outcome("arm_stale", 0.09, _stop(config, "arm_stale", 0.0, True), ["arm_stale"]),
        _outcome("arm_speed", -0.05, None),  # no stall measured before it: the controller's
        _outcome("arm_speed", 0.03, None, after_stall="simulator"),  # after one, but left in
    ]
    for outcome in bad:
        with pytest.raises(AssertionError):
            assert_stalled_safely(config, outcome)


def _pressure_record(time_s: float, gripper: float, setpoint: float) -> tuple:
    values = dict.fromkeys(FIELDS)
    values.update(
        time_s=time_s,
        phase="grip",
        gripper_kpa=gripper,
        gripper_setpoint_kpa=setpoint,
        sensor_kpa=-5.0,
        sensor_setpoint_kpa=-5.0,
    )
    return tuple(values[name] for name in FIELDS)


def test_pressure_figures_time_the_first_step_and_the_settled_error() -> None:
    """A step set in the sampling's first cycle: rise 10 -> 90 % between the cycles that reach
    them, the overshoot above the setpoint, the error only from 1 s after the step."""
    trace = [0.0, 2.0, 10.0, 18.0, 21.0, 20.0] + [20.5] * 200
    window = [_pressure_record(0.01 * k, p, 20.0) for k, p in enumerate(trace)]
    figures = pressure_figures(window)
    g = figures["gripper"]
    assert g["setpoint_kpa"] == 20.0 and g["rise_s"] == pytest.approx(0.02)
    assert g["overshoot_kpa"] == pytest.approx(1.0)
    assert g["steady_error_kpa"] == pytest.approx(0.5)  # the rise itself is not counted
    assert g["settled_s"] == pytest.approx(106 / 206, abs=1e-3)
    s = figures["sensor"]  # held since before the sampling: settled, no step
    assert s["setpoint_kpa"] is None and s["steady_error_kpa"] == 0.0
