"""The pump board's real firmware (firmware/pump, the ATmega328P ELF) in simavr, closed through
the pneumatic model of [sim.pump_firmware], against the real host driver (drivers/pumps.py)
and a raw host written from docs/pump_protocol.md.

Figures are taken in the harness's simulated time (its status lines), never the wall clock:
the MCU's own clock is what the firmware's timing is specified in."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import pytest
import serial

from drivers.pumps import SerialPumps
from hal_sim.pump_firmware import FirmwareLimits, FirmwarePumps, FirmwareSample, HarnessPumpModel
from protocols import pump as proto
from swabd.app import sim_serve
from swabd.app.loopback import run_loopback
from swabd.app.registry import load
from tests.firmware_build import ROOT, firmware
from tests.loopback_checks import assert_stalled_safely
from tests.test_pumps_link import CONFIG, LINK, RawHost, ack, nack

SIM = CONFIG.sim
F = proto.Flags
R = proto.NackReason


def wait_for(predicate: Callable[[], object], timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


def board(**kwargs: object) -> FirmwarePumps:
    build = firmware()
    if "elf" not in kwargs:
        kwargs["elf"] = build / "pump.elf"
    return FirmwarePumps(SIM.pumps, SIM.pump_mcu, SIM.pump_firmware, seed=16, **kwargs)  # type: ignore[arg-type]


@pytest.fixture
def mcu() -> Iterator[FirmwarePumps]:
    b = board()
    yield b
    b.close()


def start_driver(path: str, **changes: object) -> SerialPumps:
    driver = SerialPumps(dataclasses.replace(LINK, **changes), path)
    driver.open()
    fault = driver.wait_ready(3.0)
    if fault:
        driver.close()
        raise AssertionError(fault)
    driver.activate()
    return driver


def identity(host: RawHost, seq: int) -> proto.Identity:
    host.port.write(proto.encode(proto.Identify(), seq))
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        for f in host.read():
            if isinstance(f.message, proto.Identity):
                return f.message
    raise AssertionError("no IDENTITY")


def feed(host: RawHost, seconds: float) -> None:
    """Heartbeats for ``seconds`` (the host stays alive), reading what comes."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        host.port.write(proto.encode(proto.Heartbeat(), 0))
        host.read()
        time.sleep(0.02)


def feed_until(host: RawHost, predicate: Callable[[], object], timeout_s: float = 5.0) -> bool:
    """Heartbeats (the host stays alive) until ``predicate`` holds."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        feed(host, 0.02)
    return bool(predicate())


def build_id() -> int:
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short=8", "HEAD"],
        capture_output=True,
        text=True,
        check=False,
    ).stdout.strip()
    return int(head or "0", 16)


def test_make_firmware_prints_flash_and_ram_with_margin() -> None:
    firmware()  # the toolchain (installed when missing)
    out = subprocess.run(
        ["make", "--no-print-directory", "-C", str(ROOT / "firmware"), "-B", "build/pump.elf"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    line = next(x for x in out.splitlines() if x.startswith("pump.elf: flash"))
    flash = int(line.split("flash ")[1].split(" /")[0])
    ram = int(line.split("RAM ")[1].split(" /")[0])
    assert flash < 0.75 * 32256 and ram < 0.75 * 2048, line


# --- boot, identity -------------------------------------------------------------------------
def test_boot_state_is_vented_with_the_host_timeout_latched() -> None:
    with (
        board(wait_booted=False) as mcu,
        serial.Serial(mcu.path, LINK.baud_rate, timeout=0.01) as port,
    ):
        host = RawHost(port)
        first = host.first_telemetry()
        assert first.sequence == 0
        assert isinstance(first.message, proto.Telemetry)
        assert first.message.flags == F.HOST_TIMEOUT_VENTED | F.VENTING
        s = mcu.status()
        assert s is not None and s.gripper_vent_open and s.sensor_vent_open
        assert s.gripper_duty == 0.0 and s.sensor_duty == 0.0
        assert (
            abs(first.message.gripper_kpa) < 0.5 and abs(first.message.sensor_kpa) < 0.5
        )  # zeroed
        assert host.send(proto.Setpoint(10.0, -2.0), 7) == nack(7, R.FAULT_LATCHED)
        ident = identity(host, 7)
        assert ident.reset_cause == proto.ResetCause.POWER_ON
        assert ident.protocol_minor == proto.PROTOCOL_MINOR and ident.firmware == "1.0"
        assert ident.build_id == build_id()
        assert ident.limits_default  # an erased EEPROM: the defaults
        assert (ident.gripper_ceiling_kpa, ident.vacuum_limit_kpa) == (40.0, -10.0)
        assert host.send(proto.ResetFault(), 8) == ack(8)
        assert host.send(proto.Setpoint(10.0, -2.0), 9) == ack(9)
        assert feed_until(host, lambda: mcu.status().flags == 0)  # type: ignore[union-attr]


def test_the_driver_checks_the_identity_at_start(mcu: FirmwarePumps) -> None:
    driver = start_driver(mcu.path)
    try:
        ident = driver.identity()
        assert ident is not None and ident.firmware == "1.0" and ident.build_id == build_id()
    finally:
        driver.close()
    time.sleep(0.3)  # the MCU's host timeout: a new host session
    wrong = SerialPumps(dataclasses.replace(LINK, gripper_ceiling_kpa=45.0), mcu.path)
    wrong.open()
    try:
        assert wrong.wait_ready(3.0) == (
            f"pump MCU firmware 1.0 (build {build_id():08x}) does not fit: gripper ceiling "
            "40.00 kPa < pumps.gripper_ceiling_kpa 45.00"
        )
    finally:
        wrong.close()


def test_limits_come_from_the_eeprom_and_a_bad_record_gives_the_defaults() -> None:
    stored = FirmwareLimits(gripper_ceiling_kpa=30.0, overpressure_trip_kpa=35.0)
    with board(eeprom=stored.record()) as b:
        driver = SerialPumps(LINK, b.path)
        driver.open()
        try:
            fault = driver.wait_ready(3.0)
            assert "gripper ceiling 30.00 kPa < pumps.gripper_ceiling_kpa 40.00" in fault
            ident = driver.identity()
            assert ident is not None and not ident.limits_default
            assert ident.overpressure_trip_kpa == 35.0
        finally:
            driver.close()
    corrupt = bytearray(stored.record())
    corrupt[4] ^= 0x01  # one bit: the CRC fails
    with board(eeprom=bytes(corrupt)) as b:
        driver = start_driver(b.path)
        try:
            ident = driver.identity()
            assert ident is not None and ident.limits_default
            assert ident.gripper_ceiling_kpa == 40.0
        finally:
            driver.close()


# --- control --------------------------------------------------------------------------------
def step_figures(
    history: list[FirmwareSample], channel: int, target_kpa: float
) -> tuple[float, float, float]:
    """(10-90 % rise time, overshoot, mean |steady error| over the last second) of a step to
    ``target_kpa`` in the samples after the setpoint came into force (simulated time)."""

    def value(s: FirmwareSample) -> float:
        return s.gripper_kpa if channel == 0 else s.sensor_kpa

    def setpoint(s: FirmwareSample) -> float:
        return s.gripper_setpoint_kpa if channel == 0 else s.sensor_setpoint_kpa

    after = [s for s in history if setpoint(s) == target_kpa]
    assert after, "the setpoint never came into force"
    sign = 1.0 if target_kpa > 0 else -1.0
    t10 = next(s.time_s for s in after if sign * value(s) >= 0.1 * abs(target_kpa))
    t90 = next(s.time_s for s in after if sign * value(s) >= 0.9 * abs(target_kpa))
    overshoot = max(sign * value(s) for s in after) - abs(target_kpa)
    end = after[-1].time_s
    tail = [abs(value(s) - target_kpa) for s in after if s.time_s >= end - 1.0]
    return t90 - t10, overshoot, sum(tail) / len(tail)


def test_setpoint_tracking_rise_time_and_steady_error(mcu: FirmwarePumps) -> None:
    driver = start_driver(mcu.path)
    try:
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: driver.state().setpoint_kpa == (19.0, -5.0))
        start = mcu.status()
        assert start is not None
        mcu.wait_for_time(start.time_s + 3.0)
        history = mcu.history()
        g_rise, g_over, g_err = step_figures(history, 0, 19.0)
        s_rise, s_over, s_err = step_figures(history, 1, -5.0)
        print(
            f"gripper 0->19 kPa: rise {g_rise:.3f} s, overshoot {g_over:.2f} kPa, steady error "
            f"{g_err:.3f} kPa; sensor 0->-5 kPa: rise {s_rise:.3f} s, overshoot {s_over:.2f} "
            f"kPa, steady error {s_err:.3f} kPa"
        )
        # the emulator's first-order circuits rise in 2.2 tau (0.66 s / 0.88 s): no slower
        assert g_rise < 2.2 * SIM.pumps.gripper_time_constant_s
        assert s_rise < 2.2 * SIM.pumps.sensor_time_constant_s
        assert g_over < 1.0 and s_over < 1.0  # far below the trip margins (5 / 2 kPa)
        assert g_err < 0.3 and s_err < 0.3
        tel = driver.state()  # what the host sees: the firmware's filtered reading
        assert abs(tel.gripper_kpa - 19.0) < 0.5 and abs(tel.sensor_kpa + 5.0) < 0.5
        # a lower setpoint is reached through the valve (a bleed), not by waiting on leaks
        driver.set_pressures(10.0, -2.0)
        t = mcu.status().time_s  # type: ignore[union-attr]
        mcu.wait_for_time(t + 1.5)
        last = mcu.status()
        assert last is not None and abs(last.gripper_kpa - 10.0) < 0.5
        assert abs(last.sensor_kpa + 2.0) < 0.5
        assert driver.link_fault() == ""
    finally:
        driver.close()


# --- safety ---------------------------------------------------------------------------------
def test_host_silence_vents(mcu: FirmwarePumps) -> None:
    driver = start_driver(mcu.path)
    try:
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: abs(mcu.status().gripper_kpa - 19.0) < 0.5)  # type: ignore[union-attr]
        driver.pause_transmit(True)  # a hung host: not even heartbeats
        assert wait_for(lambda: mcu.status().flags & F.HOST_TIMEOUT_VENTED)  # type: ignore[union-attr]
        s = mcu.status()
        assert s is not None and s.gripper_vent_open and s.sensor_vent_open
        assert s.gripper_duty < 0.05 and s.sensor_duty < 0.05
        mcu.wait_for_time(s.time_s + 0.3)  # six vent time constants
        s = mcu.status()
        assert s is not None and abs(s.gripper_kpa) < 0.5 and abs(s.sensor_kpa) < 0.5
        driver.pause_transmit(False)
        assert wait_for(lambda: "host timeout" in driver.link_fault())
    finally:
        driver.close()


def test_over_pressure_trips_and_latches(mcu: FirmwarePumps) -> None:
    driver = start_driver(mcu.path)
    trip = SIM.pump_mcu.overpressure_trip_kpa
    try:
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: abs(mcu.status().gripper_kpa - 19.0) < 0.5)  # type: ignore[union-attr]
        # a squeezed finger: more inflow than the open valve relieves below the trip level
        # (it settles at 75 kPa with the vent open, inside the sensor's range: no FAULT)
        mcu.inflow("gripper", 1500.0)
        assert wait_for(lambda: mcu.status().flags & F.OVERPRESSURE_VENTED)  # type: ignore[union-attr]
        history = mcu.history()
        above = next(i for i, s in enumerate(history) if s.gripper_kpa > trip)
        assert not any(s.flags & F.OVERPRESSURE_VENTED for s in history[:above])
        s = mcu.status()
        assert s is not None and s.gripper_vent_open and s.sensor_vent_open
        assert s.gripper_duty < 0.05 and s.flags == F.OVERPRESSURE_VENTED | F.VENTING
        assert wait_for(lambda: "trip level" in driver.link_fault())
        mcu.inflow("gripper", 0.0)
        assert wait_for(lambda: mcu.status().gripper_kpa < 0.5)  # type: ignore[union-attr]
        driver.set_pressures(25.0, -5.0)  # refused while latched
        assert wait_for(lambda: driver.stats()["nacks"] >= 1)
        assert mcu.status().gripper_setpoint_kpa == 0.0  # type: ignore[union-attr]
    finally:
        driver.close()


def test_an_open_sensor_is_a_fault_not_a_trip(mcu: FirmwarePumps) -> None:
    driver = start_driver(mcu.path)
    try:
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: driver.state().setpoint_kpa == (19.0, -5.0))
        mcu.sensor("sensor", "open")
        assert wait_for(lambda: mcu.status().flags & F.FAULT)  # type: ignore[union-attr]
        s = mcu.status()
        assert s is not None and not s.flags & F.OVERPRESSURE_VENTED
        assert s.gripper_vent_open and s.sensor_vent_open
        assert wait_for(lambda: "MCU fault" in driver.link_fault())
    finally:
        driver.close()


def test_a_line_off_its_pump_is_a_stuck_fault(mcu: FirmwarePumps) -> None:
    """The pump runs flat out and the pressure does not move (a line off, a dead pump, a
    sensor that does not follow): FAULT after 2 s, cause 4 (gripper stuck) in GPIOR0."""
    driver = start_driver(mcu.path)
    try:
        mcu.inflow("gripper", -5000.0)  # everything the pump delivers escapes
        driver.set_pressures(19.0, -5.0)
        assert wait_for(lambda: mcu.status().gripper_setpoint_kpa == 19.0)  # type: ignore[union-attr]
        t = mcu.status().time_s  # type: ignore[union-attr]
        assert wait_for(lambda: mcu.status().flags & F.FAULT)  # type: ignore[union-attr]
        faulted = next(s for s in mcu.history() if s.flags & F.FAULT)
        assert faulted.fault_cause == 4
        assert 1.95 <= faulted.time_s - t <= 2.2  # the stuck time (telemetry: 20 ms steps)
        assert faulted.gripper_vent_open and faulted.sensor_vent_open
    finally:
        driver.close()


def test_a_setpoint_is_not_held_beyond_the_maximum_time() -> None:
    with board(eeprom=FirmwareLimits(max_pressure_time_s=1).record()) as b:
        driver = start_driver(b.path)
        try:
            driver.set_pressures(19.0, -5.0)
            assert wait_for(lambda: b.status().gripper_setpoint_kpa == 19.0)  # type: ignore[union-attr]
            t = b.status().time_s  # type: ignore[union-attr]
            assert wait_for(lambda: b.status().flags & F.MAX_TIME_VENTED)  # type: ignore[union-attr]
            vented = next(s for s in b.history() if s.flags & F.MAX_TIME_VENTED)
            assert 0.9 <= vented.time_s - t <= 1.2  # simulated time: the firmware's own clock
            assert wait_for(lambda: "longer than its maximum time" in driver.link_fault())
        finally:
            driver.close()


def test_the_watchdog_resets_a_hung_main_loop() -> None:
    build = firmware()
    with (
        board(elf=build / "pump_test.elf") as b,
        serial.Serial(b.path, 115200, timeout=0.01) as port,
    ):
        host = RawHost(port)
        assert host.send(proto.ResetFault(), 1) == ack(1)
        assert host.send(proto.Setpoint(19.0, -5.0), 2) == ack(2)
        assert feed_until(host, lambda: abs(b.status().gripper_kpa - 19.0) < 1.0)  # type: ignore[union-attr]
        b.hang(True)
        assert wait_for(lambda: b.status().resets == 1)  # type: ignore[union-attr]
        b.hang(False)  # before the rebooted firmware's loop samples the pin (~0.23 s: zeroing)
        history = b.history()
        hung = next(s.time_s for s in history if s.hang)  # the pin went low (10 ms samples)
        reset = next(s.time_s for s in history if s.resets == 1)
        # the 120 ms watchdog, not the 250 ms host timeout (simulated time)
        assert reset - hung < 0.2

        # the rebooted firmware: frame 0, vented, latched (after the hung one's last frames)
        def rebooted() -> proto.Frame | None:
            host.read()
            t = host.telemetry
            return next((t[k] for k in range(1, len(t)) if t[k].sequence < t[k - 1].sequence), None)

        assert wait_for(rebooted)
        first = rebooted()
        assert first is not None and first.sequence == 0
        assert isinstance(first.message, proto.Telemetry)
        assert first.message.flags == F.HOST_TIMEOUT_VENTED | F.VENTING
        assert identity(host, 3).reset_cause == proto.ResetCause.WATCHDOG
        s = b.status()
        assert s is not None and s.gripper_vent_open and s.sensor_vent_open


def test_a_replayed_setpoint_is_refused(mcu: FirmwarePumps) -> None:
    with serial.Serial(mcu.path, LINK.baud_rate, timeout=0.01) as port:
        host = RawHost(port)
        assert host.send(proto.ResetFault(), 200) == ack(200)
        assert host.send(proto.Setpoint(19.0, -5.0), 201) == ack(201)
        assert host.send(proto.Vent(), 202) == ack(202)
        assert host.send(proto.Setpoint(19.0, -5.0), 201) == nack(201, R.STALE)
        assert host.send(proto.Vent(), 202) == ack(202, proto.AckResult.DUPLICATE)
        feed(host, 0.1)
        s = mcu.status()
        assert s is not None and s.flags & F.VENTING and s.gripper_setpoint_kpa == 0.0
        assert s.gripper_vent_open and s.sensor_vent_open


# --- the backend in the simulated device ----------------------------------------------------
def test_the_world_feels_the_firmwares_pneumatics() -> None:
    """``swabd sim-serve --pumps firmware`` in process: the world's pump model is the harness's
    truth, so the swab seats on the firmware's pressure."""
    firmware()
    config = load(ROOT / "config.toml")
    handle = sim_serve.start(config.sim, config.position, 3, 1.0, config.arm, "firmware")
    try:
        assert handle.paths["pumps_backend"] == "firmware"
        assert isinstance(handle.world.pumps, HarnessPumpModel)
        driver = start_driver(handle.paths["pumps_port"])
        try:
            driver.set_pressures(19.0, -5.0)
            assert wait_for(lambda: abs(handle.world.pumps.gripper_kpa - 19.0) < 0.5)
            with handle.lock:
                assert handle.world.pumps.gripper_setpoint_kpa == 19.0
                assert handle.world.swab_seated  # the world's physics sees the firmware's
            truth = handle.truth()
            assert truth["mcu"]["backend"] == 1.0 and truth["mcu"]["resets"] == 0.0
        finally:
            driver.close()
    finally:
        handle.stop()


def test_python_m_hal_sim_serve_pumps_firmware() -> None:
    firmware()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hal_sim",
            "serve",
            "--config",
            str(ROOT / "config.toml"),
            "--pumps",
            "firmware",
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        driver = start_driver(path)
        try:
            ident = driver.identity()
            assert ident is not None and ident.firmware == "1.0"  # the real firmware
        finally:
            driver.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0


def test_a_full_sampling_with_the_firmware_in_the_loop(tmp_path) -> None:
    """``swabd loopback --pumps firmware --seed 1``: the daemon, its real pump driver and the
    real firmware in simavr. Up to three attempts, as tests/test_loopback.py: this shared VM
    can stall every thread, and the supervisor must then fault as its table says."""
    firmware()
    config = load(ROOT / "config.toml").replace("daemon", log_dir=str(tmp_path / "logs"))
    for _attempt in range(3):
        result = run_loopback(config, seed=1, timeout_s=60.0, pumps="firmware")
        if result["success"]:
            break
        assert_stalled_safely(config, result)
    assert result["success"], result
    assert result["pumps"] == "firmware" and result["pump_mcu"]["backend"] == 1.0
    assert result["pump_mcu"]["resets"] == 0.0  # no watchdog reset in a sampling
    assert result["daemon_exit"] == 0 and result["tip_depth_m"] < 0.0
    g = result["pressures"]["gripper"]
    assert g["setpoint_kpa"] == config.sequencer.gripper_kpa and g["rise_s"] is not None
    assert g["overshoot_kpa"] < config.pumps.gripper_ceiling_kpa - g["setpoint_kpa"]
