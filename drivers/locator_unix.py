"""``swabd.core.hal.MouthLocator`` over the Unix socket of the locator process (``swabd locator``).

The locator process (:mod:`swabd.app.locator_service`) sends one JSON line per camera frame
with its newest detection (world frame, capture time on the monotonic clock, which the cycle
runs on too: one clock per host). A background thread (started by ``open()``; the constructor
does no I/O) connects, reads the lines and keeps the newest valid detection; :meth:`locate`
only returns it and never blocks. Freshness is the sequencer's (``locate_max_age_s`` against
``capture_time_s``), its patient box and axis checks too; this driver rejects what cannot be
a detection at all (not three finite numbers, a zero axis, a capture time that is not finite
or lies ahead of the clock) and drops the connection on it.

:meth:`link_fault` is one line: not connected (and why: the socket file missing, nobody
listening), the process silent for ``[locator] silence_limit_s``, a malformed line, or the
process's own camera fault. "No face yet" is not a fault: LOCATE keeps asking until its
timeout, whose message names the newest status (:meth:`status`).
"""

from __future__ import annotations

import contextlib
import json
import math
import socket
import threading
import time
from collections.abc import Callable

from drivers.locator_http import LocatorLinkSettings, parse_mouth
from swabd.core.device import DeviceBase
from swabd.core.errors import DataError
from swabd.core.hal import MouthPose

#: a capture time this far ahead of the clock is not a capture time, s (one host, one clock:
#: only rounding separates them)
_FUTURE_S = 0.01
#: the longest line accepted, bytes (a message is ~300)
_MAX_LINE = 65536


def parse_message(line: bytes, now_s: float) -> tuple[MouthPose | None, str, str]:
    """(detection or None, status, camera fault) of one line; DataError if malformed."""
    try:
        payload = json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"not a JSON line: {exc}") from None
    if not isinstance(payload, dict):
        raise DataError("not a JSON object")
    status, camera = payload.get("status", ""), payload.get("camera_fault", "")
    if not isinstance(status, str) or not isinstance(camera, str):
        raise DataError("'status' and 'camera_fault' must be strings")
    detection = payload.get("detection")
    if detection is None:
        return None, status, camera
    point, axis = parse_mouth(detection)
    t = detection.get("capture_time_s")
    if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
        raise DataError("detection 'capture_time_s' must be a finite number")
    if t > now_s + _FUTURE_S:
        raise DataError(f"detection captured {t - now_s:.3f} s in the future (another clock?)")
    return MouthPose(point, axis, float(t)), status, camera


class UnixMouthLocator(DeviceBase):
    """The detections of the locator process at ``path``; see the module docstring."""

    def __init__(
        self,
        path: str,
        settings: LocatorLinkSettings,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__("locator", ("messages", "connects", "bad_messages"))
        self.path = path
        self._clock = clock
        self._retry_s = settings.refresh_interval_s
        self._silence_s = settings.silence_limit_s
        self._pose: MouthPose | None = None
        self._status = ""
        self._fault = f"locator: not connected to {path} yet"
        self._last_message_s = math.nan
        self._first = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None

    # --- lifecycle ----------------------------------------------------------------------------
    def _open(self) -> None:
        self._thread = self._spawn(self._run, "locator-unix")

    def _wait_ready(self, timeout_s: float) -> str:
        """'' once a first message arrived; else why not (the daemon names it at start-up)."""
        self._first.wait(timeout_s)
        return self._link_fault()

    def _close(self) -> None:
        sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)  # wakes the reader
        assert self._thread is not None
        self._thread.join(timeout=2.0)

    def _link_fault(self) -> str:
        with self._lock:
            fault, last = self._fault, self._last_message_s
        if fault:
            return fault
        silent = self._clock() - last
        if silent > self._silence_s:
            return f"locator: {self.path}: no message for {silent:.1f} s (> {self._silence_s:g} s)"
        return ""

    # --- hal.MouthLocator ---------------------------------------------------------------------
    def locate(self, time_s: float) -> MouthPose | None:
        return self._pose

    def status(self) -> str:
        """The locator's newest word on its frames ('' after a detection): why there is none."""
        with self._lock:
            return self._status

    # --- thread -------------------------------------------------------------------------------
    def _set(self, **values: object) -> None:
        with self._lock:
            for key, value in values.items():
                setattr(self, f"_{key}", value)

    def _connect(self) -> socket.socket | None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.connect(self.path)
        except OSError as exc:
            sock.close()
            reason = exc.strerror or str(exc)
            hint = " (is swabd-locator.service running?)"
            self._set(fault=f"locator: cannot connect to {self.path}: {reason}{hint}")
            return None
        sock.settimeout(self._silence_s)  # a silent process is seen within the limit
        self._count("connects")
        self._set(fault="", last_message_s=self._clock())  # silence counts from here
        return sock

    def _run(self) -> None:
        while not self._closing.is_set():
            sock = self._connect()
            if sock is None:
                self._first.set()  # wait_ready: the reason is known now
                if self._closing.wait(self._retry_s):
                    return
                continue
            self._sock = sock
            try:
                self._read(sock)
            finally:
                self._sock = None
                sock.close()
            if self._closing.wait(self._retry_s):
                return

    def _read(self, sock: socket.socket) -> None:
        buffer = b""
        while not self._closing.is_set():
            try:
                chunk = sock.recv(4096)
            except TimeoutError:
                continue  # link_fault reports the silence from the last message's time
            except OSError as exc:
                self._set(fault=f"locator: {self.path}: {exc.strerror or exc}")
                return
            if not chunk:
                self._set(fault=f"locator: {self.path}: the locator process closed the socket")
                return
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            if len(buffer) > _MAX_LINE:
                self._set(fault=f"locator: {self.path}: a line longer than {_MAX_LINE} bytes")
                return
            for line in lines:
                if not self._message(line):
                    return

    def _message(self, line: bytes) -> bool:
        now = self._clock()
        try:
            pose, status, camera = parse_message(line, now)
        except DataError as exc:
            self._count("bad_messages")
            self._set(fault=f"locator: {self.path}: bad message: {exc}")
            return False
        self._count("messages")
        fault = f"locator: {camera}" if camera else ""
        with self._lock:
            self._last_message_s, self._status, self._fault = now, status, fault
        if pose is not None and (
            self._pose is None or pose.capture_time_s != self._pose.capture_time_s
        ):
            self._pose = pose
        self._first.set()
        return True
