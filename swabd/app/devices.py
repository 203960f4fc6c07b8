"""Device construction: the driver each configured device gets, nothing opened yet.

``[camera]`` -> :class:`drivers.camera.OpenCvCamera`; ``[pumps]`` ->
:class:`drivers.pumps.SerialPumps`; ``[arm] driver`` "piper" -> :class:`drivers.piper.PiperArm`
over CAN, "sim" -> :class:`hal_sim.sim_arm.SimulatedArm` (the simulator's arm model on the
monotonic clock: bring-up without an arm); ``[daemon] locator_socket`` ->
:class:`drivers.locator_unix.UnixMouthLocator` (the locator process), else ``locator_url`` ->
:class:`drivers.locator_http.HttpMouthLocator` (both with ``[locator]``), or
:class:`NoLocator` when both are empty.

A ``swabd sim-serve`` paths file (``--devices FILE``, :func:`read_devices_file`) overrides where
each device is: ``camera_source``, ``pumps_port``, ``arm_interface`` with ``arm_channel``,
``locator_url``.

Constructors do no I/O (``swabd.core.hal``): the callers (the daemon, ``swabd calibrate
reference``) run the lifecycle: open, wait_ready, activate, ..., deactivate, close.
:func:`open_all` opens them for the daemon's start-up and names every device that cannot be
opened by its config key (:func:`where`), all at once, with the OS error.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import can

from drivers.camera import OpenCvCamera, source_kind
from drivers.locator_http import HttpMouthLocator
from drivers.locator_unix import UnixMouthLocator
from drivers.piper import PiperArm
from drivers.pumps import SerialPumps
from hal_sim.sim_arm import SimulatedArm
from swabd.app.registry import Config
from swabd.core.config import ConfigError
from swabd.core.device import DeviceBase
from swabd.core.hal import Arm, Camera, Device, MouthLocator, MouthPose, Pumps

DevicePaths = dict[str, str]


def read_devices_file(path: str) -> DevicePaths:
    """The device paths a `swabd sim-serve` wrote (``--devices FILE``)."""
    try:
        paths: DevicePaths = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read device paths: {exc}") from None
    return paths


def make_camera(config: Config, paths: DevicePaths) -> OpenCvCamera:
    settings = config.camera
    if "camera_source" in paths:
        settings = dataclasses.replace(settings, source=paths["camera_source"])
    return OpenCvCamera(settings)


def make_pumps(config: Config, paths: DevicePaths) -> SerialPumps:
    """ConfigError when no port is configured or given."""
    return SerialPumps(config.pumps, port=paths.get("pumps_port", config.pumps.port))


def make_arm(config: Config, paths: DevicePaths) -> Arm:
    settings = config.arm
    if "arm_channel" in paths:
        settings = dataclasses.replace(
            settings, interface=paths["arm_interface"], channel=paths["arm_channel"]
        )
    if settings.driver == "sim":
        return SimulatedArm(config.sim.arm)
    return PiperArm(settings)


class NoLocator(DeviceBase):
    """No mouth detection configured: LOCATE never finds one (its timeout faults the task)."""

    def __init__(self) -> None:
        super().__init__("locator")

    def locate(self, time_s: float) -> MouthPose | None:
        return None

    def _link_fault(self) -> str:
        return "locator: none configured (daemon.locator_socket and daemon.locator_url are empty)"


def locator_socket(config: Config, paths: DevicePaths) -> str:
    """The socket to read ('' none): a paths file's ``locator_url`` (a ``swabd sim-serve``)
    replaces the configured socket, as its other paths replace the configured devices."""
    if "locator_url" in paths and "locator_socket" not in paths:
        return ""
    return paths.get("locator_socket", config.daemon.locator_socket)


def make_locator(config: Config, paths: DevicePaths) -> MouthLocator:
    """The Unix socket of the locator process, else the HTTP endpoint, else none (the
    configuration never sets both)."""
    path = locator_socket(config, paths)
    if path:
        return UnixMouthLocator(path, config.locator)
    url = paths.get("locator_url", config.daemon.locator_url)
    return HttpMouthLocator(url, config.locator) if url else NoLocator()


def locator_key(config: Config, paths: DevicePaths) -> str:
    """The config key and value the locator is built from (what a failure names)."""
    path = locator_socket(config, paths)
    if path:
        return f"daemon.locator_socket = {path!r}"
    return f"daemon.locator_url = {paths.get('locator_url', config.daemon.locator_url)!r}"


@dataclass(frozen=True)
class Devices:
    """The daemon's four devices, constructed (UNCONFIGURED); typed as the hal Protocols, so
    the daemon can call nothing a Protocol does not declare."""

    camera: Camera
    pumps: Pumps
    arm: Arm
    locator: MouthLocator

    def named(self) -> tuple[tuple[str, Device], ...]:
        """In the order they are opened (the reverse is the order they are closed)."""
        return (
            ("camera", self.camera),
            ("pumps", self.pumps),
            ("arm", self.arm),
            ("locator", self.locator),
        )


def make_devices(config: Config, paths: DevicePaths) -> Devices:
    return Devices(
        make_camera(config, paths),
        make_pumps(config, paths),
        make_arm(config, paths),
        make_locator(config, paths),
    )


def where(config: Config, paths: DevicePaths) -> dict[str, str]:
    """Each device's config key and value as the drivers get them (``paths`` applied), e.g.
    ``pumps.port = '/dev/ttyACM0'``: what a start-up failure is reported against."""
    arm = config.arm
    interface = paths.get("arm_interface", arm.interface)
    channel = paths.get("arm_channel", arm.channel)
    return {
        "camera": f"camera.source = {paths.get('camera_source', config.camera.source)!r}",
        "pumps": f"pumps.port = {paths.get('pumps_port', config.pumps.port)!r}",
        "arm": (
            f"arm.driver = {arm.driver!r}"
            if arm.driver == "sim"
            else f"arm.channel = {channel!r} ({interface})"
        ),
        "locator": locator_key(config, paths),
    }


def _os_error(exc: BaseException) -> str:
    """The OS's words for an open failure ("No such file or directory"), else the message."""
    if isinstance(exc, OSError) and isinstance(exc.errno, int) and exc.errno > 0:
        return os.strerror(exc.errno)  # pyserial's message repeats the port twice around it
    return str(exc)


def _source_missing(source: str) -> str:
    """'' unless the camera's device or file is not there. The driver itself retries a
    missing source (a camera unplugged in use comes back); at start a source that does not
    exist is an installation fault, and must not wait for ``startup_timeout_s``."""
    if source_kind(source) == "stream":
        return ""
    try:
        os.stat(source)  # follows the /dev/v4l/by-id symlink
    except OSError as exc:
        return _os_error(exc)
    return ""


def open_all(devices: Devices, config: Config, paths: DevicePaths) -> list[str]:
    """Open every device (UNCONFIGURED -> INACTIVE), in order, trying all of them; one line
    per device that could not be opened, naming its key (:func:`where`) and the OS error; []
    when all opened. The ones that did open stay open: the caller closes them."""
    keys = where(config, paths)
    failures: list[str] = []
    for name, device in devices.named():
        if name == "camera":
            missing = _source_missing(paths.get("camera_source", config.camera.source))
            if missing:
                failures.append(f"{keys[name]}: cannot open: {missing}")
                continue
        try:
            device.open()
        except (OSError, can.CanError) as exc:  # serial, socket, python-can: the transport
            failures.append(f"{keys[name]}: cannot open: {_os_error(exc)}")
    return failures
