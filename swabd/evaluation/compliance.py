"""`swabd sim --scenario compliance`: the paper's force-compliance experiment, in simulation.

The force-compliance task (``swabd ctl start --mode compliance``, swabd/control/sequencer.py COMPLY)
runs on a simulated rig with the swab in free air. A scripted hand touches the swab tip in each
of the six tool directions (left/right = tool +-x, up/down = +-y, back = -z pushes the swab into
the gripper, forward = +z pulls it out) with touches of rising force. Each touch is a force
held on the tip for ``TOUCH_S``; the arm "moved the right way" when its tool centre point
travelled at least ``MIN_TRAVEL_M`` during the touch (and the settle after it) with a direction
within ``MAX_DIRECTION_ERROR_DEG`` of the push. Per direction the report gives the smallest
such touch (``min_force_n``, the paper's "a touching force as small as 0.05 N") and the
direction error at that touch. Only the cycle's own inputs (camera, arm, pumps) reach swabd;
the touch is physics in hal_sim (``SimWorld.push_tip``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import TypedDict

import numpy as np

from drivers.piper import velocity_noise_mps
from swabd.calibration.files import load_force
from swabd.control.sequencer import Phase, TaskMode
from swabd.core.transforms import rotvec_to_matrix
from swabd.evaluation.simulate import Episode, EpisodeConfig

#: The six directions of the paper's Fig. "Force compliance experiment", tool frame.
DIRECTIONS = {
    "left": (1.0, 0.0, 0.0),
    "right": (-1.0, 0.0, 0.0),
    "up": (0.0, 1.0, 0.0),
    "down": (0.0, -1.0, 0.0),
    "back": (0.0, 0.0, -1.0),
    "forward": (0.0, 0.0, 1.0),
}
# The scripted test's conditions, not configuration: fixed so that runs of any configuration
# compare (config.toml holds what is tested).
#: Touch forces tried in order, N (the target is 0.02 N; the paper reached 0.05 N).
TOUCH_LEVELS_N = (0.0025, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05)
SETTLE_S = 1.0  # COMPLY running before the first touch (blob filter and AVF settled)
TOUCH_S = 0.6  # a touch holds its force this long
AFTER_S = 0.4  # the arm's motion is measured until this long after the hand lets go
REST_S = 0.2  # then the arm must be still this long before the next touch ...
# ... below STILL_NOISE_MULTIPLE x the measured velocity's noise at rest, per axis
# (drivers.piper.velocity_noise_mps of the simulated feedback's position noise: 1.63 mm/s by
# default), so a touch's travel is its own, not the end of the previous one's (the AVF settles
# in ~D/S). 4: the noise's norm (3 axes) exceeds 4 sigma in ~0.1 % of samples, so a resting
# arm is seen still within a few REST_S; a threshold at the ideal arm's 1 mm/s never was.
STILL_NOISE_MULTIPLE = 4.0
MAX_RUN_S = 150.0  # the whole scripted run, simulated time
MIN_TRAVEL_M = 0.5e-3  # travel that counts as moved: ~50x the arm feedback noise
MAX_DIRECTION_ERROR_DEG = 30.0


class TouchReport(TypedDict):
    force_n: float
    travel_mm: float
    direction_error_deg: float
    moved: bool


class DirectionReport(TypedDict):
    min_force_n: float | None  # the smallest touch the arm followed (None: it never moved)
    direction_error_deg: float | None  # that touch's
    touches: list[TouchReport]


class ComplianceReport(TypedDict):
    """The run's JSON line (``swabd sim --scenario compliance``, docs/sampling.md)."""

    scenario: str
    seed: int
    phase: str
    fault: str
    peak_force_n: float
    idle_drift_mm: float | None  # None: COMPLY never ran for SETTLE_S
    worst_min_force_n: float | None  # over the directions (None: one never moved)
    directions: dict[str, DirectionReport]


@dataclass
class Touch:
    direction: str
    force_n: float
    start_s: float
    position_start_m: np.ndarray | None = None
    travel_m: float = math.nan
    direction_error_deg: float = math.nan

    @property
    def moved(self) -> bool:
        return self.travel_m >= MIN_TRAVEL_M and self.direction_error_deg <= MAX_DIRECTION_ERROR_DEG


def still_speed_mps(config: EpisodeConfig) -> float:
    """The speed below which the arm counts as still: a multiple of its measured velocity's
    noise at rest (the driver's estimator on the simulated feedback)."""
    arm = config.sim.arm
    noise = velocity_noise_mps(
        config.arm, arm.feedback_position_noise_m, 1.0 / arm.feedback_rate_hz
    )
    return STILL_NOISE_MULTIPLE * noise


def run_scenario(config: EpisodeConfig, seed: int) -> ComplianceReport:
    """One seeded compliance run: per direction, touches of rising force until one moves the
    arm the right way (then the next direction); the task ends when the script does."""
    config = config.replace("sequencer", compliance_duration_s=MAX_RUN_S)
    still_mps = still_speed_mps(config)
    episode = Episode(config, load_force(config), seed, 0, task_mode=TaskMode.COMPLIANCE)
    plan = [(name, level) for name in DIRECTIONS for level in TOUCH_LEVELS_N]
    touches: list[Touch] = []
    next_start_s = math.nan
    still_since_s = math.nan
    settle_start_m: list[np.ndarray] = []  # the arm when COMPLY began: it must not creep
    idle_drift_m = math.nan

    def on_record(record, world) -> None:
        nonlocal next_start_s, still_since_s, idle_drift_m
        t = record.time_s
        if record.decision.phase is not Phase.COMPLY or record.arm is None:
            world.push_tip(None)
            return
        if math.isnan(next_start_s):
            next_start_s = t + SETTLE_S
            settle_start_m.append(record.arm.position_m.copy())
        touch = touches[-1] if touches else None
        if touch is None and t >= next_start_s:
            idle_drift_m = float(np.linalg.norm(record.arm.position_m - settle_start_m[0]))
        if touch is None or not math.isnan(touch.travel_m):  # between touches
            done = {x.direction for x in touches if x.moved}
            tried = {(x.direction, x.force_n) for x in touches}
            remaining = [(n, f) for n, f in plan if n not in done and (n, f) not in tried]
            if not remaining:
                episode.cycle.sequencer.finish_compliance()
                return
            if float(np.linalg.norm(record.arm.velocity_mps)) >= still_mps:
                still_since_s = math.nan
            elif math.isnan(still_since_s):
                still_since_s = t
            if t >= next_start_s and t - still_since_s >= REST_S:
                name, level = remaining[0]
                touches.append(Touch(name, level, t, record.arm.position_m.copy()))
                world.push_tip(np.asarray(DIRECTIONS[name]) * level)
            return
        if t < touch.start_s + TOUCH_S:
            return
        if t < touch.start_s + TOUCH_S + AFTER_S:
            world.push_tip(None)
            return
        rotation = rotvec_to_matrix(record.arm.rotvec_rad)
        moved_tool = rotation.T @ (record.arm.position_m - touch.position_start_m)
        touch.travel_m = float(np.linalg.norm(moved_tool))
        push = np.asarray(DIRECTIONS[touch.direction])
        cosine = float(moved_tool @ push) / touch.travel_m if touch.travel_m > 0 else -1.0
        touch.direction_error_deg = math.degrees(math.acos(max(-1.0, min(1.0, cosine))))
        next_start_s = t
        still_since_s = math.nan

    result = episode.run(on_record, max_time_s=MAX_RUN_S)
    per_direction: dict[str, DirectionReport] = {}
    for name in DIRECTIONS:
        mine = [t for t in touches if t.direction == name and not math.isnan(t.travel_m)]
        first = next((t for t in mine if t.moved), None)
        per_direction[name] = {
            "min_force_n": first.force_n if first else None,
            "direction_error_deg": round(first.direction_error_deg, 1) if first else None,
            "touches": [
                {
                    "force_n": t.force_n,
                    "travel_mm": round(t.travel_m * 1e3, 2),
                    "direction_error_deg": round(t.direction_error_deg, 1),
                    "moved": t.moved,
                }
                for t in mine
            ],
        }
    found = [d["min_force_n"] for d in per_direction.values()]
    followed = [f for f in found if f is not None]
    return {
        "scenario": "compliance",
        "seed": seed,
        "phase": result.phase,
        "fault": result.fault,
        "peak_force_n": round(result.peak_force_n, 4),
        # arm travel over the settle time before the first touch, nothing touching
        "idle_drift_mm": round(idle_drift_m * 1e3, 3) if math.isfinite(idle_drift_m) else None,
        "worst_min_force_n": max(followed) if len(followed) == len(found) else None,
        "directions": per_direction,
    }


def run_cli(config: EpisodeConfig, seed: int, as_json: bool) -> int:
    report = run_scenario(config, seed)
    if not as_json:
        for name, row in report["directions"].items():
            f, e = row["min_force_n"], row["direction_error_deg"]
            shown = f"{f:.4f} N, direction error {e:.1f} deg" if f is not None else "never moved"
            print(f"{name:<8} smallest touch followed: {shown}")
        print(
            f"end: {report['phase']}{' (' + report['fault'] + ')' if report['fault'] else ''}, "
            f"peak force {report['peak_force_n']} N, drift untouched {report['idle_drift_mm']} mm "
            f"in {SETTLE_S} s"
        )
    print(json.dumps(report, allow_nan=False))
    ok = report["fault"] == "" and report["worst_min_force_n"] is not None
    return 0 if ok else 1
