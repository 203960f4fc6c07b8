"""Emulator of the pump microcontroller: the MCU side of ``docs/pump_protocol.md``.

It speaks the real wire protocol on a file descriptor (the master side of a pseudo-terminal
from :func:`open_pty_pair`, or a serial device path) and drives the same pneumatics as the
stepped simulator (``hal_sim.dynamics.PumpModel``) in real time on the monotonic clock. Like
the firmware it stands for, it:

- streams TELEMETRY at ``[sim.pumps].telemetry_rate_hz`` (absolute schedule, late slots are
  skipped, never bunched);
- boots as the firmware does: vented, HOST_TIMEOUT_VENTED latched (nobody has talked yet), its
  first frame numbered 0;
- ACKs or NACKs every command by its sequence number; a repeated frame (a host retry after a
  lost answer) is answered again but not applied twice; a command whose sequence is not newer
  than the last one answered (a replay) is NACKed STALE and not applied;
- rejects setpoints beyond ``[sim.pumps].gripper_ceiling_kpa`` / ``sensor_vacuum_limit_kpa``
  (NACK, the previous setpoint stays in force);
- trips when a *measured* pressure passes ``[sim.pump_mcu]`` overpressure_trip_kpa /
  vacuum_trip_kpa (strictly, per raw sample): pumps off, vent open, OVERPRESSURE_VENTED
  latched; a reading the wire cannot carry (a broken sensor) latches FAULT instead;
- turns the pumps off, opens the vent and latches HOST_TIMEOUT_VENTED when no valid host frame
  arrived for host_timeout_s (corrupt frames are no sign of life);
- refuses setpoints while a fault is latched until RESET_FAULT.

Limits: the transport delay and latency of ``[sim.pumps]`` (command_delay_s,
telemetry_latency_s) are not added: the pseudo-terminal is the transport. A pty has no baud
rate, so frames arrive faster than on a 115200 baud UART. Writes that the host does not drain
are dropped and counted (a UART without flow control). Test hooks: :meth:`PumpMcu.inject`
(a stuck valve or a broken sensor), :meth:`PumpMcu.stop` without closing the port (a hung
firmware: no telemetry, the port stays open) and :meth:`PumpMcu.detach` (a new ``PumpMcu``
on the same fd is a reboot).
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import random
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass

from protocols import pump as proto
from swabd.core.config import ConfigError

from .dynamics import PumpModel
from .settings import PumpMcuSettings, PumpSettings, load_sim


@dataclass(frozen=True, slots=True)
class McuStatus:
    """The emulator's true state (tests and tools; the host only sees telemetry)."""

    gripper_kpa: float
    sensor_kpa: float
    gripper_setpoint_kpa: float
    sensor_setpoint_kpa: float
    flags: proto.Flags
    host_silent_s: float


#: The emulator's IDENTITY: firmware version 0.0 and build 0 say "not a firmware".
EMULATOR_FIRMWARE_VERSION = 0
EMULATOR_BUILD_ID = 0
#: The emulator has no time-at-pressure limit of its own; it reports the firmware's default.
MAX_PRESSURE_TIME_S = 600


def emulator_identity(pumps: PumpSettings, settings: PumpMcuSettings) -> proto.Identity:
    """What the emulator answers IDENTIFY with: the limits of [sim.pumps] and [sim.pump_mcu]
    it enforces (it boots once: reset cause power-on; its limits are configuration)."""
    return proto.Identity(
        protocol_minor=proto.PROTOCOL_MINOR,
        reset_cause=proto.ResetCause.POWER_ON,
        firmware_version=EMULATOR_FIRMWARE_VERSION,
        build_id=EMULATOR_BUILD_ID,
        gripper_ceiling_kpa=pumps.gripper_ceiling_kpa,
        vacuum_limit_kpa=pumps.sensor_vacuum_limit_kpa,
        overpressure_trip_kpa=settings.overpressure_trip_kpa,
        vacuum_trip_kpa=settings.vacuum_trip_kpa,
        host_timeout_ms=round(settings.host_timeout_s * 1e3),
        max_pressure_time_s=MAX_PRESSURE_TIME_S,
        telemetry_period_ms=round(1e3 / pumps.telemetry_rate_hz),
        limits_default=False,
    )


def open_pty_pair() -> tuple[str, int]:
    """A pseudo-terminal in raw mode: (path the host opens with pyserial, MCU-side fd).

    Raw mode (no echo, no line editing, 8 bit) is set before anyone opens the path, so no
    byte the MCU writes is echoed back to it. The caller owns the fd (PumpMcu closes it).
    """
    mcu_fd, host_fd = os.openpty()
    tty.setraw(host_fd)
    path = os.ttyname(host_fd)
    os.close(host_fd)
    return path, mcu_fd


class PumpMcu:
    """The pump firmware on ``port``: an fd (owned from now on) or a device path."""

    def __init__(
        self,
        pumps: PumpSettings,
        settings: PumpMcuSettings,
        port: int | str,
        *,
        seed: int,
        clock: Callable[[], float] = time.monotonic,
        model: PumpModel | None = None,
        lock: threading.Lock | threading.RLock | None = None,
        model_time: Callable[[], float] | None = None,
    ) -> None:
        """``model``: drive an EXTERNAL ``PumpModel`` (e.g. ``SimWorld.pumps``) that its owner
        steps; the MCU then only applies setpoints (queued at ``model_time()``, the owner's
        clock, called with ``lock`` held, so it must not take ``lock`` itself), the vent and
        the stuck-valve hooks, and never integrates the model. ``lock``: the lock the owner
        holds while stepping the model (used as this MCU's own lock)."""
        if (model is None) != (model_time is None):
            raise ValueError("PumpMcu: model and model_time go together")
        if settings.overpressure_trip_kpa <= pumps.gripper_ceiling_kpa:
            raise ConfigError(
                f"sim.pump_mcu.overpressure_trip_kpa = {settings.overpressure_trip_kpa}: must be "
                f"> sim.pumps.gripper_ceiling_kpa ({pumps.gripper_ceiling_kpa})"
            )
        if settings.vacuum_trip_kpa >= pumps.sensor_vacuum_limit_kpa:
            raise ConfigError(
                f"sim.pump_mcu.vacuum_trip_kpa = {settings.vacuum_trip_kpa}: must be "
                f"< sim.pumps.sensor_vacuum_limit_kpa ({pumps.sensor_vacuum_limit_kpa})"
            )
        self.pumps = pumps
        self.settings = settings
        if isinstance(port, str):
            fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
            tty.setraw(fd)
        else:
            fd = port
        os.set_blocking(fd, False)
        self._fd: int | None = fd
        self._clock = clock
        self._rng = random.Random(seed)
        self._external = model is not None
        self._model = model if model is not None else PumpModel(pumps)
        self._model_time = model_time
        self._decoder = proto.FrameDecoder(accept=proto.HOST_TO_MCU)
        self._lock = lock if lock is not None else threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = clock()
        self._last_rx = self._t0
        self._last_step = self._t0
        # The state after a boot (docs/pump_protocol.md): vented, the host timeout latched
        # (nobody has talked yet), so no setpoint applies before a RESET_FAULT.
        self._flags = proto.Flags.HOST_TIMEOUT_VENTED
        self._venting = True
        self._seq = 0  # the next frame's sequence: the first frame is 0
        # (sequence, message) of the last command answered and the answer; None: any
        # sequence is accepted (after boot and a host timeout: a new host session)
        self._last_cmd: tuple[int, proto.Message] | None = None
        self._last_reply: proto.Message | None = None
        self._measured = (0.0, 0.0)
        self._stuck: tuple[float | None, float | None] = (None, None)
        self._counts: dict[str, int] = {
            "rx_frames": 0,
            "tx_frames": 0,
            "tx_dropped": 0,
            "telemetry": 0,
            "acks": 0,
            "nacks": 0,
            "duplicates": 0,
            "stale_commands": 0,
            "sensor_faults": 0,
            "trips": 0,
            "host_timeouts": 0,
        }
        for kind in proto.ERROR_KINDS:
            self._counts[f"error_{kind}"] = 0

    # --- lifecycle -----------------------------------------------------------------------
    def start(self) -> PumpMcu:
        self._stop.clear()
        with self._lock:
            self._t0 = self._last_rx = self._last_step = self._clock()
        self._thread = threading.Thread(target=self._run, name="pump-mcu", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the firmware loop; the port stays open (a hung MCU: silence, no hang-up)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def detach(self) -> int:
        """Stop and hand the port's fd over, not closed (tests: a new ``PumpMcu`` on it is
        the MCU rebooting on the same line)."""
        self.stop()
        fd, self._fd = self._fd, None
        if fd is None:
            raise ValueError("PumpMcu.detach: the port is closed")
        return fd

    def close(self) -> None:
        self.stop()
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> PumpMcu:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- inspection and fault injection ----------------------------------------------------
    def status(self) -> McuStatus:
        with self._lock:
            m = self._model
            return McuStatus(
                m.gripper_kpa,
                m.sensor_kpa,
                m.gripper_setpoint_kpa,
                m.sensor_setpoint_kpa,
                self._current_flags(),
                self._clock() - self._last_rx,
            )

    def stats(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def inject(
        self,
        gripper_kpa: float | None = None,
        sensor_kpa: float | None = None,
        *,
        fault: bool = False,
    ) -> None:
        """Force the true pressures (a stuck valve: they stay there until the vent trips or
        :meth:`release`), or latch FAULT (a broken sensor)."""
        with self._lock:
            self._stuck = (gripper_kpa, sensor_kpa)
            if fault:
                self._flags |= proto.Flags.FAULT
                self._vent()

    def release(self) -> None:
        with self._lock:
            self._stuck = (None, None)

    def inject_bytes(self, data: bytes) -> None:
        """Write raw bytes to the host between frames (line noise, a confused firmware)."""
        with self._lock:
            self._write(data)

    # --- firmware loop -------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.pumps.telemetry_rate_hz
        tick = self.settings.control_period_s
        next_telemetry = self._clock()
        fd = self._fd
        assert fd is not None
        self._write(proto.DELIMITER)  # flush whatever partial frame the host holds
        while not self._stop.is_set():
            now = self._clock()
            timeout = max(0.0, min(next_telemetry, now + tick) - now)
            try:
                readable, _, _ = select.select([fd], [], [], timeout)
            except (OSError, ValueError):
                return
            data = b""
            if readable:
                try:
                    data = os.read(fd, 4096)
                except BlockingIOError:
                    pass
                except OSError as exc:
                    if exc.errno != errno.EIO:  # EIO: the host side is not open (yet)
                        return
                    time.sleep(tick)
            now = self._clock()
            with self._lock:
                for item in self._decoder.feed(data) if data else ():
                    self._handle(item, now)
                self._step(now)
                if now >= next_telemetry:
                    self._send_telemetry(now)
                    next_telemetry += period
                    if next_telemetry <= now:  # fell behind: skip the missed slots
                        next_telemetry = now + period

    def _step(self, now: float) -> None:
        dt = now - self._last_step
        self._last_step = now
        m = self._model
        if not self._external:  # an external model is stepped by its owner
            m.step(now - self._t0, dt)
        if self._venting:
            decay = math.exp(-dt / self.settings.vent_time_constant_s)
            m.gripper_kpa *= decay
            m.sensor_kpa *= decay
        stuck_g, stuck_s = self._stuck
        if stuck_g is not None:
            m.gripper_kpa = stuck_g
        if stuck_s is not None:
            m.sensor_kpa = stuck_s
        noise = self.pumps.noise_kpa
        g = m.gripper_kpa + self._rng.gauss(0.0, noise)
        s = m.sensor_kpa + self._rng.gauss(0.0, noise)
        ms = self.settings
        readable = all(proto.PRESSURE_MIN_KPA <= p <= proto.PRESSURE_MAX_KPA for p in (g, s))
        # a reading the wire cannot carry is a broken sensor, not a pressure: FAULT, the rail
        self._measured = (
            proto.clamp_kpa(g) if math.isfinite(g) else proto.PRESSURE_MAX_KPA,
            proto.clamp_kpa(s) if math.isfinite(s) else proto.PRESSURE_MAX_KPA,
        )
        if not readable:
            if not self._flags & proto.Flags.FAULT:
                self._flags |= proto.Flags.FAULT
                self._counts["sensor_faults"] += 1
                self._vent()
        elif (g > ms.overpressure_trip_kpa or s < ms.vacuum_trip_kpa) and not (
            self._flags & proto.Flags.OVERPRESSURE_VENTED
        ):
            self._flags |= proto.Flags.OVERPRESSURE_VENTED
            self._counts["trips"] += 1
            self._stuck = (None, None)  # the vent relieves a stuck valve
            self._vent()
        if now - self._last_rx > ms.host_timeout_s and not (
            self._flags & proto.Flags.HOST_TIMEOUT_VENTED
        ):
            self._flags |= proto.Flags.HOST_TIMEOUT_VENTED
            self._counts["host_timeouts"] += 1
            self._last_cmd = None  # a new host session may reuse any sequence number
            self._vent()

    def _apply(self, gripper_kpa: float, sensor_kpa: float) -> None:
        """A new setpoint in force now (the model's queue with no delay: the pty is the
        transport)."""
        external = self._model_time
        t = external() if external is not None else self._last_step - self._t0
        self._model.queue(t, gripper_kpa, sensor_kpa)
        self._model.step(t, 0.0)

    def _vent(self) -> None:
        self._apply(0.0, 0.0)
        self._venting = True

    def _current_flags(self) -> proto.Flags:
        flags = self._flags
        if self._venting:
            flags |= proto.Flags.VENTING
        return flags

    def _handle(self, item: proto.Frame | proto.FrameError, now: float) -> None:
        if isinstance(item, proto.FrameError):
            self._counts[f"error_{item.kind}"] += 1
            if item.sequence is not None:  # CRC passed: the sender can be told
                self._reply(proto.Nack(item.sequence, proto.NackReason.MALFORMED))
            return
        self._counts["rx_frames"] += 1
        self._last_rx = now
        msg = item.message
        if isinstance(msg, proto.Heartbeat):
            return
        if isinstance(msg, proto.Identify):  # no state: not sequence-checked
            self._send(emulator_identity(self.pumps, self.settings))
            return
        last = self._last_cmd
        if last is not None:
            if last == (item.sequence, msg) and self._last_reply is not None:
                # a retry (the same frame): the same answer, not applied again; a NACK is
                # repeated as it was, not re-evaluated
                self._counts["duplicates"] += 1
                reply = self._last_reply
                if isinstance(reply, proto.Ack):
                    reply = proto.Ack(item.sequence, proto.AckResult.DUPLICATE)
                self._reply(reply)
                return
            if not proto.sequence_newer(item.sequence, last[0]):
                # a replay or a reordered frame: never undo a newer command (the memory stays)
                self._counts["stale_commands"] += 1
                self._reply(proto.Nack(item.sequence, proto.NackReason.STALE))
                return
        reply = self._command(msg, item.sequence)
        self._last_cmd, self._last_reply = (item.sequence, msg), reply
        self._reply(reply)

    def _command(self, msg: proto.Message, seq: int) -> proto.Message:
        ok = proto.Ack(seq, proto.AckResult.OK)
        if isinstance(msg, proto.Vent):
            self._vent()
            return ok
        if isinstance(msg, proto.ResetFault):
            self._flags &= ~proto.LATCHED
            return ok
        assert isinstance(msg, proto.Setpoint)
        p, eps = self.pumps, 1e-9
        reason: proto.NackReason | None = None
        if self._flags & proto.LATCHED:
            reason = proto.NackReason.FAULT_LATCHED
        elif msg.gripper_kpa > p.gripper_ceiling_kpa + eps:
            reason = proto.NackReason.ABOVE_CEILING
        elif msg.sensor_kpa < p.sensor_vacuum_limit_kpa - eps:
            reason = proto.NackReason.BEYOND_VACUUM_LIMIT
        elif msg.gripper_kpa < 0.0 or msg.sensor_kpa > 0.0:
            reason = proto.NackReason.OUT_OF_RANGE
        if reason is not None:
            if reason is not proto.NackReason.FAULT_LATCHED:
                self._flags |= proto.Flags.CEILING_HIT
            return proto.Nack(seq, reason)
        self._flags &= ~proto.Flags.CEILING_HIT
        self._venting = False
        self._apply(msg.gripper_kpa, msg.sensor_kpa)
        return ok

    def _reply(self, msg: proto.Message) -> None:
        self._counts["acks" if isinstance(msg, proto.Ack) else "nacks"] += 1
        self._send(msg)

    def _send_telemetry(self, now: float) -> None:
        m, (g, s) = self._model, self._measured
        msg = proto.Telemetry(
            mcu_time_ms=int((now - self._t0) * 1000.0),
            gripper_kpa=g,
            sensor_kpa=s,
            gripper_setpoint_kpa=m.gripper_setpoint_kpa,
            sensor_setpoint_kpa=m.sensor_setpoint_kpa,
            flags=self._current_flags(),
        )
        self._counts["telemetry"] += 1
        self._send(msg)

    def _send(self, msg: proto.Message) -> None:
        seq, self._seq = self._seq, (self._seq + 1) & 0xFFFF
        if self._write(proto.encode(msg, seq)):
            self._counts["tx_frames"] += 1

    def _write(self, data: bytes) -> bool:
        fd = self._fd
        try:
            n = os.write(fd, data) if fd is not None else 0
        except OSError:  # buffer full (EAGAIN) or host side not open (EIO)
            n = 0
        if n < len(data):
            self._counts["tx_dropped"] += 1
            return False
        return True


def main(argv: list[str] | None = None) -> int:
    """``python -m hal_sim.pump_mcu --config PATH``: print the pty path, serve until killed."""
    parser = argparse.ArgumentParser(prog="python -m hal_sim.pump_mcu", description=__doc__)
    parser.add_argument("--config", required=True, help="config.toml")
    parser.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    args = parser.parse_args(argv)
    try:
        sim = load_sim(args.config).sim
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    path, fd = open_pty_pair()
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    with PumpMcu(sim.pumps, sim.pump_mcu, fd, seed=args.seed):
        print(path, flush=True)
        while not done.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
