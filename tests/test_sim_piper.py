"""The stepped simulation's arm: the daemon's Piper driver against the simulated Piper controller
(issue 13 item 1, the arm): the same frames as the daemon, the controller's delays, limits,
feedback rate and quantisation as configured, and deterministic."""

from __future__ import annotations

import dataclasses
import math
import time

import can
import numpy as np
import pytest

from drivers.piper import PiperArm, velocity_noise_mps
from hal_sim.dynamics import ArmModel
from hal_sim.patient import nominal_patient
from hal_sim.piper_controller import PiperController, SteppedPiper, frame_time_s
from hal_sim.piper_emulator import PiperEmulator
from hal_sim.world import SimWorld
from protocols import piper as pp
from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.evaluation.simulate import Episode, attach_stepped_piper

from .conftest import ROOT

CONFIG = load(ROOT / "config.toml")
CYCLE_S = CONFIG.cycle.period_s
FRAME_S = frame_time_s(8, CONFIG.arm.bitrate_bps)
TCP_LIMITS = (CONFIG.arm.tcp_max_speed_mps, CONFIG.arm.tcp_max_accel_mps2)


def _world(settings=CONFIG.sim) -> tuple[SimWorld, SteppedPiper, PiperArm]:
    """A world whose arm is the simulated Piper, and the daemon's driver on it (stepped)."""
    world = SimWorld(settings, nominal_patient(settings), np.random.default_rng(3))
    link, arm = attach_stepped_piper(world, CONFIG.arm)
    arm.open()
    arm.activate()
    return world, link, arm


def _run(world: SimWorld, arm: PiperArm, until_s: float) -> None:
    """Advance cycle by cycle, the driver taking in its frames at each (as the daemon's)."""
    while world.time_s < until_s - 1e-12:
        world.advance(min(world.time_s + CYCLE_S, until_s))
        arm.state()


def _record(link: SteppedPiper) -> tuple[list, list]:
    """(frames the host sent, frames the host received), each with its time."""
    sent: list[tuple[float, can.Message]] = []
    received: list[tuple[float, can.Message]] = []
    send, receive = link.host_send, link.host_receive

    def host_send(msg: can.Message) -> None:
        sent.append((link._clock(), msg))
        send(msg)

    def host_receive() -> can.Message | None:
        msg = receive()
        if msg is not None:
            received.append((msg.timestamp, msg))
        return msg

    link.host_send = host_send  # type: ignore[method-assign]
    link.host_receive = host_receive  # type: ignore[method-assign]
    return sent, received


def _velocity(k: int) -> np.ndarray:
    """A command sequence with a speed-clip, a reversal and a pause in it."""
    t = k * CYCLE_S
    if t < 0.3:
        return np.array([0.03, -0.01, 0.0])
    if t < 0.5:
        return np.array([0.0, 0.3, 0.0])  # above [arm] max_speed_mps: clipped
    if t < 0.6:
        return np.zeros(3)
    return np.array([-0.02 * math.sin(5.0 * t), 0.0, 0.01])


def _frame_key(msg: can.Message) -> tuple[int, bytes]:
    return msg.arbitration_id, bytes(msg.data)


def test_the_stepped_arm_sends_what_the_daemons_driver_sends() -> None:
    """Frame by frame: the stepped simulation's arm commands are what the daemon's PiperArm
    (threaded, on a python-can bus) sends for the same velocity sequence and feedback."""
    world, link, stepped = _world()
    sent, received = _record(link)
    n = 100
    sends_at: list[int] = []  # how many frames the stepped host had sent after cycle k
    seen_at: list[int] = []  # how many it had received before cycle k's command
    world.advance(0.05)
    stepped.enable()
    sends_at.append(len(sent))
    for k in range(n):
        world.advance(0.05 + (k + 1) * CYCLE_S)
        assert stepped.state() is not None
        seen_at.append(len(received))
        stepped.command_velocity(_velocity(k))
        sends_at.append(len(sent))
    assert world.arm.enabled and stepped.link_fault() == ""
    # enable: 0x471, 0x151 (0x471 again while the drivers report disabled); each command:
    # 0x151 + 0x152-0x154
    ids = [m.arbitration_id for _, m in sent]
    assert ids[:2] == [pp.ID_MOTOR_ENABLE, pp.ID_MOTION_CTRL_2]
    assert ids.count(pp.ID_END_POSE_CTRL_1) == n

    # the daemon's driver, threaded, fed the same frames at the same instants
    channel = f"piper13-{time.monotonic_ns()}"
    host_bus = can.Bus(interface="virtual", channel=channel)
    arm_bus = can.Bus(interface="virtual", channel=channel)
    now = [0.05]
    daemon = PiperArm(CONFIG.arm, host_bus, lambda: now[0])
    daemon.open()
    daemon.activate()
    try:
        out: list[can.Message] = []

        def collect(count: int) -> None:
            deadline = time.monotonic() + 2.0
            while len(out) < count and time.monotonic() < deadline:
                msg = arm_bus.recv(timeout=0.05)
                if msg is not None:
                    out.append(msg)

        def feed(upto: int, fed: int) -> int:
            for _, msg in received[fed:upto]:
                arm_bus.send(msg)
            deadline = time.monotonic() + 2.0
            while daemon.stats()["frames"] < upto and time.monotonic() < deadline:
                time.sleep(0.001)
            assert daemon.stats()["frames"] == upto  # the reader took each frame at now[0]
            return upto

        daemon.enable()
        assert daemon.flush(2.0)
        collect(sends_at[0])
        fed = 0
        for k in range(n):
            now[0] = 0.05 + (k + 1) * CYCLE_S
            fed = feed(seen_at[k], fed)
            daemon.command_velocity(_velocity(k))
            assert daemon.flush(2.0)
            collect(sends_at[k + 1])
        assert [_frame_key(m) for m in out] == [_frame_key(m) for _, m in sent]
    finally:
        daemon.close()
        host_bus.shutdown()
        arm_bus.shutdown()
        stepped.close()


def test_the_episode_drives_the_daemons_driver() -> None:
    episode = Episode(CONFIG, load_force(CONFIG), seed=1, index=0)
    assert type(episode.devices.arm) is PiperArm
    assert episode.cycle.arm is episode.devices.arm
    assert episode.world.piper is episode.piper


def test_commands_reach_the_planner_after_the_transport_and_the_controller_delay() -> None:
    """A target sent at t is on the bus after the adapter, takes 4 frames of 135 us (0x151 +
    0x152-0x154), and the planner takes it controller_delay_s after its last frame."""
    s = CONFIG.sim.arm
    assert pytest.approx(135e-6) == FRAME_S  # 8 data bytes at 1 Mbit/s, worst-case stuffing
    world, _, arm = _world()
    _run(world, arm, 0.1)
    arm.enable()
    _run(world, arm, 0.2)
    assert world.arm.enabled
    queued: list[tuple[float, str]] = []
    queue = world.arm.queue

    def recording(t: float, kind, payload) -> None:
        queued.append((t, kind))
        queue(t, kind, payload)

    world.arm.queue = recording  # type: ignore[method-assign]
    t_send = world.time_s  # a feedback tick: its frames are ready 2 ms later, the bus is idle
    arm.command_velocity(np.array([0.01, 0.0, 0.0]))
    world.advance(t_send + 0.02)
    expected = t_send + s.adapter_latency_s + 4 * FRAME_S + s.controller_delay_s
    assert [kind for _, kind in queued] == ["pose"]
    assert queued[0][0] == pytest.approx(expected, abs=1e-12)


def test_a_lag_spike_delays_the_targets_without_reordering_them() -> None:
    world, link, arm = _world()
    _run(world, arm, 0.1)
    arm.enable()
    _run(world, arm, 0.2)
    queued: list[float] = []
    queue = world.arm.queue

    def recording(t: float, kind, payload) -> None:
        queued.append(t)
        queue(t, kind, payload)

    world.arm.queue = recording  # type: ignore[method-assign]
    link.extra_delay_s = 0.1
    t0 = world.time_s
    arm.command_velocity(np.array([0.01, 0.0, 0.0]))
    link.extra_delay_s = 0.0
    world.advance(t0 + CYCLE_S)
    arm.command_velocity(np.array([0.01, 0.0, 0.0]))  # not before the delayed one
    world.advance(t0 + 0.2)
    assert len(queued) == 2
    s = CONFIG.sim.arm
    spike = t0 + 0.1 + s.adapter_latency_s + 4 * FRAME_S + s.controller_delay_s
    assert queued[0] == pytest.approx(spike, abs=1e-12)
    assert queued[1] == pytest.approx(spike + 4 * FRAME_S, abs=1e-12)  # right behind it


def _drive(
    controller: PiperController, target_m: tuple[float, float, float], percent: int, seconds: float
) -> tuple[list[float], list[float]]:
    """Enable, then one far target (MOVE P at ``percent``): the model's speed and the rate of
    change of its speed per 2 ms substep."""
    model = controller.model
    rx, ry, rz = pp.matrix_to_euler(model.rotation)
    controller.receive(pp.pack_motor_enable(True), 0.0)
    for msg in (
        pp.pack_motion_ctrl_2(pp.MotionCtrl2(pp.CTRL_MODE_CAN, pp.MOVE_P, percent)),
        *pp.pack_end_pose_ctrl(pp.EndPose(*target_m, rx, ry, rz)),
    ):
        controller.receive(msg, 0.01)
    dt, t = 0.002, 0.0
    speeds, accels = [], []
    last = 0.0
    while t < seconds:
        t += dt
        model.step(t, dt)
        speed = math.hypot(*model.velocity)
        speeds.append(speed)
        accels.append(abs(speed - last) / dt)
        last = speed
    return speeds, accels


@pytest.mark.parametrize("percent", [50, 100])
def test_the_arm_keeps_its_own_limits_scaled_by_the_speed_percentage(percent: int) -> None:
    s = CONFIG.sim.arm
    controller = PiperController(s, ArmModel(s), TCP_LIMITS)
    home = s.home_position_m
    target = (home[0] + 0.1, home[1], home[2])
    speeds, accels = _drive(controller, target, percent, 2.0)
    v_max = TCP_LIMITS[0] * percent / 100
    a_max = TCP_LIMITS[1] * percent / 100
    assert max(accels) <= a_max * (1 + 1e-9)
    assert max(accels) > 0.95 * a_max  # the limit is reached, not merely respected
    assert max(speeds) <= v_max * (1 + 1e-9)
    # braking: it stops at the target, it does not run past it
    assert controller.model.position[0] <= target[0] + 1e-6
    assert controller.model.position[0] == pytest.approx(target[0], abs=1e-3)


def test_feedback_comes_at_its_rate_with_its_quantisation_and_latency() -> None:
    """200 Hz poses, each frame's 0.001 mm / 0.001 deg, the capture time being the arrival of
    0x2A2 (sample + controller latency + one frame + the adapter); the driver's velocity is
    the finite difference of those frames."""
    s = dataclasses.replace(CONFIG.sim.arm, feedback_position_noise_m=0.0)
    world, link, arm = _world(dataclasses.replace(CONFIG.sim, arm=s))
    _, received = _record(link)
    home_euler = pp.matrix_to_euler(world.arm.rotation)
    world.advance(0.1)
    arm.enable()
    for k in range(125):  # 1 s of 10 mm/s
        world.advance(0.1 + (k + 1) * CYCLE_S)
        arm.command_velocity(np.array([0.0, 0.01, 0.0]))
    t0 = world.time_s
    poses = arm.stats()["poses"]
    captures: list[float] = []
    for k in range(200):  # 1 s more
        world.advance(t0 + (k + 1) * 0.005)
        state = arm.state()
        assert state is not None
        if not captures or state.capture_time_s != captures[-1]:
            captures.append(state.capture_time_s)
            # quantised to the frame's 1 um, and that far from the true sample at most
            assert np.allclose(state.position_m / 1e-6, np.round(state.position_m / 1e-6))
        arm.command_velocity(np.array([0.0, 0.01, 0.0]))
    assert arm.stats()["poses"] - poses == 200
    periods = np.diff(captures)
    # a pose may wait behind a command's four frames: jitter of a few frame times at most
    assert np.allclose(periods, 1.0 / s.feedback_rate_hz, atol=5 * FRAME_S)
    # the sample's instant: the arrival less the latency, one frame (0x2A2) and the adapter
    first_pose = next(t for t, m in received if m.arbitration_id == pp.ID_END_POSE_1)
    sample = first_pose - s.adapter_latency_s - FRAME_S - s.feedback_latency_s
    on_grid = round(sample * s.feedback_rate_hz) / s.feedback_rate_hz
    assert sample == pytest.approx(on_grid, abs=1e-9)
    # the angles: 0.001 deg on the wire (the first frame: the home orientation)
    _, ry, rz = home_euler
    frame = next(m for t, m in received if m.arbitration_id == pp.ID_END_POSE_3)
    _, ry_wire, rz_wire = pp.unpack_end_pose_feedback_part(frame)
    assert abs(ry_wire - ry) <= pp.RAD_PER_LSB / 2 + 1e-12
    assert abs(rz_wire - rz) <= pp.RAD_PER_LSB / 2 + 1e-12
    assert ry_wire / pp.RAD_PER_LSB == pytest.approx(round(ry_wire / pp.RAD_PER_LSB), abs=1e-6)
    # the driver's velocity (finite difference of the frames), not the model's
    state = arm.state()
    assert state is not None
    assert state.velocity_mps[1] == pytest.approx(0.01, abs=5e-4)
    assert not np.array_equal(state.velocity_mps, np.array(world.arm.velocity))


def test_the_velocity_noise_at_rest_is_the_estimators_of_the_feedback_noise() -> None:
    """The measured velocity of an arm at rest (20 s, the configured 0.05 mm position noise) has
    the per-axis spread velocity_noise_mps derives from the noise, the window and the filter
    (the harness's stillness threshold is a multiple of it). The poses' arrival stamps vary by
    a few frame times, so the finite difference sometimes spans one period more: the spread
    lies between the formula's at m + 1 periods and at m (the bound)."""
    world, _link, arm = _world()
    _run(world, arm, 0.5)
    samples = []
    while world.time_s < 20.5 - 1e-9:
        _run(world, arm, world.time_s + CYCLE_S)
        state = arm.state()
        assert state is not None
        samples.append(state.velocity_mps.copy())
    spread = np.std(np.array(samples), axis=0)
    period = 1.0 / CONFIG.sim.arm.feedback_rate_hz
    noise = CONFIG.sim.arm.feedback_position_noise_m
    bound = velocity_noise_mps(CONFIG.arm, noise, period)
    m = math.ceil(CONFIG.arm.velocity_window_s / period - 1e-9)
    longer = dataclasses.replace(CONFIG.arm, velocity_window_s=(m + 1) * period)
    assert np.all(spread <= bound), (spread, bound)
    assert np.all(spread >= velocity_noise_mps(longer, noise, period)), spread


def test_the_emulator_is_the_same_controller() -> None:
    bus = can.Bus(interface="virtual", channel=f"piper13-emu-{time.monotonic_ns()}")
    try:
        emulator = PiperEmulator(
            CONFIG.sim.arm,
            bus,
            seed=1,
            physics_dt_s=CONFIG.sim.physics_dt_s,
            tcp_limits=TCP_LIMITS,
        )
        assert type(emulator.controller) is PiperController
        emulator.controller.receive(
            pp.pack_motion_ctrl_2(pp.MotionCtrl2(pp.CTRL_MODE_CAN, pp.MOVE_P, 40)), 0.0
        )
        v_max = 0.4 * TCP_LIMITS[0]
        assert emulator.model._vmax == pytest.approx(v_max)
    finally:
        bus.shutdown()


def test_stepped_episodes_are_deterministic() -> None:
    runs = []
    for _ in range(2):
        episode = Episode(CONFIG, load_force(CONFIG), seed=1, index=3)
        frames: list[tuple[int, bytes]] = []
        send = episode.piper.host_send

        def recording(msg: can.Message, send=send, frames=frames) -> None:
            frames.append(_frame_key(msg))
            send(msg)

        episode.piper.host_send = recording  # type: ignore[method-assign]
        result = episode.run(max_time_s=9.0)
        runs.append((frames, tuple(episode.world.arm.position), result.peak_force_n, result.phase))
    assert runs[0] == runs[1]
    assert len(runs[0][0]) > 1000
