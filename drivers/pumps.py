"""The pump microcontroller over a serial port: ``swabd.core.hal.Pumps``.

The wire protocol is ``docs/pump_protocol.md``.

``open()`` opens the port (the constructor does no I/O), queues RESET_FAULT and starts two
threads, which own the port from then on: ``pumps-rx`` reads bytes, splits them on 0x00, decodes
strictly (malformed frames are counted per kind in :meth:`SerialPumps.stats` / :meth:`rejected`
and skipped), drops frames whose sequence number is not newer than the last accepted one (a
replayed or reordered frame must never overwrite newer telemetry) and publishes the newest
telemetry; ``pumps-tx`` is the only writer: commands (one in flight, resent after
``ack_timeout_s`` up to ``max_retries`` times), and a HEARTBEAT whenever nothing else was sent
for ``heartbeat_interval_s``.

The control cycle never waits on the link: :meth:`state` returns an immutable ``PumpState``
published by a single reference assignment, and :meth:`set_pressures` puts the setpoint into a
small queue (a waiting setpoint is replaced, not queued behind) and wakes the writer. A
non-blocking write from the caller would be the other choice; it was rejected because a
partial write on a full OS buffer would leave half a frame for the next writer to finish and
the retry timing would then live in the cycle.

``PumpState.capture_time_s`` is the host's clock (``clock``, monotonic by default) when the
read that completed the frame returned: it lags the MCU's measurement by the UART time of the
frame (~2 ms at 115200 baud) plus OS latency, and is never corrected by the MCU's own clock
(which is reported in :meth:`telemetry` for diagnosis).

Lifecycle (``swabd.core.device``): telemetry is read from ``open()`` on; the commands
(:meth:`set_pressures`, :meth:`vent`, :meth:`reset_fault`) only while ACTIVE.

Identity: ``open()`` also sends IDENTIFY (resent like a command, the retries counted from the
MCU's first telemetry; not sequence-checked by the MCU) and the MCU's IDENTITY is checked
against this host (:func:`identity_mismatch`): the protocol minor version, and the limits the
MCU enforces against the host's own (a firmware ceiling below the host's clip would NACK the
host's setpoints). A mismatch latches one line naming what differs; no answer after the
retries is a link fault. :meth:`identity` returns it (firmware version, build id, reset
cause) for the log.

Limits: no reconnect: a port error is reported by :meth:`link_fault` and the driver must be
rebuilt. On open the driver sends RESET_FAULT (the MCU latches HOST_TIMEOUT whenever no host
is talking, including at its boot); latched MCU faults after that are reported and cleared only
by :meth:`reset_fault`. Neither :meth:`deactivate` nor :meth:`close` vents: call :meth:`vent`
first to release the gripper at once, otherwise the MCU vents by itself after its host timeout.
"""

from __future__ import annotations

import collections
import math
import random
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import serial

from protocols import pump as proto
from swabd.core.config import param, settings_class
from swabd.core.device import DeviceBase
from swabd.core.errors import ConfigError
from swabd.core.hal import PumpState


@settings_class
class PumpLinkSettings:
    """[pumps]: the serial link to the pump microcontroller."""

    port: str = param("serial device path; empty: the caller passes the port")
    baud_rate: int = param("UART rate, bit/s", min=1200, max=4_000_000)
    heartbeat_interval_s: float = param("HEARTBEAT after this much silence", min=0.002, max=1.0)
    telemetry_timeout_s: float = param("telemetry older than this is a fault", min=0.005, max=5)
    ack_timeout_s: float = param("resend a command not ACKed within", min=0.001, max=2.0)
    max_retries: int = param("resends before a link fault", min=0, max=100)
    gripper_ceiling_kpa: float = param("host-side setpoint clip", min=0.1, max=300.0)
    vacuum_limit_kpa: float = param("host-side deepest vacuum setpoint (< 0)", min=-300, max=-0.1)
    read_timeout_s: float = param("reader wakes at least this often", min=0.001, max=1.0)
    command_queue_capacity: int = param("commands waiting behind the one in flight", min=1)


@dataclass(frozen=True, slots=True)
class PumpTelemetry:
    """The newest TELEMETRY frame in full (diagnosis, logging)."""

    sequence: int
    mcu_time_ms: int
    gripper_kpa: float
    sensor_kpa: float
    gripper_setpoint_kpa: float
    sensor_setpoint_kpa: float
    flags: proto.Flags
    capture_time_s: float  # host clock at reception


@dataclass(slots=True)
class _Pending:
    sequence: int
    message: proto.Message
    data: bytes
    deadline_s: float
    attempts: int


_FLAG_REASONS = (
    (proto.Flags.OVERPRESSURE_VENTED, "MCU vented: measured pressure above its trip level"),
    (proto.Flags.HOST_TIMEOUT_VENTED, "MCU vented: host timeout"),
    (proto.Flags.FAULT, "MCU fault"),
    (proto.Flags.MAX_TIME_VENTED, "MCU vented: setpoint held longer than its maximum time"),
)


def _name(message: proto.Message) -> str:
    return proto._TYPE_OF[type(message)].name


#: Key of :meth:`SerialPumps.rejected` for well-formed frames dropped for their sequence number.
STALE = "stale"
#: This many consecutive stale frames with consecutive sequence numbers are a new MCU session
#: (a rebooted MCU counts from 0 again), not replays: the receiver re-bases on them. At 50 Hz
#: that is 0.16 s, longer than the telemetry staleness limit, so the reboot is still a fault.
RESYNC_FRAMES = 8

#: :meth:`SerialPumps.stats` keys (besides ``error_<kind>`` and the totals)
COUNTERS = (
    "rx_frames",
    "telemetry",
    "acks",
    "nacks",
    "unexpected_acks",
    "sequence_gaps",
    "stale_frames",
    "stale_telemetry",
    "sequence_resyncs",
    "tx_frames",
    "heartbeats",
    "commands",
    "retries",
    "ack_failures",
    "superseded",
    "queue_overflow",
    "clipped",
    "write_timeouts",
    "identifies",
)


def identity_mismatch(identity: proto.Identity, settings: PumpLinkSettings) -> str:
    """'' when the MCU's identity fits this host, else one line naming every difference."""
    s, i, diffs = settings, identity, []
    if i.protocol_minor != proto.PROTOCOL_MINOR:
        diffs.append(
            f"protocol {proto.VERSION}.{i.protocol_minor} (host {proto.VERSION}."
            f"{proto.PROTOCOL_MINOR})"
        )
    if i.gripper_ceiling_kpa < s.gripper_ceiling_kpa:
        diffs.append(
            f"gripper ceiling {i.gripper_ceiling_kpa:.2f} kPa < pumps.gripper_ceiling_kpa "
            f"{s.gripper_ceiling_kpa:.2f}"
        )
    if i.vacuum_limit_kpa > s.vacuum_limit_kpa:
        diffs.append(
            f"vacuum limit {i.vacuum_limit_kpa:.2f} kPa > pumps.vacuum_limit_kpa "
            f"{s.vacuum_limit_kpa:.2f}"
        )
    if i.host_timeout_ms < 2.0 * s.heartbeat_interval_s * 1e3:
        diffs.append(
            f"host timeout {i.host_timeout_ms} ms < 2 x pumps.heartbeat_interval_s "
            f"({s.heartbeat_interval_s * 1e3:.0f} ms)"
        )
    if i.telemetry_period_ms * 1e-3 >= s.telemetry_timeout_s:
        diffs.append(
            f"telemetry period {i.telemetry_period_ms} ms >= pumps.telemetry_timeout_s "
            f"({s.telemetry_timeout_s * 1e3:.0f} ms)"
        )
    if not diffs:
        return ""
    return f"pump MCU firmware {i.firmware} (build {i.build_id:08x}) does not fit: " + "; ".join(
        diffs
    )


class SerialPumps(DeviceBase):
    """``swabd.core.hal.Pumps`` over pyserial. ``port``: a device path (default: settings.port) or
    an already-open serial-like object (``read(n)``, ``write(b)``; not closed by us). The path
    is opened by ``open()``."""

    def __init__(
        self,
        settings: PumpLinkSettings,
        port: str | Any | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__("pumps", (*COUNTERS, *(f"error_{k}" for k in proto.ERROR_KINDS)))
        self.settings = settings
        target = settings.port if port is None else port
        if isinstance(target, str) and not target:
            raise ConfigError("pumps.port is empty and no port was given")
        self._target = target
        self._owns_port = isinstance(target, str)
        self._ser: Any = None if isinstance(target, str) else target
        self._clock = clock
        self._wake = threading.Event()
        self._ready = threading.Event()
        self._decoder = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
        # A random start: a restarted host does not repeat the previous session's sequence.
        self._seq = random.randrange(0x10000)
        self._queue: deque[proto.Message] = deque()
        self._inflight: _Pending | None = None
        self._started = False
        self._paused = False
        self._state: PumpState | None = None
        self._telemetry: PumpTelemetry | None = None
        self._last_rx_seq: int | None = None  # sequence of the newest accepted frame
        self._stale_seq: int | None = None  # newest stale frame, and how many consecutive
        self._stale_run = 0  # sequence numbers ended with it (see RESYNC_FRAMES)
        self._opened_s = math.nan
        self._last_tx_s = -math.inf
        self._write_fault = ""
        self._ack_fault = ""
        self._nack_fault = ""
        # the newest set_pressures: what was sent, its wire counts and the caller's values
        # (PumpState.setpoint_kpa); None before one and after a vent()
        self._wanted: tuple[proto.Setpoint, tuple[int, int], tuple[float, float]] | None = None
        self._reset_acked = False  # RESET_FAULT ACKed, no telemetry sent after it seen yet
        self._identity: proto.Identity | None = None
        self._identify_due_s = -math.inf  # next IDENTIFY send; inf once answered or given up
        self._identify_sent = 0
        self._identify_fault = ""
        self._threads: tuple[threading.Thread, ...] = ()

    # --- lifecycle (swabd.core.device) ------------------------------------------------------
    def _open(self) -> None:
        s = self.settings
        if isinstance(self._target, str):
            self._ser = serial.Serial(
                self._target,
                s.baud_rate,
                timeout=s.read_timeout_s,
                write_timeout=s.ack_timeout_s,
                exclusive=True,
            )
        self._opened_s = self._clock()
        self._identify_due_s = self._opened_s
        self._enqueue(proto.ResetFault())
        self._threads = (
            self._spawn(self._rx_loop, "pumps-rx"),
            self._spawn(self._tx_loop, "pumps-tx"),
        )

    def _wait_ready(self, timeout_s: float) -> str:
        """Telemetry after the MCU has acknowledged the opening RESET_FAULT and identified
        itself (or the identity's mismatch, or its absence, at once)."""
        if self._ready.wait(timeout_s):
            return self.link_fault()
        return self.link_fault() or f"pump MCU not ready within {timeout_s:.2f} s"

    def _close(self) -> None:
        """Stop both threads, then close the port if we opened it."""
        self._wake.set()
        for thread in self._threads:
            if thread.is_alive() and thread is not threading.current_thread():
                thread.join(timeout=2.0)
        if self._owns_port:
            self._ser.close()

    # --- swabd.core.hal.Pumps -----------------------------------------------------------------
    def state(self) -> PumpState | None:
        return self._state

    def set_pressures(self, gripper_kpa: float, sensor_kpa: float) -> None:
        """Queue new setpoints, clipped to [0, gripper_ceiling_kpa] and [vacuum_limit_kpa, 0].
        Never blocks; NaN or infinity raise ValueError (a caller bug, never sent)."""
        self._require_active()
        if not (math.isfinite(gripper_kpa) and math.isfinite(sensor_kpa)):
            raise ValueError(f"pump setpoints must be finite: {gripper_kpa}, {sensor_kpa}")
        s = self.settings
        g = min(max(float(gripper_kpa), 0.0), s.gripper_ceiling_kpa)
        v = max(min(float(sensor_kpa), 0.0), s.vacuum_limit_kpa)
        message = proto.Setpoint(g, v)
        counts = (proto.kpa_to_counts(g), proto.kpa_to_counts(v))
        with self._lock:
            if g != gripper_kpa or v != sensor_kpa:
                self._counts["clipped"] += 1
            self._wanted = (message, counts, (gripper_kpa, sensor_kpa))
        self._enqueue(message)

    def reset_fault(self) -> None:
        """Clear the MCU's latched faults (the operator's reset)."""
        self._require_active()
        self._enqueue(proto.ResetFault())

    # --- more than the Protocol ----------------------------------------------------------
    def vent(self) -> None:
        """Pumps off and vent valves open now (a later setpoint closes them). The wanted
        setpoint is forgotten: ``PumpState.setpoint_kpa`` is None until the next one, so a
        caller re-sending on a difference does not undo the vent."""
        self._require_active()
        with self._lock:
            self._wanted = None
        self._enqueue(proto.Vent())

    def telemetry(self) -> PumpTelemetry | None:
        return self._telemetry

    def identity(self) -> proto.Identity | None:
        """The MCU's IDENTITY (None until it answered)."""
        return self._identity

    def _link_fault(self) -> str:
        """'' while the link is healthy, else a one-line reason (most fundamental first)."""
        if self.latched_fault:
            return self.latched_fault
        timeout = self.settings.telemetry_timeout_s
        now = self._clock()
        tel = self._telemetry
        if tel is None:
            waited = now - self._opened_s
            if waited > timeout:
                return f"no pump telemetry since the port was opened {waited * 1e3:.0f} ms ago"
            return ""
        age = now - tel.capture_time_s
        if age > timeout:
            return f"pump telemetry stale: age {age * 1e3:.0f} ms > {timeout * 1e3:.0f} ms"
        if self._started and not self._reset_acked:  # (older telemetry predates the reset)
            for flag, reason in _FLAG_REASONS:
                if tel.flags & flag:
                    return f"{reason} (latched until reset_fault)"
        if self._identity is None and self._identify_fault:
            return self._identify_fault
        return self._ack_fault or self._nack_fault or self._write_fault

    def stats(self) -> dict[str, int]:
        """Counters: frames, errors per kind (``error_crc``, ...), stale frames, retries, drops.

        ``errors_total`` counts malformed frames; ``stale_frames`` well-formed frames dropped
        because their sequence was not newer than the last accepted one (``stale_telemetry``
        of them telemetry); ``sequence_resyncs`` how often the receiver re-based on a new MCU
        session; ``rejected_total`` is both kinds of drop."""
        counts = super().stats()
        counts["errors_total"] = sum(counts[f"error_{k}"] for k in proto.ERROR_KINDS)
        counts["rejected_total"] = counts["errors_total"] + counts["stale_frames"]
        return counts

    def rejected(self) -> collections.Counter[str]:
        """Received frames dropped, by why: a :class:`~protocols.pump.FrameError` kind
        (``crc``, ``cobs``, ...) or :data:`STALE`; only kinds that occurred (for the log)."""
        with self._lock:
            counts = self._counts
            out = collections.Counter({k: counts[f"error_{k}"] for k in proto.ERROR_KINDS})
            out[STALE] = counts["stale_frames"]
        return +out

    def pause_transmit(self, paused: bool) -> None:
        """Fault injection: stop (or resume) every write, heartbeats included (a hung host)."""
        with self._lock:
            self._paused = paused
        self._wake.set()

    # --- writer --------------------------------------------------------------------------
    def _enqueue(self, message: proto.Message) -> None:
        with self._lock:
            q = self._queue
            if isinstance(message, proto.Setpoint) and q and isinstance(q[-1], proto.Setpoint):
                q[-1] = message
                self._counts["superseded"] += 1
            else:
                if len(q) >= self.settings.command_queue_capacity:
                    q.popleft()
                    self._counts["queue_overflow"] += 1
                q.append(message)
        self._wake.set()

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _tx_loop(self) -> None:
        s = self.settings
        self._write(proto.DELIMITER)  # end any partial frame in the MCU's buffer
        while not self._closing.is_set():
            now = self._clock()
            out: list[bytes] = []
            with self._lock:
                wait = s.heartbeat_interval_s
                if not self._paused and not self.latched_fault:
                    self._schedule(now, out)
                    wait = s.heartbeat_interval_s - (now - self._last_tx_s)
                    if self._inflight is not None:
                        wait = min(wait, self._inflight.deadline_s - now)
            for data in out:
                self._write(data)
            self._wake.wait(max(wait, 1e-4))
            self._wake.clear()

    def _schedule(self, now: float, out: list[bytes]) -> None:
        """Under the lock: what to send now (retry, next command, heartbeat)."""
        s, p = self.settings, self._inflight
        if self._identity is None and now >= self._identify_due_s:
            if self._identify_sent <= s.max_retries:
                # the retries count from the MCU's first telemetry: a board still booting
                # (the firmware zeroes its sensors first) is not one that cannot identify
                if self._telemetry is not None:
                    self._identify_sent += 1
                self._identify_due_s = now + s.ack_timeout_s
                out.append(proto.encode(proto.Identify(), self._next_seq()))
                self._counts["identifies"] += 1
            else:
                self._identify_fault = (
                    f"pump MCU did not answer IDENTIFY ({s.max_retries} retries): firmware "
                    f"older than protocol {proto.VERSION}.{proto.PROTOCOL_MINOR}?"
                )
                self._identify_due_s = math.inf
                self._ready.set()  # wait_ready reports it now
        if p is not None and now >= p.deadline_s:
            if p.attempts <= s.max_retries:
                p.attempts += 1
                p.deadline_s = now + s.ack_timeout_s
                out.append(p.data)
                self._counts["retries"] += 1
            else:
                self._ack_fault = (
                    f"pump {_name(p.message)} seq {p.sequence} unacknowledged after "
                    f"{s.max_retries} retries"
                )
                self._counts["ack_failures"] += 1
                self._inflight = None
        if self._inflight is None and self._queue:
            message = self._queue.popleft()
            seq = self._next_seq()
            data = proto.encode(message, seq)
            self._inflight = _Pending(seq, message, data, now + s.ack_timeout_s, 1)
            out.append(data)
            self._counts["commands"] += 1
        if not out and now - self._last_tx_s >= s.heartbeat_interval_s:
            out.append(proto.encode(proto.Heartbeat(), self._next_seq()))
            self._counts["heartbeats"] += 1
        if out:
            self._last_tx_s = now
            self._counts["tx_frames"] += len(out)

    def _write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
            self._write_fault = ""
        except serial.SerialTimeoutException:
            with self._lock:
                self._counts["write_timeouts"] += 1
            self._write_fault = "pump serial write timed out"
        except (serial.SerialException, OSError) as exc:
            self._latch_fault(f"pump serial write failed: {exc}")

    def _in_force(self, msg: proto.Telemetry) -> tuple[float, float] | None:
        """Under the lock: ``PumpState.setpoint_kpa`` for this telemetry. The caller's values
        when what was sent for them is in force; None when nothing can be judged: no setpoint
        wanted (none yet, or vented), it is still queued or in flight (this telemetry may
        predate its ACK), or the MCU refuses setpoints (a latch, a standing NACK)."""
        wanted = self._wanted
        if wanted is None or self._nack_fault or msg.flags & proto.LATCHED:
            return None
        sent, counts, asked = wanted
        p = self._inflight
        if (p is not None and p.message is sent) or any(m is sent for m in self._queue):
            return None
        g, v = msg.gripper_setpoint_kpa, msg.sensor_setpoint_kpa
        if (proto.kpa_to_counts(g), proto.kpa_to_counts(v)) == counts:
            return asked
        return (g, v)

    # --- reader --------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        ser = self._ser
        while not self._closing.is_set():
            try:
                data = ser.read(getattr(ser, "in_waiting", 0) or 1)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                # TypeError/AttributeError: pyserial's fd vanished under a concurrent close.
                self._latch_fault(f"pump serial read failed: {exc}")
                return
            if data:
                self.receive(data, self._clock())

    def receive(self, data: bytes, now_s: float) -> None:
        """The receive path: bytes read from the port at host time ``now_s``. Called by the
        reader thread; public so it can be driven without a port (tests, replay) by a port
        that delivers nothing: the decoder is not shared between two concurrent callers."""
        for item in self._decoder.feed(data):
            self._handle(item, now_s)

    def _in_sequence(self, item: proto.Frame) -> bool:
        """Under the lock: accept a frame newer than the last accepted one; count and drop
        the rest, unless RESYNC_FRAMES consecutive ones show a new MCU session."""
        counts, seq, last = self._counts, item.sequence, self._last_rx_seq
        if last is None or proto.sequence_newer(seq, last):
            if last is not None:
                counts["sequence_gaps"] += (seq - last - 1) % proto.SEQUENCE_MODULUS
            self._last_rx_seq = seq
            self._stale_seq, self._stale_run = None, 0
            return True
        counts["stale_frames"] += 1
        if isinstance(item.message, proto.Telemetry):
            counts["stale_telemetry"] += 1
        follows = (
            self._stale_seq is not None and seq == (self._stale_seq + 1) % proto.SEQUENCE_MODULUS
        )
        self._stale_run = self._stale_run + 1 if follows else 1
        self._stale_seq = seq
        if self._stale_run >= RESYNC_FRAMES:  # re-base; the next frame is accepted
            counts["sequence_resyncs"] += 1
            self._last_rx_seq = seq
            self._stale_seq, self._stale_run = None, 0
        return False

    def _handle(self, item: proto.Frame | proto.FrameError, now: float) -> None:
        with self._lock:
            if isinstance(item, proto.FrameError):
                self._counts[f"error_{item.kind}"] += 1
                return
            if not self._in_sequence(item):
                return
            counts = self._counts
            counts["rx_frames"] += 1
            msg = item.message
            if isinstance(msg, proto.Telemetry):
                counts["telemetry"] += 1
                self._telemetry = PumpTelemetry(
                    item.sequence,
                    msg.mcu_time_ms,
                    msg.gripper_kpa,
                    msg.sensor_kpa,
                    msg.gripper_setpoint_kpa,
                    msg.sensor_setpoint_kpa,
                    msg.flags,
                    now,
                )
                self._reset_acked = False
                self._state = PumpState(msg.gripper_kpa, msg.sensor_kpa, now, self._in_force(msg))
                if self._started and self._identity is not None:
                    self._ready.set()
                return
            if isinstance(msg, proto.Identity):
                if self._identity is None:
                    self._identity = msg
                    self._identify_due_s = math.inf
                    mismatch = identity_mismatch(msg, self.settings)
                    if mismatch:
                        self._latch_fault(mismatch)
                        self._ready.set()
                return
            assert isinstance(msg, proto.Ack | proto.Nack)
            p = self._inflight
            if p is None or msg.acked_sequence != p.sequence:
                counts["unexpected_acks"] += 1  # e.g. the answer to a retry of an acked command
                return
            self._inflight = None
            self._ack_fault = ""
            self._started = True  # the MCU has processed the opening RESET_FAULT (or lost it)
            if isinstance(msg, proto.Ack):
                counts["acks"] += 1
                if isinstance(p.message, proto.Setpoint | proto.ResetFault):
                    # the operator's reset clears a standing refusal at once: a start must not
                    # wait for a setpoint that may not change (one refused again reports again)
                    self._nack_fault = ""
                if isinstance(p.message, proto.ResetFault):
                    self._reset_acked = True
            else:
                counts["nacks"] += 1
                detail = ""
                if isinstance(p.message, proto.Setpoint):
                    detail = f" ({p.message.gripper_kpa:.2f}, {p.message.sensor_kpa:.2f} kPa)"
                self._nack_fault = (
                    f"pump MCU rejected {_name(p.message)} seq {p.sequence}{detail}: "
                    f"{msg.reason.name}"
                )
        self._wake.set()
