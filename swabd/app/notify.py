"""A dependency-free sd_notify client for ``Type=notify`` units.

systemd passes the notification socket in ``NOTIFY_SOCKET`` (a file-system path, or an
abstract socket name written ``@name``) and, with ``WatchdogSec=``, the watchdog interval in
``WATCHDOG_USEC`` (and the pid it is meant for in ``WATCHDOG_PID``). Messages are newline-
separated ``KEY=VALUE`` assignments sent as one datagram over ``AF_UNIX`` ``SOCK_DGRAM``
(sd_notify(3)).

:class:`Notifier` never raises into its caller: the socket is non-blocking, every failure is
counted (:attr:`Notifier.failures`, :attr:`Notifier.last_error`) and the call returns
``False``. Without ``NOTIFY_SOCKET`` (not started by systemd) every method is a no-op that
returns ``False``. A Notifier may be used from one thread at a time (the daemon's control
loop).

The daemon's use (see systemd/swabd.service)::

    notifier = Notifier.from_env()
    ...hardware checked, tactile reference captured...
    notifier.ready("idle: waiting for operator")        # READY=1 + STATUS=
    every cycle on time: notifier.watchdog_tick(time.monotonic())  # WATCHDOG=1 at 1/2 interval
    on a phase change: notifier.status("sampling: approach")
    on SIGTERM: notifier.stopping("stopping: retracting")              # STOPPING=1 + STATUS=
"""

from __future__ import annotations

import math
import os
import socket
from collections.abc import Mapping


def _one_line(text: str) -> str:
    """STATUS= values must not contain a newline (it would start a new assignment)."""
    return " ".join(str(text).split())


class Notifier:
    """sd_notify messages to systemd; a no-op when ``address`` is None."""

    def __init__(self, address: str | bytes | None, watchdog_usec: int | None = None) -> None:
        #: The socket address (str path, or bytes ``b"\\0name"`` for an abstract socket).
        self.address = address
        self._watchdog_usec = watchdog_usec
        self._sock: socket.socket | None = None
        self._last_ping: float = -math.inf
        #: Messages that could not be sent (socket missing, refused, full, ...).
        self.failures = 0
        #: The last failure as one line ("" when none).
        self.last_error = ""
        #: Messages sent.
        self.sent = 0

    @classmethod
    def from_env(
        cls, environ: Mapping[str, str] | None = None, *, unset_environment: bool = False
    ) -> Notifier:
        """The notifier systemd asked for through ``NOTIFY_SOCKET`` / ``WATCHDOG_USEC``.

        ``WATCHDOG_USEC`` is ignored when ``WATCHDOG_PID`` names another process (the variable
        was inherited). ``unset_environment`` removes the three variables from ``os.environ``
        so child processes do not inherit them (only when ``environ`` is None).
        """
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET", "")
        address: str | bytes | None = None
        notifier_error = ""
        if raw.startswith("@"):
            address = b"\0" + raw[1:].encode()
        elif raw.startswith("/"):
            address = raw
        elif raw:
            notifier_error = f"NOTIFY_SOCKET={raw!r}: unsupported address (path or @name only)"
        watchdog_usec: int | None = None
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        try:
            if usec and int(usec) > 0 and (not pid or int(pid) == os.getpid()):
                watchdog_usec = int(usec)
        except ValueError:
            notifier_error = f"WATCHDOG_USEC={usec!r} / WATCHDOG_PID={pid!r}: not integers"
        if unset_environment and environ is None:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)
        notifier = cls(address, watchdog_usec)
        if notifier_error:
            notifier.failures += 1
            notifier.last_error = notifier_error
        return notifier

    @property
    def enabled(self) -> bool:
        """True when started by systemd with a notification socket."""
        return self.address is not None

    def watchdog_interval_s(self) -> float | None:
        """systemd's watchdog interval (``WatchdogSec=``), s; None without a watchdog."""
        return None if self._watchdog_usec is None else self._watchdog_usec / 1e6

    def watchdog_ping_period_s(self) -> float | None:
        """How often to send ``WATCHDOG=1``: half the interval (sd_watchdog_enabled(3))."""
        interval = self.watchdog_interval_s()
        return None if interval is None else interval / 2.0

    def notify(self, message: str) -> bool:
        """Send one raw message (``KEY=VALUE`` lines); True when the datagram was sent."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
                )
            self._sock.sendto(message.encode("utf-8", "replace"), self.address)
        except Exception as exc:  # never into the caller (the control loop)
            self.failures += 1
            self.last_error = f"sd_notify to {self.address!r}: {exc}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (start-up finished: hardware checked), with an optional ``STATUS=``."""
        return self.notify("READY=1" if status is None else f"READY=1\nSTATUS={_one_line(status)}")

    def status(self, text: str) -> bool:
        """``STATUS=text``: the phase shown by ``systemctl status``."""
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        """``WATCHDOG=1`` now (while the loop runs its cycles on time)."""
        return self.notify("WATCHDOG=1")

    def watchdog_tick(self, now: float) -> bool:
        """``WATCHDOG=1`` if half the interval has passed since the last ping (``now`` on the
        monotonic clock, s); call it every cycle that met its deadline. False when not due or
        no watchdog."""
        period = self.watchdog_ping_period_s()
        if period is None or self.address is None or now - self._last_ping < period:
            return False
        self._last_ping = now
        return self.watchdog()

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1`` (shutdown begun), with an optional ``STATUS=``."""
        return self.notify(
            "STOPPING=1" if status is None else f"STOPPING=1\nSTATUS={_one_line(status)}"
        )

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
