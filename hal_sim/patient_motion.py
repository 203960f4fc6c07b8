"""The patient does not hold still: sway, breathing, swallowing and sudden head motion.

A seated patient with the head free (no head rest: the device is meant for a chair) moves the
head all the time; the throat moves with it. :class:`PatientMotion` is a seeded, deterministic
function of time, drawn once per episode, giving the head's displacement from where LOCATE saw
it (world frame, m). Each part is in ``[sim.patient_motion]`` with its source:

- **sway**: postural sway of the seated head, a few mm at 0.05-0.5 Hz, drawn as a sum of
  sinusoids per axis with random phases and frequencies;
- **breathing**: the head and neck move with each breath, ~0.5 mm along the insertion axis at
  12-20 breaths per minute;
- **swallowing**: the larynx rises and the posterior pharyngeal wall moves forward for ~0.6 s
  (modelled as the throat moving towards the swab along the insertion axis, a raised-cosine
  pulse), at a rate per minute;
- **head events**: a sudden motion towards or away from the swab (a gag reflex, a cough,
  flinching) at 30-100 mm/s over a few mm, at a rate per minute, at a random time.

Events are Poisson-distributed over the episode's horizon; at the default rates of 0 none
happens (``swabd sim --faults head_toward`` injects the worst case on purpose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .settings import PatientMotionSettings

#: the longest episode the event schedule is drawn for, s (hal_sim's MAX_EPISODE_S is 120)
HORIZON_S = 180.0


@dataclass(frozen=True, slots=True)
class HeadEvent:
    start_s: float
    velocity_mps: float  # along the insertion axis: > 0 into the mouth (away), < 0 towards
    duration_s: float


class PatientMotion:
    """The head's displacement from its located pose at time t (world frame, m)."""

    def __init__(
        self, settings: PatientMotionSettings, axis_world: np.ndarray, rng: np.random.Generator
    ) -> None:
        s = settings
        self.axis = tuple(float(v) for v in axis_world)  # into the mouth (unit)
        n = s.sway_components
        lo, hi = s.sway_frequency_hz
        # per axis, (angular frequency, phase) of each component: Python floats, since the
        # physics calls this every 2 ms substep (numpy's per-call overhead would dominate)
        self._sway = [
            [
                (2.0 * math.pi * rng.uniform(lo, hi), rng.uniform(0.0, 2.0 * math.pi))
                for _ in range(n)
            ]
            for _ in range(3)
        ]
        # the components share the amplitude so that their sum peaks near it
        self._sway_a = s.sway_amplitude_mm * 1e-3 / max(math.sqrt(n), 1.0)
        blo, bhi = s.breaths_per_min
        self._breath_w = 2.0 * math.pi * rng.uniform(blo, bhi) / 60.0
        self._breath_phase = rng.uniform(0.0, 2.0 * math.pi)
        self._breath_a = s.breathing_amplitude_mm * 1e-3
        self._swallows = _poisson_times(rng, s.swallows_per_min)
        self._swallow_depth = s.swallow_depth_mm * 1e-3
        self._swallow_s = s.swallow_duration_s
        self.head_events: list[HeadEvent] = []
        for start in _poisson_times(rng, s.head_events_per_min):
            speed = rng.uniform(*s.head_event_speed_mps)
            travel = rng.uniform(*s.head_event_travel_mm) * 1e-3
            toward = rng.random() < 0.5
            self.head_events.append(HeadEvent(start, -speed if toward else speed, travel / speed))

    def offset_world_m(self, time_s: float) -> tuple[float, float, float]:
        """The head's displacement at ``time_s``."""
        a_sway, sin = self._sway_a, math.sin
        sway = [a_sway * sum(sin(w * time_s + p) for w, p in axis) for axis in self._sway]
        along = self._breath_a * math.sin(self._breath_w * time_s + self._breath_phase)
        for start in self._swallows:
            if start <= time_s < start + self._swallow_s:
                # the wall comes forward (towards the swab: against the axis) and goes back
                phase = (time_s - start) / self._swallow_s
                along -= self._swallow_depth * 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))
        for event in self.head_events:
            if time_s > event.start_s:
                along += event.velocity_mps * min(time_s - event.start_s, event.duration_s)
        a = self.axis
        return (sway[0] + along * a[0], sway[1] + along * a[1], sway[2] + along * a[2])


def _poisson_times(rng: np.random.Generator, per_min: float) -> list[float]:
    """Event times of a Poisson process at ``per_min`` over the horizon (none at 0)."""
    if per_min <= 0.0:
        return []
    times: list[float] = []
    t = 0.0
    while True:
        t += rng.exponential(60.0 / per_min)
        if t > HORIZON_S:
            return times
        times.append(t)
