"""``swabd.core.hal.MouthLocator`` from an HTTP JSON endpoint (``swabd sim-serve``'s ``/mouth``).

The endpoint answers ``GET`` with ``{"point_m": [x, y, z], "axis": [x, y, z]}`` in the world
(arm base) frame. A background thread (started by ``open()``; the constructor does no I/O)
does every fetch; :meth:`locate` only returns the newest cached
:class:`~swabd.core.hal.MouthPose` and never blocks on I/O.

Freshness: the pose's ``capture_time_s`` is ``clock()`` when its fetch completed (the clock the
cycle runs on), and the sequencer drops detections older than ``locate_max_age_s``. So the
thread keeps fetching every ``refresh_interval_s`` while :meth:`locate` is being called (like a
detector running while LOCATE asks for it) and goes idle ``idle_after_s`` after the last call
(``[locator]``, :class:`LocatorLinkSettings`). One fetch is made at ``open()``, so a wrong URL
shows in :meth:`link_fault` before any motion.

Limits: no authentication, loopback use only; a failed fetch is retried at the refresh period
(the last good pose stays cached and ages out through its timestamp).
"""

from __future__ import annotations

import json
import math
import threading
import time
import urllib.request
from collections.abc import Callable

import numpy as np

from swabd.core.config import param, settings_class
from swabd.core.device import DeviceBase
from swabd.core.errors import DataError
from swabd.core.hal import MouthPose


@settings_class
class LocatorLinkSettings:
    """[locator]: the host side of the mouth detection endpoint (its URL: [daemon] locator_url)."""

    request_timeout_s: float = param("a fetch not answered within this fails", min=0.01, max=10.0)
    refresh_interval_s: float = param("fetch period while LOCATE asks", min=0.005, max=10.0)
    idle_after_s: float = param("stop fetching this long after the last locate()", min=0.01)
    silence_limit_s: float = param(
        "Unix-socket locator: no message for this long is a link fault", min=0.05, max=10.0
    )


def parse_mouth(payload: object) -> tuple[np.ndarray, np.ndarray]:
    """(point_m, unit axis) from the endpoint's JSON; DataError if malformed."""
    if not isinstance(payload, dict):
        raise DataError("mouth: not a JSON object")
    out = []
    for key in ("point_m", "axis"):
        value = payload.get(key)
        if not isinstance(value, list) or len(value) != 3:
            raise DataError(f"mouth: {key!r} must be a list of 3 numbers")
        try:
            vec = np.array([float(v) for v in value])
        except (TypeError, ValueError):
            raise DataError(f"mouth: {key!r} must be a list of 3 numbers") from None
        if not np.all(np.isfinite(vec)):
            raise DataError(f"mouth: {key!r} is not finite")
        out.append(vec)
    point, axis = out
    norm = float(np.linalg.norm(axis))
    if not norm > 1e-9:
        raise DataError("mouth: 'axis' has zero length")
    return point, axis / norm


class HttpMouthLocator(DeviceBase):
    """The mouth detection served at ``url``; see the module docstring."""

    def __init__(
        self,
        url: str,
        settings: LocatorLinkSettings,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__("locator")
        self.url = url
        self._clock = clock
        self._timeout_s = settings.request_timeout_s
        self._refresh_s = settings.refresh_interval_s
        self._idle_s = settings.idle_after_s
        self._pose: MouthPose | None = None
        self._fault = "locator: no detection fetched yet"
        self._last_request = -math.inf
        self._wake = threading.Event()
        self._fetched = threading.Event()
        self.fetches = 0
        self.failures = 0
        self._thread: threading.Thread | None = None

    # --- lifecycle (swabd.core.device) ------------------------------------------------------
    def _open(self) -> None:
        self._last_request = self._clock()  # the first fetch happens at once
        self._wake.set()
        self._thread = self._spawn(self._run, "locator-http")

    def _wait_ready(self, timeout_s: float) -> str:
        """Wait for the first fetch to finish; '' if it succeeded, else the fault."""
        self._fetched.wait(timeout_s)
        return self._fault if self._pose is None or self._fault else ""

    def _close(self) -> None:
        self._wake.set()
        assert self._thread is not None
        self._thread.join(timeout=self._timeout_s + 1.0)

    def _link_fault(self) -> str:
        """'' when the last fetch succeeded, else why it failed."""
        return self._fault

    # --- hal.MouthLocator ---------------------------------------------------------------
    def locate(self, time_s: float) -> MouthPose | None:
        self._last_request = self._clock()
        if not self._wake.is_set():
            self._wake.set()
        return self._pose

    # --- thread -------------------------------------------------------------------------
    def _fetch(self) -> None:
        try:
            with urllib.request.urlopen(self.url, timeout=self._timeout_s) as reply:
                payload = json.loads(reply.read().decode("utf-8"))
            point, axis = parse_mouth(payload)
        except (OSError, ValueError) as exc:  # URLError, timeouts, JSON errors are these
            self.failures += 1
            self._fault = f"locator: {self.url}: {exc}"
            return
        self.fetches += 1
        self._pose = MouthPose(point, axis, self._clock())
        self._fault = ""

    def _run(self) -> None:
        while not self._closing.is_set():
            self._wake.wait()
            if self._closing.is_set():
                return
            if self._clock() - self._last_request > self._idle_s:
                self._wake.clear()  # nobody is asking: sleep until locate() is called
                if self._clock() - self._last_request <= self._idle_s:
                    self._wake.set()  # a request raced the clear
                continue
            self._fetch()
            self._fetched.set()
            if self._closing.wait(self._refresh_s):
                return
