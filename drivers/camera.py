"""The tactile sensor camera through OpenCV ``VideoCapture`` (``swabd.core.hal.Camera``).

One capture thread per camera (started by ``open()``: the constructor does no I/O) opens the
source, negotiates the format and the fixed image controls, then reads frames in a loop and
keeps ONLY the newest one (a lock-protected reference swap: no queue, nothing can pile up
behind a slow consumer). ``latest()`` never blocks on I/O. The camera has no commands:
``activate()`` only changes its lifecycle state (``swabd.core.device``).

Sources (``[camera] source``):

- a V4L2 device path, ideally the stable ``/dev/v4l/by-id/...`` link (resolved again at every
  (re)connect, so a camera that re-enumerates as another ``/dev/videoN`` is found again) —
  opened with ``cv2.CAP_V4L2``; FOURCC, size, fps, manual exposure / white balance / gain are
  set and every one is read back;
- a stream URL (``scheme://...``) — ``cv2.CAP_FFMPEG``; only size and fps are checked;
- a video file — ``cv2.CAP_FFMPEG``; reads are paced to the file's fps (otherwise the whole
  file would be read at once), the file optionally loops (``loop_file``; it is re-opened at
  the end, so a deleted or truncated file is noticed) and its end without looping is a
  disconnect.

What is checked and what is fatal (``link_fault()`` non-empty while it lasts):

- fatal: the source cannot be opened or stops delivering (read failure, end of a non-looping
  file); no new frame for more than ``stale_frame_periods`` nominal periods; the granted frame
  size (as reported by the backend, and of every decoded frame) differing from the configured
  one by more than ``max_size_mismatch_px``; the granted fps (devices and files; a stream's
  reported rate is a backend guess) differing by more than ``max_fps_mismatch_fraction``; on
  a V4L2 device with ``require_manual_controls``, an automatic control (exposure, white
  balance) still on, or a manual value read back differently from the configured one
  (tolerance: 2 % or 1 unit) — the tactile reference frame is only valid under the
  exposure, white balance and gain it was taken with;
- recorded in ``negotiated()`` / ``warnings()`` only: a FOURCC other than the configured one
  (its consequences, size and rate, are checked), a control the device does not have.

Timestamps are ``clock()`` read right after ``grab()`` returns, before the JPEG decode, on the
host clock the cycle runs on. Every frame is a fresh array (``read`` without an output buffer
allocates one; a frame that shares memory with the previous one is copied), because the log
keeps references to frames.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from swabd.core.config import ConfigError, param, settings_class
from swabd.core.device import DeviceBase
from swabd.core.hal import TactileFrame

# V4L2_CID_EXPOSURE_AUTO values (OpenCV's V4L2 backend passes CAP_PROP_AUTO_EXPOSURE through)
V4L2_EXPOSURE_MANUAL = 1.0
V4L2_EXPOSURE_APERTURE_PRIORITY = 3.0


@settings_class(slots=True)
class CameraSettings:
    """[camera]: the tactile sensor camera (drivers/camera.py, docs/camera.md)."""

    source: str = param("V4L2 device path, video file path or stream URL")
    loop_file: bool = param("a video file source restarts at its end")
    fourcc: str = param("pixel format requested from a V4L2 device (4 characters)")
    width_px: int = param("frame width", min=16, max=4096)
    height_px: int = param("frame height", min=16, max=4096)
    fps: float = param("frame rate requested (device) / expected (all sources)", min=1, max=1000)
    auto_exposure: bool = param("leave automatic exposure on")
    exposure_100us: float = param("manual exposure time, 100 us units (V4L2)", min=1, max=1e5)
    auto_white_balance: bool = param("leave automatic white balance on")
    white_balance_k: float = param("manual white balance temperature", min=1000, max=15000)
    gain: float = param("manual gain, device units (V4L2 gain control)", min=0, max=1e4)
    require_manual_controls: bool = param("a V4L2 control not held as configured is a fault")
    v4l2_buffers: int = param("driver buffers (fewer: lower latency)", min=1, max=32)
    max_size_mismatch_px: int = param("tolerated frame size difference", min=0, max=4096)
    max_fps_mismatch_fraction: float = param("tolerated granted fps difference", min=0, max=1)
    stale_frame_periods: float = param("no new frame for this many periods is a fault", min=1)
    fps_window_frames: int = param("frames over which fps is measured", min=2, max=10000)
    read_timeout_s: float = param("a read blocking longer than this fails", min=0.01, max=60)
    reconnect_initial_s: float = param("first reconnect delay (doubles)", min=0.001, max=60)
    reconnect_max_s: float = param("longest reconnect delay", min=0.001, max=600)

    def validate(self) -> None:
        if len(self.fourcc) != 4 or not self.fourcc.isascii():
            raise ConfigError(f"fourcc = {self.fourcc!r}: must be 4 ASCII characters")
        if not self.source:
            raise ConfigError("source = '': must name a device, file or URL")
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ConfigError(
                f"reconnect_max_s = {self.reconnect_max_s}: must be >= reconnect_initial_s "
                f"= {self.reconnect_initial_s}"
            )


def source_kind(source: str) -> str:
    """'device' (a /dev path), 'stream' (scheme://...) or 'file'."""
    if source.startswith("/dev/"):
        return "device"
    if "://" in source:
        return "stream"
    return "file"


def geometry_mismatch(settings: CameraSettings, image_width_px: int, image_height_px: int) -> str:
    """'' or why the camera's configured size differs from what perception expects."""
    if (settings.width_px, settings.height_px) != (image_width_px, image_height_px):
        return (
            f"camera.width_px x height_px = {settings.width_px}x{settings.height_px} differs "
            f"from tactile image {image_width_px}x{image_height_px}"
        )
    return ""


def fourcc_text(code: float) -> str:
    value = int(code) if math.isfinite(code) and code > 0 else 0
    text = value.to_bytes(4, "little").decode("ascii", errors="replace")
    return text if value and text.isprintable() else ""


class Backoff:
    """Reconnect delays: initial, doubling up to max; ``reset()`` after a good connection."""

    def __init__(self, initial_s: float, max_s: float) -> None:
        self.initial_s, self.max_s = initial_s, max_s
        self._next = initial_s

    def next_delay(self) -> float:
        delay = self._next
        self._next = min(self._next * 2.0, self.max_s)
        return delay

    def reset(self) -> None:
        self._next = self.initial_s


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= max(1.0, 0.02 * abs(b))


#: :meth:`OpenCvCamera.stats` keys, written by the capture thread only
COUNTERS = (
    "open_attempts",
    "reconnect_attempts",  # opens after a failure (not the first, not file loops)
    "reconnects",  # successful opens after a failure
    "file_loops",
    "read_failures",
)


class OpenCvCamera(DeviceBase):
    """``swabd.core.hal.Camera`` over ``cv2.VideoCapture`` with a capture thread (see module doc).

    ``clock`` stamps frames and judges freshness (the cycle's clock, monotonic seconds);
    ``capture_factory(source, api, params)`` builds the capture (tests inject fakes). The
    thread starts in ``open()``; ``close()`` stops it and releases the source.
    """

    def __init__(
        self,
        settings: CameraSettings,
        clock: Callable[[], float] = time.monotonic,
        capture_factory: Callable[..., Any] | None = None,
    ) -> None:
        super().__init__("camera", COUNTERS)
        self.settings = settings
        self._clock = clock
        self._factory = capture_factory or cv2.VideoCapture
        self._kind = source_kind(settings.source)
        self._frame: TactileFrame | None = None
        self._sequence = 0
        self._negotiated: dict[str, float | str] = {}
        self._warnings: list[str] = []
        self._format_fault = ""
        self._capture_fault = "camera: not opened yet"
        self._opened_at: float | None = None
        self._times: collections.deque[float] = collections.deque(maxlen=settings.fps_window_frames)
        self._backoff = Backoff(settings.reconnect_initial_s, settings.reconnect_max_s)
        #: the reconnect delays used, newest last (read by status and tests)
        self.backoff_delays: collections.deque[float] = collections.deque(maxlen=64)
        self._period_s = 1.0 / settings.fps
        self._thread: threading.Thread | None = None

    # -- lifecycle (swabd.core.device) -----------------------------------------------------------
    def _open(self) -> None:
        self._thread = self._spawn(self._run, "camera-capture")

    def _wait_ready(self, timeout_s: float) -> str:
        if self._wait_for(lambda: self.latest() is not None, timeout_s):
            return ""
        return f"no frame within {timeout_s} s ({self.link_fault() or 'silent'})"

    def _close(self) -> None:
        assert self._thread is not None
        self._thread.join(timeout=5.0)

    # -- hal.Camera ----------------------------------------------------------------------------

    def latest(self) -> TactileFrame | None:
        with self._lock:
            return self._frame

    # -- status --------------------------------------------------------------------------------

    def negotiated(self) -> dict[str, float | str]:
        """What the source granted at the last open (read back), flat str/float values."""
        with self._lock:
            return dict(self._negotiated)

    def warnings(self) -> list[str]:
        """Non-fatal findings of the last negotiation."""
        with self._lock:
            return list(self._warnings)

    def measured_fps(self) -> float:
        """Rate of new frames over the last ``fps_window_frames`` (0 until two frames)."""
        with self._lock:
            times = tuple(self._times)
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / (times[-1] - times[0])

    def frame_age_s(self, now: float | None = None) -> float:
        """Age of the newest frame on ``clock`` (inf before the first frame)."""
        frame = self.latest()
        if frame is None:
            return math.inf
        return (self._clock() if now is None else now) - frame.capture_time_s

    def _link_fault(self) -> str:
        """'' while healthy, else a one-line reason (at ``clock()`` now)."""
        with self._lock:
            link, fmt, frame, opened_at = (
                self._capture_fault,
                self._format_fault,
                self._frame,
                self._opened_at,
            )
        if link:
            return link
        if fmt:
            return fmt
        now = self._clock()
        limit = self.settings.stale_frame_periods * self._period_s
        since = frame.capture_time_s if frame is not None else opened_at
        if since is None or (frame is None and now - since <= limit):
            return "camera: no frame yet"
        if now - since > limit:
            what = "no frame" if frame is None else "no new frame"
            return (
                f"camera: {what} for {now - since:.3f} s (> {self.settings.stale_frame_periods:g}"
                f" periods of {self._period_s * 1e3:.1f} ms)"
            )
        return ""

    # -- capture thread ------------------------------------------------------------------------

    def _set_capture_fault(self, reason: str) -> None:
        with self._lock:
            self._capture_fault = reason

    def _open_capture(self) -> Any | None:
        s = self.settings
        self._count("open_attempts")
        timeout_ms = int(s.read_timeout_s * 1000)
        if self._kind == "device":
            target = os.path.realpath(s.source)
            cap = self._factory(target, cv2.CAP_V4L2)
        else:
            target = s.source
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, timeout_ms]
            params += [cv2.CAP_PROP_READ_TIMEOUT_MSEC, timeout_ms]
            cap = self._factory(target, cv2.CAP_FFMPEG, params)
        if not cap.isOpened():
            cap.release()
            return None
        negotiated, warnings, fault = self._negotiate(cap, target)
        with self._lock:
            self._negotiated, self._warnings, self._format_fault = negotiated, warnings, fault
            self._times.clear()
            self._opened_at = self._clock()
        return cap

    def _negotiate(self, cap: Any, target: str) -> tuple[dict[str, float | str], list[str], str]:
        s = self.settings
        warnings: list[str] = []
        faults: list[str] = []
        if self._kind == "device":
            # format first (size/fps depend on it), then the automatic controls off, then the
            # manual values (a driver ignores a manual value while its automatic mode is on)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, s.v4l2_buffers)
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*s.fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, s.width_px)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, s.height_px)
            cap.set(cv2.CAP_PROP_FPS, s.fps)
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, int(s.read_timeout_s * 1000))
            ae = V4L2_EXPOSURE_APERTURE_PRIORITY if s.auto_exposure else V4L2_EXPOSURE_MANUAL
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, ae)
            cap.set(cv2.CAP_PROP_AUTO_WB, 1.0 if s.auto_white_balance else 0.0)
            if not s.auto_exposure:
                cap.set(cv2.CAP_PROP_EXPOSURE, s.exposure_100us)
            if not s.auto_white_balance:
                cap.set(cv2.CAP_PROP_WB_TEMPERATURE, s.white_balance_k)
            cap.set(cv2.CAP_PROP_GAIN, s.gain)
        width = float(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = float(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        fourcc = fourcc_text(float(cap.get(cv2.CAP_PROP_FOURCC)))
        backend = ""
        with contextlib.suppress(cv2.error, AttributeError):
            backend = str(cap.getBackendName())
        out: dict[str, float | str] = {
            "source": s.source,
            "opened": target,
            "kind": self._kind,
            "backend": backend,
            "fourcc": fourcc,
            "width_px": width,
            "height_px": height,
            "fps": fps if math.isfinite(fps) else 0.0,
        }
        if fourcc != s.fourcc:
            warnings.append(f"fourcc {fourcc or '?'} granted, {s.fourcc} configured")
        if width > 0 and height > 0:
            reason = self._size_reason(int(width), int(height))
            if reason:
                faults.append(reason)
        # a stream's rate is what the backend guesses (MJPEG over HTTP: always 25): not checked
        if math.isfinite(fps) and fps > 0 and self._kind != "stream":
            if abs(fps - s.fps) > s.max_fps_mismatch_fraction * s.fps:
                faults.append(f"camera: {fps:g} fps granted, {s.fps:g} configured")
            if self._kind == "file":
                self._period_s = 1.0 / fps  # pace reads and judge staleness at the file's rate
        if self._kind == "file":
            out["frame_count"] = float(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if self._kind == "device":
            controls = {
                "auto_exposure": cap.get(cv2.CAP_PROP_AUTO_EXPOSURE),
                "exposure_100us": cap.get(cv2.CAP_PROP_EXPOSURE),
                "auto_white_balance": cap.get(cv2.CAP_PROP_AUTO_WB),
                "white_balance_k": cap.get(cv2.CAP_PROP_WB_TEMPERATURE),
                "gain": cap.get(cv2.CAP_PROP_GAIN),
            }
            for key, value in controls.items():
                out[key] = float(value)
            problems = self._control_problems(controls, warnings)
            if problems and s.require_manual_controls:
                faults.append("camera: controls not held: " + "; ".join(problems))
            elif problems:
                warnings.extend(problems)
        return out, warnings, (faults[0] if faults else "")

    def _control_problems(self, got: dict[str, float], warnings: list[str]) -> list[str]:
        s = self.settings
        problems = []
        ae = got["auto_exposure"]
        if not s.auto_exposure:
            if ae < 0:
                warnings.append("auto exposure control not reported")
            elif ae != V4L2_EXPOSURE_MANUAL:
                problems.append(f"auto exposure mode {ae:g} (manual is 1)")
            if got["exposure_100us"] < 0:
                problems.append("exposure not reported")
            elif not _close(got["exposure_100us"], s.exposure_100us):
                problems.append(f"exposure {got['exposure_100us']:g} != {s.exposure_100us:g}")
        if not s.auto_white_balance:
            awb, wb = got["auto_white_balance"], got["white_balance_k"]
            if awb < 0 and wb < 0:
                warnings.append("white balance controls not reported")
            else:
                if awb > 0:
                    problems.append("auto white balance still on")
                if wb >= 0 and not _close(wb, s.white_balance_k):
                    problems.append(f"white balance {wb:g} K != {s.white_balance_k:g} K")
        if got["gain"] < 0:
            warnings.append("gain control not reported")
        elif not _close(got["gain"], s.gain):
            problems.append(f"gain {got['gain']:g} != {s.gain:g}")
        return problems

    def _size_reason(self, width: int, height: int) -> str:
        s = self.settings
        tol = s.max_size_mismatch_px
        if abs(width - s.width_px) > tol or abs(height - s.height_px) > tol:
            return f"camera: frame size {width}x{height} != configured {s.width_px}x{s.height_px}"
        return ""

    def _wait_reconnect(self, failure: str) -> bool:
        """Back off before the next open; False when asked to stop."""
        delay = self._backoff.next_delay()
        self.backoff_delays.append(delay)
        retry = self._counts["reconnect_attempts"] + 1
        self._set_capture_fault(f"{failure}; retry {retry} in {delay:g} s")
        return not self._closing.wait(delay)

    def _run(self) -> None:
        s = self.settings
        failed = False  # a failure happened since the last good connection
        cap = None
        while not self._closing.is_set():
            if cap is None:
                if failed:
                    self._count("reconnect_attempts")
                cap = self._open_capture()
                if cap is None:
                    failed = True
                    if not self._wait_reconnect(f"camera: cannot open {s.source}"):
                        break
                    continue
                if failed:
                    self._count("reconnects")
                self._set_capture_fault("")
            ok, reason = self._read_loop(cap)
            cap.release()
            cap = None
            if ok:  # end of a looping file: re-open at once (not a failure)
                self._count("file_loops")
                continue
            if self._closing.is_set():
                break
            self._count("read_failures")
            failed = True
            if not self._wait_reconnect(reason):
                break
        if cap is not None:
            cap.release()

    def _read_loop(self, cap: Any) -> tuple[bool, str]:
        """Read until failure or stop; (True, '') at the end of a looping file."""
        s = self.settings
        paced = self._kind == "file"
        next_due = time.monotonic()
        previous: np.ndarray | None = None
        frames = 0
        while not self._closing.is_set():
            if paced:
                # absolute schedule at the file's rate; after a stall, restart it (no bursts)
                delay = next_due - time.monotonic()
                if delay > 0.0 and self._closing.wait(delay):
                    return False, "camera: stopped"
                now_wall = time.monotonic()
                next_due = max(next_due + self._period_s, now_wall)
            if not cap.grab():
                if paced and frames > 0 and s.loop_file:
                    return True, ""
                what = "end of file" if paced else "read failed"
                return False, f"camera: {what} on {s.source}"
            stamp = self._clock()
            ok, image = cap.retrieve()
            if not ok or image is None or image.size == 0:
                return False, f"camera: decode failed on {s.source}"
            if previous is not None and np.shares_memory(image, previous):
                image = image.copy()  # never hand out a reused buffer
            previous = image
            frames += 1
            self._publish(image, stamp)
        return False, "camera: stopped"

    def _publish(self, image: np.ndarray, stamp: float) -> None:
        h, w = image.shape[:2]
        size_fault = self._size_reason(w, h)
        self._backoff.reset()
        with self._lock:
            self._sequence += 1
            self._frame = TactileFrame(image=image, sequence=self._sequence, capture_time_s=stamp)
            self._times.append(stamp)
            if size_fault:
                self._format_fault = size_fault
