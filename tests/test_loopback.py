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

from swabd.app.loopback import EXTRAS, FIELDS, _plain, area_strokes, run_loopback, samplings
from swabd.app.registry import load
from swabd.calibration.common import sha256_file
from swabd.calibration.files import grip_file, load_force, reference_file
from swabd.evaluation.simulate import Episode, summarise
from swabd.log.reader import LogReader

ROOT = Path(__file__).resolve().parents[1]
#: what a stall of every thread on this shared VM (~70-120 ms) makes the supervisor fault on
STALL_FAULTS = ("deadline misses", "no new frame", "no frame for", "stale")


@pytest.fixture
def config(tmp_path: Path):
    return load(ROOT / "config.toml").replace("daemon", log_dir=str(tmp_path / "logs"))


def test_a_full_sampling_in_real_time_through_the_drivers(config) -> None:
    """Up to three attempts: this shared VM sometimes stalls every thread for ~70 ms, and the
    supervisor must then fault (deadline misses, stale inputs). An attempt may fail only that
    way, and only safely (latched in HOLD; retracted out of the mouth unless the fault table
    says stop: the arm's link or feedback lost, or a new motion fault during the retract, when
    it is stopped where it is); one must succeed."""
    for _attempt in range(3):
        result = run_loopback(config, seed=3, timeout_s=60.0)
        if result["success"]:
            break
        assert any(kind in result["fault"] for kind in STALL_FAULTS), result
        assert result["final_phase"] == "hold", result
        if not result["stopped_in_place"]:
            assert result["tip_depth_m"] < 0.0, result
    assert result["success"], result
    assert result["daemon_exit"] == 0
    assert set(result["surfaces_touched"]) == {"left", "right", "posterior"}
    assert result["peak_force_n"] <= config.safety.soft_force_limit_n
    assert result["log_status"] == "finished" and result["dropped_records"] == 0
    assert result["dropped_bytes"] == 0
    assert result["tip_depth_m"] < 0.0 and not result["stopped_in_place"]  # retracted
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


def _stalled(result: dict) -> bool:
    """A VM stall's fault, first or during the retract (which it then stops where it is)."""
    return any(
        kind in text for kind in STALL_FAULTS for text in (result["fault"], *result["escalations"])
    )


def test_sigterm_during_sampling_retracts_and_exits_cleanly(config) -> None:
    """Up to three attempts, as above: a stall's fault (before the SIGTERM, or during its
    retract) may spoil one, and only safely; one must be the SIGTERM's own clean retract."""
    for _attempt in range(3):
        result = run_loopback(config, seed=4, timeout_s=60.0, sigterm_in="sample")
        assert result["daemon_exit"] == 0
        assert result["final_phase"] == "hold"  # SAFE_RETRACT, then HOLD: nothing moves
        assert result["log_status"] == "finished"
        assert result["summary"]["successes"] == 0
        if not result["stopped_in_place"]:
            assert result["tip_depth_m"] < 0.0, result  # the swab is out of the mouth
        if result["fault"] == "operator abort: SIGTERM" and not result["escalations"]:
            break
        assert _stalled(result), result
    assert result["fault"] == "operator abort: SIGTERM" and not result["escalations"], result
    assert result["tip_depth_m"] < 0.0 and not result["stopped_in_place"]  # retracted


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
