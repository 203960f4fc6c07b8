"""The install steps of systemd/README.md work as written (issue 15, item 1): the same check as
``make install-check`` (tests/install_check.py): systemd/install.sh into a staged root, the
daemon started as its unit starts it (user, groups, umask, working directory, NOTIFY_SOCKET with
an enforced watchdog) against ``swabd sim-serve``, one sampling through ``swabd ctl``, SIGTERM,
the log in the log directory.

It skips only where it cannot run at all: not root (it creates the swabd system user and
root-owned directories; CI runs as root), or without /usr/bin/python3.11 or util-linux's
prlimit/setpriv/runuser. A failed pip install (no registry) is a failure, not a skip.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from swabd.app import install_paths
from swabd.app.robot_config import robot_values

from . import install_check

WHY = install_check.missing_prerequisite()


@pytest.mark.skipif(bool(WHY), reason=WHY or "runs")
def test_install_as_written_then_a_sampling_under_the_units_settings() -> None:
    root = install_check.make_root()
    report: list[str] = []
    try:
        install_check.install_check(root, 1, report)
    except install_check.InstallCheckError as exc:
        pytest.fail(f"install check: {exc}\n" + "\n".join(report))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    text = "\n".join(report)
    assert "sampling: done" in text
    assert "STOPPING=1" in text and "exit 0" in text
    assert f"{root}/var/log/swabd/swabd-" in text


def test_the_robot_paths_are_the_units_directories() -> None:
    """The configuration install.sh writes names the unit's directories (swabd.service)."""
    unit = (install_check.ROOT_DIR / "systemd" / "swabd.service").read_text()
    for directive in ("StateDirectory=swabd", "LogsDirectory=swabd", "RuntimeDirectory=swabd"):
        assert directive in unit
    assert f"--config {install_paths.CONFIG_PATH}" in unit
    assert f"ExecStart={install_paths.VENV_DIR}/bin/swabd run" in unit
    values = robot_values()
    assert values["daemon.log_dir"] == "/var/log/swabd"
    assert values["control.socket_path"] == "/run/swabd/control.sock"
    assert all(
        values[key].startswith("/var/lib/swabd/")
        for key in ("daemon.state_file", "force.calibration_file", "calibration.grip_file")
    )


@pytest.mark.skipif(bool(WHY), reason=WHY or "runs")
def test_install_sh_refuses_an_interpreter_under_root(tmp_path: Path) -> None:
    """A venv made from a pyenv interpreter under /root fails as the swabd user (Permission
    denied) and ProtectHome=yes hides it: install.sh refuses it before it makes anything."""
    home = Path(tempfile.mkdtemp(prefix="swabd-python-", dir="/root"))
    try:
        python = home / "python3.11"
        shutil.copy2(install_check.SYSTEM_PYTHON, python)
        done = subprocess.run(
            [
                "bash",
                str(install_check.ROOT_DIR / "systemd" / "install.sh"),
                "--root",
                str(tmp_path / "root"),
                "--python",
                str(python),
            ],
            capture_output=True,
            text=True,
            check=False,
        )
    finally:
        shutil.rmtree(home)
    assert done.returncode == 1
    assert done.stderr.count("\n") == 1 and "ProtectHome=yes" in done.stderr, done.stderr
    assert not (tmp_path / "root" / "opt").exists()


def test_the_readme_steps_are_the_ones_checked() -> None:
    """systemd/README.md's steps run install.sh (what the install check runs, with --root),
    then check-config and the unit; the paths it names are install_paths'."""
    text = (install_check.ROOT_DIR / "systemd" / "README.md").read_text()
    steps = text.split("## Steps (as root)", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    commands = [line.split("#")[0].strip() for line in steps.splitlines()]
    commands = [c for c in commands if c]
    assert "/opt/swabd/systemd/install.sh" in commands
    assert commands.index("/opt/swabd/systemd/install.sh") < commands.index("swabd check-config")
    assert commands[-3:] == [
        "systemctl enable --now swabd",
        "systemctl status swabd",
        "journalctl -u swabd -f",
    ]
    for path in (
        install_paths.CONFIG_PATH,
        install_paths.SOCKET_PATH,
        install_paths.LOG_DIR,
        install_paths.CALIBRATION_DIR,
        install_paths.VENV_DIR,
    ):
        assert f"`{path}" in text, path
