"""sd_notify client: exact datagrams on a fake NOTIFY_SOCKET, watchdog timing, no-op, failures."""

from __future__ import annotations

import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from swabd.app.notify import Notifier


@pytest.fixture
def notify_socket() -> Iterator[tuple[str, socket.socket]]:
    """A datagram socket standing in for systemd's (short path: sun_path is 108 bytes)."""
    directory = tempfile.mkdtemp(prefix="sdn", dir="/tmp")
    path = os.path.join(directory, "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(1.0)
    try:
        yield path, sock
    finally:
        sock.close()
        os.unlink(path)
        os.rmdir(directory)


def _recv(sock: socket.socket) -> bytes:
    return sock.recv(4096)


def test_messages_are_exact(notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert notifier.enabled
    assert notifier.ready("idle: waiting for operator")
    assert _recv(sock) == b"READY=1\nSTATUS=idle: waiting for operator"
    assert notifier.ready()
    assert _recv(sock) == b"READY=1"
    assert notifier.status("sampling:\napproach")  # a newline would start a new assignment
    assert _recv(sock) == b"STATUS=sampling: approach"
    assert notifier.watchdog()
    assert _recv(sock) == b"WATCHDOG=1"
    assert notifier.stopping()
    assert _recv(sock) == b"STOPPING=1"
    assert notifier.stopping("stopping: retracting")
    assert _recv(sock) == b"STOPPING=1\nSTATUS=stopping: retracting"
    assert (notifier.sent, notifier.failures) == (6, 0)
    notifier.close()


def test_abstract_socket_address() -> None:
    name = f"swabd-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    sock.settimeout(1.0)
    try:
        notifier = Notifier.from_env({"NOTIFY_SOCKET": "@" + name})
        assert notifier.watchdog()
        assert sock.recv(100) == b"WATCHDOG=1"
    finally:
        sock.close()


def test_watchdog_interval_and_tick(notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
    notifier = Notifier.from_env(env)
    assert notifier.watchdog_interval_s() == 1.0
    assert notifier.watchdog_ping_period_s() == 0.5
    # first healthy cycle pings at once, then only every half interval
    sent = [notifier.watchdog_tick(t) for t in (10.0, 10.2, 10.49, 10.5, 10.9, 11.0)]
    assert sent == [True, False, False, True, False, True]
    assert [_recv(sock) for _ in range(3)] == [b"WATCHDOG=1"] * 3


def test_watchdog_pid_of_another_process_is_ignored() -> None:
    env = {"NOTIFY_SOCKET": "/nonexistent", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}
    notifier = Notifier.from_env(env)
    assert notifier.watchdog_interval_s() is None
    assert not notifier.watchdog_tick(0.0)
    assert Notifier.from_env({"WATCHDOG_USEC": "2000000"}).watchdog_interval_s() == 2.0


def test_noop_without_notify_socket() -> None:
    notifier = Notifier.from_env({})
    assert not notifier.enabled
    assert notifier.watchdog_interval_s() is None
    assert not notifier.ready("x")
    assert not notifier.status("x")
    assert not notifier.watchdog()
    assert not notifier.watchdog_tick(1.0)
    assert not notifier.stopping()
    assert (notifier.sent, notifier.failures) == (0, 0)


def test_failures_are_counted_never_raised(tmp_path: Path) -> None:
    notifier = Notifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "absent")})
    assert not notifier.ready("x")
    assert not notifier.watchdog()
    assert notifier.failures == 2
    assert "absent" in notifier.last_error and "\n" not in notifier.last_error
    bad = Notifier.from_env({"NOTIFY_SOCKET": "vsock:2:1", "WATCHDOG_USEC": "abc"})
    assert not bad.enabled
    assert bad.failures == 1 and bad.last_error
    assert not bad.watchdog()


def test_unset_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "/run/systemd/notify")
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    notifier = Notifier.from_env(unset_environment=True)
    assert notifier.address == "/run/systemd/notify"
    assert notifier.watchdog_interval_s() == 1.0
    assert not {"NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"} & set(os.environ)
