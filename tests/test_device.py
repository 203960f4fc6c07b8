"""swabd.core.device: the lifecycle every driver shares, its order checks and idempotent close."""

from __future__ import annotations

import threading

import pytest

from swabd.core.device import DeviceBase, DeviceWrapper
from swabd.core.hal import Lifecycle, LifecycleError


class Recorder(DeviceBase):
    """A driver that records its hooks and runs one thread until closing."""

    def __init__(self, fail_open: bool = False) -> None:
        super().__init__("thing", ("reads",))
        self.calls: list[str] = []
        self.fail_open = fail_open
        self.thread: threading.Thread | None = None

    def _open(self) -> None:
        if self.fail_open:
            raise OSError("no such port")
        self.calls.append("open")
        self.thread = self._spawn(self._run, "recorder")

    def _run(self) -> None:
        while not self._closing.wait(0.001):
            self._count("reads")

    def _activate(self) -> None:
        self.calls.append("activate")

    def _deactivate(self) -> None:
        self.calls.append("deactivate")

    def _close(self) -> None:
        self.calls.append("close")
        assert self.thread is not None
        self.thread.join(1.0)

    def command(self) -> None:
        self._require_active()
        self.calls.append("command")


def test_the_lifecycle_in_order_with_commands_only_while_active() -> None:
    d = Recorder()
    assert d.lifecycle is Lifecycle.UNCONFIGURED and d.thread is None  # no I/O, no thread
    assert d.link_fault() == "thing: not opened yet"
    with pytest.raises(LifecycleError, match="thing: wait_ready while unconfigured"):
        d.wait_ready(0.0)
    d.open()
    assert d.lifecycle is Lifecycle.INACTIVE and d.link_fault() == "" and d.wait_ready(0.0) == ""
    assert d._wait_for(lambda: d.stats()["reads"] > 0, 2.0)  # its thread runs from open()
    with pytest.raises(LifecycleError, match="thing: command while inactive"):
        d.command()
    d.activate()
    d.command()
    d.deactivate()
    with pytest.raises(LifecycleError):
        d.command()
    d.activate()
    d.close()
    assert d.calls == ["open", "activate", "command", "deactivate", "activate", "close"]
    assert d.lifecycle is Lifecycle.FINALIZED and d.link_fault() == "thing: closed"
    assert d.thread is not None and not d.thread.is_alive()


def test_transitions_out_of_order_are_refused() -> None:
    d = Recorder()
    with pytest.raises(LifecycleError, match="activate while unconfigured"):
        d.activate()
    d.open()
    with pytest.raises(LifecycleError, match="open while inactive"):
        d.open()
    with pytest.raises(LifecycleError, match="deactivate while inactive"):
        d.deactivate()
    d.close()
    with pytest.raises(LifecycleError, match="open while finalized"):
        d.open()


def test_close_is_idempotent_and_releases_only_what_was_opened() -> None:
    never = Recorder()
    never.close()
    never.close()
    assert never.calls == [] and never.lifecycle is Lifecycle.FINALIZED
    d = Recorder()
    d.open()
    closers = [threading.Thread(target=d.close) for _ in range(4)]
    for t in closers:
        t.start()
    for t in closers:
        t.join()
    assert d.calls.count("close") == 1


def test_a_failed_open_leaves_nothing_to_release() -> None:
    d = Recorder(fail_open=True)
    with pytest.raises(OSError):
        d.open()
    assert d.lifecycle is Lifecycle.UNCONFIGURED
    d.close()
    assert d.calls == []


def test_context_manager_opens_and_closes() -> None:
    with Recorder() as d:
        assert d.lifecycle is Lifecycle.INACTIVE
    assert d.lifecycle is Lifecycle.FINALIZED and d.calls == ["open", "close"]


def test_the_fault_latch_keeps_the_first_reason_and_none_while_closing() -> None:
    d = Recorder()
    d.open()
    d._latch_fault("thing: port vanished")
    d._latch_fault("thing: second")
    assert d.link_fault() == "thing: port vanished" == d.latched_fault
    late = Recorder()
    late.open()
    late.close()
    late._latch_fault("thing: read failed after close")
    assert late.latched_fault == ""


def test_wait_for_returns_false_at_the_timeout_and_at_close() -> None:
    d = Recorder()
    d.open()
    assert not d._wait_for(lambda: False, 0.05)
    threading.Timer(0.05, d.close).start()
    assert not d._wait_for(lambda: False, 5.0)  # woken by the closing event, not the timeout


def test_a_wrapper_keeps_the_inner_lifecycle() -> None:
    inner = Recorder()
    wrapper = DeviceWrapper(inner)
    wrapper.open()
    wrapper.activate()
    assert inner.lifecycle is Lifecycle.ACTIVE is wrapper.lifecycle
    wrapper.deactivate()
    wrapper.close()
    assert inner.calls == ["open", "activate", "deactivate", "close"]
