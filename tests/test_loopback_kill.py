"""SIGKILL mid-sampling and restart (issue 5): the persistent latch and the killed run's log.

``swabd sim-serve`` keeps running across the kill (the emulated hardware does not die with the
daemon); a second daemon starts against it with the same log directory and working directory
(where the relative ``[daemon] state_file`` lives). Behaviour only: the one bound on time is
the log's flush interval (records older than ~1 s before the kill are on disk), with slack.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from swabd.app.daemon import Latch, StateFile
from swabd.app.loopback import (
    Operator,
    get_json,
    read_cycles,
    start_daemon,
    start_serve,
    stop_process,
)
from swabd.app.registry import load
from swabd.core.faults import FaultCode
from swabd.log.recover import recovered_path

from .loopback_checks import assert_stalled_safely, wait_held_outcome

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def config():
    return load(ROOT / "config.toml")


# -- the state file on its own ----------------------------------------------------------------


def test_state_file_round_trip_reasons_and_codes(tmp_path: Path) -> None:
    state = StateFile(tmp_path / "sub" / "swabd.state")
    assert state.load() is None  # never written: a first start
    state.write_now({"state": "idle", "phase": "idle", "reason": "", "code": ""})
    assert state.load() is None
    state.write_now(
        {"state": "active", "phase": "sample", "reason": "", "started_utc": "T", "log": "L"}
    )
    latch = state.load()
    assert latch is not None and latch.code is FaultCode.RESTART
    assert latch.reason.startswith("previous run ended during a sampling (phase sample")
    assert latch.reason.endswith("reset required") and "\n" not in latch.reason
    reason = "arm feedback stale: age 40.0 ms > 30.0 ms"
    state.write_now({"state": "fault", "phase": "hold", "reason": reason, "code": "arm_stale"})
    # the fault keeps its code (the restart's HOLD carries it), the reason says what it was
    assert state.load() == Latch(
        FaultCode.ARM_STALE, f"previous run ended with a latched fault ({reason}): reset required"
    )
    # a file written before codes were stored: the reason, and the restart's own code
    state.write_now({"state": "fault", "phase": "hold", "reason": "arm CAN bus dead"})
    assert state.load() == Latch(
        FaultCode.RESTART,
        "previous run ended with a latched fault (arm CAN bus dead): reset required",
    )
    assert not list(state.path.parent.glob(".*.tmp"))  # tmp + rename leaves nothing behind


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b'{"state": "act',  # truncated
        b"\xff\xfe garbage",
        b"[1, 2]",
        b'{"state": "sleeping"}',
        b'{"state": "fault", "reason": ""}',
        b'{"state": "active", "phase": 3}',
        b'{"state": "fault", "reason": "x", "code": "gremlins"}',
        b'{"state": "fault", "reason": "x", "code": 7}',
    ],
)
def test_a_corrupt_state_file_means_unknown_reset_required(tmp_path: Path, content) -> None:
    path = tmp_path / "swabd.state"
    path.write_bytes(content)
    latch = StateFile(path).load()
    assert latch is not None and latch.code is FaultCode.RESTART
    assert "state unknown: reset required" in latch.reason and str(path) in latch.reason
    assert "\n" not in latch.reason


def test_state_thread_writes_the_newest_content_and_flushes_on_close(tmp_path: Path) -> None:
    state = StateFile(tmp_path / "swabd.state")
    state.start()
    for i in range(50):  # faster than the disk: only the newest must end up there
        state.put({"state": "active", "phase": "sample", "reason": "", "seq": i})
    state.put({"state": "fault", "phase": "hold", "reason": "last one"})
    state.close()
    assert json.loads(state.path.read_text())["reason"] == "last one"
    assert state.error == "" and 1 <= state.writes <= 51


def test_an_unwritable_state_file_is_one_line_not_a_crash(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    state = StateFile(blocker / "swabd.state")
    state.start()
    state.put({"state": "idle", "phase": "idle", "reason": ""})
    state.close()
    assert state.error.startswith(f"state file {blocker / 'swabd.state'}: cannot write")


# -- SIGKILL in loopback ----------------------------------------------------------------------


def _eventually(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _tcp(truth_url: str) -> list[float]:
    return get_json(truth_url)["tcp_position_world_m"]


def test_sigkill_mid_sampling_then_restart_holds_until_reset(config, tmp_path: Path) -> None:
    log_dir, cwd = tmp_path / "logs", tmp_path / "daemon"
    serve = start_serve(config, seed=2, work=tmp_path)
    first = second = None
    try:
        first = start_daemon(config, serve.paths_file, tmp_path / "c1.sock", log_dir, cwd)
        op = Operator(first.socket)
        for attempt in range(1, 4):  # a stall on this shared VM may end one early (in HOLD)
            assert op.wait_phase(("idle",), 30.0)["phase"] == "idle"
            assert op.request("start")["ok"]
            status = op.wait_phase(("insert", "sample", "done", "hold"), 60.0, poll_s=0.05)
            if status["phase"] in ("insert", "sample"):
                # past the log's 1 s flush: APPROACH (before INSERT) must then be on disk
                time.sleep(1.2)
                status = op.request("status")
            if status["phase"] in ("insert", "sample"):
                break
            # ended early: only by a stall's fault, and as the fault table says
            assert status["phase"] == "hold", status
            assert_stalled_safely(
                config, wait_held_outcome(config, first.log_path(), serve.paths, attempt)
            )
            assert op.request("reset")["ok"]
        assert status["phase"] in ("insert", "sample"), status
        killed_log = Path(first.log_path())
        kill_s = time.monotonic()
        first.proc.send_signal(signal.SIGKILL)
        first.proc.wait()
        state = json.loads((cwd / "swabd.state").read_text())
        assert state["state"] == "active" and state["phase"] in ("insert", "sample")

        # the restarted daemon: HOLD with the reason, start refused, the arm does not move
        second = start_daemon(config, serve.paths_file, tmp_path / "c2.sock", log_dir, cwd)
        op = Operator(second.socket)
        status = op.wait_phase(("hold",), 30.0)
        assert status["phase"] == "hold" and status["resume_pending"] is False, status
        assert status["fault"].startswith("previous run ended during a sampling (phase ")
        assert status["fault"].endswith(": reset required")
        before = _tcp(serve.paths["truth_url"])
        refused = op.request("start")
        assert not refused["ok"] and "reset required" in refused["error"]
        time.sleep(1.0)
        assert op.request("status")["phase"] == "hold"
        after = _tcp(serve.paths["truth_url"])
        assert math.dist(before, after) < 1e-3, (before, after)  # still: noise-level only
        assert json.loads((cwd / "swabd.state").read_text())["state"] == "active"  # kept

        # the killed run's log was recovered at the restart and reads back
        recovered = recovered_path(killed_log)
        assert recovered.exists(), sorted(p.name for p in log_dir.iterdir())
        out = subprocess.run(
            [sys.executable, "-m", "swabd.app.cli", "log", "info", "--json", str(recovered)],
            capture_output=True,
            text=True,
            check=False,
            cwd=ROOT,
        )
        assert out.returncode == 0, out.stderr
        info = json.loads(out.stdout.strip().splitlines()[-1])
        assert info["status"] == "recovered"
        assert {p["phase"] for p in info["phases"]} >= {"grip", "approach"}
        last_s = read_cycles(recovered)[-1][0]  # the cycle clock: CLOCK_MONOTONIC
        assert kill_s - 3.0 < last_s < kill_s  # flushed every [log] flush_interval_s = 1 s

        # the operator's reset clears the latch; then a start is accepted
        assert op.request("reset")["ok"]
        assert _eventually(lambda: json.loads((cwd / "swabd.state").read_text())["state"] == "idle")
        reply = op.request("start")
        assert reply["ok"], reply
    finally:
        for daemon in (first, second):
            if daemon is not None:
                stop_process(daemon.proc)
        stop_process(serve.proc)
