"""systemd/swabd.service passes `systemd-analyze verify` without a single warning.

`systemd-analyze verify` exits 0 on unknown keys and unparsable values ("Unknown key ...,
ignoring", "Failed to parse ..., ignoring"), so the test fails on any line it prints about the
unit. The shipped ExecStart (/opt/swabd/.venv/bin/swabd) does not exist on a development
machine and verify reports exactly that ("Command ... is not executable"); the main check
therefore runs on a copy whose ExecStart points at an existing binary, and the original is
checked separately with only that one message allowed.
"""

from __future__ import annotations

import configparser
import shutil
import subprocess
from pathlib import Path

import pytest

from swabd.app.install_paths import LOCATOR_SOCKET_PATH, ROBOT_PATHS

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "swabd.service"
EXEC_START = "ExecStart=/opt/swabd/.venv/bin/swabd run --config /etc/swabd/config.toml"
ANALYZE = shutil.which("systemd-analyze")

pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def _verify(unit: Path) -> tuple[int, list[str]]:
    """Exit code and the output lines that concern ``unit`` (its file name in them)."""
    assert ANALYZE is not None
    proc = subprocess.run(
        [ANALYZE, "verify", "--man=no", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = (proc.stdout + proc.stderr).splitlines()
    return proc.returncode, [line for line in lines if unit.name in line]


def _copy_with_exec_start(tmp_path: Path, exec_start: str, extra: str = "") -> Path:
    text = UNIT.read_text()
    assert text.count(EXEC_START + "\n") == 1
    text = text.replace(EXEC_START, f"ExecStart={exec_start}")
    if extra:
        text = text.replace("[Service]\n", f"[Service]\n{extra}\n", 1)
    copy = tmp_path / "swabd.service"
    copy.write_text(text)
    return copy


def test_unit_verifies_without_warnings(tmp_path: Path) -> None:
    copy = _copy_with_exec_start(tmp_path, f"{shutil.which('true') or '/bin/true'} run")
    code, lines = _verify(copy)
    assert lines == [], "\n".join(lines)
    assert code == 0


def test_original_unit_only_misses_the_install_path() -> None:
    code, lines = _verify(UNIT)
    if Path("/opt/swabd/.venv/bin/swabd").exists():
        assert (code, lines) == (0, [])
        return
    # the one expected message: the daemon is not installed on this machine
    assert lines == [
        "swabd.service: Command /opt/swabd/.venv/bin/swabd is not executable: "
        "No such file or directory"
    ], "\n".join(lines)


def test_the_check_catches_bad_keys(tmp_path: Path) -> None:
    """The filter is not vacuous: an unknown key and a bad value are reported (and exit 0)."""
    copy = _copy_with_exec_start(tmp_path, "/bin/true", extra="WatchdogSecs=1s\nRestartSec=soon")
    _, lines = _verify(copy)
    assert any("Unknown key" in line and "WatchdogSecs" in line for line in lines), lines
    assert any("Failed to parse" in line for line in lines), lines


def test_unit_settings_the_daemon_relies_on() -> None:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment, method-assign]  # configparser's hook
    parser.read_string(UNIT.read_text())
    service = parser["Service"]
    assert service["Type"] == "notify"
    assert service["NotifyAccess"] == "main"
    assert service["ExecStart"] == EXEC_START.partition("=")[2]
    assert service["WatchdogSec"] == "1s"
    assert service["Restart"] == "on-failure"
    assert service["KillSignal"] == "SIGTERM"
    assert service["RuntimeDirectory"] == "swabd"  # /run/swabd/control.sock in config.toml
    assert service["UMask"] == "0007"
    assert service["ProtectSystem"] == "strict"
    assert service["DevicePolicy"] == "closed"
    assert service["LimitMEMLOCK"] == "infinity"
    assert int(service["LimitRTPRIO"]) >= 80  # config.toml [loop] realtime_priority
    assert "CPUSchedulingPolicy" not in service
    assert parser["Unit"]["StartLimitBurst"] and parser["Unit"]["StartLimitIntervalSec"]


LOCATOR_UNIT = ROOT / "systemd" / "swabd-locator.service"
LOCATOR_EXEC = "ExecStart=/opt/swabd/.venv/bin/swabd locator --config /etc/swabd/config.toml"


def test_locator_unit_verifies_without_warnings(tmp_path: Path) -> None:
    text = LOCATOR_UNIT.read_text()
    assert text.count(LOCATOR_EXEC + "\n") == 1
    copy = tmp_path / LOCATOR_UNIT.name
    copy.write_text(text.replace(LOCATOR_EXEC, f"ExecStart={shutil.which('true') or '/bin/true'}"))
    code, lines = _verify(copy)
    assert lines == [], "\n".join(lines)
    assert code == 0


def test_locator_unit_serves_the_configured_socket_without_ip() -> None:
    keys = dict(line.split("=", 1) for line in LOCATOR_UNIT.read_text().splitlines() if "=" in line)
    assert keys["IPAddressDeny"] == "any"
    assert keys["RestrictAddressFamilies"].split() == ["AF_UNIX", "AF_NETLINK"]
    assert f"/run/{keys['RuntimeDirectory']}/locator.sock" == LOCATOR_SOCKET_PATH
    assert ROBOT_PATHS["daemon.locator_socket"] == LOCATOR_SOCKET_PATH
    assert keys["User"] == "swabd"  # the daemon (user swabd) may connect to its 0660 socket
    daemon = UNIT.read_text()
    assert "Wants=swabd-locator.service\n" in daemon and "IPAddressDeny=any\n" in daemon
