"""drivers/piper.py against hal_sim/piper_emulator.py: python-can virtual bus and slcan on a pty.

Real time on a shared machine: the timing assertions are loose (what a user would notice, not
benchmarks).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.piper import PiperArm, PiperSettings, device_gone
from hal_sim.piper_emulator import LawicelEndpoint, PiperEmulator, open_slcan_pty
from hal_sim.settings import ArmSettings
from protocols import piper as pp
from swabd.app.registry import load
from swabd.core.faults import FAULT_TABLE, STOP, FaultCode
from swabd.core.hal import LifecycleError
from swabd.core.transforms import matrix_to_rotvec, rotvec_to_matrix

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cfg():
    return load(ROOT / "config.toml")


@pytest.fixture
def sim_arm(cfg) -> ArmSettings:
    return cfg.sim.arm


def tcp_limits(cfg) -> tuple[float, float]:
    return cfg.arm.tcp_max_speed_mps, cfg.arm.tcp_max_accel_mps2


def virtual_settings(cfg, channel: str) -> PiperSettings:
    return dataclasses.replace(cfg.arm, interface="virtual", channel=channel)


@contextlib.contextmanager
def linked(
    cfg, sim_arm: ArmSettings, arm_settings=lambda settings: settings
) -> Iterator[tuple[PiperArm, PiperEmulator]]:
    """A driver and an emulator on one virtual bus, the driver ACTIVE; ``arm_settings`` edits
    the driver's [arm] settings. Both stopped and the buses shut down after."""
    channel = f"swabd-test-{uuid.uuid4().hex}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    arm_bus = can.Bus(interface="virtual", channel=channel)
    emulator = PiperEmulator(
        sim_arm, emu_bus, seed=3, physics_dt_s=cfg.sim.physics_dt_s, tcp_limits=tcp_limits(cfg)
    ).start()
    arm = PiperArm(arm_settings(virtual_settings(cfg, channel)), bus=arm_bus)
    try:
        arm.open()
        arm.wait_ready(1.0)
        arm.activate()
        yield arm, emulator
    finally:
        emulator.stop()
        arm.close()
        arm_bus.shutdown()
        emu_bus.shutdown()
        assert emulator.error == ""


@pytest.fixture
def link(cfg, sim_arm) -> Iterator[tuple[PiperArm, PiperEmulator]]:
    with linked(cfg, sim_arm) as pair:
        yield pair


def wait_for(predicate, timeout_s: float, period_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


def stream(arm: PiperArm, seconds: float, command) -> None:
    """Call ``command()`` at ~125 Hz for ``seconds`` (the cycle's pattern)."""
    t_end = time.monotonic() + seconds
    next_t = time.monotonic()
    while next_t < t_end:
        command()
        next_t += 0.008
        time.sleep(max(0.0, next_t - time.monotonic()))


def test_feedback_arrives_at_its_rate_fresh_and_consistent(link, sim_arm):
    arm, emulator = link
    time.sleep(0.4)
    rates = arm.rates()
    assert rates["pose"] == pytest.approx(sim_arm.feedback_rate_hz, rel=0.3)
    for name in ("end_pose_1", "end_pose_2", "end_pose_3"):
        assert rates[name] == pytest.approx(sim_arm.feedback_rate_hz, rel=0.3)
    assert rates["arm_status"] > 0.0 and rates["driver_low_speed_6"] > 0.0
    # fresh (waited for: this VM stops every process for up to ~140 ms every 2 minutes)
    assert wait_for(lambda: time.monotonic() - arm.state().capture_time_s < 0.05, 1.0)
    state = arm.state()
    position, rotvec, enabled = emulator.true_pose()
    assert state.position_m == pytest.approx(position, abs=5e-4)  # noise 0.05 mm
    assert state.rotvec_rad == pytest.approx(rotvec, abs=1e-4)
    assert np.linalg.norm(state.velocity_mps) < 0.02
    assert state.enabled is False and enabled is False
    assert arm.link_fault() == ""
    stats = arm.stats()
    assert stats["poses"] > 50 and stats["poses_dropped"] == 0 and stats["bad_frames"] == 0


def test_command_pose_moves_the_enabled_arm_to_the_target(link):
    arm, emulator = link
    arm.enable()
    assert wait_for(lambda: arm.state().enabled, 0.5)
    start = arm.state()
    # a step (not smoothed as the cycle would): the model's accel limit overshoots, then settles
    target = start.position_m + np.array([0.015, -0.01, 0.005])
    stream(arm, 0.8, lambda: arm.command_pose(target, start.rotvec_rad))
    assert emulator.true_pose()[0] == pytest.approx(target, abs=1e-3)
    assert arm.state().position_m == pytest.approx(target, abs=1e-3)
    assert arm.link_fault() == ""


def test_command_pose_changes_orientation(link):
    arm, emulator = link
    arm.enable()
    wait_for(lambda: arm.state().enabled, 0.5)
    start = arm.state()
    tilt = np.array([0.0, 0.0, 0.15])  # 8.6 deg about world z
    target_r = matrix_to_rotvec(rotvec_to_matrix(tilt) @ rotvec_to_matrix(start.rotvec_rad))
    stream(arm, 0.4, lambda: arm.command_pose(start.position_m, target_r))
    assert emulator.true_pose()[1] == pytest.approx(target_r, abs=2e-3)
    assert arm.state().rotvec_rad == pytest.approx(target_r, abs=2e-3)


def test_command_velocity_moves_at_the_commanded_velocity(link):
    arm, _ = link
    arm.enable()
    wait_for(lambda: arm.state().enabled, 0.5)
    v = np.array([0.0, 0.05, -0.02])
    stream(arm, 0.2, lambda: arm.command_velocity(v))  # past the lag
    s0 = arm.state()
    stream(arm, 0.5, lambda: arm.command_velocity(v))
    s1 = arm.state()
    measured = (s1.position_m - s0.position_m) / (s1.capture_time_s - s0.capture_time_s)
    assert measured == pytest.approx(v, abs=0.1 * np.linalg.norm(v))
    assert s1.velocity_mps == pytest.approx(v, abs=0.02)
    # stop holds where the arm is: the measured pose when stop() was sent; the arm, braking at
    # its own acceleration limit (0.5 m/s^2 at speed_percent 50, [sim.arm]), runs ~3 mm past
    # it from 54 mm/s and comes back, settled within ~0.4 s
    arm.stop()
    time.sleep(0.5)
    held = arm.state().position_m
    stream(arm, 0.2, arm.stop)
    assert arm.state().position_m == pytest.approx(held, abs=1e-3)


def test_disabled_arm_does_not_move_and_disable_drops_it(link, sim_arm):
    arm, emulator = link
    start = arm.state()
    target = start.position_m + np.array([0.05, 0.0, 0.0])
    stream(arm, 0.3, lambda: arm.command_pose(target, start.rotvec_rad))
    assert emulator.true_pose()[0] == pytest.approx(start.position_m, abs=5e-4)
    assert emulator.counts["rejected"] > 10
    assert arm.state().enabled is False
    # enabled, moving, then disabled (issue 12 item 11): motor power is cut, the arm falls
    arm.enable()
    wait_for(lambda: arm.state().enabled, 0.5)
    stream(arm, 0.1, lambda: arm.command_pose(target, start.rotvec_rad))
    arm.disable()
    assert wait_for(lambda: not arm.state().enabled, 0.5)
    cut = emulator.true_pose()[0]
    stream(arm, 0.2, lambda: arm.command_pose(target, start.rotvec_rad))
    fallen = emulator.true_pose()[0]
    assert fallen[:2] == pytest.approx(cut[:2], abs=1e-6)  # no target followed
    assert cut[2] - fallen[2] > 0.05  # ~0.09 m in 0.2 s at sim.arm's fall model
    assert wait_for(lambda: emulator.true_pose()[0][2] <= sim_arm.workspace_min_m[2] + 1e-9, 1.0)


def test_emergency_stop_descends_slowly_and_its_reset_drops_the_arm(link, sim_arm):
    """Issue 12 item 11: the emulator does what the arm does on 0x150: a quick stop (0x01) is
    a slow damped descent; the reset (0x02) cuts power (disabled, the arm falls)."""
    arm, emulator = link
    arm.enable()
    assert wait_for(lambda: arm.state().enabled, 0.5)
    arm.emergency_stop()
    assert wait_for(lambda: emulator.estop, 0.5)
    z0 = emulator.true_pose()[0][2]
    time.sleep(0.4)
    z1 = emulator.true_pose()[0][2]
    assert 0.0 < z0 - z1 <= sim_arm.estop_descent_speed_mps * 0.6  # slow, downwards
    assert emulator.true_pose()[2] is True  # still powered
    arm.reset_emergency_stop()
    assert wait_for(lambda: not emulator.estop, 0.5)
    assert wait_for(lambda: not arm.state().enabled, 0.5)
    z2 = emulator.true_pose()[0][2]
    time.sleep(0.1)
    assert z2 - emulator.true_pose()[0][2] > 0.02  # falling, not descending


def test_enable_never_resets_an_emergency_stop(link):
    """Issue 12 item 9: 0x150 = 0x02 (the SDK's ResetPiper) cuts the arm's power, so
    ``enable()`` never sends it; only the operator's explicit reset does."""
    arm, emulator = link
    arm.enable()
    wait_for(lambda: arm.state().enabled, 0.5)
    start = arm.state()
    arm.emergency_stop()
    assert wait_for(lambda: emulator.estop, 0.5)
    assert wait_for(lambda: "emergency stop" in arm.link_fault(), 0.5)
    arm.enable()  # a task start: must not reset the stop
    assert arm.flush(0.5)
    time.sleep(0.1)
    assert emulator.estop, "enable() reset the emergency stop (0x150 = 0x02: a power cut)"
    assert "emergency stop" in arm.link_fault() and "arm-reset" in arm.link_fault()
    target = start.position_m + np.array([0.015, 0.0, 0.0])
    stream(arm, 0.2, lambda: arm.command_pose(target, start.rotvec_rad))
    moved = emulator.true_pose()[0] - start.position_m
    assert math.hypot(moved[0], moved[1]) < 5e-4  # no move to the target (it descends)
    arm.reset_emergency_stop()  # the operator's command, the arm parked
    assert wait_for(lambda: not emulator.estop, 0.5)
    assert wait_for(lambda: arm.link_fault() == "", 0.5)
    arm.enable()  # it fell after the reset: back up from where it lies
    assert wait_for(lambda: arm.state().enabled, 0.5)
    stream(arm, 2.0, lambda: arm.command_pose(target, start.rotvec_rad))
    assert emulator.true_pose()[0] == pytest.approx(target, abs=1e-3)


def test_stopped_emulator_is_reported_as_a_dead_bus(link, cfg):
    arm, emulator = link
    assert arm.link_fault() == ""
    emulator.stop()
    # noticed within the wait (the exact latency is the feedback timeout; not asserted on the
    # wall clock: this VM stops every process for up to ~140 ms every 2 minutes)
    assert wait_for(lambda: arm.link_fault() != "", 1.0, period_s=0.001)
    assert "dead" in arm.link_fault()
    assert arm.rates()["pose"] == 0.0


def pose_frame(arb: int, a: int, b: int) -> can.Message:
    import struct

    return can.Message(arbitration_id=arb, is_extended_id=False, data=struct.pack(">ii", a, b))


class ScriptedBus(can.BusABC):
    """A stepped driver's bus on a test's clock: ``recv`` returns the scripted frames whose
    arrival (``timestamp``) is at or before the clock, in order; sends are dropped."""

    def __init__(self, clock) -> None:
        super().__init__(channel="scripted")
        self._clock = clock
        self.frames: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.frames and self.frames[0].timestamp <= self._clock():
            return self.frames.pop(0), True
        return None, True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._recv_internal(timeout)[0]


def _feedback_tick(t_s: float, status: bool) -> list[can.Message]:
    """One tick of the arm's feedback arriving from ``t_s``: the pose's three frames, then (a
    status tick) 0x2A1 and the six drivers' 0x261-0x266, 0.135 ms apart as on a 1 Mbit/s bus."""
    frames = list(pp.pack_end_pose_feedback(pp.EndPose(0.3, 0.0, 0.3, 0.0, 1.5, 0.0)))
    if status:
        frames.append(
            pp.pack_arm_status(
                pp.ArmStatus(pp.CTRL_MODE_CAN, pp.ARM_STATUS_NORMAL, pp.MOVE_P, 0, 0, 0, 0)
            )
        )
        frames += [
            pp.pack_driver_low_speed(pp.DriverLowSpeed(j, 240, 35, 30, 0, 200)) for j in range(1, 7)
        ]
    for i, msg in enumerate(frames):
        msg.timestamp = t_s + i * 135e-6
    return frames


@pytest.mark.parametrize("last_tick_has_status", [True, False])
def test_a_bus_going_silent_is_dead_from_the_pose_timeout_on(cfg, last_tick_has_status):
    """Every frame stops after a tick (CI: a status tick's 7 frames after the last pose; the
    driver said 'end-pose feedback lost' for the 1 ms between the pose's timeout and the last
    frame's, then 'dead'). A bus that goes silent is dead, and says so from the moment the pose
    is overdue (feedback_timeout_s after it), never 'lost'. Stepped: exact instants."""
    now = [0.0]
    bus = ScriptedBus(lambda: now[0])
    arm = PiperArm(cfg.arm, bus, lambda: now[0], stepped=True)
    arm.open()
    period_s, ticks = 0.005, 20
    for k in range(ticks):
        bus.frames += _feedback_tick(k * period_s, status=k % 10 == 9 or k == ticks - 1)
    if not last_tick_has_status:
        bus.frames = bus.frames[:-7]
    last_pose_s = (ticks - 1) * period_s + 2 * 135e-6  # the last 0x2A4's arrival
    timeout_s = cfg.arm.feedback_timeout_s
    reasons = []
    for step in range(1, 2000):  # every 0.05 ms up to 100 ms after the last pose
        now[0] = last_pose_s + step * 5e-5
        reasons.append((now[0] - last_pose_s, arm.link_fault()))
    faulted = [(dt, r) for dt, r in reasons if r]
    assert faulted, reasons[-1]
    first_s, _ = faulted[0]
    assert timeout_s < first_s <= timeout_s + 1e-4, first_s
    assert all(r.startswith("arm CAN bus dead: ") for _, r in faulted), faulted[:3]


def test_poses_stopping_while_other_frames_arrive_are_lost_not_dead(cfg):
    """Only the pose stops (status and driver frames go on every tick): 'end-pose feedback lost'
    from feedback_timeout_s after the last pose, and never 'dead' while frames arrive."""
    now = [0.0]
    bus = ScriptedBus(lambda: now[0])
    arm = PiperArm(cfg.arm, bus, lambda: now[0], stepped=True)
    arm.open()
    period_s = 0.005
    for k in range(60):
        tick = _feedback_tick(k * period_s, status=True)
        bus.frames += tick if k < 20 else tick[3:]  # from tick 20 on: no pose frames
    last_pose_s = 19 * period_s + 2 * 135e-6
    timeout_s = cfg.arm.feedback_timeout_s
    reasons = []
    for step in range(1, 3000):  # every 0.05 ms while the status frames still come
        now[0] = last_pose_s + step * 5e-5
        if now[0] > 59 * period_s:
            break
        reasons.append((now[0] - last_pose_s, arm.link_fault()))
    faulted = [(dt, r) for dt, r in reasons if r]
    assert faulted
    assert timeout_s < faulted[0][0] <= timeout_s + 1e-4, faulted[0]
    assert all(r.startswith("arm end-pose feedback lost: ") for _, r in faulted), faulted[:3]


def test_pose_frames_are_assembled_only_in_order_and_never_mixed(cfg):
    channel = f"swabd-test-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    arm = PiperArm(virtual_settings(cfg, channel), bus=rx)
    try:
        arm.open()
        # 0x2A2 and 0x2A3 of sample A, then a new 0x2A2 of sample B: A is dropped
        tx.send(pose_frame(0x2A2, 100_000, 0))
        tx.send(pose_frame(0x2A3, 200_000, 0))
        tx.send(pose_frame(0x2A2, 300_000, 1000))
        tx.send(pose_frame(0x2A3, 400_000, 0))
        tx.send(pose_frame(0x2A4, 0, 0))
        # out of order: 0x2A4 without its predecessors
        tx.send(pose_frame(0x2A4, 0, 0))
        # a short frame and an error frame are counted, not decoded
        tx.send(can.Message(arbitration_id=0x2A2, is_extended_id=False, data=bytes(4)))
        tx.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=True))
        assert wait_for(lambda: arm.stats()["error_frames"] == 1, 1.0)
        state = arm.state()
        assert state.position_m == pytest.approx([0.3, 0.001, 0.4])
        stats = arm.stats()
        assert stats["poses"] == 1
        assert stats["poses_dropped"] == 2
        assert stats["bad_frames"] == 1
    finally:
        arm.close()
        rx.shutdown()
        tx.shutdown()


class FailingBus(can.BusABC):
    """A bus whose transmit queue is always full and that never receives."""

    def __init__(self) -> None:
        super().__init__(channel="failing")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("transmit buffer full")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        time.sleep(timeout or 0.0)
        return None, False


def test_send_errors_are_counted_and_reported_without_blocking(cfg):
    bus = FailingBus()
    arm = PiperArm(virtual_settings(cfg, "unused"), bus=bus)
    try:
        arm.open()
        arm.activate()
        t0 = time.monotonic()
        arm.enable()
        arm.command_pose(np.array([0.3, 0.0, 0.3]), np.zeros(3))
        assert time.monotonic() - t0 < 0.5  # the caller never waits for the bus
        assert arm.flush(timeout_s=2.0)  # the sender thread has tried every frame
        assert arm.stats()["send_errors"] >= 3
        # no feedback either: the dead-bus reason takes precedence once the timeout passed
        fault = arm.link_fault()
        assert fault is not None and ("send failing" in fault or "dead" in fault)
        time.sleep(cfg.arm.feedback_timeout_s * 1.5)
        assert "dead" in arm.link_fault()
    finally:
        arm.close()
        bus.shutdown()


def test_no_bus_before_open_and_commands_only_while_active(cfg, sim_arm):
    channel = f"swabd-test-{uuid.uuid4().hex}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    emulator = PiperEmulator(
        sim_arm, emu_bus, seed=3, physics_dt_s=cfg.sim.physics_dt_s, tcp_limits=tcp_limits(cfg)
    ).start()
    arm = PiperArm(virtual_settings(cfg, channel))  # its own bus, opened by open()
    try:
        assert arm._bus is None and arm.link_fault() == "arm: not opened yet"
        time.sleep(0.05)
        assert arm.state() is None  # nothing reads before open()
        arm.open()
        assert arm.wait_ready(2.0) == ""  # feedback is read while INACTIVE
        with pytest.raises(LifecycleError, match="arm: command while inactive"):
            arm.enable()
        arm.activate()
        arm.enable()
        assert wait_for(lambda: arm.state().enabled, 1.0)
        arm.deactivate()
        with pytest.raises(LifecycleError):
            arm.command_velocity(np.zeros(3))
    finally:
        arm.close()
        arm.close()  # idempotent: the bus is shut down once
        emulator.stop()
        emu_bus.shutdown()
    assert emulator.error == ""


def test_wait_ready_names_a_silent_bus(cfg):
    bus = FailingBus()
    with PiperArm(virtual_settings(cfg, "unused"), bus=bus) as arm:
        reason = arm.wait_ready(0.1)
    bus.shutdown()
    assert reason.startswith("no feedback within 0.1 s (")


def test_non_finite_commands_are_refused(link):
    arm, _ = link
    with pytest.raises(ValueError):
        arm.command_pose(np.array([np.nan, 0.0, 0.3]), np.zeros(3))
    with pytest.raises(ValueError):
        arm.command_velocity(np.array([0.0, np.inf, 0.0]))


def test_slcan_over_a_pty_round_trip(cfg, sim_arm):
    pytest.importorskip("serial", reason="pyserial is needed by python-can's slcan interface")
    try:
        from can.interfaces.slcan import slcanBus  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the install
        pytest.skip(f"python-can slcan interface unavailable: {exc}")
    pty = open_slcan_pty()
    endpoint = LawicelEndpoint(pty)
    emulator = PiperEmulator(
        sim_arm, endpoint, seed=4, physics_dt_s=cfg.sim.physics_dt_s, tcp_limits=tcp_limits(cfg)
    ).start()
    settings = dataclasses.replace(cfg.arm, interface="slcan", channel=pty.device)
    arm = PiperArm(settings)  # opens can.Bus(interface="slcan") itself, at open()
    try:
        arm.open()
        assert arm.wait_ready(2.0) == "", "no feedback over slcan"
        arm.activate()
        assert endpoint.is_open and "S8" in endpoint.commands  # 1 Mbit/s, then O
        time.sleep(0.2)
        assert arm.rates()["pose"] > 0.0  # the rate itself depends on the machine's load
        assert arm.stats()["poses"] > 10
        arm.enable()
        assert wait_for(lambda: arm.state().enabled, 1.0)
        start = arm.state()
        target = start.position_m + np.array([0.01, 0.0, -0.005])
        stream(arm, 0.8, lambda: arm.command_pose(target, start.rotvec_rad))
        assert emulator.true_pose()[0] == pytest.approx(target, abs=1e-3)
        assert arm.state().position_m == pytest.approx(target, abs=1e-3)
        assert arm.link_fault() == ""
    finally:
        arm.close()
        emulator.stop()
        endpoint.shutdown()
        pty.close()
    assert emulator.error == ""


def test_closing_after_the_emulator_is_gone_is_quiet(cfg, sim_arm):
    """Issue 15: every stop against the emulator printed `closing the arm: Could not write to
    serial device` when `swabd sim-serve` ended first (one Ctrl-C stops both): slcan's closing
    command then has no pty to go to. The driver closes without an error; an error that is not
    a vanished device still raises."""
    pty = open_slcan_pty()
    endpoint = LawicelEndpoint(pty)
    emulator = PiperEmulator(
        sim_arm, endpoint, seed=4, physics_dt_s=cfg.sim.physics_dt_s, tcp_limits=tcp_limits(cfg)
    ).start()
    arm = PiperArm(dataclasses.replace(cfg.arm, interface="slcan", channel=pty.device))
    arm.open()
    try:
        assert arm.wait_ready(2.0) == ""
        arm.activate()
    finally:
        emulator.stop()
        endpoint.shutdown()
        pty.close()  # the emulator's end is gone before the driver closes
    arm.deactivate()
    arm.close()  # no exception
    gone = can.CanOperationError("Could not write to serial device")
    try:
        raise OSError(errno.EIO, "Input/output error")
    except OSError as io_error:
        gone.__context__ = io_error
    assert device_gone(gone)
    assert not device_gone(can.CanOperationError("Could not write to serial device"))


def test_lawicel_endpoint_answers_what_python_can_sends():
    pty = open_slcan_pty()
    endpoint = LawicelEndpoint(pty)
    import os

    host = os.open(pty.device, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(host, b"C\rS8\r\rO\rV\rt1518" + b"0100320000000000" + b"\rX\r")
        received = []
        deadline = time.monotonic() + 1.0
        while not received and time.monotonic() < deadline:
            msg = endpoint.recv(timeout=0.05)
            if msg is not None:
                received.append(msg)
        assert received[0].arbitration_id == 0x151
        assert bytes(received[0].data) == bytes.fromhex("0100320000000000")
        endpoint.poll(0.05)
        time.sleep(0.05)
        replies = os.read(host, 1024)
        assert replies == b"\r\r\r\rV1013\rz\r\a"
        endpoint.send(pp.pack_motion_ctrl_1(pp.EMERGENCY_STOP))
        time.sleep(0.05)
        assert os.read(host, 1024) == b"t15080100000000000000\r"
    finally:
        os.close(host)
        endpoint.shutdown()
        pty.close()


def test_bunched_pose_times_do_not_spike_the_measured_velocity(cfg) -> None:
    """Poses read in one chunk carry nearly equal receive times: the velocity stays the truth."""
    channel = f"swabd-test-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    arm = PiperArm(virtual_settings(cfg, channel), bus=bus)
    try:
        speeds = []
        t = 100.0
        for i in range(80):  # 0.06 m/s along x, a pose every 5 ms, received in pairs
            t_receive = t + (0.005 if i % 2 else 0.0001)
            t += 0.005
            arm._publish(t_receive, np.array([0.3 + 0.06 * 0.005 * i, 0.0, 0.3]), (0.0, 0.0, 0.0))
            speeds.append(float(np.linalg.norm(arm.state().velocity_mps)))
        steady = speeds[20:]
        assert max(steady) < 0.06 * 1.2 and min(steady) > 0.06 * 0.8, (min(steady), max(steady))
    finally:
        arm.close()
        bus.shutdown()


def test_enable_is_resent_until_all_six_drivers_report_enabled(link, cfg):
    """Issue 12 item 10: one 0x471 may be missed (the SDK re-sends it until all six joint
    drivers report enabled); the driver re-sends within [arm] enable_timeout_s, and past it
    link_fault() names the drivers still disabled (the daemon refuses start with it)."""
    arm, emulator = link
    emulator.enables_to_ignore = 2  # the first two 0x471 frames are missed
    arm.enable()
    assert wait_for(lambda: arm.state().enabled, cfg.arm.enable_timeout_s)
    assert emulator.enables_to_ignore == 0 and arm.link_fault() == ""
    arm.disable()
    assert wait_for(lambda: not arm.state().enabled, 0.5)
    emulator.enables_to_ignore = 10**6  # drivers that never come up
    arm.enable()
    time.sleep(cfg.arm.enable_timeout_s / 2)
    assert arm.link_fault() == ""  # still within the bound
    assert wait_for(lambda: "not enabled" in arm.link_fault(), cfg.arm.enable_timeout_s)
    assert "joints 1, 2, 3, 4, 5, 6" in arm.link_fault()
    emulator.enables_to_ignore = 0
    arm.enable()  # a new attempt starts a new bound
    assert wait_for(lambda: arm.state().enabled, cfg.arm.enable_timeout_s)
    assert arm.link_fault() == ""


class FixedClock:
    """A host clock the test moves by hand: no wall-clock window decides the outcome."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def send_pose(bus: can.BusABC, raw: tuple[int, int, int, int, int, int]) -> None:
    """One measured pose as the arm sends it: 0x2A2 (X, Y), 0x2A3 (Z, RX), 0x2A4 (RY, RZ)."""
    x, y, z, rx, ry, rz = raw
    for arb, a, b in ((0x2A2, x, y), (0x2A3, z, rx), (0x2A4, ry, rz)):
        bus.send(pose_frame(arb, a, b))


def test_implausible_feedback_is_a_link_fault_never_a_pose(cfg):
    """Issue 12 item 12: the SDK drops end-pose feedback with |x|, |y|, |z| > 1 m or an angle
    beyond 361 deg; here such a frame is the driver's link fault (the supervisor's ARM_LINK row:
    stop), one line naming the field and the value, and its sample never becomes a pose."""
    assert FAULT_TABLE[FaultCode.ARM_LINK].reaction == STOP
    channel = f"swabd-test-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    clock = FixedClock()
    arm = PiperArm(virtual_settings(cfg, channel), bus=rx, clock=clock)
    try:
        arm.open()
        good = (300_000, 0, 400_000, 180_000, 0, -90_000)
        send_pose(tx, good)
        assert wait_for(lambda: arm.stats()["poses"] == 1, 1.0)
        assert arm.link_fault() == ""
        first = arm.state()
        cases = [
            ((1_200_000, 0, 400_000, 0, 0, 0), "0x2A2 x = 1.200000 m"),
            ((300_000, -1_000_001, 400_000, 0, 0, 0), "0x2A2 y = -1.000001 m"),
            ((300_000, 0, 400_000, 400_000, 0, 0), "0x2A3 rx = 400.000 deg"),
            ((300_000, 0, 400_000, 0, 0, -361_001), "0x2A4 rz = -361.001 deg"),
        ]
        frames, poses = 3, 1
        for n, (raw, named) in enumerate(cases, start=1):
            send_pose(tx, raw)
            frames += 3
            assert wait_for(lambda f=frames: arm.stats()["frames"] == f, 1.0)
            assert arm.stats()["poses"] == poses and arm.state() is first  # no new pose
            assert arm.stats()["implausible_frames"] == n
            fault = arm.link_fault()
            assert fault.startswith("arm feedback implausible: end-pose feedback "), fault
            assert named in fault and "\n" not in fault, fault
            # plausible again: the fault stands feedback_timeout_s after the last bad frame
            clock.t += 0.5 * cfg.arm.feedback_timeout_s
            send_pose(tx, good)
            frames, poses = frames + 3, poses + 1
            assert wait_for(lambda p=poses: arm.stats()["poses"] == p, 1.0)
            assert arm.link_fault() == fault
            clock.t += 0.75 * cfg.arm.feedback_timeout_s
            assert arm.link_fault() == ""
            first = arm.state()
        # the SDK's limits are exclusive: exactly 1 m and 361 deg are poses
        send_pose(tx, (1_000_000, -1_000_000, 1_000_000, 361_000, -361_000, 361_000))
        assert wait_for(lambda: arm.stats()["poses"] == poses + 1, 1.0)
        assert arm.state().position_m == pytest.approx([1.0, -1.0, 1.0])
        assert arm.stats()["implausible_frames"] == len(cases) and arm.link_fault() == ""
    finally:
        arm.close()
        rx.shutdown()
        tx.shutdown()


@pytest.fixture
def outside(cfg, sim_arm) -> Iterator[tuple[PiperArm, PiperEmulator]]:
    """The emulated arm at home (z = 0.30 m), the driver's [arm] workspace above it (z >= 0.35)."""
    quiet = dataclasses.replace(sim_arm, feedback_position_noise_m=0.0)
    lo = cfg.arm.workspace_min_m

    def above(settings):
        return dataclasses.replace(settings, workspace_min_m=(lo[0], lo[1], 0.35))

    with linked(cfg, quiet, above) as (arm, emulator):
        arm.enable()
        assert wait_for(lambda: arm.state().enabled, 1.0)
        assert arm.state().position_m[2] == pytest.approx(0.30, abs=1e-6)
        yield arm, emulator


def test_stop_outside_the_workspace_holds_where_the_arm_is(outside):
    """Issue 12 item 12: a stop holds the measured pose unclipped, and the hold streamed after
    it (the cycle's zero velocity) never pulls the arm into the workspace; the link fault
    names the axis. Before: the clipped hold moved the arm up into the box (0.30 -> 0.355 m
    in 0.4 s)."""
    arm, emulator = outside
    arm.stop()
    fault = arm.link_fault()
    assert fault.startswith("arm held where it is, outside the [arm] workspace: z = 0.3000 m")
    assert "< workspace_min_m[2] = 0.35" in fault
    stream(arm, 0.4, lambda: arm.command_velocity(np.zeros(3)))
    assert emulator.true_pose()[0][2] == pytest.approx(0.30, abs=1e-3)
    # further out is refused, back towards the box is followed without a jump
    stream(arm, 0.3, lambda: arm.command_velocity(np.array([0.0, 0.0, -0.02])))
    assert emulator.true_pose()[0][2] == pytest.approx(0.30, abs=1e-3)
    stream(arm, 0.3, lambda: arm.command_velocity(np.array([0.0, 0.0, 0.02])))
    z = emulator.true_pose()[0][2]
    assert 0.30 + 0.002 < z < 0.30 + 0.02 * 0.3 + 0.002  # followed the velocity, no more
    assert "outside the [arm] workspace" in arm.link_fault()


def test_pose_command_outside_the_workspace_is_not_pulled_into_it(outside):
    """A pose target is clipped to the box widened to where the arm is: the smoother's first
    target (the measured pose) holds; before, it was clipped up to z = 0.35 and the arm went."""
    arm, emulator = outside
    start = arm.state()
    stream(arm, 0.4, lambda: arm.command_pose(start.position_m, start.rotvec_rad))
    assert emulator.true_pose()[0][2] == pytest.approx(0.30, abs=1e-3)
    assert "z = 0.3000 m" in arm.link_fault()
    lower = start.position_m - np.array([0.0, 0.0, 0.01])  # further out: clipped where it is
    stream(arm, 0.3, lambda: arm.command_pose(lower, start.rotvec_rad))
    assert emulator.true_pose()[0][2] == pytest.approx(0.30, abs=1e-3)
    inside = start.position_m + np.array([0.0, 0.0, 0.06])  # into the box: fault clears
    stream(arm, 1.0, lambda: arm.command_pose(inside, start.rotvec_rad))
    assert emulator.true_pose()[0][2] == pytest.approx(0.36, abs=1e-3)
    assert arm.link_fault() == ""
