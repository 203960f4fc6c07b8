"""The pump link end to end: drivers/pumps.py against hal_sim/pump_mcu.py over a real pty.

Timing is only used to wait (generous timeouts); rates are checked on the MCU's own clock.
The pump time constants are shortened so convergence takes a fraction of a second.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import serial

from drivers.pumps import PumpLinkSettings, SerialPumps, identity_mismatch
from hal_sim.pump_mcu import PumpMcu, emulator_identity, open_pty_pair
from protocols import pump as proto
from swabd.app.registry import load
from swabd.core.hal import LifecycleError

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load(ROOT / "config.toml")
SIM_PUMPS = dataclasses.replace(
    CONFIG.sim.pumps, gripper_time_constant_s=0.05, sensor_time_constant_s=0.06
)
MCU = CONFIG.sim.pump_mcu
LINK: PumpLinkSettings = CONFIG.pumps
F = proto.Flags


def wait_for(predicate: Callable[[], object], timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.002)
    return bool(predicate())


@pytest.fixture
def mcu() -> Iterator[tuple[PumpMcu, str]]:
    path, fd = open_pty_pair()
    emulator = PumpMcu(SIM_PUMPS, MCU, fd, seed=3).start()
    yield emulator, path
    emulator.close()


def start(driver: SerialPumps, timeout_s: float = 2.0) -> SerialPumps:
    """The daemon's start-up: open, ready, activate."""
    driver.open()
    assert driver.wait_ready(timeout_s) == ""
    driver.activate()
    return driver


def connect(path: str, **changes: object) -> SerialPumps:
    return start(SerialPumps(dataclasses.replace(LINK, **changes), path))


@pytest.fixture
def link(mcu: tuple[PumpMcu, str]) -> Iterator[tuple[PumpMcu, SerialPumps]]:
    emulator, path = mcu
    driver = connect(path)
    yield emulator, driver
    driver.close()


def test_no_port_before_open_and_commands_only_while_active(mcu, tmp_path) -> None:
    emulator, path = mcu
    missing = SerialPumps(LINK, str(tmp_path / "ttyNothing"))  # constructing opens nothing
    assert missing.link_fault() == "pumps: not opened yet"
    with pytest.raises(serial.SerialException):
        missing.open()
    missing.close()
    driver = SerialPumps(LINK, path)
    try:
        driver.open()
        assert driver.wait_ready(2.0) == ""  # telemetry is read while INACTIVE
        with pytest.raises(LifecycleError):
            driver.set_pressures(19.0, -5.0)
        with pytest.raises(LifecycleError):
            driver.reset_fault()
        driver.activate()
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: emulator.status().gripper_setpoint_kpa == 19.0)
        driver.deactivate()
        with pytest.raises(LifecycleError):
            driver.vent()
    finally:
        driver.close()
    driver.close()  # idempotent


def test_telemetry_streams_at_its_rate_and_state_is_fresh(link) -> None:
    _, driver = link
    seen: dict[int, int] = {}

    def collect() -> bool:
        t = driver.telemetry()
        if t is not None:
            seen[t.sequence] = t.mcu_time_ms
        return len(seen) >= 15

    assert wait_for(collect)
    times = sorted(seen.values())
    period_ms = 1000.0 / SIM_PUMPS.telemetry_rate_hz
    assert statistics.median(b - a for a, b in itertools.pairwise(times)) == (
        pytest.approx(period_ms, abs=1.0)
    )
    assert driver.state() is not None
    # fresh, and a healthy link: waited for, since this VM stops every process for up to
    # ~140 ms every 2 minutes (longer than the 100 ms telemetry timeout); one fresh sample
    # proves the stream is current
    assert wait_for(
        lambda: (
            time.monotonic() - driver.state().capture_time_s <= LINK.telemetry_timeout_s
            and driver.link_fault() == ""
        )
    ), driver.link_fault()
    stats = driver.stats()
    assert stats["errors_total"] == 0 and stats["sequence_gaps"] == 0


def test_setpoint_is_acked_and_pressures_converge(link) -> None:
    emulator, driver = link
    acks = driver.stats()["acks"]
    driver.set_pressures(19.0, -5.0)
    assert wait_for(lambda: driver.stats()["acks"] == acks + 1)
    assert emulator.status().gripper_setpoint_kpa == pytest.approx(19.0)
    tol = 4 * SIM_PUMPS.noise_kpa + 0.05

    def converged() -> bool:
        s = driver.state()
        return abs(s.gripper_kpa - 19.0) < tol and abs(s.sensor_kpa + 5.0) < tol

    assert wait_for(converged)
    t = driver.telemetry()
    assert (t.gripper_setpoint_kpa, t.sensor_setpoint_kpa) == (19.0, -5.0)
    assert t.flags == F(0)
    assert driver.link_fault() == ""
    assert driver.stats()["retries"] == 0


def test_host_clips_setpoints_to_its_own_limits(link) -> None:
    emulator, driver = link
    driver.set_pressures(80.0, -30.0)
    assert wait_for(lambda: emulator.status().gripper_setpoint_kpa > 0)
    status = emulator.status()
    assert status.gripper_setpoint_kpa == LINK.gripper_ceiling_kpa
    assert status.sensor_setpoint_kpa == LINK.vacuum_limit_kpa
    assert driver.stats()["clipped"] == 1
    with pytest.raises(ValueError):
        driver.set_pressures(float("nan"), 0.0)


def test_a_host_configured_above_the_mcu_ceiling_is_refused_at_start(mcu) -> None:
    """The MCU would NACK the host's setpoints (ABOVE_CEILING): its IDENTITY says so first."""
    _emulator, path = mcu
    driver = SerialPumps(replace(LINK, port=path, gripper_ceiling_kpa=60.0))
    try:
        driver.open()
        fault = driver.wait_ready(2.0)
        assert fault == (
            "pump MCU firmware 0.0 (build 00000000) does not fit: gripper ceiling 40.00 kPa "
            "< pumps.gripper_ceiling_kpa 60.00"
        )
        assert driver.identity() is not None and driver.link_fault() == fault
    finally:
        driver.close()


@pytest.mark.parametrize("silence", ["pause", "close"])
def test_silent_host_makes_the_mcu_vent(mcu, silence: str) -> None:
    emulator, path = mcu
    driver = connect(path)
    driver.set_pressures(19.0, -5.0)
    assert wait_for(lambda: emulator.status().gripper_kpa > 10.0)
    if silence == "pause":
        driver.pause_transmit(True)
    else:
        driver.close()
    assert wait_for(lambda: emulator.status().flags & F.HOST_TIMEOUT_VENTED, MCU.host_timeout_s + 1)
    status = emulator.status()
    assert status.host_silent_s > MCU.host_timeout_s
    assert status.flags & F.VENTING
    assert (status.gripper_setpoint_kpa, status.sensor_setpoint_kpa) == (0.0, 0.0)
    assert wait_for(lambda: abs(emulator.status().gripper_kpa) < 1.0)
    if silence == "close":
        return
    # The host is back: the vent stays latched and setpoints are refused until a reset.
    driver.pause_transmit(False)
    try:
        assert wait_for(lambda: "host timeout" in driver.link_fault())
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: driver.stats()["nacks"] == 1)
        assert emulator.status().gripper_setpoint_kpa == 0.0
        driver.reset_fault()
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: emulator.status().gripper_setpoint_kpa == 19.0)
        assert wait_for(lambda: driver.link_fault() == "")
    finally:
        driver.close()


def test_measured_overpressure_trips_the_vent(link) -> None:
    emulator, driver = link
    driver.set_pressures(19.0, -5.0)
    assert wait_for(lambda: emulator.status().gripper_setpoint_kpa == 19.0)
    emulator.inject(gripper_kpa=MCU.overpressure_trip_kpa + 5.0)  # a stuck valve
    assert wait_for(lambda: "trip level" in driver.link_fault())
    assert wait_for(lambda: driver.state().gripper_kpa < 1.0)
    assert emulator.stats()["trips"] == 1


def test_corrupt_bytes_are_counted_and_the_link_survives(mcu) -> None:
    emulator, path = mcu
    port = serial.Serial(path, LINK.baud_rate, timeout=LINK.read_timeout_s)
    driver = SerialPumps(LINK, port)  # an open port: the test can write into it as well
    try:
        start(driver, 2.0)
        good = proto.encode(proto.Telemetry(1, 1.0, -1.0, 0.0, 0.0, F(0)), 9)
        flipped = bytearray(proto.cobs.decode(good[:-1]))
        flipped[7] ^= 0x10
        noise = (
            proto.stuff(bytes(flipped))  # crc
            + b"\x05\x01\x00"  # cobs
            + b"\x02\x07\x00"  # short
            + b"\x01" * 300
            + b"\x00"  # oversize
        )
        emulator.inject_bytes(noise)
        port.write(b"\x00" + noise)  # and the other direction, into the MCU
        assert wait_for(lambda: driver.stats()["errors_total"] >= 4)
        stats = driver.stats()
        for kind in ("crc", "cobs", "short", "oversize"):
            assert stats[f"error_{kind}"] == 1, kind
        assert wait_for(lambda: emulator.stats()["error_crc"] >= 1)
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: emulator.status().gripper_setpoint_kpa == 19.0)
        telemetry = driver.stats()["telemetry"]
        assert wait_for(lambda: driver.stats()["telemetry"] > telemetry + 5)
        assert driver.link_fault() == ""
    finally:
        driver.close()
        port.close()


def test_hung_mcu_is_reported_as_stale_telemetry(link) -> None:
    emulator, driver = link
    emulator.stop()  # the firmware hangs; the port stays open
    assert wait_for(lambda: driver.link_fault() != "", LINK.telemetry_timeout_s + 1.0)
    assert "pump telemetry stale" in driver.link_fault()
    assert time.monotonic() - driver.state().capture_time_s > LINK.telemetry_timeout_s


def test_killed_emulator_process_is_a_link_fault() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "hal_sim.pump_mcu", "--config", str(ROOT / "config.toml")],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        env=env,
    )
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        driver = SerialPumps(LINK, path)
        try:
            start(driver, 3.0)
            proc.send_signal(signal.SIGKILL)
            proc.wait(5)
            assert wait_for(lambda: driver.link_fault() != "", LINK.telemetry_timeout_s + 1.0)
            fault = driver.link_fault()
            assert "stale" in fault or "read failed" in fault, fault
        finally:
            driver.close()
    finally:
        proc.kill()
        proc.wait(5)
        proc.stdout.close()


# --- host driver against a scripted MCU: retries and give-up ----------------------------
class ScriptedPort:
    """A serial-like object: telemetry every read, ACKs only for the listed attempts."""

    def __init__(self, ack_attempts: set[int]) -> None:
        self.ack_attempts = ack_attempts
        self.commands: list[proto.Frame] = []
        self._replies: list[bytes] = []
        self._decoder = proto.FrameDecoder(accept=proto.HOST_TO_MCU)
        self._lock = threading.Lock()
        self._seq = 0

    def write(self, data: bytes) -> int:
        for frame in self._decoder.feed(data):
            assert isinstance(frame, proto.Frame)
            if isinstance(frame.message, proto.Heartbeat):
                continue
            if isinstance(frame.message, proto.Identify):
                with self._lock:
                    self._replies.append(self._frame(emulator_identity(SIM_PUMPS, MCU)))
                continue
            with self._lock:
                self.commands.append(frame)
                if len(self.commands) in self.ack_attempts:
                    self._replies.append(self._frame(proto.Ack(frame.sequence, proto.AckResult.OK)))
        return len(data)

    def _frame(self, msg: proto.Message) -> bytes:
        self._seq += 1
        return proto.encode(msg, self._seq)

    def read(self, n: int) -> bytes:
        time.sleep(0.005)
        with self._lock:
            out = b"".join(self._replies) + self._frame(
                proto.Telemetry(0, 0.0, 0.0, 0.0, 0.0, F(0))
            )
            self._replies.clear()
        return out


def test_unacked_command_is_resent_then_reported() -> None:
    port = ScriptedPort(ack_attempts={1})  # the opening RESET_FAULT only
    driver = SerialPumps(LINK, port)
    try:
        start(driver, 2.0)
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: "unacknowledged" in driver.link_fault())
        setpoints = [f for f in port.commands if isinstance(f.message, proto.Setpoint)]
        assert len(setpoints) == 1 + LINK.max_retries
        assert len({f.sequence for f in setpoints}) == 1  # a resend keeps its sequence
        assert driver.stats()["retries"] == LINK.max_retries
        # The next command that gets through clears the fault.
        port.ack_attempts.add(len(port.commands) + 1)
        driver.set_pressures(18.0, -5.0)
        assert wait_for(lambda: driver.link_fault() == "")
    finally:
        driver.close()


def test_lost_ack_is_recovered_by_a_retry() -> None:
    port = ScriptedPort(ack_attempts={1, 3})  # the first send of the setpoint is lost
    driver = SerialPumps(LINK, port)
    try:
        start(driver, 2.0)
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: driver.stats()["acks"] == 2)
        assert driver.stats()["retries"] == 1
        assert driver.link_fault() == ""
    finally:
        driver.close()


def test_mcu_answers_a_repeated_sequence_without_applying_it_twice(mcu) -> None:
    emulator, path = mcu
    with serial.Serial(path, LINK.baud_rate, timeout=0.05) as port:
        decoder = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
        replies: list[proto.Message] = []

        def send_and_wait(msg: proto.Message, seq: int) -> proto.Message:
            port.write(proto.encode(msg, seq))
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                for f in decoder.feed(port.read(256)):
                    if isinstance(f, proto.Frame) and isinstance(f.message, proto.Ack | proto.Nack):
                        replies.append(f.message)
                        if f.message.acked_sequence == seq:
                            return f.message
            raise AssertionError("no reply")

        assert send_and_wait(proto.ResetFault(), 100) == proto.Ack(100, proto.AckResult.OK)
        assert send_and_wait(proto.Setpoint(10.0, -2.0), 101) == proto.Ack(101, proto.AckResult.OK)
        assert send_and_wait(proto.Setpoint(10.0, -2.0), 101) == proto.Ack(
            101, proto.AckResult.DUPLICATE
        )
        assert send_and_wait(proto.Setpoint(10.0, -20.0), 102) == proto.Nack(
            102, proto.NackReason.BEYOND_VACUUM_LIMIT
        )
        assert send_and_wait(proto.Setpoint(-1.0, -2.0), 103) == proto.Nack(
            103, proto.NackReason.OUT_OF_RANGE
        )
        bad = proto.stuff(proto.raw_frame(proto.MsgType.TELEMETRY, 104, bytes(14)))
        port.write(bad)
        assert send_and_wait(proto.Vent(), 105) == proto.Ack(105, proto.AckResult.OK)
        assert proto.Nack(104, proto.NackReason.MALFORMED) in replies  # wrong direction
        assert emulator.stats()["duplicates"] == 1
        assert emulator.status().flags & F.VENTING


class RawHost:
    """A host written from the protocol page alone: raw frames over the pty, no driver."""

    def __init__(self, port: serial.Serial) -> None:
        self.port = port
        self.decoder = proto.FrameDecoder(accept=proto.MCU_TO_HOST)
        self.telemetry: list[proto.Frame] = []

    def read(self) -> list[proto.Frame]:
        frames = [f for f in self.decoder.feed(self.port.read(256)) if isinstance(f, proto.Frame)]
        self.telemetry += [f for f in frames if isinstance(f.message, proto.Telemetry)]
        return frames

    def first_telemetry(self) -> proto.Frame:
        end = time.monotonic() + 2.0
        while not self.telemetry and time.monotonic() < end:
            self.read()
        return self.telemetry[0]

    def send(self, msg: proto.Message, seq: int) -> proto.Message:
        self.port.write(proto.encode(msg, seq))
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            for f in self.read():
                if (
                    isinstance(f.message, proto.Ack | proto.Nack)
                    and f.message.acked_sequence == seq
                ):
                    return f.message
        raise AssertionError(f"no answer to {msg} seq {seq}")


def ack(seq: int, result: proto.AckResult = proto.AckResult.OK) -> proto.Ack:
    return proto.Ack(seq, result)


def nack(seq: int, reason: proto.NackReason) -> proto.Nack:
    return proto.Nack(seq, reason)


def test_mcu_boots_vented_with_the_host_timeout_latched() -> None:
    """Issue 12 item 13: from its first frame (sequence 0) the MCU is vented and latched, so no
    host frame applies a setpoint before a RESET_FAULT."""
    path, fd = open_pty_pair()
    with serial.Serial(path, LINK.baud_rate, timeout=0.01) as port:
        emulator = PumpMcu(SIM_PUMPS, MCU, fd, seed=3).start()
        try:
            host = RawHost(port)
            first = host.first_telemetry()
            assert first.sequence == 0
            assert isinstance(first.message, proto.Telemetry)
            assert first.message.flags == F.HOST_TIMEOUT_VENTED | F.VENTING
            assert host.send(proto.Setpoint(10.0, -2.0), 7) == nack(
                7, proto.NackReason.FAULT_LATCHED
            )
            assert emulator.status().gripper_setpoint_kpa == 0.0
            assert host.send(proto.ResetFault(), 8) == ack(8)
            assert emulator.status().flags == F.VENTING  # the vents stay open, setpoints 0
            assert host.send(proto.Setpoint(10.0, -2.0), 9) == ack(9)
            assert emulator.status().flags == F(0)
            assert emulator.status().gripper_setpoint_kpa == 10.0
        finally:
            emulator.close()


def test_an_mcu_reboot_during_heartbeats_is_seen_by_the_host(mcu) -> None:
    """Issue 12 item 13: a brown-out reset of the MCU while the host only sends heartbeats
    (no command the MCU could refuse) is reported by the host, and cleared by the reset."""
    emulator, path = mcu
    driver = connect(path)
    try:
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: emulator.status().gripper_setpoint_kpa == 19.0)
        assert wait_for(lambda: driver.link_fault() == "")
        emulator.stop()  # the firmware halts; the port stays open: a new boot on the same line
        rebooted = PumpMcu(SIM_PUMPS, MCU, emulator.detach(), seed=4).start()
        try:
            assert wait_for(lambda: "host timeout" in driver.link_fault())
            driver.reset_fault()
            assert wait_for(lambda: driver.link_fault() == "")
        finally:
            rebooted.close()
    finally:
        driver.close()


def test_the_operators_reset_clears_the_latch_without_a_new_setpoint(mcu) -> None:
    """Issue 12 item 14: after a latch refused a setpoint, the RESET_FAULT's ACK clears the
    FAULT_LATCHED state; the driver then reports the in-force setpoint as differing from the
    wanted one (the cycle re-sends it), and equal once re-sent."""
    emulator, path = mcu
    driver = connect(path)
    try:
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: driver.state().setpoint_kpa == (19.0, -5.0))
        driver.pause_transmit(True)
        assert wait_for(lambda: emulator.status().flags & F.HOST_TIMEOUT_VENTED, 2.0)
        driver.pause_transmit(False)
        assert wait_for(lambda: "host timeout" in driver.link_fault())
        driver.set_pressures(19.0, -5.0)  # refused: the latch
        assert wait_for(lambda: driver.stats()["nacks"] == 1)
        assert driver.state().setpoint_kpa is None  # nothing applies while latched
        driver.reset_fault()
        assert wait_for(lambda: driver.link_fault() == "")
        assert wait_for(lambda: driver.state().setpoint_kpa == (0.0, 0.0))  # vented: differs
        driver.set_pressures(19.0, -5.0)  # what the cycle does on the difference
        assert wait_for(lambda: driver.state().setpoint_kpa == (19.0, -5.0))
        assert emulator.status().gripper_setpoint_kpa == 19.0
    finally:
        driver.close()


def test_a_vent_is_not_reported_as_a_lost_setpoint(link) -> None:
    """The re-send rule must not undo a deliberate vent: vent() forgets the wanted setpoint."""
    emulator, driver = link
    driver.set_pressures(19.0, -5.0)
    assert wait_for(lambda: driver.state().setpoint_kpa == (19.0, -5.0))
    driver.vent()
    assert wait_for(lambda: emulator.status().flags & F.VENTING)
    time.sleep(0.05)
    assert driver.state().setpoint_kpa is None


def test_the_mcu_applies_only_newer_sequences(mcu) -> None:
    """Issue 12 item 15: SETPOINT S, VENT S+1, then S again must not close the vents: the MCU
    NACKs it STALE. A NACKed command's duplicate gets the same NACK; after a host timeout the
    MCU re-bases on whatever sequence the next host starts with."""
    emulator, path = mcu
    with serial.Serial(path, LINK.baud_rate, timeout=0.01) as port:
        host = RawHost(port)
        assert host.send(proto.ResetFault(), 200) == ack(200)
        assert host.send(proto.Setpoint(19.0, -5.0), 201) == ack(201)
        assert host.send(proto.Vent(), 202) == ack(202)
        assert host.send(proto.Setpoint(19.0, -5.0), 201) == nack(201, proto.NackReason.STALE)
        status = emulator.status()
        assert status.flags & F.VENTING and status.gripper_setpoint_kpa == 0.0
        assert host.send(proto.Vent(), 150) == nack(150, proto.NackReason.STALE)
        port.write(proto.encode(proto.Heartbeat(), 203))  # heartbeats do not move the window
        assert host.send(proto.Setpoint(-1.0, -2.0), 203) == nack(
            203, proto.NackReason.OUT_OF_RANGE
        )
        assert host.send(proto.Setpoint(-1.0, -2.0), 203) == nack(
            203, proto.NackReason.OUT_OF_RANGE
        )
        # the same sequence with other contents is not a retry
        assert host.send(proto.Setpoint(19.0, -5.0), 203) == nack(203, proto.NackReason.STALE)
        assert host.send(proto.Setpoint(19.0, -5.0), 203 + 32768) == nack(
            203 + 32768,
            proto.NackReason.STALE,  # half the space ahead counts as behind
        )
        assert host.send(proto.Setpoint(19.0, -5.0), 203 + 32767) == ack(203 + 32767)
        assert host.send(proto.Setpoint(19.0, -5.0), 0xFFFF) == ack(0xFFFF)
        assert host.send(proto.Vent(), 0) == ack(0)  # 65535 -> 0 is newer
        # a new host session after the MCU's host timeout may start anywhere
        assert wait_for(lambda: emulator.status().flags & F.HOST_TIMEOUT_VENTED, 2.0)
        assert host.send(proto.ResetFault(), 40000) == ack(40000)  # behind 0, but re-based
        assert host.send(proto.Setpoint(10.0, -2.0), 40001) == ack(40001)
        assert emulator.status().gripper_setpoint_kpa == 10.0
        assert emulator.stats()["stale_commands"] == 4


def test_the_mcu_follows_the_pages_decisions(mcu) -> None:
    """Issue 12 item 16, as docs/pump_protocol.md decides it: the order of NACK reasons,
    CEILING_HIT covers OUT_OF_RANGE, SETPOINT 0/0 closes the vents (not a vent), RESET_FAULT
    with nothing latched changes nothing, a reading beyond the range is FAULT (not a trip)."""
    emulator, path = mcu
    with serial.Serial(path, LINK.baud_rate, timeout=0.01) as port:
        host = RawHost(port)
        assert host.send(proto.ResetFault(), 10) == ack(10)
        assert host.send(proto.Setpoint(50.0, 1.0), 11) == nack(11, proto.NackReason.ABOVE_CEILING)
        assert host.send(proto.Setpoint(-1.0, -20.0), 12) == nack(
            12, proto.NackReason.BEYOND_VACUUM_LIMIT
        )
        assert host.send(proto.Setpoint(-1.0, 0.0), 13) == nack(13, proto.NackReason.OUT_OF_RANGE)
        assert emulator.status().flags & F.CEILING_HIT
        assert host.send(proto.Setpoint(0.0, 0.0), 14) == ack(14)
        assert emulator.status().flags == F(0)  # 0 / 0: regulated to 0, the vents closed
        assert host.send(proto.Setpoint(10.0, -2.0), 15) == ack(15)
        assert host.send(proto.ResetFault(), 16) == ack(16)  # nothing latched: nothing changes
        status = emulator.status()
        assert status.flags == F(0) and status.gripper_setpoint_kpa == 10.0
        emulator.inject(gripper_kpa=proto.PRESSURE_MAX_KPA + 10.0)  # a sensor at its rail
        assert wait_for(lambda: emulator.status().flags & F.FAULT)
        time.sleep(0.02)
        status = emulator.status()
        assert status.flags == F.FAULT | F.VENTING  # FAULT, not OVERPRESSURE_VENTED
        assert host.send(proto.Setpoint(10.0, -2.0), 17) == nack(17, proto.NackReason.FAULT_LATCHED)
        assert emulator.stats()["sensor_faults"] == 1 and emulator.stats()["trips"] == 0


class OldFirmwarePort(ScriptedPort):
    """An MCU of protocol 2.0: IDENTIFY is an unknown type (NACK MALFORMED)."""

    def write(self, data: bytes) -> int:
        for frame in self._decoder.feed(data):
            assert isinstance(frame, proto.FrameError | proto.Frame)
            if isinstance(frame, proto.Frame) and isinstance(frame.message, proto.Identify):
                with self._lock:
                    nack = proto.Nack(frame.sequence, proto.NackReason.MALFORMED)
                    self._replies.append(self._frame(nack))
            elif isinstance(frame, proto.Frame) and not isinstance(frame.message, proto.Heartbeat):
                with self._lock:
                    self._replies.append(self._frame(proto.Ack(frame.sequence, proto.AckResult.OK)))
        return len(data)


def test_an_mcu_that_does_not_identify_is_a_link_fault() -> None:
    driver = SerialPumps(LINK, OldFirmwarePort(set()))
    try:
        driver.open()
        fault = driver.wait_ready(2.0)
        assert fault.startswith("pump MCU did not answer IDENTIFY (3 retries)")
        # the retries count from the first telemetry: those sent before it come on top
        assert driver.stats()["identifies"] >= 1 + LINK.max_retries
    finally:
        driver.close()


class WrongIdentityPort(ScriptedPort):
    def __init__(self, identity: proto.Identity) -> None:
        super().__init__({1})
        self.identity = identity

    def write(self, data: bytes) -> int:
        for frame in self._decoder.feed(data):
            if isinstance(frame, proto.Frame) and isinstance(frame.message, proto.Identify):
                with self._lock:
                    self._replies.append(self._frame(self.identity))
            elif isinstance(frame, proto.Frame) and not isinstance(frame.message, proto.Heartbeat):
                with self._lock:
                    self._replies.append(self._frame(proto.Ack(frame.sequence, proto.AckResult.OK)))
        return len(data)


def test_an_identity_mismatch_names_every_difference() -> None:
    good = emulator_identity(SIM_PUMPS, MCU)
    bad = replace(good, protocol_minor=0, vacuum_limit_kpa=-5.0, firmware_version=0x0102)
    driver = SerialPumps(LINK, WrongIdentityPort(bad))
    try:
        driver.open()
        assert driver.wait_ready(2.0) == (
            "pump MCU firmware 1.2 (build 00000000) does not fit: protocol 2.0 (host 2.1); "
            "vacuum limit -5.00 kPa > pumps.vacuum_limit_kpa -10.00"
        )
    finally:
        driver.close()
    assert identity_mismatch(good, LINK) == ""
