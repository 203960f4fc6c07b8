"""STOPPING=1 when SIGTERM arrives, not once the retract is over (issue 15, wording): a SIGTERM
during a sampling sends STOPPING=1 before the phase changes (the retract, then HOLD; the daemon
used to send it after them, ~3 s later), then exit 0. Real time against `swabd sim-serve`."""

from __future__ import annotations

import signal
import tempfile
from pathlib import Path

from swabd.app.loopback import Operator, start_daemon, start_serve, stop_process
from swabd.app.registry import load

from .install_check import NotifySocket
from .loopback_checks import assert_stalled_safely, wait_held_outcome

ROOT = Path(__file__).resolve().parents[1]


def test_stopping_is_sent_when_sigterm_arrives(tmp_path: Path) -> None:
    config = load(ROOT / "config.toml")
    short = Path(tempfile.mkdtemp(prefix="sds", dir="/tmp"))  # sun_path is 108 bytes
    notify = NotifySocket(short / "notify", 1.0)
    serve = start_serve(config, seed=2, work=tmp_path)
    daemon = None
    try:
        env = {"NOTIFY_SOCKET": str(notify.path), "WATCHDOG_USEC": "1000000"}
        daemon = start_daemon(
            config, serve.paths_file, short / "c.sock", tmp_path / "logs", tmp_path / "d", env=env
        )
        notify.pid = daemon.proc.pid
        op = Operator(daemon.socket)
        for attempt in range(1, 4):  # a stall on this shared machine may end one early
            assert op.wait_phase(("idle",), 30.0)["phase"] == "idle"
            assert op.request("start")["ok"]
            phase = op.wait_phase(("insert", "sample", "done", "hold"), 60.0)["phase"]
            if phase in ("insert", "sample"):
                break
            assert phase == "hold", phase
            assert_stalled_safely(
                config, wait_held_outcome(config, daemon.log_path(), serve.paths, attempt)
            )
            assert op.request("reset")["ok"]
        assert phase in ("insert", "sample"), phase
        before = len(notify.seen.messages)
        daemon.proc.send_signal(signal.SIGTERM)
        assert daemon.proc.wait(30.0) == 0
        after = [line for _, line in notify.seen.messages[before:] if line != "WATCHDOG=1"]
        # first STOPPING=1, then the retract's phases (the daemon used to send it at the end)
        assert after[0] == "STOPPING=1", after
        assert any(line.startswith("STATUS=phase ") for line in after[1:]), after
        assert not notify.seen.watchdog_killed
    finally:
        if daemon is not None:
            stop_process(daemon.proc)
        stop_process(serve.proc)
        notify.close()
        for child in short.iterdir():
            child.unlink()
        short.rmdir()
