"""The simulated face camera behind the real RealSense SDK: pyrealsense2's ``software_device``.

:class:`SoftwareRealSense` is an ``rs.software_device`` shaped like a D4xx: a "Stereo Module"
sensor with a ``z16`` depth stream (``depth_units`` a read-only option) and an "RGB Camera"
sensor with an ``rgb8`` colour stream, both with the ``[position]`` intrinsics, the depth
registered to the colour camera (identity extrinsics: :mod:`hal_sim.face` renders the depth per
colour pixel). :meth:`SoftwareRealSense.push` injects one rendered frame pair, stamped in the
SDK's ``global_time`` domain (host wall clock, ms), so a reader (``drivers.realsense``) goes
through the SDK's sensors, syncer, align block and frame API exactly as with a camera.

:class:`SimFaceFeed` renders one simulated patient (:func:`hal_sim.face.random_scene` of a
seed) at ``[sim.face] fps_hz`` into such a device from a thread and keeps each frame's
landmarks (the renderer's truth plus the ``[sim.locator]`` detector error, as
:mod:`hal_sim.locator` adds it) by frame number, for a landmark provider that stands in for a
face landmark model on the rendered faces (:meth:`SimFaceFeed.landmarks`).

Needs the optional ``pyrealsense2`` (imported when a device is built).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from .face import FaceFrame, FaceRenderer, random_scene
from .settings import SimSettings

#: the serial number the software device reports (``[realsense] serial_number`` in the tests)
SERIAL_NUMBER = "swabd-sim-0001"
#: depth units of the software device, m: 0.1 mm (a D4xx can be set to it), finer than the
#: renderer's depth noise at the face (0.4 mm), so the z16 encoding adds no visible error
DEPTH_UNITS_M = 1e-4
#: how many frames' landmarks are kept (a reader more than this far behind finds none; the
#: driver's syncer queue holds 4 framesets)
_KEPT_FRAMES = 16
#: how many rendered frames are kept with their push time (:attr:`SimFaceFeed.pushed`, tests)
_KEPT_RENDERED = 8


class SoftwareRealSense:
    """A D4xx-shaped ``rs.software_device`` (module docstring); ``device`` is the rs.device."""

    def __init__(
        self, intrinsics_px: tuple[float, ...], image_size_px: tuple[int, ...], fps: int
    ) -> None:
        import pyrealsense2 as rs  # optional extra

        self._rs = rs
        self.width, self.height = int(image_size_px[0]), int(image_size_px[1])
        fx, fy, cx, cy = (float(v) for v in intrinsics_px)
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, "swabd simulated RealSense D4xx")
        dev.register_info(rs.camera_info.serial_number, SERIAL_NUMBER)
        self._depth_sensor = dev.add_sensor("Stereo Module")
        self._colour_sensor = dev.add_sensor("RGB Camera")
        k = rs.intrinsics()
        k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = self.width, self.height, fx, fy, cx, cy
        k.model, k.coeffs = rs.distortion.brown_conrady, [0.0] * 5
        self._depth_profile = self._stream(
            self._depth_sensor, rs.stream.depth, rs.format.z16, 2, fps, k, 0
        )
        self._colour_profile = self._stream(
            self._colour_sensor, rs.stream.color, rs.format.rgb8, 3, fps, k, 1
        )
        self._depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self._depth_profile.register_extrinsics_to(self._colour_profile, identity)
        dev.create_matcher(rs.matchers.default)
        self.device = dev

    def _stream(
        self, sensor: Any, kind: Any, fmt: Any, bpp: int, fps: int, k: Any, uid: int
    ) -> Any:
        s = self._rs.video_stream()
        s.type, s.index, s.uid, s.fmt, s.bpp = kind, 0, uid, fmt, bpp
        s.width, s.height, s.fps, s.intrinsics = self.width, self.height, fps, k
        return sensor.add_video_stream(s, True)

    def push(self, rgb: np.ndarray, depth_m: np.ndarray, wall_ms: float, number: int) -> None:
        """Inject one frame pair (RGB uint8 H x W x 3, depth float metres, 0 = none)."""
        rs = self._rs
        z16 = np.clip(np.rint(np.nan_to_num(depth_m) / DEPTH_UNITS_M), 0, 65535).astype(np.uint16)
        for sensor, profile, pixels, bpp in (
            (self._depth_sensor, self._depth_profile, z16, 2),
            (self._colour_sensor, self._colour_profile, np.ascontiguousarray(rgb), 3),
        ):
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp, frame.stride = pixels, bpp, bpp * self.width
            frame.timestamp, frame.domain = wall_ms, rs.timestamp_domain.global_time
            frame.frame_number, frame.profile = number, profile.as_video_stream_profile()
            sensor.on_video_frame(frame)


class SimFaceFeed:
    """One simulated patient streamed into a :class:`SoftwareRealSense` (module docstring)."""

    def __init__(
        self,
        sim: SimSettings,
        intrinsics_px: tuple[float, ...],
        image_size_px: tuple[int, ...],
        seed: int,
    ) -> None:
        self.sim = sim
        self.camera = SoftwareRealSense(intrinsics_px, image_size_px, round(sim.face.fps_hz))
        self.renderer = FaceRenderer(sim.face, intrinsics_px, image_size_px)
        self._rng = np.random.default_rng(seed)
        self.scene = random_scene(sim, self._rng)
        s = sim.locator
        self._landmark_error_px = self._rng.normal(0.0, s.landmark_shift_std_px, 2) + (
            self._rng.normal(0.0, s.landmark_bias_std_px, (68, 2))
        )
        self.truth: FaceFrame = self.renderer.render(self.scene, self._rng)
        self._landmarks: OrderedDict[int, np.ndarray] = OrderedDict()
        #: frame number -> (the rendered frame, monotonic time of its push), the newest few
        self.pushed: OrderedDict[int, tuple[FaceFrame, float]] = OrderedDict()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_pushed = 0

    def push_one(self) -> None:
        """Render the patient once more (new depth noise, landmark jitter) and inject it."""
        frame = self.renderer.render(self.scene, self._rng)
        jitter = self._rng.normal(0.0, self.sim.locator.landmark_noise_std_px, (68, 2))
        number = self.frames_pushed + 1
        with self._lock:
            self._landmarks[number] = frame.landmarks_px + self._landmark_error_px + jitter
            while len(self._landmarks) > _KEPT_FRAMES:
                self._landmarks.popitem(last=False)
            self.pushed[number] = (frame, time.monotonic())
            while len(self.pushed) > _KEPT_RENDERED:
                self.pushed.popitem(last=False)
        self.camera.push(frame.rgb, frame.depth_m, time.time() * 1e3, number)
        self.frames_pushed = number

    def rendered(self, frame_number: int) -> tuple[FaceFrame, float] | None:
        """Frame ``frame_number`` as rendered and the monotonic time it was pushed (None once
        it is older than the newest few)."""
        with self._lock:
            return self.pushed.get(frame_number)

    def landmarks(self, frame_number: int) -> list[np.ndarray]:
        """The faces "found" in frame ``frame_number``: its landmarks ([] if unknown)."""
        with self._lock:
            face = self._landmarks.get(frame_number)
        return [] if face is None else [face.copy()]

    def start(self) -> None:
        """Stream at ``fps_hz`` from a thread until :meth:`stop`."""
        self._thread = threading.Thread(target=self._run, name="sim-face-feed", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        period = 1.0 / self.sim.face.fps_hz
        due = time.monotonic()
        while not self._stop.is_set():
            self.push_one()
            due = max(due + period, time.monotonic())
            if self._stop.wait(max(0.0, due - time.monotonic())):
                return
