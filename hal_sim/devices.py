"""Simulated arm, pumps and camera implementing the ``swabd.core.hal`` Protocols against a SimWorld.

The world owns the true dynamics (``ArmModel``, ``PumpModel``) and steps them in its physics
substeps; the devices here are thin facades that queue commands (with their transport delay)
and hand out the newest sample whose capture time + latency has passed on the world's clock.
The caller drives time: ``world.advance(t)``, then a control cycle at ``t`` calls the devices.

Limits: the arm is Cartesian (no joints, no singularities); a commanded pose is followed by a
P-law on position (lag ~ 1/gain) and a first-order law on orientation; the pumps' firmware
ceiling clamps the setpoints (the serial protocol and heartbeat timeout are emulated elsewhere).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from swabd.core.config import ConfigError, param
from swabd.core.hal import ArmState, PumpState, TactileFrame
from swabd.core.transforms import matrix_to_rotvec, rotvec_to_matrix

if TYPE_CHECKING:
    from .renderer import BlobTruth, TactileRenderer
    from .world import SimWorld


# --- settings ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ArmSettings:
    """[sim.arm]: a Cartesian arm with transport delay, first-order lag and limits."""

    home_position_m: tuple[float, ...] = param("TCP at start (world)", length=3)
    home_rotvec_rad: tuple[float, ...] = param("tool orientation at start (world)", length=3)
    command_delay_s: float = param("bus + driver transport delay", min=0.0, max=0.1)
    velocity_time_constant_s: float = param("first-order lag to the command", min=1e-3, max=1)
    max_speed_mps: float = param("Cartesian speed limit", min=1e-3, max=5.0)
    max_accel_mps2: float = param("Cartesian acceleration limit", min=1e-2, max=100.0)
    pose_gain_per_s: float = param("P-law gain of command_pose", min=0.1, max=200.0)
    command_timeout_s: float = param("velocity commands expire after", min=1e-3, max=10.0)
    orientation_time_constant_s: float = param("orientation lag", min=1e-3, max=1.0)
    max_angular_speed_radps: float = param("orientation rate limit", min=1e-3, max=20.0)
    workspace_min_m: tuple[float, ...] = param("TCP box lower corner (world)", length=3)
    workspace_max_m: tuple[float, ...] = param("TCP box upper corner (world)", length=3)
    feedback_rate_hz: float = param("end-pose feedback rate", min=1.0, max=2000.0)
    feedback_latency_s: float = param("feedback delay after capture", min=0.0, max=0.1)
    feedback_position_noise_m: float = param("feedback position noise (std)", min=0.0)
    feedback_velocity_noise_mps: float = param("feedback velocity noise (std)", min=0.0)

    def validate(self) -> None:
        for i in range(3):
            lo, hi, home = self.workspace_min_m[i], self.workspace_max_m[i], self.home_position_m[i]
            if not lo < hi:
                raise ConfigError(f"workspace_min_m[{i}] = {lo}: must be < workspace_max_m")
            if not lo <= home <= hi:
                raise ConfigError(f"home_position_m[{i}] = {home}: must be inside the workspace")


@dataclass(frozen=True)
class PumpSettings:
    """[sim.pumps]: two pneumatic circuits with first-order pressure dynamics."""

    gripper_time_constant_s: float = param("gripper pressure lag", min=1e-3, max=10.0)
    sensor_time_constant_s: float = param("sensor vacuum lag", min=1e-3, max=10.0)
    gripper_ceiling_kpa: float = param("firmware's gripper ceiling", min=1.0, max=100.0)
    sensor_vacuum_limit_kpa: float = param("firmware's deepest vacuum (< 0)", min=-50, max=-0.1)
    command_delay_s: float = param("serial transport delay of a setpoint", min=0.0, max=0.5)
    telemetry_rate_hz: float = param("telemetry rate", min=1.0, max=1000.0)
    telemetry_latency_s: float = param("telemetry delay after capture", min=0.0, max=0.5)
    noise_kpa: float = param("pressure sensor noise (std)", min=0.0, max=5.0)


@dataclass(frozen=True)
class CameraSettings:
    """[sim.camera]: the sensor camera's timing (appearance is [sim.renderer])."""

    fps: float = param("frame rate", min=1.0, max=1000.0)
    capture_latency_s: float = param("exposure end -> frame available", min=0.0, max=0.2)
    jitter_s: float = param("capture-instant jitter (std)", min=0.0, max=0.01)


# --- true dynamics (stepped by the world) ------------------------------------------------
class ArmModel:
    """The arm's true TCP motion. Plain floats in the hot path."""

    def __init__(self, settings: ArmSettings) -> None:
        s = settings
        self.s = s
        self.position = list(s.home_position_m)
        self.velocity = [0.0, 0.0, 0.0]
        self.rotation = rotvec_to_matrix(np.array(s.home_rotvec_rad))
        self.rotvec = matrix_to_rotvec(self.rotation)
        self.orientation_version = 0  # bumped whenever the orientation changes
        self.enabled = False
        self._lo = s.workspace_min_m
        self._hi = s.workspace_max_m
        self._queue: deque[tuple[float, str, object]] = deque()
        self._mode = "hold"
        self._v_cmd = (0.0, 0.0, 0.0)
        self._v_cmd_time = -math.inf
        self._p_target = tuple(self.position)
        self._r_target: np.ndarray | None = None
        self.workspace_clamped = False

    def queue(self, apply_time_s: float, kind: str, payload: object) -> None:
        self._queue.append((apply_time_s, kind, payload))

    def _apply(self, kind: str, payload: object, time_s: float) -> None:
        if kind == "enable":
            self.enabled = True
            self._mode = "hold"
        elif kind == "stop":
            self._mode = "hold"
        elif kind == "velocity":
            self._mode = "velocity"
            self._v_cmd = payload  # type: ignore[assignment]
            self._v_cmd_time = time_s
        elif kind == "pose":
            position, rotation = payload  # type: ignore[misc]
            self._mode = "pose"
            self._p_target = position
            self._r_target = rotation

    def step(self, t1: float, dt: float) -> None:
        q = self._queue
        while q and q[0][0] <= t1:
            apply_time, kind, payload = q.popleft()
            self._apply(kind, payload, apply_time)
        v = self.velocity
        if not self.enabled:
            v[0] = v[1] = v[2] = 0.0
            return
        s = self.s
        vmax = s.max_speed_mps
        p = self.position
        if self._mode == "velocity" and t1 - self._v_cmd_time <= s.command_timeout_s:
            tx, ty, tz = self._v_cmd
        elif self._mode == "pose":
            g = s.pose_gain_per_s
            pt = self._p_target
            tx, ty, tz = g * (pt[0] - p[0]), g * (pt[1] - p[1]), g * (pt[2] - p[2])
        else:
            tx = ty = tz = 0.0
        n = math.sqrt(tx * tx + ty * ty + tz * tz)
        if n > vmax:
            f = vmax / n
            tx, ty, tz = tx * f, ty * f, tz * f
        alpha = 1.0 - math.exp(-dt / s.velocity_time_constant_s)
        dx, dy, dz = alpha * (tx - v[0]), alpha * (ty - v[1]), alpha * (tz - v[2])
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        amax = s.max_accel_mps2 * dt
        if dn > amax:
            f = amax / dn
            dx, dy, dz = dx * f, dy * f, dz * f
        v[0] += dx
        v[1] += dy
        v[2] += dz
        clamped = False
        for i in range(3):
            x = p[i] + v[i] * dt
            if x < self._lo[i]:
                x, clamped = self._lo[i], True
                v[i] = max(v[i], 0.0)
            elif x > self._hi[i]:
                x, clamped = self._hi[i], True
                v[i] = min(v[i], 0.0)
            p[i] = x
        self.workspace_clamped = clamped
        if self._r_target is not None:
            self._step_orientation(dt)

    def _step_orientation(self, dt: float) -> None:
        s = self.s
        err = matrix_to_rotvec(self._r_target @ self.rotation.T)
        angle = float(np.linalg.norm(err))
        if angle < 1e-9:
            self._r_target = None
            return
        step = min(
            angle * (1.0 - math.exp(-dt / s.orientation_time_constant_s)),
            s.max_angular_speed_radps * dt,
        )
        self.rotation = rotvec_to_matrix(err * (step / angle)) @ self.rotation
        self.rotvec = matrix_to_rotvec(self.rotation)
        self.orientation_version += 1


class PumpModel:
    """Two first-order pressure circuits; the firmware clamps setpoints to its ceilings."""

    def __init__(self, settings: PumpSettings) -> None:
        self.s = settings
        self.gripper_kpa = 0.0
        self.sensor_kpa = 0.0
        self.gripper_setpoint_kpa = 0.0
        self.sensor_setpoint_kpa = 0.0
        self._queue: deque[tuple[float, float, float]] = deque()

    def queue(self, apply_time_s: float, gripper_kpa: float, sensor_kpa: float) -> None:
        self._queue.append((apply_time_s, gripper_kpa, sensor_kpa))

    def step(self, t1: float, dt: float) -> None:
        s = self.s
        q = self._queue
        while q and q[0][0] <= t1:
            _, g, v = q.popleft()
            # Firmware: never above its ceiling, never positive vacuum, never deeper than limit.
            self.gripper_setpoint_kpa = min(max(g, 0.0), s.gripper_ceiling_kpa)
            self.sensor_setpoint_kpa = max(min(v, 0.0), s.sensor_vacuum_limit_kpa)
        self.gripper_kpa += (self.gripper_setpoint_kpa - self.gripper_kpa) * (
            1.0 - math.exp(-dt / s.gripper_time_constant_s)
        )
        self.sensor_kpa += (self.sensor_setpoint_kpa - self.sensor_kpa) * (
            1.0 - math.exp(-dt / s.sensor_time_constant_s)
        )


# --- devices (swabd.core.hal Protocols) -------------------------------------------------------
class SimLink:
    """A simulated device's link state: healthy unless the fault layer says otherwise."""

    link_fault_reason = ""  # set by fault injection (e.g. a CAN bus-off)

    def link_fault(self) -> str:
        return self.link_fault_reason


class ArmCommands:
    """The Arm commands as ``ArmModel`` queue entries; a subclass's ``_queue(kind, payload)``
    decides when each applies (its transport delay)."""

    _queue: Callable[..., None]

    def enable(self) -> None:
        self._queue("enable")

    def stop(self) -> None:
        self._queue("stop")

    def command_velocity(self, velocity_mps: np.ndarray) -> None:
        v = velocity_mps
        self._queue("velocity", (float(v[0]), float(v[1]), float(v[2])))

    def command_pose(self, position_m: np.ndarray, rotvec_rad: np.ndarray) -> None:
        p = position_m
        target = (float(p[0]), float(p[1]), float(p[2]))
        self._queue("pose", (target, rotvec_to_matrix(np.array(rotvec_rad, dtype=float))))


class SimArm(SimLink, ArmCommands):
    """``swabd.core.hal.Arm`` on the world's arm: commands reach it after the transport delay."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._delay = world.settings.arm.command_delay_s
        self._last_apply_s = -math.inf
        self.extra_delay_s = 0.0  # fault injection: a transport lag spike
        self._cache: tuple[float, ArmState] | None = None

    def state(self) -> ArmState | None:
        sample = self._world.newest_arm_sample()
        if sample is None:
            return None
        if self._cache is not None and self._cache[0] == sample[0]:
            return self._cache[1]
        t, px, py, pz, vx, vy, vz, rotvec, enabled = sample
        state = ArmState(
            position_m=np.array((px, py, pz)),
            rotvec_rad=rotvec.copy(),
            velocity_mps=np.array((vx, vy, vz)),
            enabled=enabled,
            capture_time_s=t,
        )
        self._cache = (t, state)
        return state

    def _queue(self, kind: str, payload: object = None) -> None:
        # a transport never reorders: a shorter delay cannot overtake what is in flight
        delay = self._delay + self.extra_delay_s
        self._last_apply_s = max(self._world.time_s + delay, self._last_apply_s)
        self._world.arm.queue(self._last_apply_s, kind, payload)


class SimPumps(SimLink):
    """``swabd.core.hal.Pumps`` on the world's pump model."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        self._delay = world.settings.pumps.command_delay_s
        self._cache: PumpState | None = None

    def state(self) -> PumpState | None:
        sample = self._world.newest_pump_sample()
        if sample is None:
            return None
        if self._cache is None or self._cache.capture_time_s != sample[0]:
            self._cache = PumpState(
                gripper_kpa=sample[1], sensor_kpa=sample[2], capture_time_s=sample[0]
            )
        return self._cache

    def set_pressures(self, gripper_kpa: float, sensor_kpa: float) -> None:
        self._world.pumps.queue(
            self._world.time_s + self._delay, float(gripper_kpa), float(sensor_kpa)
        )


class SimCamera(SimLink):
    """``swabd.core.hal.Camera``: frames at the camera's own instants, rendered lazily.

    The world records the blob truth at every capture instant; an image is rendered only when
    ``latest()`` is asked for a frame that has not been rendered yet, so frames skipped between
    control cycles cost nothing.
    """

    def __init__(self, world: SimWorld, renderer: TactileRenderer) -> None:
        self._world = world
        self.renderer = renderer
        self._frame: TactileFrame | None = None
        self._truth: BlobTruth | None = None
        self.rendered_count = 0

    def latest(self) -> TactileFrame | None:
        capture = self._world.newest_capture()
        if capture is None:
            return None
        sequence, time_s, truth = capture
        if self._frame is None or self._frame.sequence != sequence:
            image = self.renderer.render(truth, time_s)
            self.rendered_count += 1
            self._frame = TactileFrame(image=image, sequence=sequence, capture_time_s=time_s)
            self._truth = truth
        return self._frame

    def latest_truth(self) -> BlobTruth | None:
        """The blob drawn in the newest frame (evaluation only; the core never calls this)."""
        capture = self._world.newest_capture()
        return None if capture is None else capture[2]


@dataclass(frozen=True)
class SimDevices:
    arm: SimArm
    pumps: SimPumps
    camera: SimCamera


def make_devices(world: SimWorld, rng: np.random.Generator) -> SimDevices:
    """The three devices of one episode; ``rng`` seeds the renderer's noise."""
    from .renderer import TactileRenderer

    renderer = TactileRenderer(world.settings.renderer, rng)
    return SimDevices(SimArm(world), SimPumps(world), SimCamera(world, renderer))
