"""Calibration rigs: the paper's DYDW-005 experiment, its gripping experiment, the sensor bench.

:class:`CalibrationRig` (force). A swab is gripped at a fixed pressure (19 kPa in the paper),
no patient; the rig pushes the swab tip with a known force (or to a known offset) along a
tool axis and returns only what a real rig gives: the tactile image and the gauge reading
with the gauge's noise. The core's force calibration must be fitted from these alone, never
from the simulator's internals.

The rig's swabs are not the episodes' swab: :meth:`CalibrationRig.new_swab` takes the gripped
swab out and grips a fresh one, drawn (:func:`hal_sim.swab.random_swab`, with its placement in
the gripper) from the rig's own swab stream, a child spawned from the rig's generator (an
episode's generator is never spawned, so no rig swab is an episode's). Each grip places the
swab a little off-centre, so the zero-force blob is not at the sensing centre exactly; the
caller takes a new zero blob after each change (as a technician does).

:class:`GripRig` (the paper's "Swab Gripping Experiment"). The swab waits in its holder; the
gripper closes on it off-centre (a seeded error), and can open, move and close again: the
placement then follows :class:`hal_sim.swab.SwabPlacement`. It gives only tactile images.

:class:`SensorBench` (bare-film reference). The simulated pumps and camera of ``hal_sim.devices``
on a world whose swab is never gripped, with the light strip and camera switched on at t = 0:
their output warms up (a real LED strip and a USB camera's exposure settle over seconds), so
the frames of the first second are not a valid reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
from numpy.typing import NDArray

from swabd.core.device import DeviceWrapper
from swabd.core.hal import Camera, TactileFrame

from .devices import make_devices
from .patient import nominal_patient
from .photometric import make_renderer
from .renderer import BlobTruth
from .settings import SimSettings
from .swab import SensorOptics, SwabMechanics, SwabPlacement, random_swab
from .world import SimWorld

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class RigReading:
    """One measurement: the sensor image and the gauge's force on the tip (tool axis, N)."""

    frame: TactileFrame
    axis: str
    gauge_force_n: float


class CalibrationRig:
    """Applies known tip loads to a gripped swab and photographs the film."""

    def __init__(self, settings: SimSettings, rng: np.random.Generator) -> None:
        s = settings
        self._s = s
        self._rng = rng
        self._swab_rng = rng.spawn(1)[0]  # the rig's swabs: a stream of their own
        self._optics = SensorOptics(s.sensor_optics, s.renderer.sensing_centre_px)
        self._renderer = make_renderer(s.renderer, rng)
        self._jitter = s.sensor_optics.blob_jitter_px
        self._sequence = 0
        self._time_s = 0.0
        self.swabs = 0  # swabs gripped so far
        self.new_swab()

    def new_swab(self) -> None:
        """Take the gripped swab out and grip a fresh one (its own size, shape, shaft, seating
        and placement), at the rig's pressure."""
        s, rng = self._s, self._swab_rng
        self.specimen = random_swab(s, rng)
        off = s.patient.swab_offset_max_mm * 1e-3
        self._placement = (float(rng.uniform(-off, off)), float(rng.uniform(-off, off)))
        self.swab = SwabMechanics(s.swab, s.gripper, s.film, self.specimen)
        self.swab.set_pressure(s.rig.gripper_kpa)
        self._ellipse = self.swab.ellipse_in_image(self._optics)
        self.swabs += 1

    def bare_film(self) -> TactileFrame:
        """A frame of the film with no swab on it (the reference is taken from these)."""
        return self._frame(None)

    def apply_force(self, axis: str, force_n: float) -> RigReading:
        """Load the tip with ``force_n`` along tool ``axis`` (signed; z < 0 pushes it back)."""
        return self._reading(axis, force_n)

    def apply_offset(self, axis: str, offset_mm: float) -> RigReading:
        """Displace the tip laterally by ``offset_mm`` (the paper's protocol), x or y only."""
        if axis not in ("x", "y"):
            raise ValueError(f"axis {axis!r}: offsets are lateral (x or y)")
        d = abs(offset_mm) * 1e-3
        force = math.copysign(self.swab.lateral_force(d)[0], offset_mm)
        return self._reading(axis, force)

    def _reading(self, axis: str, force_n: float) -> RigReading:
        if axis not in AXES:
            raise ValueError(f"axis {axis!r}: must be one of {AXES}")
        sw = self.swab
        lat_x = lat_y = 0.0
        delta = 0.0
        if axis == "z":
            delta = self._axial_delta(-force_n)
        else:
            d = math.copysign(sw.lateral_deflection(abs(force_n)), force_n)
            lat_x, lat_y = (d, 0.0) if axis == "x" else (0.0, d)
        blob = None
        patch = sw.contact(lat_x, lat_y, delta)
        if patch is not None:
            cx, cy, radius = patch
            u, v = self._optics.to_image(self._placement[0] + cx, self._placement[1] + cy)
            j = self._jitter
            blob = BlobTruth(
                u + j * float(self._rng.standard_normal()),
                v + j * float(self._rng.standard_normal()),
                radius * self._optics.px_per_m,
                *self._ellipse,
            )
        frame = self._frame(blob)
        gauge = force_n + self._s.rig.gauge_noise_n * float(self._rng.standard_normal())
        return RigReading(frame=frame, axis=axis, gauge_force_n=gauge)

    def _frame(self, blob: BlobTruth | None) -> TactileFrame:
        self._time_s += self._s.rig.reading_interval_s
        self._sequence += 1
        image = self._renderer.render(blob, self._time_s)
        return TactileFrame(image=image, sequence=self._sequence, capture_time_s=self._time_s)

    def _axial_delta(self, push_n: float) -> float:
        """Backward displacement at which the swab resists ``push_n`` (Newton, monotone)."""
        d = 0.0
        for _ in range(50):
            f, k, _ = self.swab.axial_resistance(d)
            if k <= 0.0:
                break
            step = (f - push_n) / k
            d -= step
            if abs(step) < 1e-12:
                break
        return d


class GripRig:
    """The swab in its holder under the pneumatic gripper: grip, photograph, release, move.

    Images only (and :meth:`true_offset_px` for evaluation; the core never calls it). Each
    frame advances the rig's clock by one camera period (the lighting drifts meanwhile). The
    swab is one drawn from a stream spawned from ``rng`` (its shape moves its blob off its
    placement; each regrip seats it anew along its axis).
    """

    def __init__(self, settings: SimSettings, rng: np.random.Generator) -> None:
        s = settings
        self._s = s
        self._rng = rng
        self._swab_rng = rng.spawn(1)[0]
        self.swab = SwabMechanics(s.swab, s.gripper, s.film, random_swab(s, self._swab_rng))
        self._optics = SensorOptics(s.sensor_optics, s.renderer.sensing_centre_px)
        self._renderer = make_renderer(s.renderer, rng)
        err = s.rig.grip_error_max_mm * 1e-3
        offset = (float(rng.uniform(-err, err)), float(rng.uniform(-err, err)))
        g = s.rig.regrip_gain_error_fraction
        gain = 1.0 + float(rng.uniform(-g, g))
        self.placement = SwabPlacement(offset, gain, s.rig.regrip_noise_mm * 1e-3, rng)
        self._jitter = s.sensor_optics.blob_jitter_px
        self._period_s = 1.0 / s.camera.fps
        self._gripped = False
        self._first_grip = True
        self._shift_m = (0.0, 0.0)
        self._sequence = 0
        self._time_s = 0.0
        self.grips = 0

    @property
    def gripped(self) -> bool:
        return self._gripped

    def grip(self) -> None:
        """Close the fingers (rig pressure) on the swab in its holder."""
        if self._gripped:
            return
        if not self._first_grip:
            self.placement.regrip(self._shift_m)
            self.swab.set_specimen(self.swab.specimen.reseated(self._s, self._swab_rng))
        self._first_grip = False
        self._shift_m = (0.0, 0.0)
        self.swab.set_pressure(self._s.rig.gripper_kpa)
        self._gripped = True
        self.grips += 1

    def release(self) -> None:
        """Open the fingers: the swab stays in its holder, off the film."""
        self.swab.set_pressure(0.0)
        self._gripped = False

    def move_gripper(self, dx_m: float, dy_m: float) -> None:
        """Move the open gripper by (dx, dy) in the tool frame (the swab stays in its holder)."""
        if self._gripped:
            raise RuntimeError("the gripper may only be moved while it is open")
        self._shift_m = (self._shift_m[0] + dx_m, self._shift_m[1] + dy_m)

    def frame(self) -> TactileFrame:
        """The next camera frame: the rear end's blob while gripped (tip free), else bare film."""
        self._time_s += self._period_s
        self._sequence += 1
        blob = None
        patch = self.swab.contact(0.0, 0.0, 0.0) if self._gripped else None
        if patch is not None:
            cx, cy, radius = patch
            ox, oy = self.placement.offset_m
            u, v = self._optics.to_image(ox + cx, oy + cy)
            j = self._jitter
            blob = BlobTruth(
                u + j * float(self._rng.standard_normal()),
                v + j * float(self._rng.standard_normal()),
                radius * self._optics.px_per_m,
                *self.swab.ellipse_in_image(self._optics),
            )
        image = self._renderer.render(blob, self._time_s)
        return TactileFrame(image=image, sequence=self._sequence, capture_time_s=self._time_s)

    def true_offset_px(self) -> tuple[float, float]:
        """Truth (evaluation only): the gripped swab's blob centre minus the sensing centre."""
        ox, oy = self.placement.offset_m
        cx, cy = self.swab.contact_offset_m
        u, v = self._optics.to_image(ox + cx, oy + cy)
        return u - self._optics.centre_u, v - self._optics.centre_v


class _WarmingCamera(DeviceWrapper):
    """``swabd.core.hal.Camera`` over a simulated camera whose light strip warms up from t = 0."""

    def __init__(self, camera: Camera, fraction: float, time_constant_s: float) -> None:
        super().__init__(camera)
        self._camera = camera
        self._fraction = fraction
        self._tau = time_constant_s
        self._frame: TactileFrame | None = None

    def latest(self) -> TactileFrame | None:
        frame = self._camera.latest()
        if frame is None:
            return None
        if self._frame is None or self._frame.sequence != frame.sequence:
            gain = 1.0 - self._fraction * math.exp(-frame.capture_time_s / self._tau)
            # convertScaleAbs saturates to 8 bits (its stub's MatLike has no dtype)
            image = cast("NDArray[np.uint8]", cv2.convertScaleAbs(frame.image, alpha=gain))
            self._frame = TactileFrame(image, frame.sequence, frame.capture_time_s)
        return self._frame

    def negotiated(self) -> dict[str, float | str]:
        return self._camera.negotiated()


class SensorBench:
    """The simulated pumps and camera with no swab on the film, on a stepped clock.

    ``now()`` and ``wait(dt)`` are the clock the reference capture runs on (simulated time,
    much faster than real time); ``pumps`` and ``camera`` implement ``swabd.core.hal`` (the
    caller runs their lifecycle, as for the real devices).
    """

    def __init__(self, settings: SimSettings, rng: np.random.Generator) -> None:
        self.world = SimWorld(settings, nominal_patient(settings), rng)
        devices = make_devices(self.world, rng)
        r = settings.rig
        self.pumps = devices.pumps
        self.camera = _WarmingCamera(
            devices.camera, r.lights_warmup_fraction, r.lights_warmup_time_constant_s
        )

    def now(self) -> float:
        return self.world.time_s

    def wait(self, dt_s: float) -> None:
        self.world.advance(self.world.time_s + dt_s)
