"""A stall of the arm's side in the mouth, through the real daemon (issue 12, item 8).

`swabd sim-serve` (the arm's emulator, the camera, the pumps) is frozen with SIGSTOP for
0.3 s while the swab samples in the mouth: the daemon's arm feedback goes stale, the fault
table's ``arm_stale`` stops the arm where it is (HOLD). When the feedback is fresh again the
stop's cause has cleared, so the safe retract resumes and the swab leaves the mouth; the daemon
reports ``resume_pending`` until then, and refuses a reset meanwhile. Before item 8 the swab
stayed in the mouth, the arm rigid, until someone freed the patient by hand.
"""

from __future__ import annotations

import os
import signal
import tempfile
import time
from pathlib import Path

from swabd.app.loopback import (
    FIELD_INDEX,
    RESTING,
    get_json,
    read_cycles,
    resumed_retracts,
    rig,
    samplings,
    stop_process,
    stopped_in_place,
    tip_depth,
)
from swabd.app.registry import load
from swabd.core.faults import FAULT_TABLE, STOP, FaultCode

from .loopback_checks import assert_stalled_safely, wait_held_outcome

ROOT = Path(__file__).resolve().parents[1]
FREEZE_S = 0.3  # longer than max_arm_age_s (30 ms), far shorter than stop_resume_window_s
INTO_SAMPLE_S = 1.0  # the freeze begins this long into SAMPLE: the swab is in the mouth


def test_a_frozen_arm_side_stops_in_the_mouth_then_the_retract_resumes(tmp_path: Path) -> None:
    config = load(ROOT / "config.toml").replace("daemon", log_dir=str(tmp_path / "logs"))
    assert config.safety.stop_resume_window_s > FREEZE_S
    with (
        tempfile.TemporaryDirectory(prefix="swabd-stall-") as tmp,
        rig(config, 3, Path(tmp), "stall") as (serve, daemon, operator),
    ):
        for attempt in range(1, 4):  # a stall of this shared VM may end one early (in HOLD)
            assert operator.request("start").get("ok")
            sampling = operator.wait_phase(("sample", *RESTING), 60.0)
            if sampling.get("phase") == "sample":
                break
            # ended early: only by a stall's fault, and as the fault table says
            assert_stalled_safely(
                config, wait_held_outcome(config, daemon.log_path(), serve.paths, attempt)
            )
            assert operator.request("reset")["ok"]
            assert operator.wait_phase(("idle",), 30.0).get("phase") == "idle"
        assert sampling.get("phase") == "sample", sampling
        time.sleep(INTO_SAMPLE_S)
        os.kill(serve.proc.pid, signal.SIGSTOP)
        try:
            time.sleep(FREEZE_S)
            held = operator.request("status")  # the daemon answers: its loop runs on
            refused = operator.request("reset")
        finally:
            os.kill(serve.proc.pid, signal.SIGCONT)
        final = operator.wait_phase(RESTING, 60.0)
        truth = get_json(serve.paths["truth_url"])
        assert stop_process(daemon.proc) == 0
        log_path = daemon.log_path()
    assert held["phase"] == "hold" and held["fault"].startswith("arm feedback stale"), held
    assert held["resume_pending"] is True
    assert not refused["ok"] and refused["error"].startswith("cannot reset yet"), refused
    assert final["phase"] == "hold" and final["resume_pending"] is False, final
    records = read_cycles(log_path)
    first, last = samplings(records)[-1]  # the sampling the freeze was in
    window = records[first : last + 1]
    code = FIELD_INDEX["fault_code"]
    new_faults = [rec[code] for rec in window if rec[code]]
    assert new_faults[0] == FaultCode.ARM_STALE.value  # the first fault: the stop
    assert FAULT_TABLE[FaultCode.ARM_STALE].reaction == STOP
    assert resumed_retracts(window) == 1 and not stopped_in_place(window)
    assert window[-1][FIELD_INDEX["latched_code"]] == FaultCode.ARM_STALE.value
    depth = tip_depth(truth)
    assert depth is not None and depth < 0.0, truth  # out of the mouth
