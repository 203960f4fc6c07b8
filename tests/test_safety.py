"""The supervisor's trips: each limit faults (latched, first reason kept) or backs off."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from swabd.control.safety import ArmTracking, SafetyInputs, SafetySettings, SafetySupervisor
from swabd.core.config import ConfigError, parse_section
from swabd.core.faults import FaultCode, escalates_during_retract, stops_at_once

ROOT = Path(__file__).resolve().parents[1]
#: the cycle period the supervisor is built for ([cycle] period_s)
PERIOD_S = tomllib.loads((ROOT / "config.toml").read_text())["cycle"]["period_s"]


@pytest.fixture
def settings() -> SafetySettings:
    raw = tomllib.loads((ROOT / "config.toml").read_text())
    return parse_section(SafetySettings, raw["safety"], "safety")


def healthy(**change: object) -> SafetyInputs:
    base = SafetyInputs(
        time_s=10.0,
        active=True,
        prepared=True,
        gripped=True,
        in_contact_phase=True,
        frame_time_s=9.99,
        invalid_frames=0,
        force_tool_n=np.array([0.0, 0.0, -0.1]),
        force_magnitude_n=0.1,
        force_over_range="",
        arm_time_s=9.995,
        arm_speed_mps=0.005,
        pump_time_s=9.99,
        gripper_kpa=19.0,
        sensor_kpa=-5.0,
        tip_insertion_m=np.array([0.0, 0.0, 0.05]),
        motion_error="",
        deadline_misses=0,
        link_fault="",
        link_code=None,
        moving=True,
        retracting=False,
        arm_position_m=np.array([0.3, 0.0, 0.3]),
        arm_velocity_mps=np.array([0.005, 0.0, 0.0]),
        last_command=("velocity", np.array([0.005, 0.0, 0.0])),
        dt_s=0.008,
        blob_px=None,
    )
    return dataclasses.replace(base, **change)


def healthy_at(t: float, **change: object) -> SafetyInputs:
    """Healthy inputs at cycle time ``t``, every input just arrived."""
    return healthy(time_s=t, frame_time_s=t, arm_time_s=t, pump_time_s=t, **change)


def test_healthy_inputs_pass(settings: SafetySettings) -> None:
    verdict = SafetySupervisor(settings, PERIOD_S).check(healthy())
    assert verdict.fault == "" and not verdict.backoff


@pytest.mark.parametrize(
    ("change", "code", "words"),
    [
        (
            {"force_magnitude_n": 0.6, "force_tool_n": np.array([0.6, 0, 0])},
            FaultCode.FORCE_HARD,
            "hard limit",
        ),
        ({"force_over_range": "x"}, FaultCode.FORCE_OVER_RANGE, "over calibrated range"),
        (
            {"force_magnitude_n": math.nan, "force_tool_n": np.full(3, math.nan)},
            FaultCode.FORCE_UNAVAILABLE,
            "unavailable",
        ),
        ({"frame_time_s": 9.5}, FaultCode.FRAME_STALE, "tactile frame stale"),
        ({"frame_time_s": math.nan}, FaultCode.FRAME_STALE, "tactile frame stale"),
        ({"arm_time_s": 9.0}, FaultCode.ARM_STALE, "arm feedback stale"),
        ({"pump_time_s": 8.0}, FaultCode.PUMP_STALE, "pump telemetry stale"),
        ({"gripper_kpa": 5.0}, FaultCode.GRIPPER_PRESSURE, "gripper pressure"),
        ({"sensor_kpa": 0.0}, FaultCode.SENSOR_VACUUM, "sensor vacuum"),
        ({"tip_insertion_m": np.array([0.0, 0.0, 0.2])}, FaultCode.WORKSPACE, "tip depth"),
        ({"tip_insertion_m": np.array([0.08, 0.0, 0.05])}, FaultCode.WORKSPACE, "off axis"),
        ({"arm_speed_mps": 0.5}, FaultCode.ARM_SPEED, "arm speed"),
        ({"invalid_frames": 50}, FaultCode.FRAMES_INVALID, "invalid tactile frames"),
        ({"motion_error": "ruckig: error"}, FaultCode.MOTION, "motion"),
        ({"deadline_misses": 100}, FaultCode.DEADLINE, "deadline misses"),
        (
            {
                "link_fault": "arm CAN bus is in error state (bus off)",
                "link_code": FaultCode.ARM_LINK,
            },
            FaultCode.ARM_LINK,
            "bus off",
        ),
    ],
)
def test_each_limit_faults_with_its_code(
    settings: SafetySettings, change: dict, code: FaultCode, words: str
) -> None:
    supervisor = SafetySupervisor(settings, PERIOD_S)
    verdict = supervisor.check(healthy(**change))
    assert verdict.code is code and words in verdict.fault
    assert supervisor.latched == verdict.fault and supervisor.latched_code is code


def test_fault_latches_first_reason_until_reset(settings: SafetySettings) -> None:
    supervisor = SafetySupervisor(settings, PERIOD_S)
    first = supervisor.check(healthy(gripper_kpa=5.0)).fault
    second = supervisor.check(healthy(sensor_kpa=0.0))
    assert second.fault == ""  # already latched: reported once
    assert supervisor.latched == first and supervisor.fault_count == 2
    assert supervisor.check(healthy()).fault == "" and supervisor.latched == first
    supervisor.reset()
    assert supervisor.latched == ""


def test_soft_limit_backs_off_along_the_tip_force(settings: SafetySettings) -> None:
    force = settings.soft_force_limit_n + 0.02
    verdict = SafetySupervisor(settings, PERIOD_S).check(
        healthy(force_tool_n=np.array([force, 0.0, 0.0]), force_magnitude_n=force)
    )
    assert verdict.fault == ""
    assert verdict.backoff
    assert np.allclose(verdict.backoff_direction, [1.0, 0.0, 0.0])


def test_checks_follow_what_is_established(settings: SafetySettings) -> None:
    before = healthy(
        prepared=False,
        gripped=False,
        in_contact_phase=False,
        frame_time_s=math.nan,
        gripper_kpa=0.0,
        force_magnitude_n=math.nan,
        tip_insertion_m=None,
    )
    assert SafetySupervisor(settings, PERIOD_S).check(before).fault == ""


def test_idle_does_not_fault_on_missing_inputs(settings: SafetySettings) -> None:
    idle = healthy(active=False, arm_time_s=math.nan, pump_time_s=math.nan, prepared=False)
    assert SafetySupervisor(settings, PERIOD_S).check(idle).fault == ""


def test_speed_limit_is_lower_inside_the_mouth(settings: SafetySettings) -> None:
    supervisor = SafetySupervisor(settings, PERIOD_S)
    inside = supervisor.check(healthy()).speed_limit_mps
    outside = supervisor.check(healthy(tip_insertion_m=np.array([0, 0, -0.05]))).speed_limit_mps
    assert inside < outside


def test_inconsistent_limits_are_a_config_error(settings: SafetySettings) -> None:
    raw = tomllib.loads((ROOT / "config.toml").read_text())["safety"]
    raw["hard_force_limit_n"] = raw["soft_force_limit_n"]
    with pytest.raises(ConfigError, match="hard_force_limit_n"):
        parse_section(SafetySettings, raw, "safety")


def test_inverted_tracking_step_clamps_are_a_config_error() -> None:
    raw = tomllib.loads((ROOT / "config.toml").read_text())["safety"]
    raw["tracking_dt_min_s"] = raw["tracking_dt_max_s"] * 2.0
    with pytest.raises(ConfigError, match="tracking_dt_min_s"):
        parse_section(SafetySettings, raw, "safety")


def test_the_tracking_model_steps_at_most_tracking_dt_max_s(settings: SafetySettings) -> None:
    """After a stall the arm's response model advances by tracking_dt_max_s, not the gap."""

    def expected_after(s: SafetySettings, dt_s: float) -> np.ndarray:
        tracking = ArmTracking(s, PERIOD_S)
        command = ("velocity", np.array([0.02, 0.0, 0.0]))
        for _ in range(4):  # past the response delay: the command reaches the lag
            tracking.check(healthy(last_command=command, arm_velocity_mps=np.zeros(3), dt_s=dt_s))
        assert tracking.expected is not None
        return tracking.expected

    clamp_s = settings.tracking_dt_max_s
    stalled = expected_after(settings, 10.0 * clamp_s)
    assert np.allclose(stalled, expected_after(settings, clamp_s))
    wider = dataclasses.replace(settings, tracking_dt_max_s=10.0 * clamp_s)
    assert not np.allclose(expected_after(wider, 10.0 * clamp_s), stalled)


def test_a_fast_rising_force_backs_off_before_the_soft_limit(settings: SafetySettings) -> None:
    """A patient leaning in: the back-off starts one arm response time early."""

    def ramp(rate_n_s: float) -> list[bool]:
        supervisor = SafetySupervisor(settings, PERIOD_S)
        out = []
        for i in range(12):
            f = 0.2 + rate_n_s * 0.008 * i
            if f >= settings.soft_force_limit_n:
                break
            verdict = supervisor.check(
                healthy_at(
                    10.0 + 0.008 * i, force_magnitude_n=f, force_tool_n=np.array([0.0, 0.0, -f])
                )
            )
            out.append(verdict.backoff)
        return out

    assert any(ramp(4.0))  # 4 N/s: backs off while still below the limit
    assert not any(ramp(0.5))  # a normal press: no back-off below the limit


NAN, INF = math.nan, math.inf


def _vec(value: float) -> np.ndarray:
    return np.array([0.0, value, 0.0])


#: Every float input of the supervisor made non-finite, with the fault it must latch on that
#: very cycle: the arm's inputs (and the cycle's own clock, which every age is measured on)
#: stop the arm where it is; the sensing inputs retract, as when they go stale or out of band.
#: A NaN time stamp means "none yet" and is stale; an infinite one is not a number either.
NON_FINITE_CASES = [
    ({"time_s": NAN}, FaultCode.NON_FINITE),
    ({"time_s": INF}, FaultCode.NON_FINITE),
    ({"dt_s": NAN}, FaultCode.NON_FINITE),
    ({"dt_s": INF}, FaultCode.NON_FINITE),
    ({"arm_time_s": NAN}, FaultCode.ARM_STALE),
    ({"arm_time_s": INF}, FaultCode.NON_FINITE),
    ({"arm_time_s": -INF}, FaultCode.NON_FINITE),
    ({"arm_speed_mps": NAN}, FaultCode.NON_FINITE),
    ({"arm_speed_mps": INF}, FaultCode.NON_FINITE),
    ({"arm_position_m": _vec(NAN)}, FaultCode.NON_FINITE),
    ({"arm_position_m": _vec(INF)}, FaultCode.NON_FINITE),
    ({"arm_velocity_mps": _vec(NAN)}, FaultCode.NON_FINITE),
    ({"arm_velocity_mps": _vec(-INF)}, FaultCode.NON_FINITE),
    ({"tip_insertion_m": _vec(NAN)}, FaultCode.NON_FINITE),
    ({"tip_insertion_m": np.array([0.0, 0.0, INF])}, FaultCode.NON_FINITE),
    ({"tip_insertion_m": np.array([0.0, 0.0, -INF])}, FaultCode.NON_FINITE),
    ({"last_command": ("velocity", _vec(NAN))}, FaultCode.NON_FINITE),
    ({"last_command": ("pose", _vec(INF))}, FaultCode.NON_FINITE),
    ({"pump_time_s": NAN}, FaultCode.PUMP_STALE),
    ({"pump_time_s": INF}, FaultCode.PUMP_STALE),
    ({"frame_time_s": INF}, FaultCode.FRAME_STALE),
    ({"gripper_kpa": NAN}, FaultCode.GRIPPER_PRESSURE),
    ({"gripper_kpa": INF}, FaultCode.GRIPPER_PRESSURE),
    ({"sensor_kpa": NAN}, FaultCode.SENSOR_VACUUM),
    ({"sensor_kpa": -INF}, FaultCode.SENSOR_VACUUM),
    ({"force_magnitude_n": INF}, FaultCode.FORCE_UNAVAILABLE),
    ({"force_tool_n": np.array([NAN, 0.0, -0.1])}, FaultCode.FORCE_UNAVAILABLE),
    ({"force_tool_n": np.array([0.0, INF, -0.1])}, FaultCode.FORCE_UNAVAILABLE),
]


@pytest.mark.parametrize(
    ("change", "code"), NON_FINITE_CASES, ids=[repr(c) for c, _ in NON_FINITE_CASES]
)
def test_a_non_finite_input_latches_its_fault_on_that_cycle(
    settings: SafetySettings, change: dict, code: FaultCode
) -> None:
    """NaN slips through every `>`: a NaN arm speed, tip or position passed for 999 cycles."""
    supervisor = SafetySupervisor(settings, PERIOD_S)
    assert supervisor.check(healthy_at(10.0)).fault == ""
    verdict = supervisor.check(dataclasses.replace(healthy_at(10.008), **change))
    assert verdict.code is code, verdict
    assert supervisor.latched == verdict.fault and supervisor.latched_code is code
    assert not verdict.backoff and np.isfinite(verdict.backoff_direction).all()


def test_a_non_finite_arm_input_stops_the_arm_and_escalates_a_retract(
    settings: SafetySettings,
) -> None:
    assert stops_at_once(FaultCode.NON_FINITE) and escalates_during_retract(FaultCode.NON_FINITE)
    supervisor = SafetySupervisor(settings, PERIOD_S)
    first = supervisor.check(healthy(gripper_kpa=5.0))
    assert first.code is FaultCode.GRIPPER_PRESSURE
    nan = supervisor.check(healthy(arm_speed_mps=NAN, retracting=True))
    assert nan.escalate_code is FaultCode.NON_FINITE and "arm speed" in nan.escalate


def test_a_non_finite_force_vector_never_becomes_a_back_off_direction(
    settings: SafetySettings,
) -> None:
    force = settings.soft_force_limit_n + 0.05
    verdict = SafetySupervisor(settings, PERIOD_S).check(
        healthy(force_tool_n=np.array([NAN, 0.0, 0.0]), force_magnitude_n=force)
    )
    assert not verdict.backoff and np.isfinite(verdict.backoff_direction).all()


def test_a_blob_repeating_while_the_arm_moves_in_contact_is_a_stale_camera(
    settings: SafetySettings,
) -> None:
    """Issue 12 item 6: a camera replaying a ring longer than the extractor's ring gives blob
    measurements that repeat bit for bit while the arm moves; a live camera never does."""
    limit_m = settings.still_blob_max_travel_m
    a, b = (250.123, 220.456, 20.789), (250.124, 220.455, 20.788)

    def run(blobs: list, step_m: float, force_n: float = 0.1) -> list:
        supervisor = SafetySupervisor(settings, PERIOD_S)
        verdicts = []
        for i, blob in enumerate(blobs):
            position = np.array([0.3 + i * step_m, 0.0, 0.3])
            force = np.array([0.0, 0.0, -force_n])
            verdicts.append(
                supervisor.check(
                    healthy(
                        blob_px=blob,
                        arm_position_m=position,
                        force_tool_n=force,
                        force_magnitude_n=force_n,
                    )
                )
            )
        return verdicts

    # A, B, A, B ... while the arm moves: the fault when A comes back beyond the travel limit
    steps = math.ceil(limit_m / 0.0004) + 1
    replay = run([a, b] * steps, 0.0002)
    faulted = [i for i, v in enumerate(replay) if v.code is not None]
    assert faulted, "no fault"
    first = faulted[0]
    assert replay[first].code is FaultCode.FRAME_STALE
    assert "repeats an earlier measurement" in replay[first].fault
    assert (first - 2) * 0.0002 <= limit_m < first * 0.0002 + 1e-12
    # the same measurements with the arm still, fresh ones while it moves, a free swab: none
    assert all(v.code is None for v in run([a, b] * steps, 0.0))
    fresh = [(250.0 + i * 1e-3, 220.0, 20.0) for i in range(2 * steps)]
    assert all(v.code is None for v in run(fresh, 0.0002))
    free = settings.still_blob_min_force_n / 2
    assert all(v.code is None for v in run([a, b] * steps, 0.0002, force_n=free))
