"""``swabd check-config``: the configuration, and every file and device it names.

The loader has already checked each key's type and range (a bad key is one ConfigError line
before this runs). Here each file the configuration names is opened and validated the way
``swabd run`` will at start-up, and each device path is looked at, so an install that would
stop at once says so now, all at once, one line per problem:

- the force, bare-film reference and grip calibrations (:mod:`swabd.calibration.files`: the
  same loaders and the same checks against the settings as the daemon's);
- the contact FCN's model (``[tactile] fcn_model_file``, with the fcn extractor) and the
  sensing-area mask image (``[tactile] sensing_mask_file``);
- the devices, unless skipped: the camera's device node or file (a stream URL is not probed),
  the pump controller's serial port (empty means none configured), the arm's CAN interface
  (socketcan: ``/sys/class/net/<channel>``; slcan: its serial device), the mouth locator
  (``[daemon] locator_socket``: a Unix socket the locator process made; else
  ``locator_url``; both empty means LOCATE can never find the mouth). A device is only
  looked at (it exists, this user may read and write it); nothing is opened, the daemon may
  be running. ``--devices FILE`` applies a ``swabd sim-serve`` paths file as ``swabd run`` does.

Exit status 0 and ``PATH: ok (...)`` when nothing is wrong, else each problem as
``swabd: PATH: ...`` on stderr and exit 2.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from pathlib import Path

from drivers.camera import source_kind
from swabd.app.devices import DevicePaths, locator_socket, read_devices_file, where
from swabd.app.registry import Config
from swabd.calibration.files import (
    force_file,
    grip_file,
    load_force,
    load_grip,
    load_reference_check,
    reference_file,
)
from swabd.core.errors import SwabdError
from swabd.sensing.tactile import sensing_area
from swabd.sensing.tactile_fcn import check_model


def _problem(check: Callable[[], object]) -> str:
    """'' when ``check`` passes, else its one line (a SwabdError's, or an OS or value error)."""
    try:
        check()
    except (SwabdError, OSError, ValueError) as exc:
        return " ".join(str(exc).split())
    return ""


def file_problems(config: Config) -> tuple[list[str], list[str]]:
    """(problems, the files that were checked): each named file opened and validated."""
    problems: list[str] = []
    checked: list[str] = [str(force_file(config))]
    line = _problem(lambda: load_force(config))
    if line:
        problems.append(f"force.calibration_file: {line}")
    optional: tuple[tuple[str, Path | None, Callable[[Config], object]], ...] = (
        ("calibration.reference_file", reference_file(config), load_reference_check),
        ("calibration.grip_file", grip_file(config), load_grip),
    )
    for key, path, loader in optional:
        if path is not None:
            checked.append(str(path))
            line = _problem(functools.partial(loader, config))
            if line:
                problems.append(f"{key}: {line}")
    t = config.tactile
    if t.extractor == "fcn":
        checked.append(t.fcn_model_file or "the packaged contact FCN")
        line = _problem(lambda: check_model(t))
        if line:
            problems.append(f"tactile.{line}" if line.startswith("fcn_") else f"tactile: {line}")
    if t.sensing_mask_file:
        checked.append(t.sensing_mask_file)
        line = _problem(lambda: sensing_area(t))
        if line:
            problems.append(line)
    return problems, checked


def _node(key: str, path: str, what: str) -> str:
    """'' if the device node or file ``path`` exists and this user may read and write it."""
    try:
        os.stat(path)  # follows a /dev/.../by-id symlink
    except OSError as exc:
        return f"{key}: {what} {path!r}: {exc.strerror or exc}"
    if not os.access(path, os.R_OK | os.W_OK):
        return (
            f"{key}: {what} {path!r}: no read/write permission for this user (the service has "
            "the video and dialout groups: systemd/README.md, 'Devices and groups')"
        )
    return ""


def device_problems(config: Config, paths: DevicePaths) -> list[str]:
    """One line per device that ``swabd run`` could not open as configured."""
    keys = where(config, paths)
    problems = []
    source = paths.get("camera_source", config.camera.source)
    kind = source_kind(source)
    if kind == "device":
        problems.append(_node("camera.source", source, "camera device"))
    elif kind == "file" and not Path(source).is_file():
        problems.append(f"camera.source: video file {source!r}: no such file")
    port = paths.get("pumps_port", config.pumps.port)
    if not port:
        problems.append(
            "pumps.port is empty: set the pump controller's serial port (/dev/serial/by-id/usb-...)"
        )
    else:
        problems.append(_node("pumps.port", port, "serial port"))
    arm = config.arm
    if arm.driver != "sim":
        interface = paths.get("arm_interface", arm.interface)
        channel = paths.get("arm_channel", arm.channel)
        if interface == "socketcan" and not Path("/sys/class/net", channel).exists():
            problems.append(
                f"{keys['arm']}: no such network interface (bring it up with systemd-networkd: "
                "systemd/README.md, 'CAN')"
            )
        elif interface == "slcan":
            problems.append(_node("arm.channel", channel, "slcan serial device"))
    socket_path = locator_socket(config, paths)
    if socket_path:
        if not Path(socket_path).is_socket():
            what = "not a socket" if Path(socket_path).exists() else "no such socket"
            problems.append(
                f"daemon.locator_socket = {socket_path!r}: {what} "
                "(the locator process makes it: systemctl start swabd-locator)"
            )
    elif not paths.get("locator_url", config.daemon.locator_url):
        problems.append(
            "daemon.locator_socket and daemon.locator_url are empty: "
            "LOCATE can never find the mouth"
        )
    return [line for line in problems if line]


def run_cli(config: Config, devices_file: str | None, skip_devices: bool) -> int:
    problems, checked = file_problems(config)
    if not skip_devices:
        paths = read_devices_file(devices_file) if devices_file else {}
        problems += device_problems(config, paths)
    for line in problems:
        print(f"swabd: {config.path}: {line}", file=sys.stderr)
    if problems:
        return 2
    devices = "devices not checked" if skip_devices else "camera, pumps, arm, locator"
    print(f"{config.path}: ok ({len(checked)} files: {', '.join(checked)}; {devices})")
    return 0
