"""Hardware interfaces between the core, ``drivers/`` and ``hal_sim/``.

The core (cycle, sequencer, safety...) only sees these types. Real drivers and the simulator
both implement them, like ros2_control's state and command interfaces: neither side imports
the other. Every sample carries the time it was captured on the clock that drives the cycle
(simulated or monotonic), so freshness can be checked without knowing which clock that is.

Frames: positions are in the arm's base frame ("world"), metres; the tool orientation is a
rotation vector (axis * angle, radians) whose rotated z axis is the swab axis (pointing from
the device towards the swab tip), x the device's left and y its up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True, slots=True)
class TactileFrame:
    """One camera image of the sensor film (BGR uint8, H x W x 3)."""

    image: np.ndarray
    sequence: int
    capture_time_s: float


@dataclass(frozen=True, slots=True)
class ArmState:
    """The arm's measured tool pose and velocity."""

    position_m: np.ndarray  # (3,) tool centre point in world
    rotvec_rad: np.ndarray  # (3,) tool orientation in world
    velocity_mps: np.ndarray  # (3,) tool linear velocity in world
    enabled: bool
    capture_time_s: float


@dataclass(frozen=True, slots=True)
class PumpState:
    """Telemetry of the two pneumatic circuits (gauge pressures)."""

    gripper_kpa: float  # positive: gripper fingers inflated
    sensor_kpa: float  # negative: vacuum behind the sensor film
    capture_time_s: float


@dataclass(frozen=True, slots=True)
class MouthPose:
    """A detected sampling point (the lips' centre) and insertion direction, world frame."""

    point_m: np.ndarray  # (3,)
    axis: np.ndarray  # (3,) unit vector into the mouth
    capture_time_s: float


class Camera(Protocol):
    def latest(self) -> TactileFrame | None:
        """The newest frame, never blocking; None until the first frame arrives."""
        ...

    def link_fault(self) -> str:
        """'' while the device link is healthy, else a one-line reason naming the device."""
        ...


class Arm(Protocol):
    def state(self) -> ArmState | None:
        """The newest measured state, never blocking; None before the first feedback."""
        ...

    def link_fault(self) -> str:
        """'' while the link is healthy (bus state, feedback, sends), else a one-line reason."""
        ...

    def enable(self) -> None: ...

    def stop(self) -> None:
        """Stop now: zero velocity, hold position."""
        ...

    def command_velocity(self, velocity_mps: np.ndarray) -> None:
        """Stream a Cartesian tool velocity (world frame); orientation is held."""
        ...

    def command_pose(self, position_m: np.ndarray, rotvec_rad: np.ndarray) -> None:
        """Stream a tool pose setpoint (already smoothed by the caller)."""
        ...


class Pumps(Protocol):
    def state(self) -> PumpState | None:
        """The newest telemetry, never blocking; None before the first telemetry."""
        ...

    def link_fault(self) -> str:
        """'' while the link is healthy (telemetry, acks, firmware flags), else the reason."""
        ...

    def set_pressures(self, gripper_kpa: float, sensor_kpa: float) -> None:
        """Send new setpoints (the pump firmware regulates and enforces its own ceiling)."""
        ...


class MouthLocator(Protocol):
    def locate(self, time_s: float) -> MouthPose | None:
        """The newest detection, never blocking; None while nothing has been detected."""
        ...
