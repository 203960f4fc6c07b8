"""The arm's following lag, measured through its driver: the value of ``[arm] follower_lag_s``.

What a commissioning engineer runs on the arm (``swabd bench arm-lag`` runs it against the
simulated Piper). It reads only what the daemon reads: the commands it sends and the measured
poses (``Arm.state()``: position and ``capture_time_s``), never the arm's truth.

1. **Rest**: zero velocity; the feedback's noise along the axis is the spread of the poses.
2. **Step** of ``step_m`` (``command_pose``): the dead time ``d`` is where the onset of the
   measured displacement extrapolates to zero. An arm that starts at its acceleration limit
   moves ``s = a (t - d)^2 / 2``, so ``sqrt(s)`` is linear in ``t``: a line through the samples
   between 4 noise sigmas and ``onset_fraction`` of the step.
3. **Ramp** at ``speed_mps`` (``command_velocity``: the driver integrates it into targets): in
   steady state every measured pose lies ``ramp_lag`` behind the commanded ramp, in time. For a
   follower with a P-law (gain g) behind a dead time, that is ``d + T / 2 + 1 / g`` (T / 2: the
   host holds each target for one command period; a velocity loop inside adds no mean lag), so
   ``follower lag = ramp_lag - d - T / 2``. Measured with the driver's own feed-forward lead L,
   the residual lag is ``1 / g - L``: the estimate is ``L +`` the residual, and the ramp's
   steady-state error (``ramp_error_m``) shows what the lead gains.

Both the step and the ramp are measured by the same feedback, so its latency (sample to
host stamp) cancels out of the difference. Prints numbers; asserts nothing.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from swabd.core.hal import Arm


@dataclasses.dataclass(frozen=True)
class ArmLagPlan:
    """The bench's motions (defaults: small and slow, away from the patient)."""

    axis: tuple[float, float, float] = (-1.0, 0.0, 0.0)  # unit vector, arm base frame
    rest_s: float = 0.3
    step_m: float = 0.01
    step_s: float = 0.5
    onset_fraction: float = 0.3  # the onset's line: samples up to this fraction of the step
    speed_mps: float = 0.02  # well inside the follower's linear range: g v below its limit
    ramp_s: float = 0.6
    settle_s: float = 0.25  # the ramp's first part is its transient, not its steady state
    polls_per_period: int = 8  # the arm's state is read this often per command: every pose


@dataclasses.dataclass(frozen=True)
class ArmLagResult:
    """What the bench measured (s, m)."""

    noise_m: float  # the rest poses' spread along the axis
    dead_time_s: float  # command sent -> the measured onset (transport + feedback stamp)
    ramp_lag_s: float  # a ramp's steady-state lag behind its commands, in time
    hold_lag_s: float  # half the command period: each target is held for one period
    lead_s: float  # the driver's feed-forward lead during the ramp ([arm] follower_lag_s)
    follower_lag_s: float  # lead + ramp_lag - dead_time - hold_lag: what to configure
    ramp_error_m: float  # the ramp's steady-state error, commanded minus measured, mean
    # the measured velocity's answer to the ramp's velocity step: a delay, then a first-order
    # lag (the supervisor's tracking model, [safety] arm_response_delay_s and
    # arm_velocity_time_constant_s), least squares on a 1 ms grid
    velocity_delay_s: float
    velocity_time_constant_s: float
    response_delay_s: float  # the tracking model's delay ([safety] arm_response_delay_s), and
    velocity_time_constant_at_delay_s: float  # the best time constant with it
    ramp_samples: int
    onset_samples: int


def _fit_onset(t: NDArray[np.float64], s: NDArray[np.float64]) -> float:
    """The time at which sqrt(s) = 0 on the least-squares line of sqrt(s) over t."""
    slope, intercept = np.polyfit(t, np.sqrt(s), 1)
    if not slope > 0.0:
        raise ValueError(f"arm-lag: the step's onset does not rise (slope {slope:g})")
    return float(-intercept / slope)


def _fit_step_response(
    samples: list[tuple[float, float]], step: float, delay_s: float | None = None
) -> tuple[float, float]:
    """(delay, time constant) of ``step (1 - exp(-(t - delay) / tau))`` closest to the
    samples (t from the step's command) in least squares, each on a 1 ms grid (the delay
    ``delay_s`` when given)."""
    t = np.array([s[0] for s in samples])
    y = np.array([s[1] for s in samples])
    best = (math.inf, math.nan, math.nan)
    delays = np.arange(0.0, 0.06, 0.001) if delay_s is None else np.array([delay_s])
    for delay in delays:
        rel = np.maximum(t - delay, 0.0)
        for tau in np.arange(0.002, 0.15, 0.001):
            cost = float(np.sum((step * (1.0 - np.exp(-rel / tau)) - y) ** 2))
            if cost < best[0]:
                best = (cost, float(delay), float(tau))
    return best[1], best[2]


def measure_arm_lag(
    arm: Arm,
    clock: Callable[[], float],
    wait_until: Callable[[float], None],
    period_s: float,
    lead_s: float,
    response_delay_s: float,
    plan: ArmLagPlan = ArmLagPlan(),
) -> ArmLagResult:
    """Run the plan on an enabled, ACTIVE ``arm`` at one command per ``period_s``
    (``wait_until(t)`` returns at ``t``: a sleep, or the simulation's step); ``lead_s``: the
    driver's feed-forward lead (its ``follower_lag_s``); ``response_delay_s``: the tracking
    model's delay, with which the velocity's time constant is fitted too."""
    axis = np.array(plan.axis, dtype=float)
    axis /= np.linalg.norm(axis)
    poses: dict[float, NDArray[np.float64]] = {}  # capture time -> measured position
    speeds: dict[float, float] = {}  # capture time -> measured velocity along the axis

    def run(duration_s: float, command: Callable[[], None]) -> tuple[float, float]:
        """Command every period for ``duration_s``; (first, last) command time."""
        first = last = clock()
        end = first + duration_s
        while (now := clock()) < end - 1e-9:
            command()
            last = now
            for i in range(1, plan.polls_per_period + 1):  # every pose: they come faster
                wait_until(now + period_s * i / plan.polls_per_period)
                state = arm.state()
                if state is not None:
                    poses[state.capture_time_s] = state.position_m.copy()
                    speeds[state.capture_time_s] = float(state.velocity_mps @ axis)
        return first, last

    def along(t0: float, t1: float, origin: NDArray[np.float64]) -> list[tuple[float, float]]:
        return [(t, float((p - origin) @ axis)) for t, p in sorted(poses.items()) if t0 <= t < t1]

    zero = np.zeros(3)
    state = arm.state()
    if state is None:
        raise ValueError("arm-lag: no feedback from the arm")
    rotvec = state.rotvec_rad.copy()
    rest_t0, _ = run(plan.rest_s, lambda: arm.command_velocity(zero))
    rest = [p for t, p in poses.items() if t >= rest_t0 + 0.5 * plan.rest_s]
    origin = np.mean(rest, axis=0)
    noise_m = float(np.std([(p - origin) @ axis for p in rest]))

    goal = origin + plan.step_m * axis
    step_t0, _ = run(plan.step_s, lambda: arm.command_pose(goal, rotvec))
    onset = [
        (t, s)
        for t, s in along(step_t0, step_t0 + plan.step_s, origin)
        if max(8.0 * noise_m, 1e-6) < s < plan.onset_fraction * plan.step_m
    ]
    if len(onset) < 3:
        raise ValueError(f"arm-lag: {len(onset)} poses in the step's onset (3 needed)")
    dead_time_s = _fit_onset(np.array([o[0] for o in onset]), np.array([o[1] for o in onset]))
    dead_time_s -= step_t0

    hold_t0, hold_last_s = run(plan.rest_s, lambda: arm.command_velocity(zero))
    held = [p for t, p in poses.items() if t >= hold_t0 + 0.5 * plan.rest_s]
    start = np.mean(held, axis=0)
    velocity = plan.speed_mps * axis
    ramp_t0, ramp_last = run(plan.ramp_s, lambda: arm.command_velocity(velocity))
    # the commanded ramp: the driver integrates from its held target, from the last hold command
    ramp_origin_s = hold_last_s
    samples = along(ramp_t0 + plan.settle_s, ramp_last, start)
    if len(samples) < 3:
        raise ValueError(f"arm-lag: {len(samples)} poses in the ramp's steady state")
    lags = [t - (ramp_origin_s + s / plan.speed_mps) for t, s in samples]
    errors = [plan.speed_mps * (t - ramp_origin_s) - s for t, s in samples]
    run(plan.rest_s, lambda: arm.command_velocity(zero))  # stop
    start_speeds = [(t - ramp_t0, v) for t, v in speeds.items() if ramp_t0 <= t < ramp_last]
    velocity_delay_s, velocity_tau_s = _fit_step_response(start_speeds, plan.speed_mps)
    _, tau_at_delay_s = _fit_step_response(start_speeds, plan.speed_mps, response_delay_s)
    ramp_lag_s = float(np.mean(lags))
    hold_lag_s = 0.5 * period_s
    follower = lead_s + ramp_lag_s - dead_time_s - hold_lag_s
    if not math.isfinite(follower):
        raise ValueError("arm-lag: no finite estimate")
    return ArmLagResult(
        noise_m=noise_m,
        dead_time_s=dead_time_s,
        ramp_lag_s=ramp_lag_s,
        hold_lag_s=hold_lag_s,
        lead_s=lead_s,
        follower_lag_s=follower,
        ramp_error_m=float(np.mean(errors)),
        velocity_delay_s=velocity_delay_s,
        velocity_time_constant_s=velocity_tau_s,
        response_delay_s=response_delay_s,
        velocity_time_constant_at_delay_s=tau_at_delay_s,
        ramp_samples=len(samples),
        onset_samples=len(onset),
    )
