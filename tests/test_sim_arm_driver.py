"""The simulator's arm model as a real-time driver (``[arm] driver = "sim"``)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hal_sim.sim_arm import SimulatedArm
from swabd.app.registry import load
from swabd.core.hal import LifecycleError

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
