"""`swabd run`: the daemon. Real drivers, the real-time loop, the log, the operator.

Start-up (nothing moves): prepare the process (gc freeze, SCHED_FIFO/mlockall where
permitted, one status line), load the calibration files, construct the drivers named in config
(``[camera]``, ``[pumps]``, ``[arm]``, the mouth locator: :mod:`swabd.app.devices`), open them,
wait for the camera, pumps and arm to deliver fresh data (every device that fails either is
one line naming its config key, all at once: a StartupError, exit 2, raised after the opened
devices are closed), activate them (the device lifecycle of
``swabd.core.hal``), recover unfinished logs, check the disk budget, open the log, tell systemd
READY=1. Then the 125 Hz loop runs the same
:class:`swabd.control.cycle.Cycle` as the simulation, and waits for operator commands (start, abort,
reset, status) from the control socket; a restart never resumes motion by itself.

``[live] socket_path`` (off when empty): the live feed beside the log's hand-off
(:mod:`swabd.log.live`), served by its own thread for ``swabd console`` and Foxglove.

Every cycle: operator commands are polled without blocking; the systemd watchdog is pinged
while the loop runs its cycles on time (the previous cycle met its deadline), whatever the
phase and whatever fault is latched: a retracting daemon, or one held in HOLD waiting for
``swabd ctl reset``, must not be killed; only a loop that stalls or overruns stops the pings.
STATUS= follows the phase. SIGTERM: STOPPING=1 at the next cycle; during a sampling it
aborts it (SAFE_RETRACT), the loop runs until the arm holds outside the mouth, then the log is
finished, exit 0. However the daemon ends, every device it opened is deactivated
and closed.

``--devices FILE`` takes the device paths from a ``swabd sim-serve`` paths file (loopback).

The persistent latch (``[daemon] state_file``, :class:`StateFile`): ``active`` while a sampling
runs (from an accepted start until the daemon is back in IDLE after DONE and a reset), ``fault``
with the reason and its code once a fault latches, ``idle`` otherwise. A daemon that starts and
finds ``active`` or ``fault`` (the previous run was killed, crashed or lost power mid-sampling,
or ended with a latched fault), or a file it cannot read, comes up in HOLD with a one-line
reason and refuses ``start`` until ``swabd ctl reset``. The loop never writes the file itself:
it hands the newest content to a helper thread, which writes it atomically (tmp, fsync, rename,
fsync of the directory).

Every call the daemon makes on the cycle between its steps (the start-up preparation or latch,
the operator's start, abort, reset and arm reset, SIGTERM, an error in its own work) is logged
on ``/swabd/input`` with the index of the cycle it precedes, and each cycle record carries the
loop's timing (its wake-up after the deadline, the previous cycle's whole body): ``swabd log
replay`` makes the same calls and a daemon log replays bit-identically (docs/logging.md).

``ctl status`` also carries the loop's statistics (``loop``: cycles, missed deadlines, period
error and compute time percentiles in ms), read from its fixed-size histograms.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import gc
import json
import math
import os
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers.pumps import SerialPumps
from swabd.app.ctl import CommandQueue, ControlError, ControlServer
from swabd.app.devices import DevicePaths, make_devices, open_all, read_devices_file, where
from swabd.app.notify import Notifier
from swabd.app.registry import Config
from swabd.calibration.files import (
    force_file,
    grip_centring,
    grip_file,
    load_daemon_calibrations,
    reference_file,
)
from swabd.control.cycle import Cycle, CycleRecord
from swabd.control.loop import (
    LoopStats,
    ProcessStatus,
    RealTimeLoop,
    RunningStats,
    prepare_process,
)
from swabd.control.sequencer import Phase, TaskMode
from swabd.core.errors import LogError, StartupError
from swabd.core.faults import FaultCode, code_of
from swabd.core.hal import Lifecycle
from swabd.log.cycle_logger import CycleLogger
from swabd.log.live import LiveError, LiveFeed
from swabd.log.recover import recover_unfinished
from swabd.log.schemas import INFO, WARNING
from swabd.log.writer import LogWriter, check_disk_budget, default_metadata

RESTING = (Phase.IDLE, Phase.DONE, Phase.HOLD)  # phases in which nothing moves


STATES = ("idle", "active", "fault")
_CODES = {code.value for code in FaultCode}
#: StateFile.close() waits this long for the last write (one small fsync'd file), s: a bound on
#: a stuck disk at shutdown, not configuration.
_STATE_CLOSE_WAIT_S = 5.0


@dataclass(frozen=True)
class Latch:
    """What the previous run left (reset required): the code and the one-line reason."""

    code: FaultCode
    reason: str


class StateFile:
    """The persistent latch (module docstring): one small JSON file.

    :meth:`load` turns what a previous run left into the start-up :class:`Latch` (None when
    clear);
    :meth:`put` hands new content to the helper thread (a latest-value slot and an event: the
    caller never waits for the disk; an older content not yet written is replaced);
    :meth:`write_now` writes synchronously (start-up only). A failed write is kept in
    :attr:`error` (one line) and printed once; the daemon then refuses to start a sampling.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.error = ""
        self.writes = 0
        self._slot: dict[str, Any] | None = None
        self._slot_lock = threading.Lock()
        self._wake = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="swabd-state", daemon=True)

    def load(self) -> Latch | None:
        """None when the previous run left no sampling and no fault, else the latch: a fault
        it left keeps its code (a file from before codes were stored: RESTART); a sampling in
        progress or a file that cannot be read is RESTART."""
        unknown = "state unknown: reset required"
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            reason = f"state file {self.path} unreadable ({exc.strerror or exc}): {unknown}"
            return Latch(FaultCode.RESTART, reason)
        try:
            state = json.loads(raw.decode("utf-8"))
            if not isinstance(state, dict) or state.get("state") not in STATES:
                raise ValueError("no valid 'state'")
            kind = state["state"]
            phase, reason = state.get("phase", "?"), state.get("reason", "")
            code = state.get("code", "")
            if not isinstance(phase, str) or not isinstance(reason, str):
                raise ValueError("'phase' and 'reason' must be strings")
            if not isinstance(code, str) or (code and code not in _CODES):
                raise ValueError(f"'code' {str(code)[:40]!r} is not a fault code")
            if kind == "fault" and not reason:
                raise ValueError("a fault without a reason")
        except (UnicodeDecodeError, ValueError) as exc:
            reason = f"state file {self.path} is corrupt or truncated ({exc}): {unknown}"
            return Latch(FaultCode.RESTART, reason)
        if kind == "active":
            started = state.get("started_utc") or "?"
            log = state.get("log") or "?"
            return Latch(
                FaultCode.RESTART,
                f"previous run ended during a sampling (phase {phase}, started {started}, "
                f"log {log}): reset required",
            )
        if kind == "fault":
            reason = f"previous run ended with a latched fault ({reason}): reset required"
            return Latch(code_of(code) or FaultCode.RESTART, reason)
        return None

    def write_now(self, content: dict[str, Any]) -> None:
        """Write synchronously (start-up: proves the file can be written); OSError if not."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._write(content)

    def start(self) -> None:
        self._thread.start()

    def put(self, content: dict[str, Any]) -> None:
        """Hand ``content`` to the helper thread; never blocks on I/O."""
        with self._slot_lock:
            self._slot = content
        self._wake.set()

    def close(self) -> None:
        """Write what is pending, then stop the thread."""
        self._closing = True
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(_STATE_CLOSE_WAIT_S)

    def _run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            with self._slot_lock:
                content, self._slot = self._slot, None
            if content is not None:
                try:
                    self._write(content)
                except OSError as exc:
                    if not self.error:
                        self.error = f"state file {self.path}: cannot write ({exc.strerror or exc})"
                        print(f"swabd: {self.error}", file=sys.stderr)
            if self._closing and self._slot is None:
                return

    def _write(self, content: dict[str, Any]) -> None:
        """Atomic and durable: a reader (or the next run) sees the old file or the new one."""
        data = json.dumps({**content, "written_utc": _utc_now()}, separators=(",", ":")).encode()
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o660)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, self.path)
        directory = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)
        self.writes += 1


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def loop_summary(stats: LoopStats) -> dict[str, Any]:
    """The loop's statistics for ``ctl status``, read from another thread: each histogram is
    copied first (a sample is counted or not, never half), no list grows."""
    return {
        "cycles": stats.cycles,
        "missed_deadlines": stats.missed_deadlines,
        "consecutive_misses": stats.consecutive_misses,
        "period_error_ms": _summary_ms(stats.period_error_us),
        "compute_ms": _summary_ms(stats.compute_us),
    }


def _summary_ms(stats: RunningStats) -> dict[str, float]:
    snap = copy.copy(stats)
    snap.bins = list(stats.bins)
    snap.count = sum(snap.bins)
    return {
        "p50": round(snap.percentile(50) / 1e3, 4),
        "p99": round(snap.percentile(99) / 1e3, 4),
        "p999": round(snap.percentile(99.9) / 1e3, 4),
        "max": round(snap.max / 1e3, 4) if snap.count else math.nan,
        "mean": round(snap.total / snap.count / 1e3, 4) if snap.count else math.nan,
    }


class Daemon:
    def __init__(self, config: Config, paths: DevicePaths | None = None) -> None:
        self.config = config
        self.paths = paths or {}  # `swabd sim-serve`'s device paths (--devices)
        self.commands = CommandQueue(config.control, status=self._status)
        self.stop_requested = False
        self._stopping_sent = False  # STOPPING=1 sent (at the first cycle after SIGTERM)
        self.notifier = Notifier.from_env(unset_environment=True)
        self._phase: Phase | None = None
        self.collected_objects = 0  # by the collections after each task (DONE/HOLD)
        self._stop_since = math.nan
        self._latest_status: dict[str, Any] = {"ok": True, "phase": "starting", "fault": ""}
        self._resume_pending = False
        self.loop: RealTimeLoop | None = None
        self.state = StateFile(config.daemon.state_file)
        self._latch = ""  # what the previous run left (reset required), '' when clear
        self._latch_code = FaultCode.RESTART  # its code (while _latch is set)
        self._sampling = False  # from an accepted start until IDLE again
        self._started_utc = ""
        self._state_key: tuple[Phase, str, bool] | None = None
        self.log_path: Path | None = None
        self.feed: LiveFeed | None = None  # [live]: the live feed beside the log (None: off)

    def _status_of(self, seq_fault: str) -> dict[str, Any]:
        """The status reply's own part: the phase, the latched fault and whether a stop held
        in the mouth may still resume its retract (HOLD is then not yet at rest)."""
        seq = self.cycle.sequencer
        return {
            "ok": True,
            "phase": self.cycle.sequencer.phase.value,
            "fault": seq_fault,
            "fault_code": "" if seq.fault_code is None else seq.fault_code.value,
            "resume_pending": self.cycle.recovery.waiting,
        }

    def _status(self) -> dict[str, Any]:
        """`ctl status`, answered from the control thread: a whole dict the loop replaces,
        and the loop's statistics."""
        status = dict(self._latest_status)
        if self.loop is not None:
            status["loop"] = loop_summary(self.loop.stats)
        if self.state.error:
            status["state_error"] = self.state.error
        if self.feed is not None:  # the live feed's consumers and what they did not get
            status["live"] = {
                "clients": self.feed.clients,
                "superseded": self.feed.superseded,
                "events_dropped": self.feed.events_dropped,
            }
        return status

    # -- start-up -------------------------------------------------------------------------
    def build(self) -> None:
        """The calibration files, then the devices (constructed: no I/O yet)."""
        c = self.config
        # calibration files first: a bad one is one line before any device is opened
        calibrations = load_daemon_calibrations(c)
        self.devices = make_devices(c, self.paths)
        self.camera, self.pumps = self.devices.camera, self.devices.pumps
        self.arm, self.locator = self.devices.arm, self.devices.locator
        self.calibration = calibrations.force
        self.calibration_path = force_file(c)
        self.grip_calibration = calibrations.grip  # GRIP centres the swab with it
        self.reference_check = calibrations.reference_check  # judges every PREPARE capture
        self._grip_centring = grip_centring(c, calibrations.grip)

    def open_devices(self) -> None:
        """UNCONFIGURED -> INACTIVE, in order, every device tried: those that cannot be opened
        raise together, one line each (StartupError); the ones that did open (their threads
        running) are closed by :meth:`close_devices` before the process exits."""
        failures = open_all(self.devices, self.config, self.paths)
        if failures:
            raise StartupError(failures)

    def build_cycle(self) -> None:
        self.cycle = Cycle(
            self.config,
            self.camera,
            self.arm,
            self.pumps,
            self.locator,
            self.calibration,
            self.camera.negotiated(),  # as far as the camera has negotiated by now
            self._grip_centring,
        )
        # each PREPARE capture is checked against the calibrated bare film (None: no check)
        self.cycle.perception.set_reference_check(self.reference_check)

    def _pump_identity(self) -> str:
        """The pump MCU's IDENTITY as JSON ('' for pumps without one: the simulated ones)."""
        ident = self.pumps.identity() if isinstance(self.pumps, SerialPumps) else None
        if ident is None:
            return ""
        fields = dataclasses.asdict(ident)
        fields["reset_cause"] = int(ident.reset_cause)
        return json.dumps({"firmware": ident.firmware, **fields}, sort_keys=True)

    def _reference_metadata(self, path: Path | None) -> tuple[Path, str, dict[str, Any]] | None:
        check = self.reference_check
        return None if path is None or check is None else (path, check.sha256, check.provenance)

    def check_devices(self) -> None:
        """The pumps, the arm and the camera deliver fresh data within ``startup_timeout_s``
        (waited for together: each gets the whole timeout, all of them take at most that),
        else StartupError with one line for each that did not, naming its key. The locator
        is not waited for: a detection is only needed in LOCATE, whose timeout bounds it."""
        timeout_s = self.config.daemon.startup_timeout_s
        keys = where(self.config, self.paths)
        waited = (("pumps", self.pumps), ("arm", self.arm), ("camera", self.camera))
        with ThreadPoolExecutor(len(waited), thread_name_prefix="swabd-wait") as pool:
            reasons = list(pool.map(lambda named: named[1].wait_ready(timeout_s), waited))
        failures = [f"{keys[n]}: {r}" for (n, _), r in zip(waited, reasons, strict=True) if r]
        if failures:
            raise StartupError(failures)

    def close_devices(self) -> None:
        """Deactivate what is active, close everything (reverse order); a device that fails
        to close is one line, the others still close."""
        for name, device in reversed(self.devices.named()):
            try:
                if device.lifecycle is Lifecycle.ACTIVE:
                    device.deactivate()
                device.close()
            except Exception as exc:  # a dead link at exit: one line, the rest still closes
                print(f"swabd: closing the {name}: {exc}", file=sys.stderr)

    def open_log(self) -> None:
        log_dir = Path(self.config.daemon.log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        recover_unfinished(log_dir)
        path = log_dir / time.strftime("swabd-%Y%m%d-%H%M%S.mcap", time.gmtime())
        refusal = check_disk_budget(path, self.config.log)
        if refusal:
            raise LogError(refusal)
        metadata = default_metadata(
            config_path=self.config.path,
            calibration_path=self.calibration_path,
            session={
                "command": "swabd run",
                "devices": json.dumps(self.paths),
                "pump_mcu": self._pump_identity(),
            },
            grip_path=grip_file(self.config),
            reference=self._reference_metadata(reference_file(self.config)),
        )
        self.writer = LogWriter(path, self.config.log, metadata)
        self.writer.start()
        limits = (self.config.safety.soft_force_limit_n, self.config.safety.hard_force_limit_n)
        # log_time = Unix epoch; the cycle clock is monotonic: one offset taken at start
        offset_ns = time.time_ns() - round(time.monotonic() * 1e9)
        self.logger = CycleLogger(self.writer, offset_ns, limits)
        self.log_path = path
        if self.config.live.socket_path:  # off unless configured
            self.feed = LiveFeed(self.config.live)
            self.logger.feed = self.feed

    # -- the loop -------------------------------------------------------------------------
    def body(self, time_s: float) -> bool:
        cycle, loop = self.cycle, self.loop
        if loop is None:  # the body is the loop's: only self.loop.run calls it
            raise RuntimeError("Daemon.body called without the real-time loop")
        # SIGTERM read once per cycle: one arriving mid-body is acted on from the next cycle, so
        # the cycle that ends the loop has always logged it as an input (replay makes it again;
        # read three times, a signal between the reads ended the loop unlogged)
        stop_requested = self.stop_requested
        try:
            self._serve_operator(time_s)
        except Exception as exc:  # the daemon's own work is part of the cycle: INTERNAL
            self._owner_fault(time_s, "the daemon's operator commands", exc)
        if stop_requested and not self._stopping_sent:
            # STOPPING=1 when SIGTERM arrives (the first cycle after it), not once the retract
            # is over: systemd then shows "deactivating" and applies TimeoutStopSec=. Sent from
            # the loop, not the signal handler: the notifier belongs to this thread.
            self._stopping_sent = True
            moving = cycle.sequencer.phase not in RESTING
            self.notifier.stopping("stopping: SIGTERM" + (", retracting" if moving else ""))
            # from here every cycle that finds a task running aborts it (below): one input
            self.logger.input(cycle.cycle_index, time_s, "sigterm")
        if stop_requested and cycle.sequencer.phase not in RESTING:
            cycle.abort("SIGTERM")
            if math.isnan(self._stop_since):
                self._stop_since = time_s
            elif time_s - self._stop_since > self.config.daemon.stop_timeout_s:
                print("swabd: safe retract did not finish in time: stopping here", file=sys.stderr)
                self.arm.stop()
                return False
        cycle.deadline_misses = loop.stats.consecutive_misses
        record = cycle.step(time_s)  # never raises: a stage's exception is INTERNAL there
        try:
            self._after_step(record, time_s, loop)
        except Exception as exc:  # logging, the state hand-off, notifications: INTERNAL too
            self._owner_fault(time_s, "the daemon's record and status", exc)
        # keep running until a requested stop finds the arm holding outside the mouth (a stop
        # in the mouth whose cause may still clear is not at rest: its retract may resume)
        at_rest = cycle.sequencer.phase in RESTING and not cycle.recovery.waiting
        return not (stop_requested and at_rest)

    def _owner_fault(self, time_s: float, where: str, exc: Exception) -> None:
        """An exception in the daemon's work around the cycle: latched INTERNAL like one in a
        stage (the arm retracts or stops), its traceback on stderr once; the loop goes on."""
        trace = self.cycle.owner_fault(time_s, where, exc)
        with contextlib.suppress(Exception):  # the log may be what failed
            reason = self.cycle.owner_fault_reason
            self.logger.input(self.cycle.cycle_index, time_s, "owner_fault", reason=reason)
        if trace:
            print(
                f"swabd: internal error in {where} (latched)\n{trace}", file=sys.stderr, flush=True
            )

    def _after_step(self, record: CycleRecord, time_s: float, loop: RealTimeLoop) -> None:
        """The daemon's work after a cycle: log it, hand the latch to the state thread, update
        the status and notifications, ping the watchdog."""
        cycle = self.cycle
        self.logger.record(record, (loop.late_s, loop.last_body_s))
        phase = record.decision.phase
        self._persist(phase, record.fault, record.fault_code)
        resume_pending = cycle.recovery.waiting  # HOLD that may still resume its retract
        if phase is not self._phase or resume_pending is not self._resume_pending:
            self._resume_pending = resume_pending
            self._latest_status = self._status_of(seq_fault=record.fault)
        if phase is not self._phase:
            self._phase = phase
            fault = f": {record.fault}" if record.fault else ""
            self.notifier.status(f"phase {phase.value}{fault}")
            if phase in (Phase.DONE, Phase.HOLD):
                # Automatic collection is off (no pauses while moving); reference cycles made
                # during a task are collected here, where nothing moves, so a daemon running
                # sampling after sampling does not grow. Under a millisecond: the start-up heap
                # is frozen, only this task's objects are scanned.
                self.collected_objects += gc.collect()
        if loop.stats.consecutive_misses == 0:
            # the loop is alive and on time: never gated on the phase or a latched fault (a
            # watchdog kill mid-retract leaves the swab in the throat; in HOLD it would keep
            # the operator's reset from ever reaching the daemon)
            self.notifier.watchdog_tick(time_s)

    def _persist(self, phase: Phase, fault: str, code: FaultCode | None) -> None:
        """Hand the latch's content to the state thread when it changes (never blocks)."""
        if phase is Phase.IDLE and not fault:
            self._sampling = False
        if self._latch and fault == self._latch:
            return  # the start-up latch: the file keeps what the previous run left until reset
        key = (phase, fault, self._sampling)
        if key == self._state_key:
            return
        self._state_key = key
        self.state.put(self._state_content(phase, fault, code))

    def _state_content(self, phase: Phase, fault: str, code: FaultCode | None) -> dict[str, Any]:
        kind = "fault" if fault else "active" if self._sampling else "idle"
        return {
            "version": 1,
            "state": kind,
            "phase": phase.value,
            "reason": fault,
            "code": "" if code is None else code.value,
            "started_utc": self._started_utc if self._sampling else "",
            "log": str(self.log_path or ""),
            "pid": os.getpid(),
        }

    def _serve_operator(self, time_s: float) -> None:
        request = self.commands.poll()  # never blocks
        if request is not None:
            reply = self.command(request.cmd, request.reason, time_s, request.mode)
            if request.cmd != "status":  # a status asked right after this reply sees its effect
                self._latest_status = self._status_of(self.cycle.sequencer.fault_reason)
            request.reply(reply)
            if request.cmd != "status":  # the operator's commands, in the log's event stream
                why = f" ({request.reason})" if request.reason else ""
                outcome = "ok" if reply.get("ok") else f"refused: {reply.get('error', '')}"
                level = INFO if reply.get("ok") else WARNING
                self.logger.event(
                    self.logger.log_time_ns(time_s),
                    level,
                    f"operator {request.cmd}{why}: {outcome}",
                )

    def command(
        self, cmd: str, reason: str, time_s: float, mode: str = "sampling"
    ) -> dict[str, Any]:
        seq = self.cycle.sequencer
        if cmd == "status":
            return self._status_of(seq.fault_reason)
        if cmd == "start":
            refusal = self._latch or self.state.error or self._link_faults()
            if refusal:
                return {"ok": False, "error": f"cannot start: {refusal}"}
            refusal = self.cycle.start(time_s, TaskMode(mode))  # mode checked by the parser
            arm_s, pump_s, frame_s = self.cycle.start_check_s
            self._input(
                time_s,
                "start",
                mode=mode,
                result=refusal,
                arm_time_s=arm_s,
                pump_time_s=pump_s,
                frame_time_s=frame_s,
            )
            if refusal:
                return {"ok": False, "error": refusal}
            if not self._sampling:
                self._sampling = True
                self._started_utc = _utc_now()
            return {"ok": True}
        if cmd == "abort":
            # the abort takes effect at the next step: the reply names where it goes from where
            aborted_in = seq.phase.value
            self.cycle.abort(reason)
            self._input(time_s, "abort", reason=reason)
            return {"ok": True, "phase": seq.next_phase.value, "aborted_in": aborted_in}
        if cmd == "reset":
            if self.cycle.recovery.waiting:
                window_s = self.cycle.config.safety.stop_resume_window_s
                return {
                    "ok": False,
                    "error": "cannot reset yet: the arm stopped in the mouth and its retract "
                    f"resumes if the cause clears within {window_s:g} s; wait for HOLD",
                }
            cleared = seq.fault_reason  # shown to the operator: what this reset clears
            self.pumps.reset_fault()  # a latched pump-firmware fault is part of the reset
            ok = self.cycle.reset()
            self._input(time_s, "reset", reason=cleared, result="" if ok else "refused")
            if ok:
                self._latch = ""  # the operator has seen it: the file is cleared now
                self._sampling = False
                # ready for the next swab as at start-up: the sensor vacuum is held (the reset
                # released it; a start would then find it out of its band) and the bare-film
                # reference is kept or captured; nothing moves, a start continues it
                self.cycle.standby()
                self._input(time_s, "standby")
            if not ok:
                return {"ok": False, "error": f"cannot reset in {seq.phase.value}"}
            return {"ok": True, "cleared": cleared or "nothing latched", "phase": seq.phase.value}
        if cmd == "arm-reset":  # the arm's e-stop reset: a power cut, parked arm only
            refusal = self.cycle.arm_reset()
            self._input(time_s, "arm_reset", result=refusal)
            return {"ok": False, "error": refusal} if refusal else {"ok": True}
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def _input(self, time_s: float, call: str, **fields: Any) -> None:
        """Log a call made on the cycle before its next step (replay makes it again)."""
        self.logger.input(self.cycle.cycle_index, time_s, call, **fields)

    def _link_faults(self) -> str:
        """A device link's own fault ('' when all are healthy): checked before motion starts."""
        for name, fault in (
            ("pumps", self.pumps.link_fault()),
            ("arm", self.arm.link_fault()),
            ("camera", self.camera.link_fault()),
            ("locator", self.locator.link_fault()),  # LOCATE would only time out
        ):
            if fault:
                return fault if fault.startswith(f"{name}:") else f"{name}: {fault}"
        return ""

    def run(self) -> int:
        # the one-off heavy work first (collection, freeze, memory lock): done later, it would
        # starve the device threads (the pump firmware vents when its heartbeat stops)
        status = prepare_process(self.config.loop)
        print(status.line(), flush=True)
        self.build()
        try:
            self.open_devices()
            self.build_cycle()
            self.check_devices()
            for _, device in self.devices.named():
                device.activate()
            return self._run_active(status)
        finally:
            self.close_devices()
            # undo gc.freeze()/disable() so extension objects are freed before shutdown
            gc.unfreeze()
            gc.enable()
            if "cycle" in vars(self):  # built once the devices opened
                del self.cycle
            gc.collect()

    def _run_active(self, status: ProcessStatus) -> int:
        """With the devices active: the latch, the log, the socket, then the loop."""
        if self.config.loop.require_realtime and not status.realtime:
            print("swabd: real-time scheduling required by [loop] but not granted", file=sys.stderr)
            return 1
        latch = self.state.load()
        if latch is not None:
            self._latch, self._latch_code = latch.reason, latch.code
        if not self._latch:
            try:  # proves the latch can be written before anything may move
                self.state.write_now(self._state_content(Phase.IDLE, "", None))
            except OSError as exc:
                print(
                    f"swabd: state file {self.state.path}: cannot write ({exc.strerror or exc})",
                    file=sys.stderr,
                )
                return 1
        try:
            self.open_log()
        except (LogError, OSError) as exc:  # disk budget, unwritable log directory
            print(f"swabd: log: {exc}", file=sys.stderr)
            return 1
        try:
            server = ControlServer(self.config.control, self.commands.submit)
            server.start()
        except ControlError as exc:
            print(f"swabd: {exc}", file=sys.stderr)
            self.writer.finish()
            return 2
        if self.feed is not None:
            try:
                self.feed.start()
            except LiveError as exc:
                print(f"swabd: {exc}", file=sys.stderr)
                server.close()
                self.writer.finish()
                return 2
        signal.signal(signal.SIGTERM, self._on_sigterm)
        signal.signal(signal.SIGINT, self._on_sigterm)
        self.loop = RealTimeLoop(self.config.cycle.period_s, self.config.loop)
        self.writer.gate = self.loop.wait_for_slack  # the writer keeps off the deadlines
        if self.feed is not None:
            self.feed.gate = self.loop.wait_for_slack  # and so does the live feed
        self.state.start()
        if self._latch:
            # HOLD until the operator resets (the sequencer's fault() in IDLE goes to HOLD);
            # no start-up preparation: after the reset, start() prepares the sensor itself
            self.cycle.sequencer.fault(self._latch_code, self._latch)
            self.logger.input(  # before the first cycle, on the cycle's clock
                0, time.monotonic(), "latch", code=self._latch_code.value, reason=self._latch
            )
            self._latest_status = self._status_of(self.cycle.sequencer.fault_reason)
            print(f"swabd: HOLD: {self._latch}", file=sys.stderr, flush=True)
            self.logger.event(
                self.logger.log_time_ns(time.monotonic()), WARNING, f"hold: {self._latch}"
            )
            self.notifier.ready(f"HOLD: {self._latch}")
        else:
            # the bare-film reference is captured now (sensor vacuum on, gripper off, nothing
            # moves), so a start only checks it; a start during this preparation continues it
            self.cycle.standby()
            self.logger.input(0, time.monotonic(), "standby")  # before the first cycle
            self._latest_status = self._status_of(self.cycle.sequencer.fault_reason)
            self.notifier.ready(f"preparing the sensor; log {self.log_path}")
        print(f"ready; log {self.log_path}", flush=True)
        try:
            self.loop.run(self.body)
        finally:
            if not self._stopping_sent:  # the loop ended for another reason than SIGTERM
                self.notifier.stopping("stopping")
            server.close()
            if self.feed is not None:
                self.feed.close()
            self.state.close()
            self.writer.finish()
        return 0

    def _on_sigterm(self, signum: int, frame: object) -> None:
        self.stop_requested = True


def run_cli(config: Config, devices_file: str | None) -> int:
    paths = read_devices_file(devices_file) if devices_file else None
    return Daemon(config, paths).run()
