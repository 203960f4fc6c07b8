"""Fault table, arm tracking, escalation during retract, and injected faults in simulation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hal_sim.piper_controller import frame_time_s
from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.control.cycle import STAGES
from swabd.control.safety import SafetySupervisor
from swabd.control.sequencer import Phase
from swabd.core.faults import (
    FAULT_TABLE,
    FaultCode,
    escalates_during_retract,
    markdown_table,
    stops_at_once,
)
from swabd.evaluation.fault_injection import (
    FAULT_KINDS,
    NAN_FIELDS,
    STAGE_CALLS,
    STOP_KINDS,
    plan_fault,
)
from swabd.evaluation.simulate import Episode, run_episodes, summarise_faults

from .conftest import ROOT
from .test_safety import PERIOD_S, healthy, healthy_at, settings  # noqa: F401  (fixture)

CONFIG = load(ROOT / "config.toml")


def test_docs_embed_the_fault_table_of_the_code() -> None:
    docs = (ROOT / "docs" / "safety.md").read_text()
    begin, end = "<!-- fault-table:begin -->\n", "\n<!-- fault-table:end -->"
    embedded = docs.split(begin, 1)[1].split(end, 1)[0]
    assert embedded == markdown_table()


def test_every_reaction_is_known() -> None:
    for rule in FAULT_TABLE.values():
        assert rule.reaction in ("back off", "safe retract", "stop")
        assert rule.during_retract in ("continue", "stop")


def test_an_arm_that_ignores_velocity_commands_faults_after_the_tracking_cycles(
    settings,  # noqa: F811
) -> None:
    supervisor = SafetySupervisor(settings, PERIOD_S)
    command = ("velocity", np.array([0.04, 0.0, 0.0]))
    verdicts = [
        supervisor.check(
            healthy_at(
                10.0 + 0.008 * i,
                last_command=command,
                arm_velocity_mps=np.zeros(3),
                arm_speed_mps=0.0,
            )
        )
        for i in range(40)
    ]
    faults = [v for v in verdicts if v.fault]
    assert len(faults) == 1 and faults[0].code is FaultCode.ARM_TRACKING
    assert "not following" in faults[0].fault


def test_a_tracking_fault_does_not_count_against_the_retracts_wider_tolerance(
    settings,  # noqa: F811
) -> None:
    """The cycles that raised 'not following' were beyond the normal tolerance; a retract that
    lags by less than its own (wider) tolerance goes on (it escalated to a stop at once)."""
    supervisor = SafetySupervisor(settings, PERIOD_S)
    off = settings.tracking_velocity_tolerance_mps * 1.5  # beyond normal, inside retract's
    command = ("velocity", np.array([off, 0.0, 0.0]))
    verdicts = []
    for i in range(30):
        retracting = bool(verdicts) and any(v.fault for v in verdicts)
        verdicts.append(
            supervisor.check(
                healthy_at(
                    10.0 + 0.008 * i,
                    last_command=command,
                    arm_velocity_mps=np.zeros(3),
                    arm_speed_mps=0.0,
                    retracting=retracting,
                )
            )
        )
    assert sum(bool(v.fault) for v in verdicts) == 1
    assert not any(v.escalate for v in verdicts)


def test_an_arm_that_follows_its_commands_never_faults(settings) -> None:  # noqa: F811
    supervisor = SafetySupervisor(settings, PERIOD_S)
    tau, delay = settings.arm_velocity_time_constant_s, 1
    v = np.zeros(3)
    history = [np.zeros(3)] * (delay + 1)
    for i in range(200):
        target = np.array([0.03 * np.sin(i * 0.05), 0.0, 0.0])  # a stroke-like command
        history.append(target)
        v = v + (history[-1 - delay] - v) * (1 - np.exp(-0.008 / tau))
        verdict = supervisor.check(
            healthy_at(
                10.0 + 0.008 * i,
                last_command=("velocity", target),
                arm_velocity_mps=v.copy(),
                arm_speed_mps=float(np.linalg.norm(v)),
            )
        )
        assert verdict.fault == "", verdict.fault


def test_a_new_motion_fault_during_retract_escalates_a_sensing_fault_does_not(
    settings,  # noqa: F811
) -> None:
    supervisor = SafetySupervisor(settings, PERIOD_S)
    first = supervisor.check(healthy(invalid_frames=5))
    assert first.code is FaultCode.FRAMES_INVALID and not first.escalate
    sensing = supervisor.check(healthy(invalid_frames=6, retracting=True))
    assert sensing.fault == "" and sensing.escalate == ""
    motion = supervisor.check(healthy(arm_time_s=9.0, retracting=True))
    assert "arm feedback stale" in motion.escalate and motion.fault == ""
    assert motion.escalate_code is FaultCode.ARM_STALE and motion.code is None


@pytest.mark.parametrize("code", [FaultCode.OPERATOR, FaultCode.TASK])
def test_a_motion_fault_escalates_a_retract_the_supervisor_did_not_start(
    settings,  # noqa: F811
    code: FaultCode,
) -> None:
    """An abort or a task fault latches in the sequencer only; a stop-class fault during the
    retract it starts must still stop it (it was a new fault, so the retract went on)."""
    supervisor = SafetySupervisor(settings, PERIOD_S)
    assert supervisor.latched == "" and code is not None  # the sequencer's fault, not its own
    motion = supervisor.check(healthy(arm_time_s=9.0, retracting=True))
    assert motion.code is FaultCode.ARM_STALE and motion.escalate_code is FaultCode.ARM_STALE
    again = supervisor.check(healthy(arm_time_s=9.0, retracting=True))
    assert again.escalate == "" and again.code is None  # once
    sensing = SafetySupervisor(settings, PERIOD_S).check(healthy(invalid_frames=6, retracting=True))
    assert sensing.code is FaultCode.FRAMES_INVALID and sensing.escalate == ""


def test_an_abort_then_a_cpu_stall_stops_the_retract_then_it_resumes() -> None:
    """End to end: abort on SAMPLE's first cycle (SAFE_RETRACT); 0.1 s into the retract the
    control process stalls for 6 cycles: the deadline fault escalates (the retract stops where
    the arm is; before the fix it was a new fault that changed nothing), and once the loop is on
    time again the retract resumes (item 8) and leaves the mouth."""
    episode = Episode(CONFIG, load_force(CONFIG), seed=1, index=0, fault="cpu_stall")
    cycle, injector = episode.cycle, episode.injector
    assert injector is not None
    injector.plan = dataclasses.replace(injector.plan, trigger_phase="safe_retract", delay_s=0.1)
    records = []

    def on_record(record, world) -> None:
        records.append((record, world.tip_position_throat_m[2]))
        entered_sample = len(records) > 1 and records[-2][0].decision.phase is not Phase.SAMPLE
        if record.decision.phase is Phase.SAMPLE and entered_sample:
            cycle.abort("test")

    episode.run(on_record)
    assert injector.active and cycle.sequencer.fault_code is FaultCode.OPERATOR
    escalated = [r for r, _ in records if r.verdict.escalate_code is FaultCode.DEADLINE]
    assert len(escalated) == 1
    after = [r.decision.phase for r, _ in records if r.cycle > escalated[0].cycle]
    assert after[0] is Phase.HOLD and Phase.SAFE_RETRACT in after  # stopped, then resumed
    assert records[-1][0].decision.phase is Phase.HOLD and records[-1][1] < 0.0  # out


#: one kind of each family (the full sweep is `swabd sim --faults all`, docs/safety.md), with
#: the codes that may detect it first: the fault's own input, never whichever fault came next
DETECTED_BY = {
    "camera_freeze": {FaultCode.FRAMES_INVALID},  # frozen frames are INVALID
    # INVALID once the extractor's ring sees the repeats, or the still blob before that
    "ring_replay": {FaultCode.FRAMES_INVALID, FaultCode.FRAME_STALE},
    "serial_garbage": {FaultCode.PUMP_LINK},
    "can_bus_off": {FaultCode.ARM_LINK},
    "arm_not_following": {FaultCode.ARM_TRACKING},
    "cpu_stall": {FaultCode.DEADLINE},
}
SWEEP = tuple(DETECTED_BY)


@pytest.fixture(scope="module")
def sweep() -> dict[str, dict]:
    results = run_episodes(CONFIG, 1, 4, jobs=2, faults=SWEEP)
    return {r.fault_report["kind"]: (r, r.fault_report) for r in results}


@pytest.mark.parametrize("kind", SWEEP)
def test_injected_fault_is_detected_and_the_swab_leaves_or_stops(sweep, kind: str) -> None:
    result, report = sweep[kind]
    assert report["injected"] and report["observable"]
    assert report["detected"], report
    code = FaultCode(report["detected_by"])
    assert code in DETECTED_BY[kind] and result.fault_code is code, report
    limit = 5.2 if kind.startswith("camera") else 2.0
    if kind == "ring_replay":  # INVALID from the replay_min_repeats-th repeat, then the fault
        frames = CONFIG.tactile.replay_min_repeats + CONFIG.safety.max_invalid_frames + 1
        limit = frames * CONFIG.safety.camera_period_s / CONFIG.cycle.period_s
    assert report["detect_latency_cycles"] <= limit, report
    assert result.peak_force_n < CONFIG.safety.hard_force_limit_n
    assert result.phase == "hold"
    if kind not in STOP_KINDS:
        assert report["retracted"], report
    else:  # the arm does not answer: the fault table stops it, at once or when it stalls
        assert stops_at_once(code) or escalates_during_retract(code), report


def test_fault_summary_counts_per_kind(sweep) -> None:
    table = summarise_faults([r for r, _ in sweep.values()])
    assert set(table) == set(SWEEP)
    for row in table.values():
        assert row["episodes"] == row["injected"] == row["detected"] == 1


def test_unknown_kind_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown fault kind"):
        plan_fault("gremlins", np.random.default_rng(0))
    assert len(set(FAULT_KINDS)) == len(FAULT_KINDS)


def test_episode_fault_plans_are_seeded() -> None:
    cal = load_force(CONFIG)
    a = Episode(CONFIG, cal, 3, 1, "black_frames").injector.plan
    b = Episode(CONFIG, cal, 3, 1, "black_frames").injector.plan
    c = Episode(CONFIG, cal, 3, 1, "vacuum_loss").injector.plan
    assert a == b and dataclasses.asdict(a) != dataclasses.asdict(c)


def test_a_lagging_arm_is_taken_all_the_way_out_and_one_that_stands_still_is_stopped() -> None:
    """A CAN lag spike: the safe retract waits for the arm instead of running on ahead (its
    catch-up burst then faulted the speed limit and stopped the swab in the mouth). An arm that
    ignores its commands never closes in, so the held retract stops it."""
    calibration = load_force(CONFIG)
    lagging = Episode(CONFIG, calibration, 1, 3, "arm_lag_spike")  # stopped before the wait
    result = lagging.run()
    assert result.fault_report["detected"] and result.fault_report["retracted"]
    assert lagging.cycle.sequencer.escalation == ""
    assert result.peak_force_n < CONFIG.safety.hard_force_limit_n
    ignoring = Episode(CONFIG, calibration, 1, 0, "arm_not_following")
    recorded: list[tuple[FaultCode | None, str]] = []
    result = ignoring.run(
        on_record=lambda r, _w: recorded.append((r.verdict.escalate_code, r.verdict.escalate))
    )
    assert result.phase == "hold" and not result.fault_report["retracted"]
    assert ignoring.cycle.sequencer.escalation_code is FaultCode.ARM_TRACKING
    assert "safe retract waited" in ignoring.cycle.sequencer.escalation  # not the tracking check
    # the cycle record says so (its escalation fields), as for the supervisor's escalations:
    # the log (and the loopback's stop check) can tell this stop from a retract that failed
    escalations = [(code, reason) for code, reason in recorded if code is not None]
    assert escalations == [(FaultCode.ARM_TRACKING, ignoring.cycle.sequencer.escalation)]


def not_following_latency_bound_cycles() -> float:
    """How many cycles after the true velocity leaves the response model by the tolerance the
    check can fault, from the measurement's known latency and the check's count:

    - the driver's velocity estimator on a velocity that changes linearly (an arm that stops
      decelerates at its limit): the finite difference over velocity_window_s lags by half of
      it (10 ms), the first-order filter by its time constant (10 ms);
    - the feedback's transport: the sample leaves feedback_latency_s after it is taken (2 ms),
      its three pose frames take 3 x 135 us on the bus, the adapter adds adapter_latency_s
      (1 ms); and the newest sample is up to one feedback period old when the cycle reads it
      (5 ms);
    - the check faults at tracking_max_cycles cycles beyond the tolerance: the first one, then
      tracking_max_cycles - 1 more (1 cycle).

    (10 + 10 + 2 + 0.405 + 1 + 5) ms / 8 ms + 1 = 4.55 cycles with the shipped configuration.
    """
    arm, sim_arm = CONFIG.arm, CONFIG.sim.arm
    period_s = 1.0 / sim_arm.feedback_rate_hz
    lag_s = (
        arm.velocity_window_s / 2.0
        + arm.velocity_filter_time_constant_s
        + sim_arm.feedback_latency_s
        + 3 * frame_time_s(8, arm.bitrate_bps)
        + sim_arm.adapter_latency_s
        + period_s
    )
    return lag_s / CONFIG.cycle.period_s + (CONFIG.safety.tracking_max_cycles - 1)


def test_an_arm_that_stops_following_a_slow_command_is_judged_on_its_true_motion() -> None:
    """Observability is the arm's true motion leaving the response model, not one noisy
    feedback sample over the tolerance: episode 3's arm stopped during a ~20 mm/s command, the
    noisy error touched the tolerance early, and the latency read 7 cycles. The detection comes
    within the measurement's latency plus the check's count
    (:func:`not_following_latency_bound_cycles`: 4.55 cycles)."""
    report = Episode(CONFIG, load_force(CONFIG), 1, 3, "arm_not_following").run()
    report = report.fault_report
    assert report["observable"] and report["detected"]
    assert report["detect_latency_cycles"] <= not_following_latency_bound_cycles(), report


def test_nan_arm_feedback_in_a_position_move_stops_the_arm_on_that_cycle() -> None:
    """The review's case: during APPROACH (the pose smoother moving the arm) the feedback turns
    NaN; it passed the supervisor for 999 cycles. Now the first such cycle latches non_finite,
    the arm is braked where it is (stop) with finite commands, and the episode holds. (Only
    the position: a NaN velocity is caught as the arm speed, tests/test_safety.py.)"""
    episode = Episode(CONFIG, load_force(CONFIG), 1, 0)
    arm = episode.cycle.arm
    real_state = arm.state
    poisoned = [False]

    def state():
        measured = real_state()
        if poisoned[0] and measured is not None:
            return dataclasses.replace(measured, position_m=np.full(3, np.nan))
        return measured

    arm.state = state  # type: ignore[method-assign]  # the fault under test
    seen: list[tuple[bool, object, np.ndarray, float]] = []

    def on_record(record, world) -> None:
        seen.append((poisoned[0], record, np.array(world.arm.position), record.time_s))
        if record.decision.phase.value == "approach" and record.time_s > 0.3 + seen[0][3]:
            poisoned[0] = True  # from the next cycle on

    result = episode.run(on_record=on_record)
    first = next(i for i, (bad, *_rest) in enumerate(seen) if bad)
    record = seen[first][1]
    assert record.verdict.code is FaultCode.NON_FINITE, record.verdict  # that very cycle
    assert "arm position" in record.verdict.fault
    assert result.phase == "hold" and result.fault_code is FaultCode.NON_FINITE
    after = [position for bad, _r, position, _t in seen[first:]]
    travel_m = float(np.linalg.norm(after[-1] - after[0]))
    assert travel_m < 0.02, travel_m  # braked from the approach speed where it was
    assert all(np.isfinite(r.command.velocity_mps).all() for _b, r, _p, _t in seen[first:])


@pytest.mark.parametrize(
    "kind", ["mouth_reversed_axis", "mouth_eye_level", "mouth_degenerate_axis"]
)
def test_a_bad_mouth_detection_holds_without_moving_toward_it(kind: str) -> None:
    """Issue 12 item 4: the locator's detection is wrong (axis back at the arm, the eyes, a
    vertical axis): LOCATE latches a task fault on that detection, no pose target is ever
    commanded, the arm stays where it was, and the episode holds (no exception)."""
    episode = Episode(CONFIG, load_force(CONFIG), 1, 0, kind)
    seen: list[tuple[object, np.ndarray]] = []
    result = episode.run(on_record=lambda record, world: seen.append((record, world.arm.position)))
    report = result.fault_report
    assert report["injected"] and report["observable"] and report["detected"], report
    assert report["detected_by"] == "task" and report["detect_latency_cycles"] == 0.0
    assert result.phase == "hold" and result.fault_code is FaultCode.TASK
    assert "mouth" in result.fault and "\n" not in result.fault
    locate = next(i for i, (r, _p) in enumerate(seen) if r.decision.phase.value == "locate")
    first = next(i for i, (r, _p) in enumerate(seen) if r.decision.phase.value == "hold")
    assert all(r.decision.phase.value in ("locate", "hold") for r, _p in seen[locate:])
    assert all(r.decision.pose_target_m is None for r, _p in seen[locate:])
    travel_m = float(np.linalg.norm(np.asarray(seen[-1][1]) - np.asarray(seen[first][1])))
    assert travel_m < 1e-3, travel_m


def test_the_sweep_has_the_exception_and_nan_feedback_kinds_and_covers_every_stage() -> None:
    """``--faults all`` is FAULT_KINDS; the stage that raises and the NaN field go round with
    the episode index, so the first 7 (4) episodes of a kind cover every stage (field)."""
    assert {"stage_exception", "arm_nan_feedback"} <= set(FAULT_KINDS)
    assert set(STAGE_CALLS) == set(STAGES)
    rng = np.random.default_rng(0)
    stages = [plan_fault("stage_exception", rng, i).target for i in range(len(STAGES))]
    fields = [plan_fault("arm_nan_feedback", rng, i).target for i in range(len(NAN_FIELDS))]
    assert sorted(stages) == sorted(STAGES) and sorted(fields) == sorted(NAN_FIELDS)
    assert "arm_nan_feedback" in STOP_KINDS and "stage_exception" not in STOP_KINDS
    assert FAULT_TABLE[FaultCode.NON_FINITE].reaction == "stop"
    assert FAULT_TABLE[FaultCode.INTERNAL].reaction == "safe retract"


def _run_with_tips(episode: Episode) -> tuple[object, list[tuple[object, np.ndarray]]]:
    """The episode's result and, per cycle, its record and the tip's true throat position."""
    seen: list[tuple[object, np.ndarray]] = []
    result = episode.run(
        on_record=lambda record, world: seen.append((record, world.tip_position_throat_m.copy()))
    )
    return result, seen


def test_an_exception_in_a_stage_is_internal_at_once_and_the_swab_retracts() -> None:
    """stage_exception, episode 5 (the ``act`` stage: the arm driver's command raises once,
    mid-SAMPLE with the tip in the mouth): INTERNAL on that cycle, a safe retract out of the
    mouth (the arm's feedback is valid), HOLD, and the episode runs to its end."""
    episode = Episode(CONFIG, load_force(CONFIG), 1, 5, "stage_exception")
    assert episode.injector is not None and episode.injector.plan.target == "act"
    result, seen = _run_with_tips(episode)
    report = result.fault_report
    assert report is not None and report["injected"] and report["observable"], report
    assert report["detected"] and report["detected_by"] == "internal", report
    assert report["detect_latency_cycles"] == 0.0, report
    assert result.fault_code is FaultCode.INTERNAL
    assert result.fault.startswith("internal error in act: InjectedBugError"), result.fault
    first = next(i for i, (r, _tip) in enumerate(seen) if r.internal_error)
    assert seen[first][1][2] > 0.0  # raised with the tip in the mouth
    assert Phase.SAFE_RETRACT in {r.decision.phase for r, _tip in seen[first + 1 :]}
    assert result.phase == "hold" and report["retracted"], report
    assert seen[-1][1][2] < 0.0  # out of the mouth
    assert episode.cycle.internal_errors == 1  # once: a one-shot bug
    assert result.peak_force_n < CONFIG.safety.hard_force_limit_n


@pytest.mark.parametrize(("index", "field"), [(0, "position"), (1, "velocity"), (6, "rotvec")])
def test_nan_arm_feedback_is_non_finite_at_once_and_the_arm_stops_in_place(
    index: int, field: str
) -> None:
    """arm_nan_feedback (in INSERT or SAMPLE, the admittance phases, with the tip in the
    mouth): the supervisor latches non_finite on the first NaN state (before, a NaN tip
    reached the AVF first, which raised: an internal error), the arm is braked where it is
    with finite commands (stop: no retract), HOLD in the mouth."""
    episode = Episode(CONFIG, load_force(CONFIG), 1, index, "arm_nan_feedback")
    assert episode.injector is not None and episode.injector.plan.target == field
    result, seen = _run_with_tips(episode)
    report = result.fault_report
    assert report is not None and report["injected"] and report["observable"], report
    assert report["detected"] and report["detected_by"] == "non_finite", report
    assert report["detect_latency_cycles"] == 0.0, report
    assert result.fault_code is FaultCode.NON_FINITE and episode.cycle.internal_errors == 0
    first = next(i for i, (r, _tip) in enumerate(seen) if r.verdict.code is not None)
    assert seen[first][0].verdict.code is FaultCode.NON_FINITE
    assert seen[first][1][2] > 0.0  # the tip in the mouth
    after = seen[first:]
    assert Phase.SAFE_RETRACT not in {r.decision.phase for r, _tip in after}
    assert all(np.isfinite(r.command.velocity_mps).all() for r, _tip in after)
    assert result.phase == "hold" and not report["retracted"], report
    travel_m = float(np.linalg.norm(after[-1][1] - after[0][1]))
    assert travel_m < 0.01, travel_m  # braked where it was
    assert result.peak_force_n < CONFIG.safety.hard_force_limit_n
