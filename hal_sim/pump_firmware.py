"""The pump board's real firmware in the loop: the `firmware` pump backend.

:class:`FirmwarePumps` runs ``firmware/build/pumpsim`` (firmware/harness/pumpsim.c, built by
``make firmware``): simavr executing the firmware's ELF in real time, its UART on a
pseudo-terminal (:attr:`FirmwarePumps.path`, what the host driver opens), its PWM and valve
pins driving the pneumatic model of ``[sim.pump_firmware]`` and the model's pressures driving
its ADC pins. Everything the protocol page specifies is then done by the firmware itself, not
by Python: this module only starts the harness, reads its status lines (the true pressures, in
simulated time) and forwards test hooks.

With ``model`` (``hal_sim.serve``): the true pressures and the setpoints in force (from the
firmware's own telemetry, decoded by the harness) are written into that ``PumpModel`` under
``lock``, so the simulated world's swab and film feel the firmware's pneumatics; the model is
then a :class:`HarnessPumpModel`, which never integrates itself.

Limits: real time is kept by sleeping against an absolute schedule; when a loaded machine
stalls the harness for more than 20 ms, the MCU's time stops for the stall (it is not caught
up: that would compress the host's heartbeats into a host timeout), which the host sees as a
gap in the telemetry; ``stats()["lag_ms"]`` adds up those stalls.
The harness reads the PWM duty from the timer's registers (OCR1x / ICR1) rather than timing
pin edges; the valve and LED pins are read as levels.
"""

from __future__ import annotations

import binascii
import collections
import contextlib
import struct
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from .dynamics import PumpModel
from .settings import PumpFirmwareSettings, PumpMcuSettings, PumpSettings

BUILD = Path(__file__).resolve().parents[1] / "firmware" / "build"
ELF = BUILD / "pump.elf"
#: the test build: PD2 pulled low hangs its main loop (:meth:`FirmwarePumps.hang`)
TEST_ELF = BUILD / "pump_test.elf"
HARNESS = BUILD / "pumpsim"
#: status lines kept (at 10 ms: 60 s)
HISTORY = 6000


#: firmware/pump/pump_limits.h: 'P' 'L', layout 1, four i16 (0.01 kPa), two u16, CRC u16
LIMITS_LAYOUT = 1
_LIMITS = struct.Struct("<2sBhhhhHH")


@dataclass(frozen=True, slots=True)
class FirmwareLimits:
    """The limits record the firmware reads from its EEPROM at boot."""

    gripper_ceiling_kpa: float = 40.0
    vacuum_limit_kpa: float = -10.0
    overpressure_trip_kpa: float = 45.0
    vacuum_trip_kpa: float = -12.0
    host_timeout_ms: int = 250
    max_pressure_time_s: int = 600

    def record(self) -> bytes:
        """The EEPROM bytes (at address 0) for these limits, CRC included."""
        body = _LIMITS.pack(
            b"PL",
            LIMITS_LAYOUT,
            round(self.gripper_ceiling_kpa * 100),
            round(self.vacuum_limit_kpa * 100),
            round(self.overpressure_trip_kpa * 100),
            round(self.vacuum_trip_kpa * 100),
            self.host_timeout_ms,
            self.max_pressure_time_s,
        )
        return body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


def intel_hex(data: bytes, address: int = 0) -> str:
    """``data`` as Intel HEX (what ``avrdude -U eeprom:w:FILE:i`` writes)."""
    lines = []
    for i in range(0, len(data), 16):
        chunk = data[i : i + 16]
        a = address + i
        rec = bytes([len(chunk), (a >> 8) & 0xFF, a & 0xFF, 0]) + chunk
        lines.append(f":{rec.hex().upper()}{(-sum(rec)) & 0xFF:02X}")
    return "\n".join([*lines, ":00000001FF"]) + "\n"


class FirmwareError(RuntimeError):
    """The harness could not start, or stopped."""


@dataclass(frozen=True, slots=True)
class FirmwareSample:
    """One harness status line: the plant's truth at a simulated instant."""

    time_s: float  # simulated time since the harness started
    gripper_kpa: float  # true gauge pressures
    sensor_kpa: float
    gripper_setpoint_kpa: float  # in force, from the firmware's newest telemetry
    sensor_setpoint_kpa: float
    gripper_duty: float  # pump motor's effective duty, 0..1
    sensor_duty: float
    gripper_vent_open: bool
    sensor_vent_open: bool
    flags: int  # the newest telemetry's flags
    resets: int  # MCU resets so far (the watchdog)
    lag_ms: float  # wall time the harness was stalled for, in all (simulated time stopped)
    fault_cause: int  # why FAULT latched (firmware/pump/main.c, GPIOR0), 0: none
    hang: bool  # the test hook's pin (PD2) held low now


class HarnessPumpModel(PumpModel):
    """``world.pumps`` when the firmware drives them: the harness writes the state; stepping
    the world does not integrate it."""

    def step(self, t1: float, dt: float) -> None:
        self._queue.clear()


def harness_args(
    pumps: PumpSettings, mcu: PumpMcuSettings, fw: PumpFirmwareSettings, seed: int
) -> list[str]:
    """The harness's plant arguments for this configuration."""
    vent = mcu.vent_time_constant_s
    gripper = (
        fw.gripper_pump_rate_kpa_s,
        fw.gripper_stall_kpa,
        fw.pump_motor_time_constant_s,
        fw.gripper_leak_time_constant_s,
        vent,
    )
    sensor = (
        fw.sensor_pump_rate_kpa_s,
        fw.sensor_stall_kpa,
        fw.pump_motor_time_constant_s,
        fw.sensor_leak_time_constant_s,
        vent,
    )
    return [
        "--seed",
        str(seed),
        "--noise-kpa",
        repr(pumps.noise_kpa),
        "--status-ms",
        str(max(1, round(fw.status_period_s * 1e3))),
        "--gripper",
        ",".join(repr(v) for v in gripper),
        "--sensor",
        ",".join(repr(v) for v in sensor),
    ]


class FirmwarePumps:
    """The firmware in simavr behind a pseudo-terminal; started at construction, which returns
    once it has booted (its first telemetry: the sensors zeroed, ~0.23 s)."""

    def __init__(
        self,
        pumps: PumpSettings,
        mcu: PumpMcuSettings,
        fw: PumpFirmwareSettings,
        *,
        seed: int,
        elf: Path = ELF,
        eeprom: bytes | None = None,
        model: PumpModel | None = None,
        lock: threading.Lock | threading.RLock | None = None,
        start_timeout_s: float = 10.0,
        wait_booted: bool = True,
    ) -> None:
        """``eeprom``: the EEPROM's contents (the limits record, firmware/pump/pump_limits.h;
        None: erased, the defaults apply). ``wait_booted=False``: return as soon as the
        pseudo-terminal exists (a test that watches the boot itself)."""
        for path in (HARNESS, elf):
            if not path.exists():
                raise FirmwareError(f"{path} missing: run `make firmware` first")
        self._model = model
        self._lock = lock if lock is not None else threading.Lock()
        self._history: collections.deque[FirmwareSample] = collections.deque(maxlen=HISTORY)
        self._cond = threading.Condition()
        self._tmp = tempfile.TemporaryDirectory(prefix="pumpsim-")
        cmd = [str(HARNESS), str(elf), *harness_args(pumps, mcu, fw, seed)]
        if eeprom is not None:
            image = Path(self._tmp.name) / "eeprom.bin"
            image.write_bytes(eeprom)
            cmd += ["--eeprom", str(image)]
        self._stderr = open(Path(self._tmp.name) / "stderr.txt", "w+b")  # noqa: SIM115
        self._proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            bufsize=1,
        )
        self.path = self._first_line(start_timeout_s)
        self._reader = threading.Thread(target=self._read, name="pumpsim-status", daemon=True)
        self._reader.start()
        if not wait_booted:
            return
        with self._cond:  # booted: the firmware zeroes its sensors, then talks (telemetry)
            booted = self._cond.wait_for(
                lambda: (
                    (bool(self._history) and self._history[-1].flags != 0)
                    or self._proc.poll() is not None
                ),
                start_timeout_s,
            )
        if not booted or self._proc.poll() is not None:
            error = self.stderr()
            self.close()
            raise FirmwareError(f"the firmware did not boot in pumpsim: {error}")

    def _first_line(self, timeout_s: float) -> str:
        out: list[str] = []
        stdout = self._proc.stdout
        assert stdout is not None
        t = threading.Thread(target=lambda: out.append(stdout.readline()), daemon=True)
        t.start()
        t.join(timeout_s)
        line = out[0] if out else ""
        if not line.startswith("pty "):
            self.close()
            raise FirmwareError(f"pumpsim did not start: {line.strip() or self.stderr()}")
        return line.split(None, 1)[1].strip()

    def _read(self) -> None:
        stdout = self._proc.stdout
        assert stdout is not None
        for line in stdout:
            f = line.split()
            if len(f) != 15 or f[0] != "s":
                continue
            s = FirmwareSample(
                float(f[1]) * 1e-3,
                float(f[2]),
                float(f[3]),
                float(f[4]),
                float(f[5]),
                float(f[6]),
                float(f[7]),
                f[8] == "1",
                f[9] == "1",
                int(f[10]),
                int(f[11]),
                float(f[12]),
                int(f[13]),
                f[14] == "1",
            )
            m = self._model
            if m is not None:
                with self._lock:
                    m.gripper_kpa, m.sensor_kpa = s.gripper_kpa, s.sensor_kpa
                    m.gripper_setpoint_kpa = s.gripper_setpoint_kpa
                    m.sensor_setpoint_kpa = s.sensor_setpoint_kpa
            with self._cond:
                self._history.append(s)
                self._cond.notify_all()
        with self._cond:  # the harness stopped: wake whoever waits
            self._cond.notify_all()

    # --- inspection -----------------------------------------------------------------------
    def status(self) -> FirmwareSample | None:
        with self._cond:
            return self._history[-1] if self._history else None

    def history(self) -> list[FirmwareSample]:
        with self._cond:
            return list(self._history)

    def wait_for_time(self, time_s: float, timeout_s: float = 10.0) -> FirmwareSample:
        """The first sample at or after simulated ``time_s``."""
        with self._cond:
            ok = self._cond.wait_for(
                lambda: (
                    (bool(self._history) and self._history[-1].time_s >= time_s)
                    or self._proc.poll() is not None
                ),
                timeout_s,
            )
            if not ok or not self._history or self._history[-1].time_s < time_s:
                raise FirmwareError(f"pumpsim did not reach t = {time_s:.3f} s: {self.stderr()}")
            return self._history[-1]

    def stats(self) -> dict[str, float]:
        s = self.status()
        return {
            "backend": 1.0,  # the firmware (the emulator has no such key)
            "resets": float(s.resets) if s else 0.0,
            "lag_ms": s.lag_ms if s else 0.0,
            "samples": float(len(self._history)),
        }

    def stderr(self) -> str:
        with contextlib.suppress(OSError, ValueError):
            self._stderr.seek(0)
            return self._stderr.read().decode(errors="replace").strip()[-500:]
        return ""

    # --- test hooks -----------------------------------------------------------------------
    def _command(self, line: str) -> None:
        stdin = self._proc.stdin
        if stdin is None or self._proc.poll() is not None:
            raise FirmwareError(f"pumpsim has stopped: {self.stderr()}")
        stdin.write(line + "\n")
        stdin.flush()

    def hang(self, on: bool = True) -> None:
        """PD2 low: the test build's main loop hangs (only the watchdog gets it out)."""
        self._command(f"hang {int(on)}")

    def inflow(self, channel: str, kpa_s: float) -> None:
        """An external source into circuit ``"gripper"`` or ``"sensor"`` (a squeezed finger)."""
        self._command(f"inflow {channel[0]} {kpa_s!r}")

    def sensor(self, channel: str, mode: str) -> None:
        """The sensor's output wire: ``"ok"``, ``"open"`` (0 V) or ``"short"`` (5 V)."""
        if mode not in ("ok", "open", "short"):
            raise ValueError(f"sensor mode {mode!r}: ok, open or short")
        self._command(f"sensor {channel[0]} {mode}")

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> FirmwarePumps:
        """Running since construction (PumpMcu's interface)."""
        return self

    def close(self) -> None:
        proc = self._proc
        if proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                assert proc.stdin is not None
                proc.stdin.write("quit\n")
                proc.stdin.flush()
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for stream in (proc.stdin, proc.stdout):
            with contextlib.suppress(OSError, ValueError):
                if stream is not None:
                    stream.close()
        self._stderr.close()
        self._tmp.cleanup()

    def __enter__(self) -> FirmwarePumps:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
