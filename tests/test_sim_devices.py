"""hal_sim devices: the simulated arm, pumps and camera behave like the hardware they stand for."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hal_sim.devices import SimCamera, make_devices
from hal_sim.patient import nominal_patient
from hal_sim.renderer import BlobTruth
from hal_sim.settings import SimSettings
from hal_sim.world import SimWorld
from swabd.core.config import parse_section
from swabd.core.hal import Arm, Camera, Lifecycle, LifecycleError, Pumps
from swabd.core.transforms import matrix_to_rotvec, rotvec_to_matrix

CONFIG = Path(__file__).resolve().parents[1] / "config.toml"
CYCLE_S = 0.008


@pytest.fixture(scope="module")
def settings() -> SimSettings:
    raw = tomllib.loads(CONFIG.read_text(encoding="utf-8"))
    return parse_section(SimSettings, raw["sim"], "sim")


def episode(settings: SimSettings, seed: int = 1):
    """A world and its devices, opened and activated as the cycle gets them."""
    world = SimWorld(settings, nominal_patient(settings), np.random.default_rng(seed))
    devices = make_devices(world, np.random.default_rng(seed + 100))
    for device in (devices.arm, devices.pumps, devices.camera):
        device.open()
        device.activate()
    return world, devices


def run_cycles(world: SimWorld, n: int, each=None) -> None:
    for _ in range(n):
        world.advance(world.time_s + CYCLE_S)
        if each is not None:
            each()


def test_devices_implement_the_hal_protocols(settings) -> None:
    _, d = episode(settings)
    arm: Arm = d.arm
    pumps: Pumps = d.pumps
    camera: Camera = d.camera
    assert arm.state() is None and pumps.state() is None and camera.latest() is None
    assert camera.negotiated() == {
        "source": "hal_sim",
        "width_px": settings.renderer.image_width_px,
        "height_px": settings.renderer.image_height_px,
    }


def test_commands_only_while_active_and_nothing_to_wait_for(settings) -> None:
    world = SimWorld(settings, nominal_patient(settings), np.random.default_rng(1))
    d = make_devices(world, np.random.default_rng(101))
    assert d.arm.link_fault() == "arm: not opened yet"
    with pytest.raises(LifecycleError):
        d.arm.enable()
    d.arm.open()
    d.pumps.open()
    assert d.arm.wait_ready(0.0) == "" and d.arm.link_fault() == ""
    with pytest.raises(LifecycleError, match="pumps: command while inactive"):
        d.pumps.set_pressures(10.0, -2.0)
    d.pumps.activate()
    d.pumps.set_pressures(10.0, -2.0)
    d.pumps.deactivate()
    with pytest.raises(LifecycleError):
        d.pumps.reset_fault()
    d.pumps.close()
    d.pumps.close()  # idempotent
    assert d.pumps.lifecycle is Lifecycle.FINALIZED and d.pumps.link_fault() == "pumps: closed"
    run_cycles(world, 10)
    assert world.pumps.gripper_setpoint_kpa == 10.0  # the one setpoint sent while active


def test_rotvec_round_trip() -> None:
    rng = np.random.default_rng(0)
    for rv in [*rng.normal(size=(20, 3)), np.array((math.pi, 0, 0)), np.zeros(3)]:
        r = rotvec_to_matrix(rv)
        np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(r)), r, atol=1e-9)


# --- arm ---------------------------------------------------------------------------------
def test_disabled_arm_does_not_move(settings) -> None:
    world, d = episode(settings)
    start = world.tcp_position_world_m
    run_cycles(world, 100, lambda: d.arm.command_velocity(np.array((0.05, 0.0, 0.0))))
    np.testing.assert_array_equal(world.tcp_position_world_m, start)
    assert not d.arm.state().enabled


def test_arm_follows_velocity_with_delay_and_first_order_lag(settings) -> None:
    a = settings.arm
    world, d = episode(settings)
    d.arm.enable()
    run_cycles(world, 10)
    target = np.array((0.0, 0.01, 0.0))  # small: below the acceleration limit's reach
    speeds: list[tuple[float, float]] = []
    t_cmd = world.time_s

    def cycle() -> None:
        d.arm.command_velocity(target)
        speeds.append((world.time_s - t_cmd, world.arm.velocity[1]))

    d.arm.command_velocity(target)
    run_cycles(world, 40, cycle)
    t, v = np.array(speeds).T
    assert np.all(v[t < a.command_delay_s - 1e-9] == 0.0)  # transport delay
    # one time constant after the delay: 1 - 1/e of the command (substep discretisation)
    v_tau = np.interp(a.command_delay_s + a.velocity_time_constant_s, t, v)
    assert v_tau == pytest.approx(0.01 * (1 - math.exp(-1)), rel=0.1)
    assert v[-1] == pytest.approx(0.01, rel=1e-3)
    assert np.all(np.diff(v) >= -1e-12)  # no overshoot


def test_arm_respects_speed_and_acceleration_limits(settings) -> None:
    a = settings.arm
    world, d = episode(settings)
    d.arm.enable()
    run_cycles(world, 5)
    velocities = []

    def cycle() -> None:
        d.arm.command_velocity(np.array((0.0, 0.0, 5.0)))
        velocities.append(list(world.arm.velocity))

    run_cycles(world, 50, cycle)
    v = np.array(velocities)
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() <= a.max_speed_mps + 1e-12
    assert speed.max() == pytest.approx(a.max_speed_mps, rel=1e-3)
    assert np.abs(np.diff(speed)).max() <= a.max_accel_mps2 * CYCLE_S + 1e-12


def test_arm_stays_in_its_workspace(settings) -> None:
    a = settings.arm
    world, d = episode(settings)
    d.arm.enable()
    run_cycles(world, 500, lambda: d.arm.command_velocity(np.array((0.2, -0.2, 0.2))))
    p = world.tcp_position_world_m
    assert p[0] == pytest.approx(a.workspace_max_m[0])
    assert p[1] == pytest.approx(a.workspace_min_m[1])
    assert p[2] == pytest.approx(a.workspace_max_m[2])
    assert np.all(p >= np.array(a.workspace_min_m)) and np.all(p <= np.array(a.workspace_max_m))


def test_arm_stops_on_stop_and_when_commands_stop_streaming(settings) -> None:
    world, d = episode(settings)
    d.arm.enable()
    run_cycles(world, 50, lambda: d.arm.command_velocity(np.array((0.05, 0.0, 0.0))))
    d.arm.stop()
    run_cycles(world, 50)
    assert np.linalg.norm(world.arm.velocity) < 1e-6
    run_cycles(world, 50, lambda: d.arm.command_velocity(np.array((0.05, 0.0, 0.0))))
    run_cycles(world, 50)  # no more commands: the arm's watchdog expires them
    assert np.linalg.norm(world.arm.velocity) < 1e-6


def test_arm_pose_command_reaches_position_and_orientation(settings) -> None:
    world, d = episode(settings)
    d.arm.enable()
    target = np.array((0.30, 0.05, 0.28))
    home = rotvec_to_matrix(np.array(settings.arm.home_rotvec_rad))
    tilt = rotvec_to_matrix(np.array((0.0, 0.0, 0.2))) @ home
    rv = matrix_to_rotvec(tilt)
    run_cycles(world, 250, lambda: d.arm.command_pose(target, rv))
    state = d.arm.state()
    np.testing.assert_allclose(state.position_m, target, atol=5e-4)
    np.testing.assert_allclose(rotvec_to_matrix(state.rotvec_rad), tilt, atol=1e-6)
    # the swab tip follows the tool orientation
    tip = world.tip_position_world_m
    np.testing.assert_allclose(
        tip, world.tcp_position_world_m + tilt[:, 2] * world.swab.b_m, atol=1e-9
    )


def test_arm_feedback_rate_noise_and_timestamps(settings) -> None:
    a = settings.arm
    world, d = episode(settings)
    states = []
    run_cycles(world, 250, lambda: states.append(d.arm.state()))
    states = [s for s in states if s is not None]
    times = np.array(sorted({s.capture_time_s for s in states}))
    # samples on the arm's own 200 Hz grid (the 125 Hz reader sees every 1st or 2nd)
    ticks = times * a.feedback_rate_hz
    np.testing.assert_allclose(ticks, np.round(ticks), atol=1e-6)
    assert set(np.round(np.diff(ticks)).astype(int)) <= {1, 2}
    for s in states[::25]:
        assert s.capture_time_s <= world.time_s
    pos = np.array([s.position_m for s in {id(s): s for s in states}.values()])
    noise = pos.std(axis=0)
    assert np.all(noise > 0.5 * a.feedback_position_noise_m)
    assert np.all(noise < 1.5 * a.feedback_position_noise_m)
    assert isinstance(states[-1].velocity_mps, np.ndarray) and states[-1].velocity_mps.shape == (3,)


# --- pumps -------------------------------------------------------------------------------
def test_pumps_reach_setpoints_with_their_time_constants(settings) -> None:
    p = settings.pumps
    world, d = episode(settings)
    d.pumps.set_pressures(19.0, -5.0)
    t_set = world.time_s + p.command_delay_s
    samples = []
    run_cycles(world, 500, lambda: samples.append(d.pumps.state()))
    samples = [s for s in samples if s is not None]
    t = np.array([s.capture_time_s for s in samples]) - t_set
    g = np.array([s.gripper_kpa for s in samples])
    v = np.array([s.sensor_kpa for s in samples])
    noise = 3 * p.noise_kpa
    assert np.interp(p.gripper_time_constant_s, t, g) == pytest.approx(
        19.0 * (1 - math.exp(-1)), abs=noise + 0.3
    )
    assert np.interp(p.sensor_time_constant_s, t, v) == pytest.approx(
        -5.0 * (1 - math.exp(-1)), abs=noise + 0.1
    )
    assert g[-1] == pytest.approx(19.0, abs=noise) and v[-1] == pytest.approx(-5.0, abs=noise)
    times = np.unique(t)
    np.testing.assert_allclose(np.diff(times), 1.0 / p.telemetry_rate_hz, atol=1e-9)


def test_pump_firmware_ceiling_holds(settings) -> None:
    p = settings.pumps
    world, d = episode(settings)
    d.pumps.set_pressures(100.0, -80.0)
    run_cycles(world, 1000)
    assert world.pumps.gripper_kpa <= p.gripper_ceiling_kpa + 1e-9
    assert world.pumps.gripper_kpa == pytest.approx(p.gripper_ceiling_kpa, abs=0.01)
    assert world.pumps.sensor_kpa >= p.sensor_vacuum_limit_kpa - 1e-9
    d.pumps.set_pressures(-10.0, 5.0)  # nonsense the other way: vented, never inverted
    run_cycles(world, 1000)
    assert 0.0 <= world.pumps.gripper_kpa < 0.01
    assert -0.01 < world.pumps.sensor_kpa <= 0.0


# --- camera ------------------------------------------------------------------------------
def camera_log(settings: SimSettings, cycle_s: float, duration_s: float, seed: int = 1):
    world, d = episode(settings, seed)
    d.pumps.set_pressures(19.0, -5.0)
    frames = {}
    while world.time_s < duration_s:
        world.advance(world.time_s + cycle_s)
        f = d.camera.latest()
        if f is not None:
            frames[f.sequence] = f
            assert f.capture_time_s <= world.time_s
    return frames, d.camera


def _ideal_camera(settings: SimSettings) -> SimSettings:
    """No spread, no late and no lost frames: the capture instants alone."""
    camera = dataclasses.replace(
        settings.camera, latency_jitter_s=0.0, late_fraction=0.0, drop_fraction=0.0
    )
    return dataclasses.replace(settings, camera=camera)


def test_camera_frames_at_its_fps_independent_of_the_cycle(settings) -> None:
    settings = _ideal_camera(settings)
    fps = settings.camera.fps
    fast, _ = camera_log(settings, 0.008, 2.0)
    seqs = sorted(fast)
    assert seqs == list(range(seqs[0], seqs[-1] + 1))  # 125 Hz loop > 60 fps: every frame seen
    times = np.array([fast[s].capture_time_s for s in seqs])
    mean_period = (times[-1] - times[0]) / (len(times) - 1)
    assert mean_period == pytest.approx(1.0 / fps, rel=1e-3)
    assert np.all(np.diff(times) > 0)
    assert len(seqs) == pytest.approx(2.0 * fps, abs=2)
    slow, camera = camera_log(settings, 0.05, 2.0)  # a 20 Hz reader skips frames
    assert np.all(np.diff(sorted(slow)) >= 2)
    for s in set(slow) & set(fast):  # same instants whatever the reader's rate
        assert slow[s].capture_time_s == fast[s].capture_time_s
    assert camera.rendered_count == len(slow)  # skipped frames were never rendered


def _frames_seen(settings: SimSettings, **camera: float) -> tuple[SimWorld, dict]:
    """(world, {sequence: (capture time, arrival)}) of 20 s read at 125 Hz."""
    settings = dataclasses.replace(settings, camera=dataclasses.replace(settings.camera, **camera))
    world = SimWorld(settings, nominal_patient(settings), np.random.default_rng(5))
    seen: dict[int, tuple[float, float]] = {}
    for k in range(1, 2501):
        world.advance(k * CYCLE_S)
        newest = world.newest_capture()
        if newest is not None:
            seq, tc, _truth, arrival = newest
            assert arrival <= world.time_s + 1e-12  # available only once it has arrived
            seen[seq] = (tc, arrival)
    return world, seen


def test_the_camera_loses_delays_and_stamps_frames_on_arrival(settings) -> None:
    """A UVC camera's timing ([sim.camera]): latency with a half-normal spread, late frames a
    period later, lost frames, in order, and the driver's stamp is the arrival."""
    timing = {"capture_latency_s": 0.035, "latency_jitter_s": 0.005}
    _, lossy = _frames_seen(settings, **timing, late_fraction=0.0, drop_fraction=0.1)
    seqs = sorted(lossy)
    missing = (seqs[-1] - seqs[0] + 1 - len(seqs)) / (seqs[-1] - seqs[0] + 1)
    assert 0.06 < missing < 0.14  # one in ten lost; the 125 Hz reader sees all the others
    world, late = _frames_seen(settings, **timing, late_fraction=0.2, drop_fraction=0.0)
    seqs = sorted(late)
    arrivals = np.array([late[q][1] for q in seqs])
    assert np.all(np.diff(arrivals) >= 0.0)  # in order: a frame never overtakes the one before
    latency = np.array([late[q][1] - late[q][0] for q in seqs])
    assert latency.min() >= 0.035 - 1e-12
    period = 1.0 / settings.camera.fps
    # a late frame is a period later (the spread reaches a period only at 3.3 sigma); most
    # arrive with the next frame and the reader, taking the newest, skips them: ~8 % are seen
    assert 0.04 < np.mean(latency >= 0.035 + period) < 0.15
    on_time = np.array([v[1] - v[0] for v in lossy.values()])
    assert np.mean(on_time >= 0.035 + period) < 0.005
    d = make_devices(world, np.random.default_rng(6))
    for device in (d.camera, d.arm, d.pumps):
        device.open()
        device.activate()
    world.advance(world.time_s + 0.05)
    frame = d.camera.latest()
    assert frame is not None
    assert frame.capture_time_s == world.newest_capture()[3]  # the driver's stamp: arrival


def test_camera_renders_lazily_and_once_per_frame(settings) -> None:
    # the grey model: its blob is a darkening this test reads directly
    settings = dataclasses.replace(
        settings, renderer=dataclasses.replace(settings.renderer, model="grey")
    )
    world, d = episode(settings)
    d.pumps.set_pressures(19.0, -5.0)
    camera: SimCamera = d.camera
    run_cycles(world, 400)  # nobody asks: nothing rendered
    assert camera.rendered_count == 0
    first = camera.latest()
    again = camera.latest()
    assert first is again and camera.rendered_count == 1
    truth = camera.latest_truth()
    assert isinstance(truth, BlobTruth)
    assert first.image.shape == (480, 640, 3) and first.image.dtype == np.uint8
    # the truth is what was drawn: the pixel at its centre is darker than the film around
    grey = first.image.mean(axis=2)
    cx, cy = round(truth.x_px), round(truth.y_px)
    ring = grey[cy, cx + round(truth.r_px) + 8]
    assert grey[cy, cx] < 0.85 * ring
