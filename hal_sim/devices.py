"""Simulated arm, pumps and camera implementing the ``swabd.core.hal`` Protocols against a SimWorld.

The world owns the true dynamics (``hal_sim.dynamics``: ``ArmModel``, ``PumpModel``) and steps
them in its physics substeps; the devices here are thin facades that queue commands (with their
transport delay) and hand out the newest sample whose capture time + latency has passed on the
world's clock. The caller drives time: ``world.advance(t)``, then a control cycle at ``t`` calls
the devices.
They have the drivers' lifecycle (``swabd.core.device``: commands only while ACTIVE) with
nothing to open and nothing to wait for: the world delivers as soon as it is advanced.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swabd.core.device import DeviceBase
from swabd.core.hal import Arm, ArmState, PumpState, TactileFrame

from .dynamics import ArmCommandKind, ArmCommands, ArmPayload
from .photometric import Renderer, make_renderer
from .renderer import BlobTruth
from .world import SimWorld


# --- devices (swabd.core.hal Protocols) -------------------------------------------------------
class SimLink(DeviceBase):
    """A simulated device's lifecycle and link state: healthy unless the fault layer says
    otherwise."""

    link_fault_reason = ""  # set by fault injection (e.g. a CAN bus-off)

    def _link_fault(self) -> str:
        return self.link_fault_reason


class SimArm(SimLink, ArmCommands):
    """``swabd.core.hal.Arm`` on the world's arm: commands reach it after the transport delay.

    The ideal arm (Cartesian velocity commands, [sim.arm] command_delay_s): the calibration
    rig's and the unit tests'. The stepped simulation's episodes drive the daemon's Piper
    driver against the simulated Piper controller instead (``SimWorld.attach_piper``)."""

    def __init__(self, world: SimWorld) -> None:
        super().__init__("arm")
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

    def _queue(self, kind: ArmCommandKind, payload: ArmPayload) -> None:
        self._require_active()
        # a transport never reorders: a shorter delay cannot overtake what is in flight
        delay = self._delay + self.extra_delay_s
        self._last_apply_s = max(self._world.time_s + delay, self._last_apply_s)
        self._world.arm.queue(self._last_apply_s, kind, payload)


class SimPumps(SimLink):
    """``swabd.core.hal.Pumps`` on the world's pump model."""

    def __init__(self, world: SimWorld) -> None:
        super().__init__("pumps")
        self._world = world
        self._delay = world.settings.pumps.command_delay_s
        self._cache: PumpState | None = None

    def state(self) -> PumpState | None:
        sample = self._world.newest_pump_sample()
        if sample is None:
            return None
        if self._cache is None or self._cache.capture_time_s != sample[0]:
            self._cache = PumpState(
                gripper_kpa=sample[1],
                sensor_kpa=sample[2],
                capture_time_s=sample[0],
                setpoint_kpa=None,  # the simulated firmware loses nothing: never re-sent
            )
        return self._cache

    def set_pressures(self, gripper_kpa: float, sensor_kpa: float) -> None:
        self._require_active()
        self._world.pumps.queue(
            self._world.time_s + self._delay, float(gripper_kpa), float(sensor_kpa)
        )

    def reset_fault(self) -> None:
        """The simulated firmware latches nothing: only the lifecycle is checked."""
        self._require_active()


class SimCamera(SimLink):
    """``swabd.core.hal.Camera``: frames at the camera's own instants, rendered lazily.

    The world records the blob truth at every capture instant; an image is rendered only when
    ``latest()`` is asked for a frame that has not been rendered yet, so frames skipped between
    control cycles cost nothing.
    """

    def __init__(self, world: SimWorld, renderer: Renderer) -> None:
        super().__init__("camera")
        self._world = world
        self.renderer = renderer
        self._frame: TactileFrame | None = None
        self._truth: BlobTruth | None = None
        self.rendered_count = 0

    def latest(self) -> TactileFrame | None:
        capture = self._world.newest_capture()
        if capture is None:
            return None
        sequence, time_s, truth, arrival_s = capture
        if self._frame is None or self._frame.sequence != sequence:
            image = self.renderer.render(truth, time_s)
            self.rendered_count += 1
            # stamped as a real driver stamps it: when the frame arrived, not when it was seen
            self._frame = TactileFrame(image=image, sequence=sequence, capture_time_s=arrival_s)
            self._truth = truth
        return self._frame

    def negotiated(self) -> dict[str, float | str]:
        """The rendered image's size (what a real camera's negotiation reports)."""
        r = self._world.settings.renderer
        return {"source": "hal_sim", "width_px": r.image_width_px, "height_px": r.image_height_px}

    def latest_truth(self) -> BlobTruth | None:
        """The blob drawn in the newest frame (evaluation only; the core never calls this)."""
        capture = self._world.newest_capture()
        return None if capture is None else capture[2]


@dataclass(frozen=True)
class SimDevices:
    arm: Arm
    pumps: SimPumps
    camera: SimCamera


def make_devices(world: SimWorld, rng: np.random.Generator, arm: Arm | None = None) -> SimDevices:
    """The three devices of one episode; ``rng`` seeds the renderer's noise; ``arm``: the arm
    device (default the ideal :class:`SimArm`)."""
    renderer = make_renderer(world.settings.renderer, rng)
    return SimDevices(
        SimArm(world) if arm is None else arm, SimPumps(world), SimCamera(world, renderer)
    )
