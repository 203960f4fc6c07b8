"""The fault table: every fault the supervisor knows, how it is detected and what happens.

One row per fault code. The supervisor (swabd/control/safety.py) and the sequencer report faults by
these codes; ``docs/safety.md`` embeds :func:`markdown_table` (a test keeps them identical).

Reactions:

* ``back off`` — a limit, not latched: this cycle's command moves along the force on the tip,
  away from the tissue;
* ``safe retract`` — latched: brake, then leave the mouth along the insertion axis with
  Ruckig-limited motion (SAFE_RETRACT), then HOLD until an operator reset;
* ``stop`` — latched: the arm is stopped where it is (HOLD), because moving needs the very
  thing that failed (arm feedback, the arm's link, the arm following its commands).

A *new* fault while SAFE_RETRACT is running escalates to ``stop`` when its ``during_retract``
is ``stop`` (the motion itself is unsafe); sensing faults (``continue``) let the retract finish,
because leaving the mouth is the remedy for them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FaultRule:
    code: str
    detection: str  # which input, which limit
    reaction: str  # "back off" | "safe retract" | "stop"
    during_retract: str  # "continue" | "stop"
    operator: str  # what the operator is told / should do


BACK_OFF, SAFE_RETRACT, STOP = "back off", "safe retract", "stop"
CONTINUE = "continue"

_RULES = (
    FaultRule(
        "force_soft",
        "estimated contact force > [safety] soft_force_limit_n",
        BACK_OFF,
        CONTINUE,
        "none (logged as back-off cycles)",
    ),
    FaultRule(
        "force_hard",
        "estimated contact force > [safety] hard_force_limit_n",
        SAFE_RETRACT,
        CONTINUE,
        "contact force above the hard limit: check the patient, reset",
    ),
    FaultRule(
        "force_over_range",
        "tactile offset beyond the force calibration's range (+ range_margin_px)",
        SAFE_RETRACT,
        CONTINUE,
        "force outside the calibrated range: recalibrate if it recurs",
    ),
    FaultRule(
        "force_unavailable",
        "no valid filtered blob while the swab is gripped (NO_CONTACT: swab lost or film)",
        SAFE_RETRACT,
        CONTINUE,
        "tactile blob lost: check the swab in the gripper and the film",
    ),
    FaultRule(
        "frames_invalid",
        "consecutive INVALID frames > [safety] max_invalid_frames while gripped (frozen, "
        "black, saturated, wrong size, not matching the reference)",
        SAFE_RETRACT,
        CONTINUE,
        "tactile camera image unusable (reason in the log): check camera and lighting",
    ),
    FaultRule(
        "frame_stale",
        "newest frame older than [safety] max_frame_age_periods x camera_period_s",
        SAFE_RETRACT,
        CONTINUE,
        "tactile camera stopped delivering frames",
    ),
    FaultRule(
        "camera_link",
        "the camera driver's own fault (read failure, format, controls)",
        SAFE_RETRACT,
        CONTINUE,
        "tactile camera link fault: check the USB connection",
    ),
    FaultRule(
        "pump_stale",
        "pump telemetry older than [safety] max_pump_age_s",
        SAFE_RETRACT,
        CONTINUE,
        "pump controller silent: check its USB/serial link",
    ),
    FaultRule(
        "pump_link",
        "the pump driver's own fault (corrupt frames, NACKs, firmware flags, port)",
        SAFE_RETRACT,
        CONTINUE,
        "pump link fault (reason in the log)",
    ),
    FaultRule(
        "gripper_pressure",
        "gripper pressure outside [safety] gripper_band_kpa once gripped",
        SAFE_RETRACT,
        CONTINUE,
        "gripper pressure out of band: leak or regulator fault",
    ),
    FaultRule(
        "sensor_vacuum",
        "sensor vacuum outside [safety] sensor_band_kpa once prepared",
        SAFE_RETRACT,
        CONTINUE,
        "sensor vacuum lost: check the film and the vacuum line",
    ),
    FaultRule(
        "arm_stale",
        "arm feedback older than [safety] max_arm_age_s",
        STOP,
        STOP,
        "arm feedback lost: the arm is stopped where it is; free the patient by hand",
    ),
    FaultRule(
        "arm_link",
        "the arm driver's own fault (CAN bus off, reader stopped, sends failing, arm status)",
        STOP,
        STOP,
        "arm link fault: the arm is stopped where it is; free the patient by hand",
    ),
    FaultRule(
        "arm_tracking",
        "measured arm velocity differs from the response model of the commands by more than "
        "[safety] tracking_velocity_tolerance_mps (velocity mode) or the measured position "
        "from the command by tracking_position_tolerance_m (pose mode) in "
        "tracking_max_cycles of the last 2n-1 cycles",
        SAFE_RETRACT,
        STOP,
        "arm not following its commands (lag or refusal)",
    ),
    FaultRule(
        "arm_speed",
        "measured tool speed > phase speed limit x [safety] speed_tolerance",
        SAFE_RETRACT,
        STOP,
        "arm faster than allowed",
    ),
    FaultRule(
        "workspace",
        "nominal tip beyond [safety] max_depth_m, max_lateral_m or min_depth_m",
        SAFE_RETRACT,
        CONTINUE,
        "tip left its workspace (patient moved?)",
    ),
    FaultRule(
        "deadline",
        "consecutive missed cycles >= [safety] max_consecutive_deadline_misses while moving",
        SAFE_RETRACT,
        STOP,
        "the control loop missed its deadlines (machine overloaded)",
    ),
    FaultRule(
        "motion",
        "Ruckig rejected or failed a trajectory",
        SAFE_RETRACT,
        STOP,
        "trajectory generation failed (reason in the log)",
    ),
    FaultRule(
        "task",
        "the sequencer: phase timeouts, missing wall, unstable zero blob, no mouth detection",
        SAFE_RETRACT,
        CONTINUE,
        "the sampling could not proceed (reason in the log)",
    ),
    FaultRule(
        "operator",
        "`swabd ctl abort` or SIGTERM",
        SAFE_RETRACT,
        CONTINUE,
        "aborted; reset to continue",
    ),
)

FAULT_TABLE: dict[str, FaultRule] = {rule.code: rule for rule in _RULES}


def escalates_during_retract(code: str) -> bool:
    rule = FAULT_TABLE.get(code)
    return rule is not None and rule.during_retract == STOP


def stops_at_once(code: str) -> bool:
    rule = FAULT_TABLE.get(code)
    return rule is not None and rule.reaction == STOP


def markdown_table() -> str:
    lines = [
        "| code | detection (input, limit) | reaction | new during retract | operator |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in _RULES:
        lines.append(
            f"| `{r.code}` | {r.detection} | {r.reaction} | {r.during_retract} | {r.operator} |"
        )
    return "\n".join(lines)
