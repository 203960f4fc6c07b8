"""What every device driver repeats, written once: the lifecycle, the closing event, the fault
latch, the counters and the context manager (as python-can's ``BusABC``).

The public transitions are template methods around a driver's hooks, so the order checks and
the idempotent close live here and nowhere else:

- :meth:`DeviceBase.open` -> ``_open()``: acquire the transport first, start threads last (if
  it raises, nothing is left to release and the device stays UNCONFIGURED);
- :meth:`~DeviceBase.wait_ready` -> ``_wait_ready(timeout_s)`` ('' by default);
- :meth:`~DeviceBase.activate` / :meth:`~DeviceBase.deactivate` -> ``_activate()`` /
  ``_deactivate()`` (nothing by default: the state alone gates the commands);
- :meth:`~DeviceBase.close` -> ``_close()`` once, only if the device was opened, with
  :attr:`_closing` already set (threads see it and leave);
- :meth:`~DeviceBase.link_fault` -> ``_link_fault()`` while opened; a device not opened (or
  closed) says so.

A command method starts with ``self._require_active()`` (one comparison: cheap enough for the
cycle). ``with Driver(...) as d:`` opens the device if it was not and closes it at the end.
:class:`DeviceWrapper` is the other half: a device in front of another that keeps its
lifecycle.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import Self

from swabd.core.hal import Device, Lifecycle, LifecycleError

#: how often wait_ready looks at a device that has no event to wait on, s: a poll interval, not
#: configuration (the caller's timeout, e.g. [daemon] startup_timeout_s, bounds the wait)
_POLL_S = 0.02


class DeviceBase:
    """Lifecycle, closing event, fault latch and counters of one device (module docstring).

    ``name`` starts the device's own messages ("camera", "pumps", "arm", "locator");
    ``counters`` are the keys of :meth:`stats`, all starting at 0.
    """

    def __init__(self, name: str, counters: Iterable[str] = ()) -> None:
        self.name = name
        self._lifecycle = Lifecycle.UNCONFIGURED
        self._transition = threading.Lock()  # one transition at a time (close may race)
        self._closing = threading.Event()  # set once, at close: threads leave their loops
        self._lock = threading.Lock()  # guards the counters (drivers may share it)
        self._counts: dict[str, int] = dict.fromkeys(counters, 0)
        self._latched = ""

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    def open(self) -> None:
        """UNCONFIGURED -> INACTIVE (``_open()``); raises what the transport raises."""
        with self._transition:
            self._expect(Lifecycle.UNCONFIGURED, "open")
            self._open()
            self._lifecycle = Lifecycle.INACTIVE

    def wait_ready(self, timeout_s: float) -> str:
        """'' once the device delivers (blocks up to ``timeout_s``), else the reason."""
        if self._lifecycle not in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
            raise LifecycleError(f"{self.name}: wait_ready while {self._lifecycle.value}")
        return self._wait_ready(timeout_s)

    def activate(self) -> None:
        """INACTIVE -> ACTIVE: commands are accepted."""
        with self._transition:
            self._expect(Lifecycle.INACTIVE, "activate")
            self._activate()
            self._lifecycle = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """ACTIVE -> INACTIVE: commands are refused again."""
        with self._transition:
            self._expect(Lifecycle.ACTIVE, "deactivate")
            self._deactivate()
            self._lifecycle = Lifecycle.INACTIVE

    def close(self) -> None:
        """Any state -> FINALIZED; the first call releases (``_close()``), later ones return."""
        with self._transition:
            previous = self._lifecycle
            if previous is Lifecycle.FINALIZED:
                return
            self._lifecycle = Lifecycle.FINALIZED
            self._closing.set()
            if previous is not Lifecycle.UNCONFIGURED:
                self._close()

    def link_fault(self) -> str:
        """'' while healthy, else one line; a device not open is not healthy."""
        state = self._lifecycle
        if state is Lifecycle.ACTIVE or state is Lifecycle.INACTIVE:
            return self._link_fault()
        if state is Lifecycle.UNCONFIGURED:
            return f"{self.name}: not opened yet"
        return f"{self.name}: closed"

    def __enter__(self) -> Self:
        if self._lifecycle is Lifecycle.UNCONFIGURED:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _expect(self, state: Lifecycle, transition: str) -> None:
        if self._lifecycle is not state:
            raise LifecycleError(
                f"{self.name}: {transition} while {self._lifecycle.value} (needs {state.value})"
            )

    def _require_active(self) -> None:
        """Every command's first line: refused unless ACTIVE."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            raise LifecycleError(f"{self.name}: command while {self._lifecycle.value}")

    # -- hooks (a driver overrides what it needs) -------------------------------------------
    def _open(self) -> None:
        pass

    def _wait_ready(self, timeout_s: float) -> str:
        return ""

    def _activate(self) -> None:
        pass

    def _deactivate(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _link_fault(self) -> str:
        return self._latched

    # -- helpers ------------------------------------------------------------------------------
    def _latch_fault(self, reason: str) -> None:
        """Keep the first fatal reason (a dead port, a stopped thread); none once closing
        (a read failing because close() released the port is not a fault)."""
        if not self._closing.is_set() and not self._latched:
            self._latched = reason

    @property
    def latched_fault(self) -> str:
        """The first fatal reason latched ('' none); it lasts until the device is rebuilt."""
        return self._latched

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._counts[key] += n

    def stats(self) -> dict[str, int]:
        """A copy of the counters."""
        with self._lock:
            return dict(self._counts)

    def _wait_for(self, ready: Callable[[], bool], timeout_s: float) -> bool:
        """Poll ``ready`` until true or ``timeout_s`` has passed (False; also once closing)."""
        deadline = time.monotonic() + timeout_s
        while not ready():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0 or self._closing.wait(min(_POLL_S, remaining)):
                return bool(ready())
        return True

    def _spawn(self, target: Callable[[], None], name: str) -> threading.Thread:
        """Start one of the device's threads (daemon: a hung transport never blocks exit)."""
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        return thread


class DeviceWrapper:
    """A device in front of another (fault injection, a light strip warming up): the lifecycle
    is the inner device's; a wrapper overrides what it changes (commands, samples, faults)."""

    def __init__(self, inner: Device) -> None:
        self._inner_device = inner

    @property
    def lifecycle(self) -> Lifecycle:
        return self._inner_device.lifecycle

    def open(self) -> None:
        self._inner_device.open()

    def wait_ready(self, timeout_s: float) -> str:
        return self._inner_device.wait_ready(timeout_s)

    def activate(self) -> None:
        self._inner_device.activate()

    def deactivate(self) -> None:
        self._inner_device.deactivate()

    def close(self) -> None:
        self._inner_device.close()

    def link_fault(self) -> str:
        return self._inner_device.link_fault()
