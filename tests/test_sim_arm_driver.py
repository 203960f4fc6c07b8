"""The simulator's arm model as a real-time driver (``[arm] driver = "sim"``)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hal_sim.sim_arm import SimulatedArm
from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.control.sequencer import Phase
from swabd.core.hal import LifecycleError
from swabd.core.transforms import insertion_frame, rotvec_to_matrix
from swabd.evaluation.simulate import Episode

from .conftest import ROOT


def _wait_state(arm: SimulatedArm, timeout_s: float = 2.0):
    deadline = time.monotonic() + timeout_s
    while arm.state() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    return arm.state()


def _stream(arm: SimulatedArm, velocity: np.ndarray, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        arm.command_velocity(velocity)
        time.sleep(0.008)


def test_follows_velocity_commands_only_when_enabled() -> None:
    settings = load(ROOT / "config.toml").sim.arm
    arm = SimulatedArm(settings)
    assert arm.state() is None  # constructed: no thread yet
    time.sleep(0.05)
    assert arm.state() is None
    arm.open()
    try:
        assert arm.wait_ready(2.0) == ""
        start = _wait_state(arm)
        assert start is not None and arm.link_fault() == ""
        with pytest.raises(LifecycleError):
            arm.command_velocity(np.array([0.02, 0.0, 0.0]))  # not active yet
        arm.activate()
        assert np.allclose(start.position_m, settings.home_position_m)
        _stream(arm, np.array([0.02, 0.0, 0.0]), 0.15)
        assert np.allclose(arm.state().position_m, start.position_m)  # disabled: holds
        arm.enable()
        _stream(arm, np.array([0.02, 0.0, 0.0]), 0.3)
        moved = arm.state().position_m - start.position_m
        assert moved[0] > 0.002 and abs(moved[1]) < 1e-9 and abs(moved[2]) < 1e-9
        arm.stop()
        time.sleep(0.2)
        assert np.linalg.norm(arm.state().velocity_mps) < 1e-3
        assert arm.state().capture_time_s > start.capture_time_s
    finally:
        arm.close()


def test_arm_reset_only_parked_outside_the_mouth() -> None:
    """Issue 12 item 9: the arm's emergency-stop reset cuts its power (the arm falls), so the
    operator's ``arm-reset`` is refused unless the task is over (IDLE, DONE, HOLD) and the tip
    is outside the mouth by the stand-off; a task start never resets (test_piper_link.py)."""
    config = load(ROOT / "config.toml")
    episode = Episode(config, load_force(config), 1, 0)
    episode.world.advance(0.1)  # the first arm feedback
    cycle = episode.cycle
    resets: list[str] = []
    cycle.arm.reset_emergency_stop = lambda: resets.append("reset")  # type: ignore[method-assign]
    seq = cycle.sequencer
    arm = cycle.arm.state()
    assert arm is not None
    tip = arm.position_m + rotvec_to_matrix(arm.rotvec_rad) @ np.array(
        [0.0, 0.0, config.sequencer.tip_offset_m]
    )
    axis = np.array([1.0, 0.0, 0.0])
    assert seq.phase is Phase.IDLE and seq.frame is None  # never near a mouth this run
    assert cycle.arm_reset() == "" and resets == ["reset"]
    for phase in (Phase.APPROACH, Phase.INSERT, Phase.SAMPLE, Phase.SAFE_RETRACT):
        seq.phase = phase
        refusal = cycle.arm_reset()
        assert refusal.startswith("cannot reset the arm:") and phase.value in refusal
    seq.phase = Phase.HOLD
    seq.frame = insertion_frame(tip - 0.01 * axis, axis)  # the tip 10 mm inside the mouth
    assert "mouth" in cycle.arm_reset()
    seq.frame = insertion_frame(tip + (config.sequencer.standoff_m + 0.001) * axis, axis)
    assert cycle.arm_reset() == ""
    assert resets == ["reset", "reset"]
