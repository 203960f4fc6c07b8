"""The fault table: every fault the supervisor knows, how it is detected and what happens.

One row per fault code. Every fault source (the supervisor in swabd/control/safety.py, the device
links, the sequencer, the operator, the daemon's persistent latch) reports a :class:`FaultCode`
beside its one-line reason; the code travels with the reason to the cycle record, the log, the
evaluation and the daemon, and nothing decides anything on the reason's words (they are for
people). ``docs/safety.md`` embeds :func:`markdown_table` (a test keeps them identical).

Reactions:

* ``back off`` — a limit, not latched: this cycle's command moves along the force on the tip,
  away from the tissue;
* ``safe retract`` — latched: brake, then leave the mouth along the insertion axis with
  Ruckig-limited motion (SAFE_RETRACT), then HOLD until an operator reset;
* ``stop`` — latched: the arm is stopped where it is (HOLD), because moving needs the very
  thing that failed (arm feedback, the arm's link, the arm following its commands).

A stop is graded (docs/safety.md, "HOLD with the swab in the mouth"): when its code
``resumes`` and its cause clears within ``[safety] stop_resume_window_s`` with the tip in the
mouth, the safe retract continues; while it holds in the mouth, a force over the hard limit
makes the holder compliant (the gripper at ``[safety] hold_compliant_gripper_kpa``).

A *new* fault while SAFE_RETRACT is running escalates to ``stop`` when its ``during_retract``
is ``stop`` (the motion itself is unsafe); sensing faults (``continue``) let the retract finish,
because leaving the mouth is the remedy for them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class FaultCode(enum.Enum):
    """The fault table's codes; the value is the code as logged (``fault_code`` fields)."""

    FORCE_SOFT = "force_soft"
    FORCE_HARD = "force_hard"
    FORCE_OVER_RANGE = "force_over_range"
    FORCE_UNAVAILABLE = "force_unavailable"
    FRAMES_INVALID = "frames_invalid"
    FRAME_STALE = "frame_stale"
    CAMERA_LINK = "camera_link"
    PUMP_STALE = "pump_stale"
    PUMP_LINK = "pump_link"
    GRIPPER_PRESSURE = "gripper_pressure"
    SENSOR_VACUUM = "sensor_vacuum"
    ARM_STALE = "arm_stale"
    ARM_LINK = "arm_link"
    ARM_TRACKING = "arm_tracking"
    ARM_SPEED = "arm_speed"
    NON_FINITE = "non_finite"
    WORKSPACE = "workspace"
    DEADLINE = "deadline"
    MOTION = "motion"
    TASK = "task"
    OPERATOR = "operator"
    RESTART = "restart"
    INTERNAL = "internal"


@dataclass(frozen=True)
class FaultRule:
    code: FaultCode
    detection: str  # which input, which limit
    reaction: str  # "back off" | "safe retract" | "stop"
    during_retract: str  # "continue" | "stop"
    operator: str  # what the operator is told / should do
    #: a stop of this code (its reaction, or an escalation during the retract) resumes the safe
    #: retract once its cause clears ([safety] stop_resume_*): the arm's path only (feedback,
    #: link, the loop's timing) — never a motion the arm itself got wrong
    resumes: bool = False


BACK_OFF, SAFE_RETRACT, STOP = "back off", "safe retract", "stop"
CONTINUE = "continue"

_RULES = (
    FaultRule(
        FaultCode.FORCE_SOFT,
        "estimated contact force > [safety] soft_force_limit_n",
        BACK_OFF,
        CONTINUE,
        "none (logged as back-off cycles)",
    ),
    FaultRule(
        FaultCode.FORCE_HARD,
        "a tactile frame's measured contact force > [safety] hard_force_limit_n (not the "
        "filter's extrapolation over the camera latency; a rise the frames have not shown yet is "
        "the surge guard's)",
        SAFE_RETRACT,
        CONTINUE,
        "contact force above the hard limit: check the patient, reset",
    ),
    FaultRule(
        FaultCode.FORCE_OVER_RANGE,
        "tactile offset beyond the force calibration's range (+ range_margin_px)",
        SAFE_RETRACT,
        CONTINUE,
        "force outside the calibrated range: recalibrate if it recurs",
    ),
    FaultRule(
        FaultCode.FORCE_UNAVAILABLE,
        "no valid filtered blob while the swab is gripped (NO_CONTACT: swab lost or film)",
        SAFE_RETRACT,
        CONTINUE,
        "tactile blob lost: check the swab in the gripper and the film",
    ),
    FaultRule(
        FaultCode.FRAMES_INVALID,
        "consecutive INVALID frames > [safety] max_invalid_frames while gripped (frozen, "
        "replayed, black, saturated, wrong size, not matching the reference)",
        SAFE_RETRACT,
        CONTINUE,
        "tactile camera image unusable (reason in the log): check camera and lighting",
    ),
    FaultRule(
        FaultCode.FRAME_STALE,
        "newest frame older than [safety] max_frame_age_periods x camera_period_s, or in "
        "contact a blob repeating an earlier measurement exactly while the arm moved more "
        "than [safety] still_blob_max_travel_m",
        SAFE_RETRACT,
        CONTINUE,
        "tactile camera stopped delivering new frames",
    ),
    FaultRule(
        FaultCode.CAMERA_LINK,
        "the camera driver's own fault (read failure, format, controls)",
        SAFE_RETRACT,
        CONTINUE,
        "tactile camera link fault: check the USB connection",
    ),
    FaultRule(
        FaultCode.PUMP_STALE,
        "pump telemetry older than [safety] max_pump_age_s",
        SAFE_RETRACT,
        CONTINUE,
        "pump controller silent: check its USB/serial link",
    ),
    FaultRule(
        FaultCode.PUMP_LINK,
        "the pump driver's own fault (corrupt frames, NACKs, firmware flags, port)",
        SAFE_RETRACT,
        CONTINUE,
        "pump link fault (reason in the log)",
    ),
    FaultRule(
        FaultCode.GRIPPER_PRESSURE,
        "gripper pressure outside [safety] gripper_band_kpa once gripped",
        SAFE_RETRACT,
        CONTINUE,
        "gripper pressure out of band: leak or regulator fault",
    ),
    FaultRule(
        FaultCode.SENSOR_VACUUM,
        "sensor vacuum outside [safety] sensor_band_kpa once prepared",
        SAFE_RETRACT,
        CONTINUE,
        "sensor vacuum lost: check the film and the vacuum line",
    ),
    FaultRule(
        FaultCode.ARM_STALE,
        "arm feedback older than [safety] max_arm_age_s",
        STOP,
        STOP,
        "arm feedback lost: the arm is stopped where it is; it retracts if the feedback returns "
        "soon (stop_resume_window_s), else free the patient by hand",
        resumes=True,
    ),
    FaultRule(
        FaultCode.ARM_LINK,
        "the arm driver's own fault (CAN bus off, reader stopped, sends failing, arm status, "
        "implausible end-pose feedback, the arm held outside its [arm] workspace)",
        STOP,
        STOP,
        "arm link fault: the arm is stopped where it is; it retracts if the link recovers soon, "
        "else free the patient by hand",
        resumes=True,
    ),
    FaultRule(
        FaultCode.ARM_TRACKING,
        "measured arm velocity differs from the response model of the commands by more than "
        "[safety] tracking_velocity_tolerance_mps (velocity mode) or the measured position "
        "from the command by tracking_position_tolerance_m (pose mode) in "
        "tracking_max_cycles of the last 2n-1 cycles",
        SAFE_RETRACT,
        STOP,
        "arm not following its commands (lag or refusal)",
    ),
    FaultRule(
        FaultCode.ARM_SPEED,
        "measured tool speed > phase speed limit x [safety] speed_tolerance",
        SAFE_RETRACT,
        STOP,
        "arm faster than allowed",
    ),
    FaultRule(
        FaultCode.NON_FINITE,
        "an arm input of the supervisor not a finite number (feedback time, speed, position, "
        "velocity, the nominal tip from it, the last command sent) or the cycle's own time or "
        "step: NaN passes every comparison",
        STOP,
        STOP,
        "arm feedback or the cycle clock not a number (which one in the log): the arm is "
        "stopped where it is; free the patient by hand",
        resumes=True,
    ),
    FaultRule(
        FaultCode.WORKSPACE,
        "nominal tip beyond [safety] max_depth_m, max_lateral_m or min_depth_m",
        SAFE_RETRACT,
        CONTINUE,
        "tip left its workspace (patient moved?)",
    ),
    FaultRule(
        FaultCode.DEADLINE,
        "consecutive missed cycles >= [safety] max_consecutive_deadline_misses while moving",
        SAFE_RETRACT,
        STOP,
        "the control loop missed its deadlines (machine overloaded)",
        resumes=True,
    ),
    FaultRule(
        FaultCode.MOTION,
        "Ruckig rejected or failed a trajectory",
        SAFE_RETRACT,
        STOP,
        "trajectory generation failed (reason in the log)",
    ),
    FaultRule(
        FaultCode.TASK,
        "the sequencer: phase timeouts, missing wall, unstable zero blob, no mouth detection; "
        "in evaluation (sim, loopback) also a refused start or an episode that did not end",
        SAFE_RETRACT,
        CONTINUE,
        "the sampling could not proceed (reason in the log)",
    ),
    FaultRule(
        FaultCode.OPERATOR,
        "`swabd ctl abort` or SIGTERM",
        SAFE_RETRACT,
        CONTINUE,
        "aborted; reset to continue",
    ),
    FaultRule(
        FaultCode.RESTART,
        "at start-up the state file says the previous run ended during a sampling, or cannot "
        "be read (a latched fault it left keeps its own code)",
        STOP,
        CONTINUE,
        "the previous run did not end at rest: check the patient and the swab, reset",
    ),
    FaultRule(
        FaultCode.INTERNAL,
        "an exception in a stage of the cycle (sense, perceive, decide, guard, smooth, act, "
        "record): the arm is braked through the smoother that cycle (a direct stop if that "
        "raises too); stop in place instead when the arm's feedback is not valid (missing, "
        "stale, not finite, link fault) or the next cycle raises again",
        SAFE_RETRACT,
        CONTINUE,
        "software fault (the traceback is in the log and on stderr): report it, reset",
    ),
)

FAULT_TABLE: dict[FaultCode, FaultRule] = {rule.code: rule for rule in _RULES}


def escalates_during_retract(code: FaultCode | None) -> bool:
    """A new fault of this code during SAFE_RETRACT stops the retract (None: no fault)."""
    return code is not None and FAULT_TABLE[code].during_retract == STOP


def stops_at_once(code: FaultCode | None) -> bool:
    """This code's reaction is to stop where the arm is (None: no fault)."""
    return code is not None and FAULT_TABLE[code].reaction == STOP


def resumes_after_stop(code: FaultCode | None) -> bool:
    """A stop of this code may resume the safe retract once its cause clears."""
    return code is not None and FAULT_TABLE[code].resumes


def _can_stop(rule: FaultRule) -> bool:
    return STOP in (rule.reaction, rule.during_retract)


def code_of(value: str) -> FaultCode | None:
    """The code a log field holds ("" none); ValueError for a value that is not a code."""
    return FaultCode(value) if value else None


def markdown_table() -> str:
    lines = [
        "| code | detection (input, limit) | reaction | new during retract | after a stop "
        "| operator |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in _RULES:
        after_stop = "-" if not _can_stop(r) else ("resume if clear" if r.resumes else "hold")
        cells = (
            f"`{r.code.value}`",
            r.detection,
            r.reaction,
            r.during_retract,
            after_stop,
            r.operator,
        )
        lines.append(f"| {' | '.join(cells)} |")
    return "\n".join(lines)
