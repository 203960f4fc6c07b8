"""The wording items of issue 15: each line says what it means, and nothing reads as a value
it is not ('None N', 'APPROACH to DONE' for a run that never reached DONE)."""

from __future__ import annotations

import argparse
import csv
import io
import math
import tomllib
from pathlib import Path
from types import SimpleNamespace

import pytest

from swabd.app import cli, log_commands
from swabd.app.daemon import Daemon
from swabd.app.loopback import extra_lines
from swabd.control.sequencer import Phase, Sequencer, SequencerSettings
from swabd.core.config import parse_section
from swabd.core.faults import FaultCode
from swabd.evaluation.simulate import EpisodeResult, human_summary, summarise
from swabd.log.info import format_info, info
from swabd.log.topics import TOPIC_CYCLE

ROOT = Path(__file__).resolve().parents[1]


def _result(phase: str, duration_s: float, task_s: float, mean_n: float) -> EpisodeResult:
    return EpisodeResult(
        episode=0,
        seed=1,
        success=phase == "done",
        phase=phase,
        fault="" if phase == "done" else "arm feedback stale: age 33.6 ms > 30.0 ms",
        fault_code=None if phase == "done" else FaultCode.ARM_STALE,
        duration_s=duration_s,
        task_duration_s=task_s,
        peak_force_n=0.0,
        mean_sampling_force_n=mean_n,
        area_forces_n={},
        area_strokes={},
        force_errors_n=[],
        tracking_errors_n=[],
        stroke_tracking_errors_n=[],
        blob_errors_px=[],
        sim_time_s=task_s,
        wall_time_s=task_s,
        cycle_compute_s=[1e-4],
    )


def test_a_run_that_never_sampled_says_so() -> None:
    text = human_summary(summarise([_result("hold", 0.9, 5.2, math.nan)]))
    assert "None N" not in text
    assert "mean sampling force -  (no episode reached a stroke)" in text
    assert "(APPROACH to HOLD)" in text and "to DONE" not in text


def test_a_run_held_before_approach_counts_from_the_start() -> None:
    text = human_summary(summarise([_result("hold", 2.0, 2.0, math.nan)]))
    assert "(start to HOLD)" in text


def test_a_successful_run_spans_approach_to_done_and_names_the_force() -> None:
    text = human_summary(summarise([_result("done", 14.0, 20.0, 0.245)]))
    assert "(APPROACH to DONE)" in text
    assert "mean sampling force 0.245 N (true force during the strokes)" in text


def test_deadline_misses_name_the_longest_stall() -> None:
    result = {
        "fault": "",
        "after_stall": "",
        "daemon_exit": 0,
        "log": "x.mcap",
        "log_status": "finished",
        "dropped_records": 0,
        "dropped_bytes": 0,
        "missed_deadlines": 3,
        "loop_cycles": 839,
        "max_consecutive_deadline_misses": 3,
        "period_error_ms": {"p50": 0.005, "p99": 0.3, "p999": 0.5, "max": 31.2},
        "peak_force_world_n": 0.0,
        "surfaces_touched": [],
        "tip_depth_m": -0.01,
        "stopped_in_place": False,
        "escalations": [],
        "resumed_retracts": 0,
        "stop": None,
        "trace_complete": True,
        "pumps": "emulator",
        "pressures": {},
    }
    line = next(x for x in extra_lines(result) if x.startswith("deadline misses"))
    assert line.endswith("(max 3 in a row; longest stall 31.2 ms: the latest cycle start)")


def test_log_info_defines_its_mean(sim_log: Path) -> None:
    text = format_info(info(sim_log)[0])
    assert "mean in sample" not in text
    assert "mean estimate in SAMPLE" in text and "true force during the strokes" in text


def test_log_export_defaults_to_the_cycle_topic(
    sim_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cycles.csv"
    assert cli.main(["log", "export", str(sim_log), "-o", str(out)]) == 0
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert rows and "phase" in rows[0]
    parser = argparse.ArgumentParser()
    log_commands.add_parser(parser.add_subparsers(dest="command"), lambda p: None)
    assert parser.parse_args(["log", "export", "x.mcap"]).topic == TOPIC_CYCLE


def test_sim_serve_finds_the_configuration(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = {}
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(cli.sim_serve, "run_cli", lambda args: seen.setdefault("c", args.config))
    cli.main(["sim-serve"])
    assert seen["c"] == "config.toml"


def _sequencer() -> Sequencer:
    raw = tomllib.loads((ROOT / "config.toml").read_text())
    settings = parse_section(SequencerSettings, raw["sequencer"], "sequencer")
    return Sequencer(settings, lambda axis, force_n: 100.0 * force_n)


def test_start_refused_in_hold_says_reset_first() -> None:
    seq = _sequencer()
    seq.fault(FaultCode.RESTART, "previous run ended during a sampling: reset required")
    seq.phase = Phase.HOLD  # where the next step takes it
    assert seq.start() is False
    line = seq.start_refusal()
    assert line.endswith("`swabd ctl reset` first") and "previous run ended" in line


def test_the_abort_reply_names_the_phase_it_goes_to() -> None:
    seq = _sequencer()
    seq.phase = Phase.INSERT  # a task running (as the step would have it)
    daemon = Daemon.__new__(Daemon)
    daemon.cycle = SimpleNamespace(  # type: ignore[assignment]
        sequencer=seq, abort=seq.abort, cycle_index=0
    )
    inputs: list[tuple[object, ...]] = []  # the abort is logged as an input (log replay)
    daemon.logger = SimpleNamespace(  # type: ignore[assignment]
        input=lambda *args, **fields: inputs.append((*args, fields))
    )
    reply = daemon.command("abort", "patient coughed", 0.0)
    assert reply == {"ok": True, "phase": "safe_retract", "aborted_in": "insert"}
    assert inputs == [(0, 0.0, "abort", {"reason": "patient coughed"})]
