"""Device construction: the driver each configured device gets, nothing opened yet.

``[camera]`` -> :class:`drivers.camera.OpenCvCamera`; ``[pumps]`` ->
:class:`drivers.pumps.SerialPumps`; ``[arm] driver`` "piper" -> :class:`drivers.piper.PiperArm`
over CAN, "sim" -> :class:`hal_sim.sim_arm.SimulatedArm` (the simulator's arm model on the
monotonic clock: bring-up without an arm); ``[daemon] locator_url`` ->
:class:`drivers.locator_http.HttpMouthLocator` (with ``[locator]``), or :class:`NoLocator` when
it is empty.

A ``swabd sim-serve`` paths file (``--devices FILE``, :func:`read_devices_file`) overrides where
each device is: ``camera_source``, ``pumps_port``, ``arm_interface`` with ``arm_channel``,
``locator_url``.

Constructors do no I/O (``swabd.core.hal``): the callers (the daemon, ``swabd calibrate
reference``) run the lifecycle: open, wait_ready, activate, ..., deactivate, close.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from drivers.camera import OpenCvCamera
from drivers.locator_http import HttpMouthLocator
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


def make_locator(config: Config, paths: DevicePaths) -> MouthLocator:
    url = paths.get("locator_url", config.daemon.locator_url)
    return HttpMouthLocator(url, config.locator) if url else NoLocator()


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
