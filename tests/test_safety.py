"""The supervisor's trips: each limit faults (latched, first reason kept) or backs off."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from swabd.app.registry import load
from swabd.control.limits import arm_tcp_limits
from swabd.control.safety import ArmTracking, SafetyInputs, SafetySettings, SafetySupervisor
from swabd.core.config import ConfigError, parse_section
from swabd.core.faults import FaultCode, escalates_during_retract, stops_at_once
from swabd.sensing.force import ForceCalibration, ForceSettings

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
    """Healthy inputs at cycle time ``t``, every input just arrived (unless ``change`` says
    when it did)."""
    times: dict[str, object] = {"frame_time_s": t, "arm_time_s": t, "pump_time_s": t}
    return healthy(time_s=t, **{**times, **change})


def test_healthy_inputs_pass(settings: SafetySettings) -> None:
    verdict = SafetySupervisor(settings, PERIOD_S).check(healthy())
    assert verdict.fault == "" and not verdict.backoff


UP, DOWN = math.inf, -math.inf


def past(value: float, direction: float = UP) -> float:
    """The next float beyond ``value``: a limit's boundary checked to the last bit."""
    return math.nextafter(value, direction)


def _force(force_n: float) -> dict:
    """A new frame measured ``force_n`` and the filtered estimate is the same."""
    force = np.array([0.0, 0.0, -force_n])
    return {
        "force_magnitude_n": force_n,
        "force_tool_n": force,
        "measured_force_n": force,
        "measured_time_s": 9.99,
    }


def test_the_hard_limit_is_judged_on_what_the_camera_saw(settings: SafetySettings) -> None:
    """A filtered estimate extrapolated past the hard limit over the camera's latency, while
    the newest frame measured less, backs off (a prediction) but latches no fault; the frame
    that measures the same force does."""
    s = settings
    over = past(s.hard_force_limit_n)
    predicted_only = {**_force(over), "measured_force_n": np.array([0.0, 0.0, -0.3])}
    supervisor = SafetySupervisor(s, PERIOD_S)
    verdict = supervisor.check(healthy(**predicted_only))
    assert verdict.code is None and verdict.backoff, verdict
    verdict = supervisor.check(healthy(time_s=10.008, **{**_force(over), "measured_time_s": 10.0}))
    assert verdict.code is FaultCode.FORCE_HARD, verdict


def _tip(x_m: float, z_m: float) -> dict:
    return {"tip_insertion_m": np.array([x_m, 0.0, z_m])}


def _aged(field: str, age_s: float) -> SafetyInputs:
    """Every input fresh at cycle time ``age_s`` but ``field``, captured at 0: its age is
    ``age_s`` exactly (no rounding in ``t - 0``)."""
    return healthy_at(age_s, **{field: 0.0})


def _frame_age_s(s: SafetySettings) -> float:
    return s.max_frame_age_periods * s.camera_period_s  # the product the supervisor forms


#: Every limit of the supervisor at its boundary, from the configured values: (inputs just
#: inside, inputs just past, the code of the fault table). ``>`` limits pass *at* the limit and
#: fault one float beyond it; the deadline count (``>=``) passes at n - 1 and faults at n; the
#: bands are inclusive. A limit made off by one (``>`` as ``>=``, a band made exclusive, a
#: count compared the other way) fails here.
BOUNDARIES = {
    "hard force limit": (
        lambda s: healthy(**_force(s.hard_force_limit_n)),
        lambda s: healthy(**_force(past(s.hard_force_limit_n))),
        FaultCode.FORCE_HARD,
    ),
    "speed inside the mouth x tolerance": (
        lambda s: healthy(arm_speed_mps=s.speed_limit_inside_mps * s.speed_tolerance),
        lambda s: healthy(arm_speed_mps=past(s.speed_limit_inside_mps * s.speed_tolerance)),
        FaultCode.ARM_SPEED,
    ),
    "speed outside the mouth x tolerance": (
        lambda s: healthy(
            arm_speed_mps=s.speed_limit_outside_mps * s.speed_tolerance, **_tip(0.0, -0.05)
        ),
        lambda s: healthy(
            arm_speed_mps=past(s.speed_limit_outside_mps * s.speed_tolerance), **_tip(0.0, -0.05)
        ),
        FaultCode.ARM_SPEED,
    ),
    "inside the mouth: depth > 0 (the lips are outside)": (
        lambda s: healthy(
            arm_speed_mps=past(s.speed_limit_inside_mps * s.speed_tolerance), **_tip(0.0, 0.0)
        ),
        lambda s: healthy(
            arm_speed_mps=past(s.speed_limit_inside_mps * s.speed_tolerance),
            **_tip(0.0, past(0.0)),
        ),
        FaultCode.ARM_SPEED,
    ),
    "arm feedback age": (
        lambda s: _aged("arm_time_s", s.max_arm_age_s),
        lambda s: _aged("arm_time_s", past(s.max_arm_age_s)),
        FaultCode.ARM_STALE,
    ),
    "pump telemetry age": (
        lambda s: _aged("pump_time_s", s.max_pump_age_s),
        lambda s: _aged("pump_time_s", past(s.max_pump_age_s)),
        FaultCode.PUMP_STALE,
    ),
    "tactile frame age (periods x period)": (
        lambda s: _aged("frame_time_s", _frame_age_s(s)),
        lambda s: _aged("frame_time_s", past(_frame_age_s(s))),
        FaultCode.FRAME_STALE,
    ),
    "gripper band, low end": (
        lambda s: healthy(gripper_kpa=s.gripper_band_kpa[0]),
        lambda s: healthy(gripper_kpa=past(s.gripper_band_kpa[0], DOWN)),
        FaultCode.GRIPPER_PRESSURE,
    ),
    "gripper band, high end": (
        lambda s: healthy(gripper_kpa=s.gripper_band_kpa[1]),
        lambda s: healthy(gripper_kpa=past(s.gripper_band_kpa[1])),
        FaultCode.GRIPPER_PRESSURE,
    ),
    "sensor band, low end": (
        lambda s: healthy(sensor_kpa=s.sensor_band_kpa[0]),
        lambda s: healthy(sensor_kpa=past(s.sensor_band_kpa[0], DOWN)),
        FaultCode.SENSOR_VACUUM,
    ),
    "sensor band, high end": (
        lambda s: healthy(sensor_kpa=s.sensor_band_kpa[1]),
        lambda s: healthy(sensor_kpa=past(s.sensor_band_kpa[1])),
        FaultCode.SENSOR_VACUUM,
    ),
    "workspace depth": (
        lambda s: healthy(**_tip(0.0, s.max_depth_m)),
        lambda s: healthy(**_tip(0.0, past(s.max_depth_m))),
        FaultCode.WORKSPACE,
    ),
    "workspace lateral": (
        lambda s: healthy(**_tip(s.max_lateral_m, 0.05)),
        lambda s: healthy(**_tip(past(s.max_lateral_m), 0.05)),
        FaultCode.WORKSPACE,
    ),
    "workspace lateral applies inside the mouth only": (
        lambda s: healthy(**_tip(past(s.max_lateral_m), 0.0)),
        lambda s: healthy(**_tip(past(s.max_lateral_m), past(0.0))),
        FaultCode.WORKSPACE,
    ),
    "workspace min depth": (
        lambda s: healthy(**_tip(0.0, s.min_depth_m)),
        lambda s: healthy(**_tip(0.0, past(s.min_depth_m, DOWN))),
        FaultCode.WORKSPACE,
    ),
    "consecutive invalid frames": (
        lambda s: healthy(invalid_frames=s.max_invalid_frames),
        lambda s: healthy(invalid_frames=s.max_invalid_frames + 1),
        FaultCode.FRAMES_INVALID,
    ),
    "consecutive invalid frames, gripped outside the contact phases": (
        lambda s: healthy(invalid_frames=s.max_invalid_frames, in_contact_phase=False),
        lambda s: healthy(invalid_frames=s.max_invalid_frames + 1, in_contact_phase=False),
        FaultCode.FRAMES_INVALID,
    ),
    "consecutive deadline misses (>=)": (
        lambda s: healthy(deadline_misses=s.max_consecutive_deadline_misses - 1),
        lambda s: healthy(deadline_misses=s.max_consecutive_deadline_misses),
        FaultCode.DEADLINE,
    ),
}


@pytest.mark.parametrize("name", list(BOUNDARIES))
def test_a_limit_passes_at_its_boundary_and_faults_just_past_it(
    settings: SafetySettings, name: str
) -> None:
    inside, beyond, code = BOUNDARIES[name]
    supervisor = SafetySupervisor(settings, PERIOD_S)
    verdict = supervisor.check(inside(settings))
    assert verdict.code is None and supervisor.latched_code is None, verdict
    supervisor = SafetySupervisor(settings, PERIOD_S)
    verdict = supervisor.check(beyond(settings))
    assert verdict.code is code, verdict
    assert supervisor.latched_code is code and supervisor.latched == verdict.fault != ""


@pytest.mark.parametrize(
    ("change", "code"),
    [
        ({"force_over_range": "x"}, FaultCode.FORCE_OVER_RANGE),
        ({"force_over_range": "xz"}, FaultCode.FORCE_OVER_RANGE),
        (
            {"force_magnitude_n": math.nan, "force_tool_n": np.full(3, math.nan)},
            FaultCode.FORCE_UNAVAILABLE,
        ),
        ({"frame_time_s": math.nan}, FaultCode.FRAME_STALE),  # no frame yet once prepared
        ({"motion_error": "ruckig: error"}, FaultCode.MOTION),
        ({"link_fault": "arm CAN bus is in error state", "link_code": FaultCode.ARM_LINK}, None),
        ({"link_fault": "pump NACK", "link_code": FaultCode.PUMP_LINK}, None),
        ({"link_fault": "camera: no new frame", "link_code": FaultCode.CAMERA_LINK}, None),
    ],
)
def test_a_fault_without_a_boundary_latches_its_code(
    settings: SafetySettings, change: dict, code: FaultCode | None
) -> None:
    """Flags and a driver's own link fault: the code of the fault table (a link fault keeps
    its link's code); nothing is decided on the reason's words."""
    expected = change.get("link_code", code)
    supervisor = SafetySupervisor(settings, PERIOD_S)
    verdict = supervisor.check(healthy(**change))
    assert verdict.code is expected and verdict.fault != ""
    assert supervisor.latched_code is expected


def test_the_soft_limit_backs_off_just_past_it_and_latches_nothing(
    settings: SafetySettings,
) -> None:
    """The soft limit is a limit (back off), not a fault: above it, not at it."""
    at = SafetySupervisor(settings, PERIOD_S).check(healthy(**_force(settings.soft_force_limit_n)))
    assert not at.backoff and at.code is None
    supervisor = SafetySupervisor(settings, PERIOD_S)
    beyond = supervisor.check(healthy(**_force(past(settings.soft_force_limit_n))))
    assert beyond.backoff and beyond.code is None and supervisor.latched_code is None
    assert np.allclose(beyond.backoff_direction, [0.0, 0.0, -1.0])


def test_the_force_estimate_is_over_range_one_float_past_the_calibration_plus_margin() -> None:
    """The over-range flag ([force] range_margin_px beyond each axis's calibrated offsets, the
    ends inclusive) of the calibration the daemon ships, and its fault."""
    raw = tomllib.loads((ROOT / "config.toml").read_text())
    margin_px = parse_section(ForceSettings, raw["force"], "force").range_margin_px
    calibration = ForceCalibration.load(ROOT / raw["force"]["calibration_file"])
    middle = [(a.t_min_px + a.t_max_px) / 2.0 for a in calibration.axes]
    for i, axis in enumerate(calibration.axes):
        for end, direction in ((axis.t_max_px + margin_px, UP), (axis.t_min_px - margin_px, DOWN)):
            at, beyond = np.array(middle), np.array(middle)
            at[i], beyond[i] = end, past(end, direction)
            assert calibration.estimate(at, margin_px).over_range_axes == ""
            assert calibration.estimate(beyond, margin_px).over_range_axes == "xyz"[i]
    settings = parse_section(SafetySettings, raw["safety"], "safety")
    verdict = SafetySupervisor(settings, PERIOD_S).check(healthy(force_over_range="y"))
    assert verdict.code is FaultCode.FORCE_OVER_RANGE


def _boundary_cycle(limit_s: float) -> int:
    """The first cycle (counted from the input's last update) whose age exceeds ``limit_s``:
    ages are whole cycles, so the fault comes at floor(limit / period) + 1."""
    cycles = limit_s / PERIOD_S
    assert abs(cycles - round(cycles)) > 1e-6, "a limit on a whole cycle has no clear boundary"
    return math.floor(cycles) + 1


@pytest.mark.parametrize(
    ("field", "limit", "code"),
    [
        ("arm_time_s", lambda s: s.max_arm_age_s, FaultCode.ARM_STALE),
        ("pump_time_s", lambda s: s.max_pump_age_s, FaultCode.PUMP_STALE),
        ("frame_time_s", _frame_age_s, FaultCode.FRAME_STALE),
    ],
)
def test_an_input_that_stops_faults_on_its_boundary_cycle(
    settings: SafetySettings, field: str, limit, code: FaultCode
) -> None:
    """The input's last update at 0, cycles every period after it: nothing before the first
    cycle past its age limit, its fault on that very cycle."""
    boundary = _boundary_cycle(limit(settings))
    supervisor = SafetySupervisor(settings, PERIOD_S)
    codes = [
        supervisor.check(healthy_at(k * PERIOD_S, **{field: 0.0})).code
        for k in range(1, boundary + 1)
    ]
    assert codes == [None] * (boundary - 1) + [code]


@pytest.mark.parametrize(
    ("field", "first_fault", "code"),
    [
        ("deadline_misses", lambda s: s.max_consecutive_deadline_misses, FaultCode.DEADLINE),
        ("invalid_frames", lambda s: s.max_invalid_frames + 1, FaultCode.FRAMES_INVALID),
    ],
)
def test_a_count_faults_on_its_boundary_cycle(
    settings: SafetySettings, field: str, first_fault, code: FaultCode
) -> None:
    """One more miss (invalid frame) each cycle: docs/safety.md's table, `>=` for the
    deadline misses (the n-th faults), `>` for the invalid frames (the (n+1)-th faults)."""
    n = first_fault(settings)
    supervisor = SafetySupervisor(settings, PERIOD_S)
    codes = [
        supervisor.check(healthy_at(10.0 + k * PERIOD_S, **{field: k})).code for k in range(n + 1)
    ]
    assert codes == [None] * n + [code]


def _tracking(settings: SafetySettings, mode: str, error: float, retracting: bool = False) -> dict:
    """Inputs whose measured motion is ``error`` off a still command (the response model of a
    still command stays exactly at rest: the error is exact)."""
    offset = np.array([error, 0.0, 0.0])
    change: dict = {"retracting": retracting, "arm_speed_mps": 0.0}
    if mode == "velocity":
        change.update(last_command=("velocity", np.zeros(3)), arm_velocity_mps=offset)
    else:
        change.update(last_command=("pose", np.zeros(3)), arm_position_m=offset)
        change.update(arm_velocity_mps=np.zeros(3))
    return change


def _tolerance(s: SafetySettings, mode: str, retracting: bool) -> float:
    tolerance = (
        s.tracking_velocity_tolerance_mps if mode == "velocity" else s.tracking_position_tolerance_m
    )
    return tolerance * s.retract_tracking_factor if retracting else tolerance


def _beyond_pattern(n: int, name: str) -> tuple[list[bool], int | None]:
    """(cycles beyond the tolerance, the cycle the fault must come on: None never) for the
    rule "beyond it in n of the last 2n - 1 cycles"."""
    if name == "n in a row":
        return [True] * n, n - 1
    if name == "n within 2n - 1":
        return [True] * (n - 1) + [False] * (n - 1) + [True], 2 * n - 2
    # n - 1 beyond, n below, one beyond: never n of any 2n - 1, however often repeated
    return ([True] * (n - 1) + [False] * n) * 3 + [True], None


@pytest.mark.parametrize(
    ("mode", "retracting"), [("velocity", False), ("pose", False), ("velocity", True)]
)
@pytest.mark.parametrize("pattern", ["n in a row", "n within 2n - 1", "n spread over 2n"])
def test_tracking_faults_on_its_boundary_cycle(
    settings: SafetySettings, mode: str, retracting: bool, pattern: str
) -> None:
    """Beyond the tolerance by one float counts, at the tolerance never does; the fault comes on
    the cycle that makes tracking_max_cycles of the last 2n - 1 (during the retract against
    retract_tracking_factor x the tolerance)."""
    n = settings.tracking_max_cycles
    tolerance = _tolerance(settings, mode, retracting)
    beyond, expected = _beyond_pattern(n, pattern)

    def run(errors: list[float]) -> list[FaultCode | None]:
        supervisor = SafetySupervisor(settings, PERIOD_S)
        supervisor.check(healthy(**_tracking(settings, mode, 0.0, retracting)))  # model at rest
        return [
            supervisor.check(healthy(**_tracking(settings, mode, e, retracting))).code
            for e in errors
        ]

    codes = run([past(tolerance) if b else 0.0 for b in beyond])
    faulted = [k for k, code in enumerate(codes) if code is not None]
    assert faulted == ([] if expected is None else [expected]), codes
    assert expected is None or codes[expected] is FaultCode.ARM_TRACKING
    # exactly at the tolerance, for as long as that: never beyond it
    assert run([tolerance] * (4 * n)) == [None] * (4 * n)


def test_the_still_blob_check_faults_one_float_past_its_travel_and_force(
    settings: SafetySettings,
) -> None:
    """A blob repeating bit for bit: the arm's travel since it was first seen must exceed
    still_blob_max_travel_m, with the contact force above still_blob_min_force_n."""
    blob = (250.123, 220.456, 20.789)
    travel_m, min_force_n = settings.still_blob_max_travel_m, settings.still_blob_min_force_n

    def second_sight(travel: float, force_n: float) -> FaultCode | None:
        supervisor = SafetySupervisor(settings, PERIOD_S)
        common = {"blob_px": blob, **_force(force_n)}
        first = supervisor.check(healthy(arm_position_m=np.zeros(3), **common))
        assert first.code is None
        moved = np.array([travel, 0.0, 0.0])
        return supervisor.check(healthy(arm_position_m=moved, **common)).code

    assert second_sight(travel_m, past(min_force_n)) is None
    assert second_sight(past(travel_m), past(min_force_n)) is FaultCode.FRAME_STALE
    assert second_sight(past(travel_m), min_force_n) is None  # a free swab's blob is still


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
    assert nan.escalate_code is FaultCode.NON_FINITE and nan.escalate != ""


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
    assert (first - 2) * 0.0002 <= limit_m < first * 0.0002 + 1e-12
    # the same measurements with the arm still, fresh ones while it moves, a free swab: none
    assert all(v.code is None for v in run([a, b] * steps, 0.0))
    fresh = [(250.0 + i * 1e-3, 220.0, 20.0) for i in range(2 * steps)]
    assert all(v.code is None for v in run(fresh, 0.0002))
    free = settings.still_blob_min_force_n / 2
    assert all(v.code is None for v in run([a, b] * steps, 0.0002, force_n=free))


def _reversal(
    settings: SafetySettings, arm_accel_mps2: float, follows: bool = True
) -> list[tuple[int, str]]:
    """An inserting arm (50 mm/s) reversed by a surge's back-off at 3 m/s^2 to -60 mm/s, as
    [motion] surge_linear_acceleration_mps2 asks; the arm answers its delayed command through
    a first-order lag whose step is clipped at ``arm_accel_mps2`` (hal_sim's ArmModel), or
    (``follows`` False) keeps its 50 mm/s. (cycle, fault) of each faulting cycle."""
    limit_mps2 = arm_tcp_limits(load(ROOT / "config.toml").arm)[1]
    tracking = ArmTracking(settings, PERIOD_S, limit_mps2)
    delay = round(settings.arm_response_delay_s / PERIOD_S)
    alpha = 1.0 - math.exp(-PERIOD_S / settings.arm_velocity_time_constant_s)
    commands: list[float] = []
    arm_mps, faults = 0.05, []
    for k in range(60):
        commands.append(max(0.05 - 3.0 * PERIOD_S * max(k - 5, 0), -0.06))
        delayed = commands[max(len(commands) - 1 - delay, 0)]
        if follows:
            step = alpha * (delayed - arm_mps)
            arm_mps += max(-arm_accel_mps2 * PERIOD_S, min(arm_accel_mps2 * PERIOD_S, step))
        fault = tracking.check(
            healthy(
                last_command=("velocity", np.array([commands[-1], 0.0, 0.0])),
                arm_velocity_mps=np.array([arm_mps, 0.0, 0.0]),
            )
        )
        if fault:
            faults.append((k, fault))
    return faults


def test_a_reversal_faster_than_the_arm_can_follow_is_no_tracking_fault(
    settings: SafetySettings,
) -> None:
    """The tracking model's velocity changes no faster than the arm's own acceleration limit
    ([arm] tcp_max_accel_mps2 x speed_percent): an arm reversing at its limit under a 3 m/s^2
    command follows as it physically can (the pure lag ran up to 49 mm/s ahead of it)."""
    limit_mps2 = arm_tcp_limits(load(ROOT / "config.toml").arm)[1]
    assert limit_mps2 < 3.0  # the command is faster than the arm: the case this is about
    assert _reversal(settings, limit_mps2) == []


def test_an_arm_slower_than_its_limit_or_stalled_still_faults_tracking(
    settings: SafetySettings,
) -> None:
    """The limit bounds the model, not the check: an arm at half its acceleration limit, or
    one that ignores the reversal, faults, on a cycle where tracking_max_cycles were beyond."""
    limit_mps2 = arm_tcp_limits(load(ROOT / "config.toml").arm)[1]
    for faults in (_reversal(settings, 0.5 * limit_mps2), _reversal(settings, 0.0, False)):
        assert faults, "an arm that does not follow must fault"
        first_cycle, reason = faults[0]
        assert "arm not following" in reason
        assert f"for {settings.tracking_max_cycles} cycles" in reason
        assert first_cycle < 20  # within ~0.1 s of the reversal's start (cycle 5)
