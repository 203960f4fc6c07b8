"""`swabd ctl` on an installed robot (issue 15, item 1): it finds the configuration and the
socket by itself, ``--socket`` needs no configuration, a path that is no socket is named as
such, and ``reset`` shows the latched fault and asks before it clears it."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from swabd.app import ctl, install_paths
from swabd.app.cli import main
from swabd.app.ctl import ControlClient, ControlServer, ControlSettings
from swabd.app.registry import load_section

ROOT = Path(__file__).resolve().parents[1]


class Held:
    """A daemon held in HOLD by what a previous run left, until a reset."""

    def __init__(self) -> None:
        self.fault = "previous run ended with a latched fault (watchdog restart): reset required"
        self.calls: list[tuple[str, dict[str, Any]]] = []

    def __call__(self, cmd: str, args: dict[str, Any]) -> dict[str, Any]:
        self.calls.append((cmd, args))
        if cmd == "status":
            return {"ok": True, "phase": "hold" if self.fault else "idle", "fault": self.fault}
        if cmd == "reset":
            cleared, self.fault = self.fault, ""
            return {"ok": True, "cleared": cleared or "nothing latched", "phase": "idle"}
        return {"ok": True}


@pytest.fixture
def held() -> Iterator[tuple[Held, ControlSettings]]:
    directory = Path(tempfile.mkdtemp(prefix="swi", dir="/tmp"))
    shipped = load_section(ROOT / "config.toml", ControlSettings)
    settings = dataclasses.replace(shipped, socket_path=str(directory / "control.sock"))
    handler = Held()
    server = ControlServer(settings, handler)
    server.start()
    try:
        yield handler, settings
    finally:
        server.close()
        for child in directory.iterdir():
            child.unlink()
        directory.rmdir()


def test_socket_alone_reads_no_configuration(
    held: tuple[Held, ControlSettings],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, settings = held
    monkeypatch.chdir(tmp_path)  # no ./config.toml here
    monkeypatch.setattr(install_paths, "CONFIG_SEARCH", ("config.toml", str(tmp_path / "no")))
    monkeypatch.delenv(install_paths.CONFIG_ENV, raising=False)
    assert main(["ctl", "status", "--socket", settings.socket_path]) == 0
    assert "phase: hold" in capsys.readouterr().out


def test_ctl_finds_the_installed_configuration(
    held: tuple[Held, ControlSettings],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Without --config: ./config.toml (absent here), then the installed one, which names the
    socket; with no configuration anywhere, the unit's socket /run/swabd/control.sock."""
    _, settings = held
    installed = tmp_path / "etc-swabd-config.toml"
    text = (ROOT / "config.toml").read_text()
    installed.write_text(text.replace(install_paths.SOCKET_PATH, settings.socket_path))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.delenv(install_paths.CONFIG_ENV, raising=False)
    monkeypatch.setattr(install_paths, "CONFIG_SEARCH", ("config.toml", str(installed)))
    assert main(["ctl", "status"]) == 0
    assert "phase: hold" in capsys.readouterr().out
    monkeypatch.setattr(install_paths, "CONFIG_SEARCH", ("config.toml", str(tmp_path / "none")))
    monkeypatch.setattr(install_paths, "SOCKET_PATH", str(tmp_path / "run" / "control.sock"))
    assert main(["ctl", "status"]) == 2
    assert f"no control socket at {tmp_path / 'run' / 'control.sock'}" in capsys.readouterr().err


def test_other_commands_say_where_they_looked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(install_paths.CONFIG_ENV, raising=False)
    monkeypatch.setattr(install_paths, "CONFIG_SEARCH", ("config.toml", str(tmp_path / "no")))
    assert main(["check-config"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no configuration found" in err and "--config" in err


def test_a_path_that_is_no_socket_is_not_called_stale(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["ctl", "status", "--socket", "/etc/passwd"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "/etc/passwd is a regular file, not a control socket" in err and "stale" not in err


def test_reset_shows_the_latch_and_asks(held: tuple[Held, ControlSettings]) -> None:
    handler, settings = held
    client = ControlClient(settings.socket_path, 5.0)
    asked: list[str] = []

    def no(prompt: str) -> str:
        asked.append(prompt)
        return "n"

    assert ctl.run_cli(client, "reset", None, False, ask=no) == 1
    assert asked and [c for c, _ in handler.calls] == ["status"]  # nothing sent
    assert handler.fault

    def yes(prompt: str) -> str:
        return "y"

    assert ctl.run_cli(client, "reset", "seen it", False, ask=yes) == 0
    assert handler.calls[-1] == ("reset", {"reason": "seen it"})
    assert not handler.fault


def test_reset_without_a_terminal_needs_yes(
    held: tuple[Held, ControlSettings], capsys: pytest.CaptureFixture[str]
) -> None:
    handler, settings = held
    assert main(["ctl", "reset", "--socket", settings.socket_path]) == 1
    err = capsys.readouterr().err
    assert "latched: previous run ended with a latched fault (watchdog restart)" in err
    assert "confirm with --yes" in err
    assert [c for c, _ in handler.calls] == ["status"]
    assert main(["ctl", "reset", "--yes", "--socket", settings.socket_path]) == 0
    out = capsys.readouterr().out
    assert "cleared: previous run ended with a latched fault (watchdog restart)" in out
    assert main(["ctl", "status", "--socket", settings.socket_path]) == 0
    assert "phase: idle" in capsys.readouterr().out


def test_the_operators_command_does_not_load_the_whole_program() -> None:
    """`swabd ctl` is started again and again by an operator (and polled by scripts) on the
    daemon's own 2-core PC: it must not import the drivers, OpenCV and the simulator (~1 s of
    CPU each time) as the rest of `swabd` does."""
    program = (
        "import sys\n"
        "from swabd.app.entry import main\n"
        "status = main(['ctl', 'status', '--socket', '/nonexistent/control.sock'])\n"
        "print(status, 'swabd.app.cli' in sys.modules, 'cv2' in sys.modules)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", program], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert done.stdout.split() == ["2", "False", "False"], done.stdout + done.stderr
    assert "no control socket at /nonexistent/control.sock" in done.stderr
