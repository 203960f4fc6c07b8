"""``swabd calibrate force --collect``: the paper's gauge calibration on the device, step by step.

The technician works the rig; this module tells them what to do next and records what the
sensor and the gauge say (docs/calibration.md, "On the device"):

1. the bare film (no swab in the gripper): the reference the blobs are measured against;
2. per swab (``[calibration.force_collect] swabs``): "insert swab k", the gripper inflates to
   ``[sequencer] gripper_kpa``, the unloaded tip's zero blob is taken;
3. per reading: "press the gauge on the tip along x+ to about 0.12 N": once the technician
   confirms it is steady, ``frames_per_reading`` new frames are measured (their blob centre
   and radius averaged) and the gauge is read: from its serial port, each line matched by
   ``gauge_line_pattern`` (a regular expression whose group ``force`` is the reading, times
   ``gauge_unit_n``), or typed in by the technician when ``gauge_port`` is empty. The gauge
   gives the force's magnitude; its sign is the direction's (x-, y-, and z, pushed back,
   negative).

The loads of each direction are evenly spaced over ``load_range_n`` and spread over the swabs
as the simulated rig's are (every ``swabs``-th load on one swab, so each swab spans the range).
The result is a :class:`~swabd.calibration.force_fit.SampleSet` with a swab name per reading:
what ``--samples CSV`` reads, written as that CSV, then fitted and judged as today
(:func:`swabd.calibration.force_fit.fit_and_validate`, leave-one-swab-out).

Everything is behind three small Protocols (the frames, the technician, the gauge), so the
same procedure runs on the device (``swabd.app.calibrate``: the configured camera and pumps,
the terminal, the serial gauge) and on the simulator's rig ([sim.rig], the tests).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from swabd.calibration.force_fit import DIRECTIONS, SampleSet
from swabd.calibration.settings import ForceCollectSettings
from swabd.core.errors import DataError
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import BlobMeasurement, ContactStatus
from swabd.sensing.force import AXES, CalibrationSample
from swabd.sensing.tactile import (
    ContactExtractor,
    ReferenceBuilder,
    TactileSettings,
    ZeroBlob,
    ZeroBlobBuilder,
)
from swabd.sensing.tactile_fcn import extractor_factory

#: a reading whose frames show no contact blob is asked for again this many times
RETRIES = 3


@dataclass(frozen=True)
class Step:
    """What the technician is asked to do; ``text`` says it in words."""

    kind: str  # "bare" | "swab" | "load"
    text: str
    swab: int = 0
    axis: int = -1  # load: the tool axis (0 x, 1 y, 2 z)
    sign: float = 0.0  # load: the direction along it
    load_n: float = 0.0  # load: the target magnitude (the gauge's reading is what counts)


class Frames(Protocol):
    def next_frame(self) -> TactileFrame:
        """A frame captured after this call (DataError if none comes)."""
        ...


class Technician(Protocol):
    def do(self, step: Step) -> None:
        """Carry ``step`` out; return once it is done and steady."""
        ...


class Gauge(Protocol):
    def read_n(self) -> float:
        """The gauge's reading now, N (its magnitude)."""
        ...

    @property
    def name(self) -> str: ...


def direction_name(axis: int, sign: float) -> str:
    return f"{AXES[axis]}{'+' if sign > 0 else '-'}" if axis < 2 else "z (pushed back)"


def load_plan(settings: ForceCollectSettings) -> list[list[tuple[int, float, float]]]:
    """Per swab, its (axis, sign, load) readings in order (module docstring)."""
    lo, hi = settings.load_range_n
    loads = np.linspace(lo, hi, settings.loads_per_direction)
    return [
        [
            (axis, sign, float(load))
            for axis, sign in DIRECTIONS
            for load in loads[k :: settings.swabs]
        ]
        for k in range(settings.swabs)
    ]


class Collection:
    """The procedure of the module docstring on one rig."""

    def __init__(
        self,
        tactile: TactileSettings,
        settings: ForceCollectSettings,
        frames: Frames,
        technician: Technician,
        gauge: Gauge,
        set_gripper: Callable[[float], None],
        gripper_kpa: float,
        progress: Callable[[str], None],
    ) -> None:
        self.tactile, self.settings = tactile, settings
        self.frames, self.technician, self.gauge = frames, technician, gauge
        self.set_gripper, self.gripper_kpa = set_gripper, gripper_kpa
        self.progress = progress

    def run(self, source: str) -> SampleSet:
        s = self.settings
        self.set_gripper(0.0)
        self.technician.do(Step("bare", "take any swab out of the gripper: the film is bare"))
        builder = ReferenceBuilder(self.tactile)
        while not builder.add(self.frames.next_frame()):
            pass
        extractor = extractor_factory(self.tactile)(builder.result({"source": source}))
        self.progress("bare-film reference captured")
        samples: list[CalibrationSample] = []
        plan = load_plan(s)
        total = sum(len(p) for p in plan)
        for k, readings in enumerate(plan, start=1):
            self.set_gripper(0.0)
            self.technician.do(
                Step("swab", f"insert swab {k} of {s.swabs} into the open gripper, tip free", k)
            )
            self.set_gripper(self.gripper_kpa)
            zero = self._zero(extractor, k)
            for axis, sign, load in readings:
                where = direction_name(axis, sign)
                step = Step(
                    "load",
                    f"swab {k}: press the gauge on the tip along {where} to about {load:.2f} N",
                    k,
                    axis,
                    sign,
                    load,
                )
                m = self._reading(extractor, step)
                force = math.copysign(self.gauge.read_n(), sign)
                offset = (m[0] - zero.x_px, m[1] - zero.y_px, m[2] - zero.r_px)
                samples.append(CalibrationSample(axis, force, offset, str(k)))
            self.progress(f"{len(samples)}/{total} gauge readings (swab {k})")
        self.set_gripper(0.0)
        return SampleSet(
            samples,
            self.gripper_kpa,
            f"{source}, gauge {self.gauge.name}, {total} readings on swabs 1-{s.swabs}",
        )

    def _measure(self, extractor: ContactExtractor, frame: TactileFrame) -> BlobMeasurement:
        return extractor.extract(frame)

    def _zero(self, extractor: ContactExtractor, swab: int) -> ZeroBlob:
        builder = ZeroBlobBuilder(self.tactile)
        for _ in range(RETRIES * self.tactile.zero_blob_samples):
            m = self._measure(extractor, self.frames.next_frame())
            if m.status is not ContactStatus.CONTACT:
                raise DataError(
                    f"swab {swab}: no contact blob with the gripper at {self.gripper_kpa:g} kPa "
                    f"({m.reason or m.status.value}): is the swab seated against the film?"
                )
            if builder.add(m):
                break
        reason = builder.unstable_reason()
        if reason or not builder.complete:
            raise DataError(f"swab {swab}: {reason or 'zero blob not settled'}")
        self.progress(f"swab {swab}: zero blob captured")
        return builder.result()

    def _reading(self, extractor: ContactExtractor, step: Step) -> tuple[float, float, float]:
        """The blob (x, y, r) averaged over ``frames_per_reading`` frames after ``step``."""
        why = ""
        for _ in range(RETRIES):
            self.technician.do(step if not why else Step(**{**step.__dict__, "text": why}))
            ms = [
                self._measure(extractor, self.frames.next_frame())
                for _ in range(self.settings.frames_per_reading)
            ]
            lost = [m for m in ms if m.status is not ContactStatus.CONTACT]
            if not lost:
                return (
                    statistics.fmean(m.x_px for m in ms),
                    statistics.fmean(m.y_px for m in ms),
                    statistics.fmean(m.r_px for m in ms),
                )
            why = (
                f"no contact blob in {len(lost)} of {len(ms)} frames "
                f"({lost[0].reason or lost[0].status.value}): {step.text} again"
            )
        raise DataError(f"{step.text}: {why}")
