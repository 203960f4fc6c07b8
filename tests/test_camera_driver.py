"""drivers/camera.py against real MJPG/AVI files from hal_sim/camera_source.py, and against a
fake V4L2 capture for the device negotiation. Behaviour only: no wall-clock thresholds beyond
generous waits (the machines are shared and noisy)."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera import Backoff, CameraSettings, OpenCvCamera, fourcc_text, source_kind
from hal_sim.camera_source import MjpegStreamServer, circle_track, write_tactile_video
from hal_sim.renderer import BlobTruth, TactileRenderer
from swabd.app.registry import load
from swabd.core.config import ConfigError, parse_section
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import ContactExtractor, ReferenceBuilder

ROOT = Path(__file__).resolve().parents[1]
FILE_FPS = 30.0
FILE_SECONDS = 1.0
WAIT_S = 10.0  # generous: only ever reached when something is broken


@pytest.fixture(scope="module")
def config():
    return load(ROOT / "config.toml")


@pytest.fixture(scope="module")
def video(config, tmp_path_factory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("camera") / "tactile.avi"
    # the grey model: the decoded blob is checked with the classical extractor, built for it
    grey = dataclasses.replace(config.sim.renderer, model="grey")
    truth = write_tactile_video(path, grey, FILE_SECONDS, FILE_FPS, np.random.default_rng(3))
    return path, truth


def _settings(config, source: Path | str, **changes) -> CameraSettings:
    base = dict(source=str(source), fps=FILE_FPS, reconnect_initial_s=0.01, reconnect_max_s=0.04)
    base.update(changes)
    return dataclasses.replace(config.camera, **base)


def _wait(predicate: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.002)


def _seq(camera: OpenCvCamera) -> int:
    frame = camera.latest()
    return 0 if frame is None else frame.sequence


# ---------------------------------------------------------------------------------------------
# settings


def test_config_section_parses_and_validates(config) -> None:
    assert config.camera.fourcc == "MJPG" and not config.camera.auto_exposure
    raw = {f.name: getattr(config.camera, f.name) for f in dataclasses.fields(CameraSettings)}
    with pytest.raises(ConfigError, match="fourcc"):
        parse_section(CameraSettings, raw | {"fourcc": "MJ"}, "camera")
    with pytest.raises(ConfigError, match="reconnect_max_s"):
        parse_section(CameraSettings, raw | {"reconnect_max_s": 0.001}, "camera")
    with pytest.raises(ConfigError, match=r"camera\.width_px"):
        parse_section(CameraSettings, raw | {"width_px": 2}, "camera")


def test_source_kind_and_fourcc_text() -> None:
    assert source_kind("/dev/v4l/by-id/usb-x-video-index0") == "device"
    assert source_kind("rtsp://127.0.0.1:8554/cam") == "stream"
    assert source_kind("/tmp/a.avi") == "file"
    assert fourcc_text(cv2.VideoWriter.fourcc(*"MJPG")) == "MJPG"
    assert fourcc_text(-1.0) == ""


def test_backoff_doubles_to_max_and_resets() -> None:
    b = Backoff(0.1, 0.5)
    assert [b.next_delay() for _ in range(5)] == [0.1, 0.2, 0.4, 0.5, 0.5]
    b.reset()
    assert b.next_delay() == 0.1


# ---------------------------------------------------------------------------------------------
# the simulated source


def test_rendered_video_decodes_to_the_truth_blob(config, video) -> None:
    path, truth = video
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    frames = []
    while True:
        ok, image = cap.read()
        if not ok:
            break
        frames.append(image)
    cap.release()
    assert len(frames) == len(truth) == round(FILE_SECONDS * FILE_FPS)
    bare = [i for i, t in enumerate(truth) if t is None]
    tactile = dataclasses.replace(config.tactile, reference_frames=len(bare))
    builder = ReferenceBuilder(tactile)
    for i in bare:
        builder.add(TactileFrame(frames[i], i, i / FILE_FPS))
    extractor = ContactExtractor(tactile, builder.result({"source": "test"}))
    contacts = 0
    for i, (image, blob) in enumerate(zip(frames, truth, strict=True)):
        m = extractor.extract(TactileFrame(image, i, i / FILE_FPS))
        if blob is None:
            continue
        assert m.status is ContactStatus.CONTACT, m
        assert abs(m.x_px - blob.x_px) < 1.0 and abs(m.y_px - blob.y_px) < 1.0
        assert abs(m.r_px - blob.r_px) < 1.0
        contacts += 1
    assert contacts >= len(frames) // 2


def test_blob_track_by_sequence_and_length_check(config, tmp_path) -> None:
    track = circle_track((320.0, 240.0), bare_s=0.0)
    entries = [track(i / 10.0) for i in range(5)]
    truth = write_tactile_video(
        tmp_path / "t.avi", config.sim.renderer, 0.5, 10.0, np.random.default_rng(0), entries
    )
    assert truth == entries
    with pytest.raises(ValueError, match="entries"):
        write_tactile_video(
            tmp_path / "u.avi", config.sim.renderer, 1.0, 10.0, np.random.default_rng(0), entries
        )


# ---------------------------------------------------------------------------------------------
# driver on a real file


def test_file_frames_fresh_sized_increasing_and_paced(config, video) -> None:
    path, truth = video
    with OpenCvCamera(_settings(config, path, loop_file=True)) as camera:
        assert camera.latest() is None or camera.latest().sequence >= 1
        seen: dict[int, TactileFrame] = {}
        last = 0
        deadline = time.monotonic() + WAIT_S
        while len(seen) < 20 and time.monotonic() < deadline:
            frame = camera.latest()
            if frame is not None:
                assert frame.sequence >= last  # never goes back
                last = frame.sequence
                seen[frame.sequence] = frame
            time.sleep(0.001)
        assert len(seen) >= 20
        assert camera.link_fault() == ""
        negotiated = camera.negotiated()
        fps = camera.measured_fps()
    frames = [seen[k] for k in sorted(seen)]
    for frame in frames:
        assert frame.image.shape == (480, 640, 3) and frame.image.dtype == np.uint8
    for a, b in itertools.pairwise(frames):
        assert b.capture_time_s > a.capture_time_s
        assert not np.shares_memory(a.image, b.image)  # the log may keep references
    # paced to the file's rate: frame k is never read before k periods after frame 0 (the
    # schedule only ever slips later), and the measured rate is near the file's
    first, final = frames[0], frames[-1]
    periods = final.sequence - first.sequence
    assert final.capture_time_s - first.capture_time_s >= (periods - 1) / FILE_FPS
    assert 0.3 * FILE_FPS < fps < 1.5 * FILE_FPS  # generous: stamps jitter on a busy host
    assert negotiated["kind"] == "file" and negotiated["fourcc"] == "MJPG"
    assert negotiated["backend"] == "FFMPEG"
    assert (negotiated["width_px"], negotiated["height_px"]) == (640.0, 480.0)
    assert negotiated["fps"] == FILE_FPS
    assert negotiated["frame_count"] == float(len(truth))


def test_file_loops_with_continuing_sequence(config, tmp_path, video) -> None:
    short = tmp_path / "short.avi"
    write_tactile_video(short, config.sim.renderer, 0.2, FILE_FPS, np.random.default_rng(1))
    with OpenCvCamera(_settings(config, short, loop_file=True)) as camera:
        _wait(lambda: camera.stats()["file_loops"] >= 2, "two loops")
        assert _seq(camera) >= 2 * 6
        assert camera.stats()["reconnect_attempts"] == 0 and camera.stats()["read_failures"] == 0


def test_end_of_file_without_loop_is_a_disconnect(config, tmp_path) -> None:
    short = tmp_path / "once.avi"
    write_tactile_video(short, config.sim.renderer, 0.2, FILE_FPS, np.random.default_rng(1))
    settings = _settings(config, short, loop_file=False, reconnect_initial_s=2.0)
    with OpenCvCamera(settings) as camera:
        _wait(lambda: camera.stats()["read_failures"] >= 1, "end of file")
        assert "end of file" in camera.link_fault()
        assert _seq(camera) == 6  # every frame of the file exactly once before the end
        assert camera.stats()["file_loops"] == 0


def test_slow_consumer_sees_gaps_never_a_backlog(config, video) -> None:
    path, _ = video
    with OpenCvCamera(_settings(config, path, loop_file=True)) as camera:
        _wait(lambda: camera.latest() is not None, "first frame")
        seen = []
        for _ in range(6):
            seen.append(_seq(camera))
            time.sleep(0.2)  # ~6 file frames pass between polls
    steps = np.diff(seen)
    assert (steps >= 0).all()
    assert (steps > 1).any()  # frames in between were dropped, not queued for us


def test_size_mismatch_is_a_fault(config, video) -> None:
    path, _ = video
    with OpenCvCamera(_settings(config, path, width_px=320, height_px=240)) as camera:
        _wait(lambda: "frame size" in camera.link_fault(), "size fault")
        assert camera.link_fault() == "camera: frame size 640x480 != configured 320x240"


def test_fps_mismatch_is_a_fault(config, video) -> None:
    path, _ = video
    with OpenCvCamera(_settings(config, path, fps=60.0)) as camera:
        _wait(lambda: "fps" in camera.link_fault(), "fps fault")
        assert "30 fps granted, 60 configured" in camera.link_fault()


def test_missing_source_faults_and_backs_off(config, tmp_path) -> None:
    missing = tmp_path / "nothing.avi"
    with OpenCvCamera(_settings(config, missing)) as camera:
        _wait(lambda: len(camera.backoff_delays) >= 5, "five failed opens")
        assert camera.link_fault().startswith(f"camera: cannot open {missing}; retry")
        assert camera.latest() is None and camera.frame_age_s() == float("inf")
    assert list(camera.backoff_delays)[:5] == [0.01, 0.02, 0.04, 0.04, 0.04]
    assert camera.stats()["reconnect_attempts"] == camera.stats()["open_attempts"] - 1 >= 4
    assert camera.stats()["reconnects"] == 0


@pytest.mark.parametrize("damage", ["delete", "truncate"])
def test_file_lost_mid_run_reconnects(config, video, tmp_path, damage) -> None:
    path = tmp_path / "live.avi"
    shutil.copy(video[0], path)
    with OpenCvCamera(_settings(config, path, loop_file=True)) as camera:
        _wait(lambda: _seq(camera) >= 3, "frames")
        if damage == "delete":
            path.unlink()
        else:
            os.truncate(path, 0)
        _wait(lambda: camera.stats()["reconnect_attempts"] >= 2, "reconnect attempts")
        assert camera.link_fault().startswith("camera: ")
        before = _seq(camera)
        shutil.copy(video[0], path)  # the source comes back
        _wait(
            lambda: camera.stats()["reconnects"] >= 1 and _seq(camera) > before,
            "reconnected frames",
        )
        _wait(lambda: camera.link_fault() == "", "healthy again")
    assert camera.backoff_delays[0] == 0.01


def test_no_io_before_open_and_close_stops_the_thread(config, video) -> None:
    opened = []
    camera = OpenCvCamera(
        _settings(config, video[0]),
        capture_factory=lambda *a: opened.append(a) or cv2.VideoCapture(*a),
    )
    time.sleep(0.05)
    assert opened == [] and camera.latest() is None and camera.negotiated() == {}
    assert camera.link_fault() == "camera: not opened yet"
    camera.open()
    assert camera.wait_ready(WAIT_S) == ""
    assert camera.latest() is not None and len(opened) == 1
    camera.close()
    assert camera._thread is not None and not camera._thread.is_alive()
    camera.close()  # idempotent
    assert camera.link_fault() == "camera: closed"


def test_wait_ready_names_why_no_frame_came(config, tmp_path) -> None:
    missing = tmp_path / "nothing.avi"
    with OpenCvCamera(_settings(config, missing)) as camera:
        reason = camera.wait_ready(0.2)
    assert reason.startswith(f"no frame within 0.2 s (camera: cannot open {missing}; retry")


# ---------------------------------------------------------------------------------------------
# driver on a fake V4L2 device (negotiation, freshness, non-blocking)

CONTROLS = (
    cv2.CAP_PROP_AUTO_EXPOSURE,
    cv2.CAP_PROP_EXPOSURE,
    cv2.CAP_PROP_AUTO_WB,
    cv2.CAP_PROP_WB_TEMPERATURE,
    cv2.CAP_PROP_GAIN,
)


class FakeV4l2:
    """A device that grants what it is asked unless told otherwise."""

    def __init__(self, stuck: dict[int, float] | None = None, width: int = 640) -> None:
        self.props: dict[int, float] = {
            cv2.CAP_PROP_FRAME_WIDTH: 1280.0,
            cv2.CAP_PROP_FRAME_HEIGHT: 720.0,
            cv2.CAP_PROP_FPS: 30.0,
            cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter.fourcc(*"YUYV")),
            cv2.CAP_PROP_AUTO_EXPOSURE: 3.0,
            cv2.CAP_PROP_EXPOSURE: 166.0,
            cv2.CAP_PROP_AUTO_WB: 1.0,
            cv2.CAP_PROP_WB_TEMPERATURE: 6500.0,
            cv2.CAP_PROP_GAIN: 32.0,
        }
        self.stuck = stuck or {}
        self.width = width
        self.sets: list[int] = []
        self.opened_with: tuple = ()
        self.gate = threading.Semaphore(0)  # one grab per release()
        self.frames = 0
        self.closing = False  # set by the test when done: a blocked grab() fails

    def __call__(self, target, api, params=None):
        self.opened_with = (target, api)
        return self

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return True

    def release(self) -> None:
        pass

    def getBackendName(self) -> str:  # noqa: N802
        return "V4L2"

    def set(self, prop: int, value: float) -> bool:
        self.sets.append(prop)
        if prop in self.stuck:
            return False
        self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        return self.stuck.get(prop, self.props.get(prop, -1.0))

    def grab(self) -> bool:
        while not self.gate.acquire(timeout=0.005):
            if self.closing:
                return False
        return True

    def retrieve(self):
        self.frames += 1
        return True, np.full((480, self.width, 3), self.frames % 256, np.uint8)


@contextlib.contextmanager
def _device(config, fake: FakeV4l2, clock=time.monotonic, **changes) -> Iterator[OpenCvCamera]:
    settings = dataclasses.replace(
        config.camera, source="/dev/v4l/by-id/usb-fake-video-index0", **changes
    )
    camera = OpenCvCamera(settings, clock=clock, capture_factory=fake)
    camera.open()
    try:
        yield camera
    finally:
        fake.closing = True
        camera.close()


def test_device_negotiation_sets_and_reads_back_everything(config) -> None:
    fake = FakeV4l2()
    with _device(config, fake) as camera:
        _wait(lambda: camera.negotiated() != {}, "negotiation")
        fake.gate.release()
        _wait(lambda: camera.latest() is not None, "first frame")
        assert camera.link_fault() == ""
        negotiated = camera.negotiated()
    assert fake.opened_with == ("/dev/v4l/by-id/usb-fake-video-index0", cv2.CAP_V4L2)
    s = config.camera
    assert negotiated == {
        "source": s.source.replace("usb-CoTac_Sensor_Camera", "usb-fake"),
        "opened": "/dev/v4l/by-id/usb-fake-video-index0",
        "kind": "device",
        "backend": "V4L2",
        "fourcc": "MJPG",
        "width_px": 640.0,
        "height_px": 480.0,
        "fps": 60.0,
        "auto_exposure": 1.0,
        "exposure_100us": s.exposure_100us,
        "auto_white_balance": 0.0,
        "white_balance_k": s.white_balance_k,
        "gain": s.gain,
    }
    # automatic modes go off before the manual values are written
    order = fake.sets
    assert order.index(cv2.CAP_PROP_AUTO_EXPOSURE) < order.index(cv2.CAP_PROP_EXPOSURE)
    assert order.index(cv2.CAP_PROP_AUTO_WB) < order.index(cv2.CAP_PROP_WB_TEMPERATURE)
    assert order.index(cv2.CAP_PROP_FOURCC) < order.index(cv2.CAP_PROP_FRAME_WIDTH)


def test_device_auto_exposure_refused_is_a_fault_or_a_warning(config) -> None:
    stuck = {cv2.CAP_PROP_AUTO_EXPOSURE: 3.0}
    with _device(config, FakeV4l2(stuck)) as camera:
        _wait(lambda: camera.negotiated() != {}, "negotiation")
        assert (
            camera.link_fault() == "camera: controls not held: auto exposure mode 3 (manual is 1)"
        )
    with _device(config, FakeV4l2(stuck), require_manual_controls=False) as camera:
        _wait(lambda: camera.negotiated() != {}, "negotiation")
        assert "auto exposure mode 3 (manual is 1)" in camera.warnings()
        assert camera.link_fault() == "camera: no frame yet"


def test_device_missing_controls_and_fourcc_are_warnings(config) -> None:
    stuck = {cv2.CAP_PROP_GAIN: -1.0, cv2.CAP_PROP_FOURCC: float(cv2.VideoWriter.fourcc(*"YUYV"))}
    fake = FakeV4l2(stuck)
    with _device(config, fake) as camera:
        fake.gate.release()
        _wait(lambda: camera.latest() is not None, "first frame")
        assert camera.link_fault() == ""
        assert camera.warnings() == [
            "fourcc YUYV granted, MJPG configured",
            "gain control not reported",
        ]


def test_device_wrong_decoded_size_is_a_fault(config) -> None:
    fake = FakeV4l2(width=320)  # reports 640 wide, delivers 320
    with _device(config, fake) as camera:
        fake.gate.release()
        _wait(lambda: camera.latest() is not None, "first frame")
        assert camera.link_fault() == "camera: frame size 320x480 != configured 640x480"


def test_latest_never_blocks_and_stale_frames_fault(config) -> None:
    now = [100.0]
    fake = FakeV4l2()
    with _device(config, fake, clock=lambda: now[0]) as camera:
        fake.gate.release()
        _wait(lambda: camera.latest() is not None, "first frame")
        # the capture thread now sits in a blocking grab(); latest() still answers
        answers = []
        reader = threading.Thread(target=lambda: answers.append(camera.latest()))
        reader.start()
        reader.join(timeout=WAIT_S)
        assert not reader.is_alive() and answers[0].sequence == 1
        frame = answers[0]
        assert frame.capture_time_s == 100.0
        period = 1.0 / config.camera.fps
        limit = config.camera.stale_frame_periods * period
        assert camera.frame_age_s(100.0 + 0.5 * limit) == pytest.approx(0.5 * limit)
        now[0] = 100.0 + 0.5 * limit
        assert camera.link_fault() == ""
        now[0] = 100.0 + 2.0 * limit
        assert camera.link_fault().startswith("camera: no new frame for ")
        fake.gate.release()  # a new frame: fresh again
        _wait(lambda: _seq(camera) == 2, "second frame")
        assert camera.link_fault() == ""
        assert camera.latest().capture_time_s == now[0]


# ---------------------------------------------------------------------------------------------
# driver on a live MJPEG stream (the closed-loop simulated source)


def test_live_stream_source_and_server_loss(config) -> None:
    renderer = TactileRenderer(config.sim.renderer, np.random.default_rng(5))
    server = MjpegStreamServer(
        lambda: renderer.render(BlobTruth(320, 240, 14), 0.0),
        30.0,
        config.sim.serve.stream_jpeg_quality,
    )
    settings = _settings(config, server.url)
    try:
        with OpenCvCamera(settings) as camera:
            _wait(lambda: _seq(camera) >= 10, "stream frames")
            assert camera.link_fault() == ""
            negotiated = camera.negotiated()
            assert negotiated["kind"] == "stream" and negotiated["width_px"] == 640.0
            assert camera.latest().image.shape == (480, 640, 3)
            server.close()
            _wait(lambda: camera.stats()["reconnect_attempts"] >= 2, "reconnect attempts")
            assert camera.link_fault().startswith("camera: ")
    finally:
        server.close()
