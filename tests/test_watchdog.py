"""The systemd watchdog means "the loop runs its cycles" (issue 12 item 1), in loopback.

A notify socket owned by the test stands in for systemd and enforces ``WATCHDOG_USEC`` as
systemd does: armed at ``READY=1``, a gap between ``WATCHDOG=1`` pings longer than the interval
is a kill (SIGABRT, systemd's ``WatchdogSignal=``). The daemon must keep pinging through a
stall's fault and its SAFE_RETRACT, in the HOLD after it, and after a restart into that latched
HOLD (where ``swabd ctl reset`` must reach it).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from swabd.app.loopback import LoopbackError, Operator, start_daemon, start_serve, stop_process
from swabd.app.registry import load

from .loopback_checks import assert_stalled_safely, wait_held_outcome

ROOT = Path(__file__).resolve().parents[1]
WATCHDOG_USEC = 1_000_000  # the unit's WatchdogSec=1s


class SystemdWatchdog:
    """A notify socket enforcing WATCHDOG_USEC on the process it watches (one at a time)."""

    def __init__(self, path: str, usec: int) -> None:
        self.path, self.interval_s = path, usec / 1e6
        self.env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": str(usec)}
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(path)
        self._sock.settimeout(0.02)
        self._lock = threading.Lock()
        self._pid = 0
        self._armed_at = self._last_ping = float("nan")
        self.pings: list[float] = []
        self.kills: list[str] = []  # why a watched process was killed
        self.worst_gap_s = 0.0
        self._closing = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def expect(self) -> None:
        """Before a new process starts (a restart): armed again at its READY=1."""
        with self._lock:
            self._pid, self.pings, self.worst_gap_s = 0, [], 0.0
            self._armed_at = self._last_ping = float("nan")

    def watch(self, pid: int) -> None:
        """The process to kill when its pings stop."""
        with self._lock:
            self._pid = pid

    def disarm(self) -> None:
        with self._lock:
            self._pid = 0

    @property
    def armed(self) -> bool:
        return self._armed_at == self._armed_at  # not NaN

    def _run(self) -> None:
        while not self._closing:
            try:
                data = self._sock.recv(4096)
            except TimeoutError:
                data = b""
            now = time.monotonic()
            with self._lock:
                lines = data.decode(errors="replace").split("\n") if data else []
                if "READY=1" in lines and not self.armed:
                    self._armed_at = self._last_ping = now
                if "WATCHDOG=1" in lines and self.armed:
                    self.pings.append(now)
                    self.worst_gap_s = max(self.worst_gap_s, now - self._last_ping)
                    self._last_ping = now
                if "STOPPING=1" in lines:
                    self._pid = 0  # a stop in progress: systemd's stop timeout applies
                gap = now - self._last_ping
                if self._pid and self.armed and gap > self.interval_s:
                    self.worst_gap_s = max(self.worst_gap_s, gap)
                    self.kills.append(f"pid {self._pid}: no WATCHDOG=1 for {gap:.2f} s")
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(self._pid, signal.SIGABRT)
                    self._pid = 0

    def close(self) -> None:
        self._closing = True
        self._thread.join(2.0)
        self._sock.close()


@pytest.fixture
def watchdog() -> Iterator[SystemdWatchdog]:
    directory = tempfile.mkdtemp(prefix="sdw", dir="/tmp")  # sun_path is 108 bytes
    dog = SystemdWatchdog(os.path.join(directory, "notify"), WATCHDOG_USEC)
    try:
        yield dog
    finally:
        dog.close()
        shutil.rmtree(directory, ignore_errors=True)


def _state(cwd: Path) -> dict[str, str]:
    return json.loads((cwd / "swabd.state").read_text())


def _phase(op: Operator, phases: tuple[str, ...], timeout_s: float, dog: SystemdWatchdog) -> str:
    try:
        phase = str(op.wait_phase(phases, timeout_s, poll_s=0.05)["phase"])
    except LoopbackError as exc:  # the daemon is gone: say whether the watchdog killed it
        raise AssertionError(f"{exc}; watchdog kills: {dog.kills}") from None
    assert not dog.kills, dog.kills
    return phase


def _start(op: Operator) -> None:
    """Start, retried briefly: right after a reset the pump link may still report the fault
    the reset cleared (issue 12 item 14, not this test's subject)."""
    replies = []
    for _try in range(20):
        replies.append(op.request("start"))
        if replies[-1]["ok"]:
            return
        time.sleep(0.25)
    raise AssertionError(replies[-1])


def test_watchdog_pings_through_a_stall_fault_retract_hold_and_restart(
    tmp_path: Path, watchdog: SystemdWatchdog
) -> None:
    config = load(ROOT / "config.toml")
    log_dir, cwd = tmp_path / "logs", tmp_path / "daemon"
    serve = start_serve(config, seed=2, work=tmp_path)
    first = second = None
    try:
        watchdog.expect()
        first = start_daemon(
            config, serve.paths_file, tmp_path / "c1.sock", log_dir, cwd, env=watchdog.env
        )
        watchdog.watch(first.proc.pid)
        op = Operator(first.socket)
        for attempt in range(1, 4):  # a stall on this shared VM may end one early (in HOLD)
            assert _phase(op, ("idle",), 30.0, watchdog) == "idle"
            assert watchdog.armed and watchdog.pings, "READY=1 then WATCHDOG=1 expected"
            _start(op)
            phase = _phase(op, ("insert", "sample", "done", "hold"), 60.0, watchdog)
            if phase in ("insert", "sample"):
                break
            # ended early: only by a stall's fault, and as the fault table says
            assert phase == "hold", phase
            assert_stalled_safely(
                config, wait_held_outcome(config, first.log_path(), serve.paths, attempt)
            )
            assert op.request("reset")["ok"]
        assert phase in ("insert", "sample"), phase
        # a stall of the whole daemon while it moves: its deadlines are missed (a fault whose
        # code is a deadline or a stale input, the codes that used to withhold the ping)
        os.kill(first.proc.pid, signal.SIGSTOP)
        time.sleep(0.04)  # > 3 periods (deadline), < the arm link's 0.05 s timeout
        os.kill(first.proc.pid, signal.SIGCONT)
        assert _phase(op, ("hold",), 30.0, watchdog) == "hold"
        state = _state(cwd)
        assert state["state"] == "fault"
        # (or the arm link's: the stopped daemon read no CAN frame either, and past the 50 ms
        # feedback timeout the driver names the bus dead; CI: 'no frame for 0.053 s')
        stall_codes = ("deadline", "arm_stale", "pump_stale", "frame_stale", "arm_link")
        assert state["code"] in stall_codes, state
        # and the fault table's reaction to it: out of the mouth, or held where it stopped
        assert_stalled_safely(
            config, wait_held_outcome(config, first.log_path(), serve.paths, attempt)
        )
        time.sleep(3 * watchdog.interval_s)  # HOLD with that fault latched: still pinged
        assert first.proc.poll() is None and not watchdog.kills, watchdog.kills
        assert watchdog.worst_gap_s <= watchdog.interval_s
        assert stop_process(first.proc) == 0

        # the restart: latched HOLD from the state file, pinged, and reachable for a reset
        watchdog.expect()
        second = start_daemon(
            config, serve.paths_file, tmp_path / "c2.sock", log_dir, cwd, env=watchdog.env
        )
        watchdog.watch(second.proc.pid)
        op = Operator(second.socket)
        assert _phase(op, ("hold",), 30.0, watchdog) == "hold"
        time.sleep(3 * watchdog.interval_s)
        assert second.proc.poll() is None and not watchdog.kills, watchdog.kills
        assert len(watchdog.pings) >= 4 and watchdog.worst_gap_s <= watchdog.interval_s
        assert op.request("reset")["ok"]
        assert _phase(op, ("idle",), 30.0, watchdog) == "idle"
    finally:
        watchdog.disarm()
        for daemon in (first, second):
            if daemon is not None:
                stop_process(daemon.proc)
        stop_process(serve.proc)
