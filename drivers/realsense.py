"""``swabd.core.hal.RgbdCamera`` for Intel RealSense D4xx through pyrealsense2 (the face camera).

The optional extra ``pip install 'swabd[realsense]'`` (pyrealsense2; its wheel bundles
librealsense, which needs the system's ``libusb-1.0-0``). Imported only by the locator process
(``swabd locator``), never by the daemon.

One code path for a real camera and the SDK's own ``software_device`` (the tests and
``swabd locator --sim``): the device's depth and colour sensors are opened at the configured
size and rate (depth ``z16``, colour ``rgb8``), both started into one ``rs.syncer``, and each
frameset is aligned to the colour camera by ``rs.align`` (the SDK's own registration through
the device's extrinsics), so the depth image has one value per colour pixel and the colour
camera's intrinsics, which are read from the device's colour profile (never from the
configuration). Depth in metres is ``z16 * depth_units`` (the depth sensor's option).

Capture time: a frame stamped in the host's wall-clock domain (``global_time``: the device's
clock mapped to the host's by the SDK; ``system_time``: the host's at arrival) is moved to the
monotonic clock through the current offset between the two; a ``hardware_clock`` stamp has an
unknown offset, so the monotonic time the frameset was received is used (later than the
capture: its age is over-, never under-estimated).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from swabd.core.config import param, settings_class
from swabd.core.device import DeviceBase
from swabd.core.hal import RgbdFrame

COUNTERS = ("framesets", "incomplete", "timeouts")


@settings_class
class RealSenseSettings:
    """[realsense]: the face camera (its image size: [position] camera_image_size_px)."""

    serial_number: str = param("camera to open (empty: the only one connected)")
    playback_file: str = param("a recording (.db3/.bag) to play instead (empty: the camera)")
    fps: int = param("depth and colour frame rate", min=6, max=90)
    frame_timeout_s: float = param("no frameset for this long: a link fault", min=0.05, max=10)


class RealSenseUnavailableError(RuntimeError):
    """pyrealsense2 or its libusb is missing, or no camera matches (one line: what to do)."""


def import_pyrealsense() -> Any:
    """The ``pyrealsense2`` module; RealSenseUnavailableError with one line if it cannot load."""
    try:
        import pyrealsense2 as rs  # optional extra, loaded only by the locator process
    except ImportError as exc:
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        hint = (
            "apt-get install libusb-1.0-0"
            if "libusb" in first
            else "pip install 'swabd[realsense]'"
        )
        raise RealSenseUnavailableError(
            f"realsense: cannot import pyrealsense2: {first} ({hint})"
        ) from None
    return rs


def find_device(rs: Any, serial_number: str) -> Any:
    """The connected RealSense with ``serial_number`` (empty: the only one)."""
    devices = list(rs.context().query_devices())
    serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
    if serial_number:
        for device, serial in zip(devices, serials, strict=True):
            if serial == serial_number:
                return device
        raise RealSenseUnavailableError(
            f"realsense.serial_number = {serial_number!r}: not connected "
            f"(found {serials or 'none'})"
        )
    if len(devices) != 1:
        raise RealSenseUnavailableError(
            f"realsense: {len(devices)} cameras connected ({serials}): set realsense.serial_number"
            if devices
            else "realsense: no camera connected (USB 3 cable? udev rules?)"
        )
    return devices[0]


def to_monotonic(
    rs: Any, timestamp_ms: float, domain: Any, received_s: float, wall_s: float
) -> float:
    """A frame's capture time on the monotonic clock (module docstring); ``received_s`` and
    ``wall_s`` are the monotonic and wall-clock times read together at reception."""
    if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
        capture = received_s - (wall_s - timestamp_ms * 1e-3)
        if math.isfinite(capture):
            return min(capture, received_s)  # never in the future
    return received_s


class RealSenseCamera(DeviceBase):
    """An aligned RGB-D stream of one RealSense (see the module docstring).

    ``device``: an ``rs.device`` to use instead of looking one up by serial number (the
    SDK's ``software_device`` in the tests); ``image_size_px``: (width, height)."""

    def __init__(
        self,
        settings: RealSenseSettings,
        image_size_px: tuple[int, int],
        *,
        device: Any = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__("realsense", COUNTERS)
        self.settings = settings
        self.width_px, self.height_px = int(image_size_px[0]), int(image_size_px[1])
        self._device = device
        self._clock = clock
        self._rs: Any = None
        self._sensors: list[Any] = []
        self._syncer: Any = None
        self._align: Any = None
        self._depth_units_m = math.nan
        self._last_frame_s = math.nan
        self._opened_s = math.nan
        self._fault = ""
        #: the colour camera's intrinsics as the device reports them (set by open())
        self.intrinsics_px: tuple[float, float, float, float] | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def _open(self) -> None:
        rs = self._rs = import_pyrealsense()
        device = self._device
        if device is None and self.settings.playback_file:
            try:  # the SDK's own playback device: the same sensors, syncer and align path
                device = rs.context().load_device(self.settings.playback_file)
            except RuntimeError as exc:
                raise RealSenseUnavailableError(
                    f"realsense.playback_file = {self.settings.playback_file!r}: {exc}"
                ) from None
        elif device is None:
            device = find_device(rs, self.settings.serial_number)
        depth_profile, depth_sensor = self._profile(rs, device, rs.stream.depth, rs.format.z16)
        colour_profile, colour_sensor = self._profile(rs, device, rs.stream.color, rs.format.rgb8)
        if not depth_sensor.supports(rs.option.depth_units):
            raise RealSenseUnavailableError("realsense: the depth sensor reports no depth units")
        self._depth_units_m = float(depth_sensor.get_option(rs.option.depth_units))
        k = colour_profile.as_video_stream_profile().get_intrinsics()
        self.intrinsics_px = (float(k.fx), float(k.fy), float(k.ppx), float(k.ppy))
        self._syncer = rs.syncer(4)
        self._align = rs.align(rs.stream.color)
        pairs = [(depth_sensor, depth_profile)]
        if colour_sensor is not depth_sensor:
            pairs.append((colour_sensor, colour_profile))
        else:
            pairs = [(depth_sensor, [depth_profile, colour_profile])]
        for sensor, profile in pairs:
            sensor.open(profile)
            self._sensors.append(sensor)
            sensor.start(self._syncer)
        self._opened_s = self._clock()

    def _profile(self, rs: Any, device: Any, stream: Any, fmt: Any) -> tuple[Any, Any]:
        """The (profile, sensor) of ``stream`` at the configured size, rate and format."""
        w, h, fps = self.width_px, self.height_px, self.settings.fps
        offered = []
        for sensor in device.query_sensors():
            for profile in sensor.get_stream_profiles():
                if profile.stream_type() != stream or not profile.is_video_stream_profile():
                    continue
                video = profile.as_video_stream_profile()
                offered.append(
                    f"{video.width()}x{video.height()}@{profile.fps()} {profile.format()}"
                )
                if (video.width(), video.height(), profile.fps(), profile.format()) == (
                    w,
                    h,
                    fps,
                    fmt,
                ):
                    return profile, sensor
        raise RealSenseUnavailableError(
            f"realsense: no {stream} stream {w}x{h}@{fps} {fmt} (offered: {offered or 'none'})"
        )

    def _wait_ready(self, timeout_s: float) -> str:
        return "" if self.wait_frame(timeout_s) is not None else self._link_fault()

    def _close(self) -> None:
        for sensor in self._sensors:
            sensor.stop()
            sensor.close()
        self._sensors.clear()

    def _link_fault(self) -> str:
        since = self._last_frame_s if math.isfinite(self._last_frame_s) else self._opened_s
        silent = self._clock() - since
        if self._fault:
            return self._fault
        if silent > self.settings.frame_timeout_s:
            what = "no frameset" if math.isnan(self._last_frame_s) else "no new frameset"
            return f"realsense: {what} for {silent:.2f} s (> {self.settings.frame_timeout_s:g} s)"
        return ""

    # -- hal.RgbdCamera ----------------------------------------------------------------------
    def wait_frame(self, timeout_s: float) -> RgbdFrame | None:
        """The next aligned frameset (module docstring); None on a timeout."""
        rs, deadline = self._rs, self._clock() + timeout_s
        while True:
            remaining_ms = int(max(0.0, deadline - self._clock()) * 1000)
            ok, frames = self._syncer.try_wait_for_frames(max(remaining_ms, 1))
            received_s, wall_s = self._clock(), time.time()
            if not ok:
                self._count("timeouts")
                return None
            if frames.size() < 2:  # the syncer hands over a lone frame while it locks on
                self._count("incomplete")
                if self._clock() >= deadline:
                    return None
                continue
            aligned = self._align.process(frames)
            colour, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            if not colour or not depth:
                self._count("incomplete")
                continue
            self._count("framesets")
            rgb = np.array(colour.get_data(), dtype=np.uint8, copy=True)
            z16 = np.asanyarray(depth.get_data())
            depth_m = z16.astype(np.float32) * np.float32(self._depth_units_m)
            capture_s = to_monotonic(
                rs, colour.get_timestamp(), colour.get_frame_timestamp_domain(), received_s, wall_s
            )
            self._last_frame_s = received_s
            assert self.intrinsics_px is not None
            return RgbdFrame(rgb, depth_m, self.intrinsics_px, capture_s, colour.get_frame_number())
