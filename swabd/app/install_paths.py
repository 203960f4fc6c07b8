"""Where an installed swabd lives (systemd/README.md, "Paths"), and how a command finds its
configuration when no ``--config`` is given.

The unit (systemd/swabd.service) and the install script (systemd/install.sh) use these paths;
``tests/test_install.py`` checks that they agree. :data:`ROBOT_PATHS` are the path keys of
config.toml that an install rewrites to absolute paths (``python -m swabd.app.robot_config``):
in the repository they are relative (the simulator's calibration, ``logs/``), on the robot
they name the unit's directories.
"""

from __future__ import annotations

import os
from pathlib import Path

from swabd.core.config import ConfigError

#: The robot's configuration (the unit's ``ExecStart=... --config``; ConfigurationDirectory).
CONFIG_PATH = "/etc/swabd/config.toml"
#: The control socket (``[control] socket_path``; the unit's RuntimeDirectory is /run/swabd).
SOCKET_PATH = "/run/swabd/control.sock"
STATE_DIR = "/var/lib/swabd"  # StateDirectory=swabd: the latch, the calibration files
LOG_DIR = "/var/log/swabd"  # LogsDirectory=swabd: the MCAP logs
CALIBRATION_DIR = f"{STATE_DIR}/calibration"
#: The locator process's socket (``[daemon] locator_socket``; systemd/swabd-locator.service's
#: RuntimeDirectory=swabd-locator: its own, so neither unit's stop removes the other's socket).
LOCATOR_SOCKET_PATH = "/run/swabd-locator/locator.sock"
#: The virtual environment the unit runs (``ExecStart=``), made from a system interpreter.
VENV_DIR = "/opt/swabd/.venv"

#: config.toml's path keys and their values on the robot (dotted key -> absolute path).
ROBOT_PATHS: dict[str, str] = {
    "daemon.log_dir": LOG_DIR,
    "daemon.state_file": f"{STATE_DIR}/swabd.state",
    "control.socket_path": SOCKET_PATH,
    "daemon.locator_socket": LOCATOR_SOCKET_PATH,
    "force.calibration_file": f"{CALIBRATION_DIR}/force.json",
    "calibration.reference_file": f"{CALIBRATION_DIR}/reference.npz",
    "calibration.grip_file": f"{CALIBRATION_DIR}/grip.json",
}

#: The environment variable that names the configuration (before the search below).
CONFIG_ENV = "SWABD_CONFIG"
#: Looked for in this order when neither --config nor $SWABD_CONFIG is given: the working
#: directory (a checkout: `make sim`), then the installed robot's.
CONFIG_SEARCH = ("config.toml", CONFIG_PATH)


def _present(path: str) -> bool:
    """True if ``path`` exists, or exists but cannot be looked at (the loader then says why:
    e.g. an operator not in the swabd group, whose /etc/swabd is closed to them)."""
    try:
        os.stat(path)
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def find_config(given: str | None) -> str | None:
    """The configuration to read: ``given`` (--config), else ``$SWABD_CONFIG``, else the first
    of :data:`CONFIG_SEARCH` that exists; None when there is none."""
    if given:
        return given
    named = os.environ.get(CONFIG_ENV, "")
    if named:
        return named
    return next((path for path in CONFIG_SEARCH if _present(path)), None)


def require_config(given: str | None) -> str:
    """:func:`find_config`, or ConfigError (one line) saying where it looked."""
    path = find_config(given)
    if path is None:
        where = ", ".join(f"./{p}" if not Path(p).is_absolute() else p for p in CONFIG_SEARCH)
        raise ConfigError(
            f"no configuration found (looked for ${CONFIG_ENV}, {where}): give --config PATH"
        )
    return path
