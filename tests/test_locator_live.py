"""LOCATE live: the RealSense driver on the SDK's software_device, the locator process over its
Unix socket, and the daemon's client of it (stale, missing, malformed).

The camera is pyrealsense2's own ``software_device`` fed with frames of the simulated face
(hal_sim.realsense_sim), so the driver's code path (sensors, syncer, align, frame API, depth
units, intrinsics from the device, timestamps) is the SDK's, not a fake's. No hardware."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.locator_unix import UnixMouthLocator, parse_message
from drivers.realsense import RealSenseCamera, to_monotonic
from swabd.app.registry import Config, load
from swabd.control.sequencer import Phase, Sequencer
from swabd.core.errors import DataError
from swabd.core.hal import MouthPose
from swabd.sensing.position.detect import CameraExtrinsics, FrameDetection

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (swabd[realsense]) not installed")
from hal_sim.face import FaceRenderer, random_scene  # noqa: E402
from hal_sim.realsense_sim import DEPTH_UNITS_M, SimFaceFeed  # noqa: E402
from swabd.evaluation.sim_locate import GivenLandmarkDetection, SdkRgbdDetection  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: waiting bounds, s (not pass/fail thresholds: a slow machine only waits longer)
WAIT_S = 30.0


@pytest.fixture(scope="module")
def config() -> Config:
    return load(ROOT / "config.toml")


def _feed(config: Config, seed: int = 3) -> SimFaceFeed:
    p = config.position
    return SimFaceFeed(config.sim, p.camera_intrinsics_px, p.camera_image_size_px, seed)


def _truth_world(config: Config, feed: SimFaceFeed) -> tuple[np.ndarray, np.ndarray]:
    e = CameraExtrinsics.from_settings(config.position)
    truth = feed.truth
    return e.rotation @ truth.lips_centre_m + e.position_m, e.rotation @ truth.insertion_axis


# --- the driver on the SDK's software device ---------------------------------------------------


def test_realsense_driver_delivers_the_injected_frames_aligned(config: Config) -> None:
    feed = _feed(config)
    p = config.position
    camera = RealSenseCamera(config.realsense, p.camera_image_size_px, device=feed.camera.device)
    with camera:
        assert camera.intrinsics_px == pytest.approx(p.camera_intrinsics_px)  # from the device
        feed.start()  # a stream at [sim.face] fps_hz: the syncer pairs frames of a stream
        try:
            checked = []
            end = time.monotonic() + WAIT_S
            while len(checked) < 5 and time.monotonic() < end:
                frame = camera.wait_frame(1.0)
                pushed = None if frame is None else feed.rendered(frame.frame_number)
                if frame is not None and pushed is not None:
                    checked.append((frame, *pushed))
        finally:
            feed.stop()
    assert len(checked) == 5, "framesets did not come through the SDK"
    numbers = [frame.frame_number for frame, _, _ in checked]
    assert numbers == sorted(set(numbers))
    for frame, rendered, pushed_s in checked:
        assert frame.rgb.shape == (p.camera_image_size_px[1], p.camera_image_size_px[0], 3)
        assert np.array_equal(frame.rgb, rendered.rgb)
        # rs.align re-projects each depth pixel's corners into the colour image: with the
        # same intrinsics and identity extrinsics nearly every pixel maps onto itself, but
        # its rounding leaves pinholes (~2 %) and moves depth edges by a pixel; elsewhere
        # the value is the rendered depth to half a z16 unit (0.1 mm)
        valid, got = rendered.depth_m > 0, frame.depth_m > 0
        assert int((got & ~valid).sum()) <= 1e-4 * valid.size  # nothing made up
        assert float((valid & got).sum() / valid.sum()) >= 0.97
        both = valid & got
        err = np.abs(frame.depth_m[both] - rendered.depth_m[both])
        assert float(np.mean(err <= DEPTH_UNITS_M / 2 + 1e-6)) >= 0.99
        # the global_time stamp moved onto the monotonic clock: the push's time, up to the
        # resolution of reading two clocks one after the other
        assert frame.capture_time_s == pytest.approx(pushed_s, abs=2e-3)
    assert camera.stats()["framesets"] >= 5


def test_a_recording_played_back_by_the_sdk_reads_like_the_camera(
    config: Config, tmp_path: Path
) -> None:
    """Frames recorded with the SDK's recorder (librealsense 2.59 writes ROS 2 bags, .db3)
    from the software device through the driver, then played back by the SDK through it."""
    feed = _feed(config)
    p = config.position
    bag = str(tmp_path / "face.db3")
    recorder = rs.recorder(bag, feed.camera.device)
    camera = RealSenseCamera(config.realsense, p.camera_image_size_px, device=recorder)
    recorded: dict[int, np.ndarray] = {}
    with camera:
        feed.start()
        try:
            end = time.monotonic() + WAIT_S
            while len(recorded) < 8 and time.monotonic() < end:
                frame = camera.wait_frame(1.0)
                if frame is not None:
                    recorded[frame.frame_number] = frame.rgb
        finally:
            feed.stop()
    del recorder, camera  # the recorder finishes the file when released
    settings = dataclasses.replace(config.realsense, playback_file=bag)  # as configured
    camera = RealSenseCamera(settings, p.camera_image_size_px)
    played: dict[int, np.ndarray] = {}
    with camera:
        assert camera.intrinsics_px == pytest.approx(p.camera_intrinsics_px)
        while (frame := camera.wait_frame(2.0)) is not None:
            played[frame.frame_number] = frame.rgb
    common = sorted(set(recorded) & set(played))
    assert len(common) >= 5, (sorted(recorded), sorted(played))
    for number in common:
        assert np.array_equal(played[number], recorded[number])


def test_a_hardware_clock_stamp_is_the_reception_time() -> None:
    assert to_monotonic(rs, 12345.0, rs.timestamp_domain.hardware_clock, 50.0, 1e9) == 50.0
    # a wall-clock stamp 20 ms old
    got = to_monotonic(rs, 1e12 - 20.0, rs.timestamp_domain.global_time, 50.0, 1e9)
    assert got == pytest.approx(49.98)
    # a stamp "from the future" is clipped to the reception
    assert to_monotonic(rs, 2e12, rs.timestamp_domain.system_time, 50.0, 1e9) == 50.0


def test_a_size_the_device_does_not_offer_is_one_line(config: Config) -> None:
    feed = _feed(config)
    camera = RealSenseCamera(config.realsense, (1280, 720), device=feed.camera.device)
    with pytest.raises(RuntimeError, match=r"^realsense: no stream.depth stream 1280x720@30"):
        camera.open()


# --- the locator process end to end ------------------------------------------------------------


@pytest.fixture
def locator_process(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], str]]:
    path = str(tmp_path / "locator.sock")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swabd",
            "locator",
            "--config",
            str(ROOT / "config.toml"),
            "--sim",
            "--seed",
            "3",
            "--socket",
            path,
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        yield proc, path
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


def test_the_locator_process_serves_the_simulated_mouth_over_its_socket(
    config: Config, locator_process: tuple[subprocess.Popen[str], str]
) -> None:
    proc, path = locator_process
    locator = UnixMouthLocator(path, config.locator)
    locator.open()
    try:
        end = time.monotonic() + WAIT_S
        pose = None
        while pose is None and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.05)
            pose = locator.locate(time.monotonic())
        assert pose is not None, f"no detection: {locator.link_fault()} / {locator.status()}"
        assert locator.link_fault() == ""
        age_s = time.monotonic() - pose.capture_time_s
        assert age_s >= 0.0  # its capture time is on this host's monotonic clock
        point, axis = _truth_world(config, _feed(config))
        error_mm = float(np.linalg.norm(pose.point_m - point)) * 1e3
        angle_deg = math.degrees(math.acos(min(1.0, float(pose.axis @ axis))))
        # the lip-plane detector's error on a rendered face (docs/position.md: a few mm, deg)
        assert error_mm < 5.0, error_mm
        assert angle_deg < 10.0, angle_deg
        # the sequencer's own checks accept it as a LOCATE target
        seq = Sequencer(config.sequencer, lambda axis, f: 0.0)
        assert seq._mouth_refusal(pose) == ""
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=WAIT_S)
        assert proc.returncode == 0, err
        assert "detection yes" in out
        end = time.monotonic() + WAIT_S
        while locator.link_fault() == "" and time.monotonic() < end:
            time.sleep(0.02)
        fault = locator.link_fault()
        assert fault.startswith(f"locator: {path}: the locator process closed the socket") or (
            fault.startswith(f"locator: cannot connect to {path}")
        ), fault
        assert not Path(path).exists()  # the process removed its socket
    finally:
        locator.close()


# --- the daemon's client: missing, silent, stale, malformed ------------------------------------


def test_a_missing_locator_is_one_line_and_no_detection(config: Config, tmp_path: Path) -> None:
    path = str(tmp_path / "none.sock")
    with UnixMouthLocator(path, config.locator) as locator:
        reason = locator.wait_ready(WAIT_S)
        assert reason == (
            f"locator: cannot connect to {path}: No such file or directory "
            "(is swabd-locator.service running?)"
        )
        assert locator.locate(0.0) is None


class FakeLocator:
    """A locator process that sends what a test tells it (one client)."""

    def __init__(self, path: str) -> None:
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(path)
        self.listener.listen(1)
        self.conn: socket.socket | None = None
        self._accepted = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self.conn, _ = self.listener.accept()
        self._accepted.set()

    def send(self, message: object) -> None:
        assert self._accepted.wait(WAIT_S)
        assert self.conn is not None
        text = message if isinstance(message, str) else json.dumps(message)
        self.conn.sendall(text.encode() + b"\n")

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.listener.close()


def _message(t: float, point: object = (0.45, 0.0, 0.3), axis: object = (1.0, 0.0, 0.0)) -> dict:
    return {
        "sent_s": t,
        "status": "",
        "camera_fault": "",
        "detection": {"point_m": list(point), "axis": list(axis), "capture_time_s": t, "frames": 5},
    }


def _wait(predicate, what: str) -> None:  # type: ignore[no-untyped-def]
    end = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < end, what
        time.sleep(0.01)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_silent_locator_and_a_camera_fault_are_link_faults(
    config: Config, tmp_path: Path
) -> None:
    path = str(tmp_path / "l.sock")
    fake, clock = FakeLocator(path), Clock()
    settings = dataclasses.replace(config.locator, silence_limit_s=0.5)
    locator = UnixMouthLocator(path, settings, clock=clock)
    try:
        locator.open()
        fake.send(_message(99.9))
        _wait(lambda: locator.locate(clock.t) is not None, "no detection read")
        assert locator.link_fault() == ""
        pose = locator.locate(clock.t)
        assert pose is not None and pose.capture_time_s == 99.9
        np.testing.assert_allclose(pose.point_m, [0.45, 0.0, 0.3])
        clock.t += 0.6  # nothing more arrives
        assert locator.link_fault() == f"locator: {path}: no message for 0.6 s (> 0.5 s)"
        fake.send(
            {
                "sent_s": clock.t,
                "status": "x",
                "camera_fault": "realsense: no new frameset for 0.60 s (> 0.5 s)",
                "detection": None,
            }
        )
        _wait(lambda: "realsense" in locator.link_fault(), "camera fault not reported")
        assert locator.link_fault() == "locator: realsense: no new frameset for 0.60 s (> 0.5 s)"
        # the newest detection is still handed out: its age is the sequencer's to judge
        assert locator.locate(clock.t) is pose
    finally:
        locator.close()
        fake.close()


@pytest.mark.parametrize(
    ("message", "reason"),
    [
        ("{not json", "bad message: not a JSON line"),
        (json.dumps(_message(99.0, point=(0.4, math.nan, 0.3))), "'point_m' is not finite"),
        (json.dumps(_message(99.0, axis=(0.0, 0.0, 0.0))), "'axis' has zero length"),
        (json.dumps(_message(101.0)), "detection captured 1.000 s in the future"),
    ],
)
def test_a_malformed_detection_is_refused_with_one_line(
    config: Config, tmp_path: Path, message: str, reason: str
) -> None:
    path = str(tmp_path / "l.sock")
    fake, clock = FakeLocator(path), Clock()
    locator = UnixMouthLocator(path, config.locator, clock=clock)
    try:
        locator.open()
        fake.send(message)
        _wait(lambda: "bad message" in locator.link_fault(), "not refused")
        fault = locator.link_fault()
        assert fault.startswith(f"locator: {path}: bad message: ") and reason in fault, fault
        assert "\n" not in fault
        assert locator.locate(clock.t) is None
    finally:
        locator.close()
        fake.close()


def test_parse_message_keeps_status_without_a_detection() -> None:
    line = json.dumps({"status": "rejected (no_face): no face found", "detection": None})
    assert parse_message(line.encode(), 0.0) == (None, "rejected (no_face): no face found", "")
    with pytest.raises(DataError, match="must be a finite number"):
        parse_message(json.dumps(_message(float("inf"))).replace("Infinity", "1e999").encode(), 0)


# --- LOCATE's verdicts ---------------------------------------------------------------------------


def _locating(config: Config) -> tuple[Sequencer, object]:
    from tests.test_sequencer import Script

    script = Script(config.sequencer)
    script.seq.start()
    script.state.update(sensor_kpa=-5.0)
    script.run_until(Phase.PREPARE, 0.1)
    for _ in range(40):
        if script.run().capture.name == "REFERENCE":
            break
    script.state.update(reference_ready=True)
    script.run_until(Phase.GRIP)
    script.state.update(gripper_kpa=19.0)
    for _ in range(40):
        if script.run().capture.name == "ZERO":
            break
    script.state.update(zero_ready=True, zero_centre_offset_px=3.0, force_tool_n=np.zeros(3))
    script.run_until(Phase.LOCATE)
    return script.seq, script


def _run_until_fault(script, limit_s: float) -> None:  # type: ignore[no-untyped-def]
    end = script.t + limit_s
    while not script.seq.fault_reason and script.t < end:
        script.run()
    assert script.seq.fault_reason, f"no fault in {limit_s} s ({script.seq.phase})"


def test_a_stale_detection_times_locate_out_naming_its_age(config: Config) -> None:
    seq, script = _locating(config)
    stale = MouthPose(np.array([0.45, 0.0, 0.3]), np.array([1.0, 0.0, 0.0]), script.t - 5.0)
    script.state.update(mouth=stale, locator_fault="locator: realsense: no new frameset")
    _run_until_fault(script, config.sequencer.phase_timeout_s + 1.0)
    reason = seq.fault_reason
    assert reason.startswith("LOCATE timed out: the newest mouth detection is ")
    assert reason.endswith(" s old (max 0.5 s); locator: realsense: no new frameset"), reason


def test_a_detection_outside_the_patient_box_is_refused(config: Config) -> None:
    seq, script = _locating(config)
    far = MouthPose(np.array([0.45, 0.0, 1.5]), np.array([1.0, 0.0, 0.0]), script.t)
    script.state.update(mouth=far)
    _run_until_fault(script, 0.1)
    assert seq.fault_reason.startswith("LOCATE: mouth point [") and seq.fault_reason.endswith(
        "m outside the patient box (base frame)"
    )


def test_the_simulations_detection_through_the_sdk_matches_the_direct_one(
    config: Config,
) -> None:
    """[sim.locator] through_sdk: a rendered frame injected into the software device and read
    back by the driver is detected as the rendered arrays are (the SDK's alignment pinholes
    and z16 rounding move the result by less than the detector's own error)."""
    p = config.position
    renderer = FaceRenderer(config.sim.face, p.camera_intrinsics_px, p.camera_image_size_px)
    rng = np.random.default_rng(5)
    through = SdkRgbdDetection(p, config.realsense, round(config.sim.face.fps_hz))
    direct = GivenLandmarkDetection(p)
    try:
        for _ in range(3):
            frame = renderer.render(random_scene(config.sim, rng), rng)
            a = direct.detect(frame.rgb, frame.depth_m, frame.landmarks_px)
            b = through.detect(frame.rgb, frame.depth_m, frame.landmarks_px)
            assert isinstance(a, FrameDetection) and isinstance(b, FrameDetection)
            assert float(np.linalg.norm(a.lips_centre_m - b.lips_centre_m)) < 0.5e-3
            assert math.degrees(math.acos(min(1.0, float(a.axis @ b.axis)))) < 0.5
    finally:
        through.close()
    assert through.frames_through_sdk == 3
