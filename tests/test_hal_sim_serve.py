"""``swabd sim-serve`` against the REAL drivers across a process boundary (ptys, loopback HTTP).

One server subprocess for the module (``swabd sim-serve``); every driver connects to
the paths it prints. Behaviour only, generous timeouts (shared, noisy machines).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.camera import OpenCvCamera
from drivers.locator_http import HttpMouthLocator, parse_mouth
from drivers.piper import PiperArm
from drivers.pumps import SerialPumps
from hal_sim.patient import random_patient
from hal_sim.serve import FORCE_COLUMNS, FRAME_COLUMNS, decode_table
from swabd.app import sim_serve
from swabd.app.loopback import post_json, tip_depth
from swabd.app.registry import load
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import ReferenceBuilder
from swabd.sensing.tactile_fcn import extractor_factory

ROOT = Path(__file__).resolve().parents[1]
CONFIG_PATH = ROOT / "config.toml"
SEED = 7
WAIT_S = 8.0  # generous: only reached when something is broken


@pytest.fixture(scope="module")
def config():
    return load(CONFIG_PATH)


def wait_for(predicate: Callable[[], object], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return bool(predicate())


def start_process(*extra: str) -> tuple[subprocess.Popen, dict]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "swabd", "sim-serve", "--config", str(CONFIG_PATH), *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    paths_line = proc.stdout.readline()
    ready = proc.stdout.readline()
    if ready.strip() != "ready":
        proc.kill()
        _, err = proc.communicate(timeout=5)
        pytest.fail(f"swabd sim-serve did not start: {paths_line!r} {ready!r} {err}")
    return proc, json.loads(paths_line)


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> int:
    proc.send_signal(sig)
    try:
        return proc.wait(timeout=5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[dict]:
    paths_file = tmp_path_factory.mktemp("serve") / "paths.json"
    proc, paths = start_process("--seed", str(SEED), "--paths-file", str(paths_file))
    try:
        assert json.loads(paths_file.read_text()) == paths
        yield paths
    finally:
        assert stop_process(proc) == 0


def get_json(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=2.0) as reply:
        return json.loads(reply.read())


def test_paths_name_every_device(server) -> None:
    assert server["arm_interface"] == "slcan"
    assert server["pumps_port"].startswith("/dev/pts/")
    assert server["arm_channel"].startswith("/dev/pts/")
    assert os.path.exists(server["pumps_port"]) and os.path.exists(server["arm_channel"])
    for key in ("camera_source", "locator_url", "truth_url"):
        assert server[key].startswith("http://127.0.0.1:"), key
    # the world's clock runs: its thread takes its first step world_step_s after "ready"
    # (read at once, /truth could still say 0.0: a race CI hit once in four runs)
    assert wait_for(lambda: get_json(server["truth_url"])["time_s"] > 0.0)
    assert get_json(server["truth_url"])["world_error"] == ""


def test_grip_reaches_setpoint_and_the_blob_appears_in_the_stream(server, config) -> None:
    cam_settings = dataclasses.replace(config.camera, source=server["camera_source"])
    tactile = dataclasses.replace(config.tactile, reference_frames=10)
    seq = config.sequencer
    with (
        OpenCvCamera(cam_settings) as camera,
        SerialPumps(config.pumps, server["pumps_port"]) as pumps,
    ):
        # camera: frames of the configured size at roughly the configured rate
        assert wait_for(lambda: camera.latest() is not None and camera.latest().sequence >= 30)
        frame = camera.latest()
        assert frame.image.shape == (cam_settings.height_px, cam_settings.width_px, 3)
        first, t_first = camera.latest().sequence, time.monotonic()
        time.sleep(1.0)
        rate = (camera.latest().sequence - first) / (time.monotonic() - t_first)
        assert 0.5 * cam_settings.fps < rate < 1.5 * cam_settings.fps, rate
        # bare-film reference before gripping (the world has no blob: pumps at 0)
        builder = ReferenceBuilder(tactile)
        fed = [-1]
        assert wait_for(lambda: _feed(builder, camera, fed)), builder.last_reason
        # the configured extractor, for the configured renderer's frames
        extractor = extractor_factory(tactile)(builder.result({"source": "swabd sim-serve"}))
        assert extractor.extract(camera.latest()).status is not ContactStatus.CONTACT
        # pumps: telemetry, then grip at 19 kPa with the film vacuum
        assert pumps.wait_ready(WAIT_S) == ""
        assert wait_for(lambda: pumps.state() is not None)
        pumps.activate()
        pumps.set_pressures(seq.gripper_kpa, seq.sensor_vacuum_kpa)
        tol = seq.pressure_tolerance_kpa
        assert wait_for(
            lambda: (
                abs(pumps.state().gripper_kpa - seq.gripper_kpa) < tol
                and abs(pumps.state().sensor_kpa - seq.sensor_vacuum_kpa) < tol
            )
        ), pumps.state()
        # the world's true pressure is the one the MCU reports (telemetry = truth + noise)
        assert wait_for(
            lambda: abs(get_json(server["truth_url"])["gripper_kpa"] - seq.gripper_kpa) < tol
        )
        truth = get_json(server["truth_url"])
        assert truth["swab_seated"] and truth["blob"] is not None
        # the rendered blob is found against the bare reference
        found: list = []

        def contact() -> bool:
            m = extractor.extract(camera.latest())
            found.append(m)
            return m.status is ContactStatus.CONTACT

        assert wait_for(contact), found[-1]
        bx, by, br = get_json(server["truth_url"])["blob"]
        m = found[-1]
        assert math.hypot(m.x_px - bx, m.y_px - by) < 3.0 and abs(m.r_px - br) < 3.0
        pumps.vent()
        assert wait_for(lambda: pumps.state().gripper_kpa < 2.0)


def _feed(builder: ReferenceBuilder, camera: OpenCvCamera, last: list[int]) -> bool:
    """Add the camera's newest frame to ``builder`` if it is new; True once complete."""
    frame = camera.latest()
    if frame is not None and frame.sequence != last[0]:
        last[0] = frame.sequence
        builder.add(frame)
    return builder.complete


def test_arm_feedback_and_command_pose_move_the_worlds_arm(server, config) -> None:
    settings = dataclasses.replace(config.arm, interface="slcan", channel=server["arm_channel"])
    arm = PiperArm(settings)
    try:
        arm.open()
        assert arm.wait_ready(WAIT_S) == "", "no arm feedback"
        arm.activate()
        home = np.array(get_json(server["truth_url"])["tcp_position_world_m"])
        assert arm.state().position_m == pytest.approx(home, abs=1e-3)
        arm.enable()
        assert wait_for(lambda: arm.state().enabled)
        start = arm.state()
        target = start.position_m + np.array([-0.01, 0.0, 0.005])  # away from the patient

        def stream() -> bool:
            arm.command_pose(target, start.rotvec_rad)
            time.sleep(0.008)
            return bool(np.linalg.norm(arm.state().position_m - target) < 1e-3)

        assert wait_for(stream), arm.state()
        world = np.array(get_json(server["truth_url"])["tcp_position_world_m"])
        assert world == pytest.approx(target, abs=1.5e-3)  # the world's arm moved
        arm.stop()
    finally:
        arm.close()


def test_mouth_endpoint_and_http_locator_report_the_patients_mouth(server, config) -> None:
    truth = get_json(server["truth_url"])["mouth_true"]
    served = parse_mouth(get_json(server["locator_url"]))
    with HttpMouthLocator(server["locator_url"], config.locator) as locator:
        assert locator.wait_ready(WAIT_S) == ""
        t = time.monotonic()
        pose = locator.locate(t)
        assert pose is not None and t - pose.capture_time_s < WAIT_S
        assert pose.point_m == pytest.approx(served[0]) and pose.axis == pytest.approx(served[1])
        # the served detection is the truth plus a detector-sized error (2 mm / 2 deg std)
        assert np.linalg.norm(pose.point_m - np.array(truth["point_m"])) < 0.015
        assert math.degrees(math.acos(min(1.0, float(pose.axis @ truth["axis"])))) < 10.0
        # while LOCATE keeps asking, the detection stays fresh (the sequencer's max age)
        time.sleep(0.6)
        locator.locate(time.monotonic())
        assert wait_for(
            lambda: (
                time.monotonic() - locator.locate(time.monotonic()).capture_time_s
                < config.sequencer.locate_max_age_s
            )
        )
    assert server["mouth"]["point_m"] == pytest.approx(list(served[0]))


def test_http_locator_never_blocks_and_reports_an_unreachable_url(config) -> None:
    settings = dataclasses.replace(config.locator, request_timeout_s=0.5)
    with HttpMouthLocator("http://127.0.0.1:9/mouth", settings) as locator:
        t = time.monotonic()
        assert locator.locate(t) is None
        # at once, not after the 0.5 s connect timeout (room for this VM's ~140 ms stalls)
        assert time.monotonic() - t < 0.4
        assert locator.wait_ready(WAIT_S) != ""
        assert locator.link_fault().startswith("locator: ")


def test_in_process_api_shares_the_worlds_pump_model(config) -> None:
    handle = sim_serve.start(config.sim, config.position, 3, 1.0, config.arm)
    try:
        with SerialPumps(config.pumps, handle.paths["pumps_port"]) as pumps:
            assert pumps.wait_ready(WAIT_S) == ""
            pumps.activate()
            pumps.set_pressures(12.0, -3.0)
            assert wait_for(lambda: handle.world.pumps.gripper_kpa > 10.0)
            assert handle.world.pumps.gripper_setpoint_kpa == pytest.approx(12.0)
            with handle.lock:
                assert handle.world.swab_seated  # the world's physics sees the MCU's pressure
            assert handle.truth()["mcu"]["acks"] >= 1
    finally:
        handle.stop()
        handle.stop()  # idempotent


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_the_server_cleanly(sig) -> None:
    proc, _ = start_process("--seed", "1")
    t = time.monotonic()
    assert stop_process(proc, sig) == 0
    assert time.monotonic() - t < 5.0
    assert proc.stderr is not None and "Traceback" not in proc.stderr.read()


def test_trace_is_on_the_monotonic_clock_of_this_machine(server) -> None:
    """``/trace``: the world's force rows, joinable with another process's monotonic times."""
    assert wait_for(lambda: get_json(server["trace_url"])["force"]["rows"] >= 10)
    trace = get_json(server["trace_url"])
    assert trace["episode"] == 0 and trace["seed"] == SEED
    force, frames = decode_table(trace["force"]), decode_table(trace["frames"])
    assert tuple(force) == FORCE_COLUMNS and tuple(frames) == FRAME_COLUMNS
    assert trace["force"]["written"] >= trace["force"]["rows"] >= 10
    world = force["world_time_s"]
    assert np.all(np.diff(world) > 0.0)
    state_s = trace["t0_monotonic_s"] + world / trace["real_time_factor"]
    now = time.monotonic()
    assert state_s[-1] <= now and now - state_s[-1] < WAIT_S
    # each row was computed at (or, while catching up, after) the instant it is for
    assert np.all(force["wall_monotonic_s"] >= state_s - 1e-6)
    assert np.all(force["force_n"] >= 0.0)


def test_new_episode_seats_the_next_patient_and_keeps_the_hardware(config) -> None:
    handle = sim_serve.start(config.sim, config.position, 3, 1.0, config.arm)
    try:
        url = handle.paths["episode_url"]
        with SerialPumps(config.pumps, handle.paths["pumps_port"]) as pumps:
            assert pumps.wait_ready(WAIT_S) == ""
            pumps.activate()
            pumps.set_pressures(12.0, -3.0)
            assert wait_for(lambda: handle.world.pumps.gripper_kpa > 10.0)
            old_pumps, old_mouth = handle.world.pumps, get_json(handle.paths["locator_url"])
            assert not post_json(url, {"index": "two"})["ok"]  # bad input: refused, one line
            reply = post_json(url, {})
            assert reply["ok"] and reply["episode"] == 1, reply
            # the patient of `swabd sim --seed 3` episode 1
            assert handle.world.patient == random_patient(config.sim, np.random.default_rng([3, 1]))
            assert get_json(handle.paths["locator_url"]) == reply["mouth"] != old_mouth
            truth = get_json(handle.paths["truth_url"])
            assert truth["episode"] == 1 and truth["time_s"] < 1.0  # its clock restarted
            assert truth["tcp_position_world_m"] == pytest.approx(config.sim.arm.home_position_m)
            assert not truth["arm_enabled"]  # re-homed, motors off until the host enables it
            assert handle.world.pumps is old_pumps and handle.piper.model is handle.world.arm
            assert truth["gripper_kpa"] > 5.0  # the pump circuits carried over
            pumps.set_pressures(14.0, -3.0)  # and the MCU still drives them
            assert wait_for(lambda: handle.world.pumps.gripper_setpoint_kpa == 14.0)
            assert wait_for(lambda: get_json(handle.paths["trace_url"])["force"]["rows"] > 5)
            trace = get_json(handle.paths["trace_url"])
            assert trace["episode"] == 1
            assert decode_table(trace["force"])["world_time_s"][0] < 0.5  # only this episode
            # never around a swab in the mouth: put the tip 10 mm beyond the new lips
            with handle.lock:
                w = handle.world
                mouth = w.mouth_pose_world()
                tip_from_tcp = w.tip_position_world_m - np.array(w.arm.position)
                inside = np.asarray(mouth.position_m) + 0.01 * np.asarray(mouth.insertion_axis)
                w.arm.position = list(inside - tip_from_tcp)
            assert wait_for(lambda: tip_depth(get_json(handle.paths["truth_url"])) > 0.005)
            refused = post_json(url, {"index": 5})
            assert not refused["ok"] and refused["swab_in_mouth"] is True, refused
            assert "in the mouth" in refused["error"], refused
            assert get_json(handle.paths["truth_url"])["episode"] == 1
            # ... unless the patient has withdrawn from it (the soak, after a stop in place)
            evacuated = post_json(url, {"index": 5, "evacuate": True})
            assert evacuated["ok"] and evacuated["episode"] == 5, evacuated
            assert tip_depth(get_json(handle.paths["truth_url"])) < 0.0
    finally:
        handle.stop()
