"""An exception in any stage of the cycle is the latched INTERNAL fault (issue 12 item 2).

In the stepped simulation, with the swab in the mouth: a stage method is patched to raise
(once, or on every call from then on). The cycle must never raise: INTERNAL is latched with
the stage in its reason and the traceback in the record; the arm is braked; with valid arm
feedback it retracts out of the mouth, without it (or when the failure repeats, so the retract
itself cannot run) it stops where it is; and the loop keeps running in HOLD.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swabd.app import daemon as daemon_module
from swabd.app.daemon import Daemon
from swabd.app.devices import read_devices_file
from swabd.app.loopback import Operator, get_json, start_serve, stop_process, tip_depth
from swabd.app.registry import load, loads
from swabd.calibration.files import force_file, grip_file, load_force
from swabd.control.cycle import Cycle, CycleRecord
from swabd.control.loop import ProcessStatus
from swabd.control.sequencer import Phase
from swabd.core.faults import FAULT_TABLE, FaultCode
from swabd.evaluation.simulate import Episode
from swabd.log.cycle_logger import CycleLogger
from swabd.log.reader import LogReader, payload_object
from swabd.log.replay import replay
from swabd.log.topics import TOPIC_LOG
from swabd.log.writer import LogWriter, default_metadata

from .loopback_checks import assert_stalled_safely, wait_held_outcome

ROOT = Path(__file__).resolve().parents[1]
INSIDE_M = 0.01  # the failure is armed once the tip is this deep in the mouth
NO_RT = (False, False, False, "test: no real-time set-up")


@pytest.fixture(scope="module")
def config():
    return load(ROOT / "config.toml")


class InjectedError(RuntimeError):
    """The exception a patched stage raises."""


class Trigger:
    """Wraps stage methods: pass through until armed, then raise (once, or always)."""

    def __init__(self, always: bool) -> None:
        self.always, self.armed, self.raised = always, False, 0

    def wrap(self, original: Callable[..., Any]) -> Callable[..., Any]:
        def patched(*args: Any, **kwargs: Any) -> Any:
            if self.armed and (self.always or self.raised == 0):
                self.raised += 1
                raise InjectedError("injected failure")
            return original(*args, **kwargs)

        return patched


#: each stage and the methods to patch on the cycle (attribute path from the Cycle)
STAGE_METHODS: dict[str, tuple[str, ...]] = {
    "sense": ("camera.latest",),
    "perceive": ("perception.step",),
    "decide": ("sequencer.step",),
    "guard": ("safety.check",),
    "smooth": ("_smooth",),
    "act": ("arm.command_velocity", "arm.command_pose"),
    "record": ("_record",),
}


def _patch(monkeypatch: pytest.MonkeyPatch, cycle: Cycle, path: str, trigger: Trigger) -> None:
    *owners, name = path.split(".")
    target: Any = cycle
    for owner in owners:
        target = getattr(target, owner)
    monkeypatch.setattr(target, name, trigger.wrap(getattr(target, name)))


def _run(
    episode: Episode, trigger: Trigger, logger: CycleLogger | None = None
) -> tuple[list[CycleRecord], list[np.ndarray]]:
    """The episode with the trigger armed once the tip is inside; then 100 more cycles in
    HOLD (the loop must keep running). The records and the tip's true positions."""
    records: list[CycleRecord] = []
    tips: list[np.ndarray] = []

    def on_record(record: CycleRecord, world: Any) -> None:
        if logger is not None:
            logger.record(record)
        records.append(record)
        tips.append(world.tip_position_throat_m.copy())
        if record.decision.phase in (Phase.INSERT, Phase.SAMPLE) and tips[-1][2] > INSIDE_M:
            trigger.armed = True

    result = episode.run(on_record)
    assert trigger.raised, "the failure was never injected"
    t = result.sim_time_s
    for _ in range(100):  # the loop goes on (the daemon's would): nothing raises
        t += episode.period_s
        episode.world.advance(t)
        on_record(episode.cycle.step(t), episode.world)
    return records, tips


def _first_failure(records: list[CycleRecord]) -> int:
    return next(i for i, r in enumerate(records) if r.internal_error)


@pytest.mark.parametrize("stage", list(STAGE_METHODS))
def test_an_exception_once_in_a_stage_retracts_and_holds(
    config, monkeypatch: pytest.MonkeyPatch, stage: str
) -> None:
    episode = Episode(config, load_force(config), seed=1, index=0)
    trigger = Trigger(always=False)
    for path in STAGE_METHODS[stage]:
        _patch(monkeypatch, episode.cycle, path, trigger)
    records, tips = _run(episode, trigger)
    i = _first_failure(records)
    failed = records[i]
    assert failed.fault_code is FaultCode.INTERNAL
    assert failed.fault.startswith(f"internal error in {stage}: InjectedError: injected failure")
    assert failed.verdict.code is FaultCode.INTERNAL  # logged as this cycle's new fault
    assert "Traceback" in failed.internal_error and "InjectedError" in failed.internal_error
    assert failed.command.velocity_mps is not None
    assert tips[i][2] > INSIDE_M - 1e-3  # it failed inside
    phases = [r.decision.phase for r in records[i + 1 :]]
    assert Phase.SAFE_RETRACT in phases  # valid feedback: the safe retract
    assert records[-1].decision.phase is Phase.HOLD
    assert records[-1].fault_code is FaultCode.INTERNAL
    assert tips[-1][2] < 0.0, tips[-1]  # the swab is out of the mouth
    assert episode.cycle.internal_errors == 1
    assert not episode.cycle.sequencer.escalation


@pytest.mark.parametrize("stage", list(STAGE_METHODS))
def test_an_exception_in_every_cycle_stops_in_place_and_the_loop_goes_on(
    config, monkeypatch: pytest.MonkeyPatch, stage: str
) -> None:
    episode = Episode(config, load_force(config), seed=1, index=0)
    trigger = Trigger(always=True)
    for path in STAGE_METHODS[stage]:
        _patch(monkeypatch, episode.cycle, path, trigger)
    records, tips = _run(episode, trigger)
    i = _first_failure(records)
    assert records[i].fault_code is FaultCode.INTERNAL
    # the second failing cycle in a row: HOLD at once, the retract cannot be trusted to run
    assert all(r.decision.phase is Phase.HOLD for r in records[i + 2 :])
    assert len(records) - i > 100 and trigger.raised > 1
    # braked where it was: still in the mouth, moved only while braking
    assert tips[-1][2] > 0.0
    assert float(np.linalg.norm(tips[-1] - tips[i])) < 0.01
    # a repeated traceback is counted, not logged again
    assert sum(bool(r.internal_error) for r in records) < 5 < episode.cycle.internal_errors


def test_without_valid_arm_feedback_it_stops_in_place(
    config, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The arm's link reports a fault in the cycle a stage raises: no retract, HOLD now."""
    episode = Episode(config, load_force(config), seed=1, index=0)
    trigger = Trigger(always=False)
    cycle = episode.cycle
    _patch(monkeypatch, cycle, "perception.step", trigger)
    link_fault = cycle.arm.link_fault
    monkeypatch.setattr(
        cycle.arm, "link_fault", lambda: "bus off" if trigger.armed else link_fault()
    )
    records, tips = _run(episode, trigger)
    i = _first_failure(records)
    assert records[i].fault_code is FaultCode.INTERNAL
    assert records[i].decision.phase is Phase.HOLD  # at once, not after a retract
    assert Phase.SAFE_RETRACT not in {r.decision.phase for r in records[i:]}
    assert tips[-1][2] > 0.0 and float(np.linalg.norm(tips[-1] - tips[i])) < 0.01


def test_braking_that_raises_too_stops_the_arm_directly(
    config, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A second exception while handling the first (the smoother's brake) never escapes."""
    episode = Episode(config, load_force(config), seed=1, index=0)
    trigger = Trigger(always=True)
    cycle = episode.cycle
    for path in ("_smooth", "motion.to_velocity"):
        _patch(monkeypatch, cycle, path, trigger)
    stops: list[bool] = []
    stop = cycle.arm.stop
    monkeypatch.setattr(cycle.arm, "stop", lambda: (stops.append(True), stop())[1])
    records, tips = _run(episode, trigger)
    i = _first_failure(records)
    assert records[i].fault_code is FaultCode.INTERNAL and records[i].command.error
    assert stops  # the arm's own stop
    assert records[-1].decision.phase is Phase.HOLD and tips[-1][2] > 0.0


def test_the_traceback_is_in_the_logs_log_topic(
    config, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    episode = Episode(config, load_force(config), seed=1, index=0)
    trigger = Trigger(always=False)
    _patch(monkeypatch, episode.cycle, "safety.check", trigger)
    path = tmp_path / "run.mcap"
    metadata = default_metadata(  # what replay rebuilds the cycle from, as `swabd sim` logs it
        config_path=config.path,
        calibration_path=force_file(config),
        session={"command": "test"},
        grip_path=grip_file(config),
    )
    writer = LogWriter(path, config.log, metadata, overwrite=True, block_when_full=True)
    writer.start()
    limits = (config.safety.soft_force_limit_n, config.safety.hard_force_limit_n)
    try:
        records, _ = _run(episode, trigger, CycleLogger(writer, 0, limits))
    finally:
        writer.finish()
    texts = [
        str((payload_object(m) or {}).get("message", ""))
        for m in LogReader(path).messages([TOPIC_LOG])
    ]
    assert any(t.startswith("fault: internal error in guard: InjectedError") for t in texts)
    tracebacks = [t for t in texts if t.startswith("internal error: Traceback")]
    assert len(tracebacks) == 1 and "InjectedError: injected failure" in tracebacks[0]
    # its replay runs the same code without the injected exception: identical up to the cycle
    # that raised, and that cycle is told apart from a regression
    first = replay(str(path), loads).first
    assert first is not None and first.cycle == _first_failure(records), first
    assert first.cause == "internal_error" and first.expected, first


def test_the_fault_table_has_the_internal_row() -> None:
    rule = FAULT_TABLE[FaultCode.INTERNAL]
    assert (rule.reaction, rule.during_retract) == ("safe retract", "continue")


#: where the daemon test raises: a stage of the cycle, or the daemon's own work around it (its
#: log hand-off), which ended the loop with a traceback before: attribute path, reason's start
DAEMON_FAILURES = {
    "guard": ("cycle.safety.check", "internal error in guard: InjectedError"),
    "daemon": ("logger.record", "internal error in the daemon's record and status: Injected"),
}


@pytest.mark.parametrize("where", list(DAEMON_FAILURES))
def test_through_the_daemon_an_exception_retracts_and_the_daemon_stays_up(
    config, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, where: str
) -> None:
    """The daemon in this process (its real drivers, against ``swabd sim-serve``): the guard,
    or the daemon's own log hand-off, raises once mid-sampling; the daemon retracts, holds,
    answers ``status`` and ``reset``."""
    path, reason = DAEMON_FAILURES[where]
    short = Path(tempfile.mkdtemp(prefix="sif", dir="/tmp"))  # sun_path is 108 bytes
    socket_path = short / "c.sock"
    # The daemon runs in this process, without its real-time priorities, beside pytest's
    # threads and heap: here the CAN sender thread missed the shipped 1 ms per-frame send
    # timeout often enough ("arm CAN send failing: 3 in a row") that most runs had no attempt
    # reach INSERT (cause not pinned down: neither the daemon's GIL switch interval nor a
    # frozen heap cured it). 20 ms keeps the link's check without measuring this process;
    # the send path's timing is tested with the daemon in its own process (test_loopback*).
    config = (
        config.replace("daemon", log_dir=str(tmp_path / "logs"))
        .replace("control", socket_path=str(socket_path))
        .replace("arm", send_timeout_s=0.02)
    )
    monkeypatch.chdir(tmp_path)  # the relative [daemon] state_file
    # no process-wide real-time set-up and no signal handlers inside pytest
    monkeypatch.setattr(daemon_module, "prepare_process", lambda _s: ProcessStatus(*NO_RT))
    monkeypatch.setattr(daemon_module.signal, "signal", lambda *_a: None)
    trigger = Trigger(always=False)
    build_cycle = Daemon.build_cycle

    def build_and_patch(self: Daemon) -> None:
        build_cycle(self)
        if where == "guard":
            owner: Any = self.cycle.safety
            monkeypatch.setattr(owner, "check", trigger.wrap(owner.check))

    monkeypatch.setattr(Daemon, "build_cycle", build_and_patch)
    if where == "daemon":  # the logger exists once the log is open (Daemon.open_log)
        open_log = Daemon.open_log

        def open_and_patch(self: Daemon) -> None:
            open_log(self)
            monkeypatch.setattr(self.logger, "record", trigger.wrap(self.logger.record))

        monkeypatch.setattr(Daemon, "open_log", open_and_patch)
    serve = start_serve(config, seed=2, work=tmp_path)
    daemon = Daemon(config, read_devices_file(str(serve.paths_file)))
    seen: dict[str, Any] = {}

    def operator() -> None:
        try:
            while not socket_path.exists():
                time.sleep(0.05)
            op = Operator(socket_path)
            for attempt in range(1, 4):  # a stall on this shared VM may end one early
                op.wait_phase(("idle",), 30.0)
                seen["start"] = op.request("start")
                phase = op.wait_phase(("insert", "sample", "hold", "done"), 60.0, 0.02)
                if phase["phase"] in ("insert", "sample"):
                    break
                # ended early: only by a stall's fault, and as the fault table says
                assert phase["phase"] == "hold", phase
                outcome = wait_held_outcome(config, str(daemon.log_path), serve.paths, attempt)
                assert_stalled_safely(config, outcome)
                assert op.request("reset")["ok"]
            else:  # the failure must be injected mid-sampling, never into a held daemon
                raise AssertionError("no attempt of 3 reached INSERT: each ended by a stall")
            trigger.armed = True
            seen["hold"] = op.wait_phase(("hold",), 30.0)
            time.sleep(0.5)  # still up, still answering, still holding outside the mouth
            seen["depth"] = tip_depth(get_json(serve.paths["truth_url"]))
            seen["status"] = op.request("status")
            seen["reset"] = op.request("reset")
        except Exception as exc:  # reported by the test, after the daemon stopped
            seen["error"] = repr(exc)
        finally:
            daemon.stop_requested = True

    thread = threading.Thread(target=operator, daemon=True)
    thread.start()
    try:
        rc = daemon.run()
    finally:
        daemon.stop_requested = True
        thread.join(10.0)
        stop_process(serve.proc)
        shutil.rmtree(short, ignore_errors=True)
    assert "error" not in seen, seen
    assert rc == 0 and trigger.raised == 1
    assert seen["hold"]["phase"] == "hold"
    assert seen["status"]["fault"].startswith(reason), (path, seen)
    assert seen["depth"] is not None and seen["depth"] < 0.0, seen  # retracted
    assert seen["reset"]["ok"], seen
    # the replay of its log tells the injected failure from a regression: an exception the
    # replayed cycle does not raise, or the daemon's lost record with its logged owner fault
    first = replay(str(daemon.log_path), loads).first
    assert first is not None and first.expected, first
    assert first.cause == ("internal_error" if where == "guard" else "owner_fault"), first
