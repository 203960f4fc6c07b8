"""`swabd log replay` and `swabd log plot` of a daemon's log (real time: one service session
against `swabd sim-serve`, tests/service_session.py; ~40 s).

The session comes up in HOLD on the previous run's latch, is reset, starts and is aborted
twice, and ends on SIGTERM: every call the daemon makes on the cycle between its steps is in
its log (/swabd/input), and the replay makes them again. Behaviour only: a stall of this shared
VM may latch a fault of its own; the log then still replays bit-identically.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swabd.app.registry import load, loads
from swabd.log.plot import plot_data
from swabd.log.reader import LogReader
from swabd.log.replay import replay
from swabd.log.topics import TOPIC_INPUT

from .service_session import LATCH_REASON, run_service_session
from .test_log_replay import rewrite

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def service_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("service")
    return run_service_session(load(ROOT / "config.toml"), work)


def _inputs(path: Path) -> list[dict]:
    return [m.json() for m in LogReader(path).messages([TOPIC_INPUT])]


def test_a_daemon_log_replays_bit_identically(service_log: Path) -> None:
    calls = [m["call"] for m in _inputs(service_log)]
    assert calls[0] == "latch" and calls.count("abort") == 2 and calls[-1] == "sigterm"
    assert "reset" in calls and "standby" in calls and "start" in calls
    report = replay(str(service_log), loads)
    assert report.inputs == len(calls)
    assert report.identical, report.first
    assert report.cycles > 100


def test_an_altered_start_check_is_found_at_its_cycle(service_log: Path, tmp_path: Path) -> None:
    """The accepted start's arm sample removed from the log: the replay refuses the start,
    and the first divergence is that cycle, with the start check as its cause."""
    starts = [m for m in _inputs(service_log) if m["call"] == "start" and m["result"] == ""]
    assert starts, _inputs(service_log)
    at = starts[0]["cycle"]

    def no_arm(sequence: int, data: bytes) -> bytes:
        message = json.loads(data)
        if message["call"] == "start" and sequence == at:
            message["arm_time_s"] = None
        return json.dumps(message).encode()

    altered = tmp_path / "altered.mcap"
    rewrite(service_log, altered, edit_message=no_arm, topic=TOPIC_INPUT)
    report = replay(str(altered), loads)
    first = report.first
    assert first is not None and first.cycle == at
    assert first.cause == "start_check" and first.expected
    assert "no fresh arm feedback" in first.detail
    assert "phase" in {name for name, _, _ in first.fields}


def test_the_plot_marks_the_latch_the_commands_and_why_it_held(service_log: Path) -> None:
    data = plot_data(LogReader(service_log))
    kinds = [(m.kind, m.label) for m in data.marks]
    latch = [label for kind, label in kinds if kind == "latch"]
    assert len(latch) == 1 and LATCH_REASON in latch[0] and latch[0].startswith("arm_stale: ")
    operator = [label for kind, label in kinds if kind == "operator"]
    assert len(operator) >= 6  # each command the session sent, accepted or refused
    assert "reset: ok" in operator and "start: ok" in operator
    assert "abort (patient coughed): ok" in operator and "abort (wrong swab): ok" in operator
    held = [b for b in data.bands if b.phase in ("hold", "safe_retract")]
    assert held and all(b.why for b in held)
    assert LATCH_REASON in held[0].why  # the first HOLD: the previous run's latch
    # every fault the cycles latched is marked, with its code
    assert all(": " in label for kind, label in kinds if kind in ("fault", "abort", "latch"))


def test_a_daemon_log_without_its_inputs_is_an_expected_difference(
    service_log: Path, tmp_path: Path
) -> None:
    """A daemon log from before /swabd/input (its messages removed here): the start-up latch
    and the commands are not replayed, and the report says so instead of crying regression."""
    bare = tmp_path / "no_inputs.mcap"
    rewrite(service_log, bare, edit_message=lambda _seq, _data: None, topic=TOPIC_INPUT)
    report = replay(str(bare), loads)
    first = report.first
    assert first is not None and first.cycle == 0  # the latch: HOLD from the first cycle
    assert first.cause == "unrecorded_inputs" and first.expected
    assert report.inputs == 0
