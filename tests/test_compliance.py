"""The force-compliance task: COMPLY in the sequencer, and the scripted-touch evaluation."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from swabd.app.loopback import rig
from swabd.app.registry import load
from swabd.control.sequencer import Mode, Phase, TaskMode
from swabd.core.faults import FaultCode

from .conftest import ROOT
from .test_grip_centring import gripped
from .test_sequencer import Script, settings  # noqa: F401  (fixture)


def gripped_for_compliance(script: Script) -> None:
    gripped(script, (3.0, 0.0), TaskMode.COMPLIANCE)


def test_compliance_skips_the_patient_and_runs_the_admittance_on_all_axes(
    settings,  # noqa: F811
) -> None:
    script = Script(settings)
    gripped_for_compliance(script)
    decision = script.run_until(Phase.COMPLY, 1.0)
    assert decision.mode is Mode.ADMITTANCE and decision.compliant == (True, True, True)
    assert np.array_equal(decision.desired_tactile_px, np.zeros(3))  # the zero blob
    assert np.array_equal(decision.anchor_m, np.zeros(3))  # where COMPLY began
    frame = script.seq.frame  # the tool's own frame, origin at the nominal tip
    tip = np.array([0.2, 0.0, 0.3]) + np.array([0.0, 0.0, settings.tip_offset_m])
    assert np.allclose(frame.origin_m, tip) and np.allclose(frame.rotation, np.eye(3))
    assert script.seq.finish_compliance()
    assert script.run().mode is Mode.STOP and script.seq.phase is Phase.DONE
    assert script.seq.fault_reason == ""


def test_compliance_ends_after_its_duration_and_a_fault_holds_where_it_is(
    settings,  # noqa: F811
) -> None:
    short = Script(dataclasses.replace(settings, compliance_duration_s=1.0))
    gripped_for_compliance(short)
    short.run_until(Phase.COMPLY, 1.0)
    short.run_until(Phase.DONE, 1.2)
    faulted = Script(settings)
    gripped_for_compliance(faulted)
    faulted.run_until(Phase.COMPLY, 1.0)
    faulted.seq.fault(FaultCode.FORCE_HARD, "contact force 0.6 N above hard limit")
    faulted.state.update(tip_insertion_m=np.zeros(3))  # at the frame origin: no mouth to leave
    decisions = [faulted.run() for _ in range(3)]
    assert faulted.seq.phase is Phase.HOLD
    assert all(d.mode is Mode.STOP for d in decisions)


@pytest.fixture(scope="module")
def scenario() -> dict:
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "sim", "--scenario", "compliance", "--json"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_the_arm_follows_the_smallest_touch_in_every_direction(scenario: dict) -> None:
    assert scenario["phase"] == "done" and scenario["fault"] == ""
    assert set(scenario["directions"]) == {"left", "right", "up", "down", "back", "forward"}
    for name, row in scenario["directions"].items():
        assert row["min_force_n"] is not None and row["min_force_n"] <= 0.02, (name, row)
        assert row["direction_error_deg"] <= 30.0, (name, row)
        # the touches below it did not count: the threshold is a measurement, not a given
        below = [t for t in row["touches"] if t["force_n"] < row["min_force_n"]]
        assert not any(t["moved"] for t in below)


def test_an_untouched_swab_does_not_creep(scenario: dict) -> None:
    assert scenario["idle_drift_mm"] < 0.2


def test_the_daemon_starts_the_compliance_task_over_the_control_socket(tmp_path) -> None:
    """End to end: `ctl start --mode compliance` reaches COMPLY through the real drivers
    (loopback), nothing patient-related runs, and an abort holds where the arm is."""
    config = load(ROOT / "config.toml")
    config = config.replace("daemon", log_dir=str(tmp_path / "logs"))
    with rig(config, 1, tmp_path, "compliance") as (_serve, _daemon, operator):
        assert operator.request("start", mode="compliance")["ok"]
        status = operator.wait_phase(("comply", "hold"), 20.0)
        assert status["phase"] == "comply", status
        assert operator.request("abort", reason="test over")["ok"]
        status = operator.wait_phase(("hold",), 5.0)
        assert status["phase"] == "hold" and "operator abort" in status["fault"]
