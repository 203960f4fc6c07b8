"""Ruckig smoothing (swabd/control/motion.py): limits, direction, completion, braking on errors."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from swabd.control.motion import MotionSettings, PoseSmoother, SmoothedCommand, VelocitySmoother
from swabd.core.config import parse_section

CONFIG = Path(__file__).resolve().parents[1] / "config.toml"
DT = 0.008
ZERO = np.zeros(3)


@pytest.fixture
def settings() -> MotionSettings:
    raw = tomllib.loads(CONFIG.read_text(encoding="utf-8"))
    return parse_section(MotionSettings, raw["motion"], "motion")


def assert_within_limits(
    cmds: list[SmoothedCommand], a_max: float, j_max: float, start_velocity: np.ndarray = ZERO
) -> None:
    vel = np.array([start_velocity] + [c.velocity_mps for c in cmds])
    acc = np.array([c.acceleration_mps2 for c in cmds])
    assert np.all(np.abs(acc) <= a_max * (1 + 1e-6))
    assert np.all(np.abs(np.diff(vel, axis=0)) <= a_max * DT * (1 + 1e-6))
    assert np.all(np.abs(np.diff(acc, axis=0)) <= j_max * DT * (1 + 1e-6))


def test_velocity_smoother_respects_limits_and_reaches_target(settings: MotionSettings) -> None:
    smoother = VelocitySmoother(settings, DT)
    target = np.array([0.02, -0.01, 0.005])
    cmds = [smoother.update(target, 0.05) for _ in range(100)]
    assert_within_limits(cmds, settings.max_linear_acceleration_mps2, settings.max_linear_jerk_mps3)
    assert cmds[-1].velocity_mps == pytest.approx(target, abs=1e-9)
    assert cmds[-1].finished and cmds[-1].error == ""
    assert np.all(np.isnan(cmds[-1].rotvec_rad))
    # The position is the integral of the smoothed velocity.
    assert cmds[-1].position_m[0] > 0.0


def test_velocity_target_clamped_to_speed_limit_keeps_direction(settings: MotionSettings) -> None:
    smoother = VelocitySmoother(settings, DT)
    target = np.array([0.3, 0.4, 0.0])
    cmds = [smoother.update(target, 0.02) for _ in range(100)]
    assert cmds[-1].velocity_mps == pytest.approx([0.012, 0.016, 0.0], abs=1e-9)
    for c in cmds:  # straight line in velocity space while ramping
        assert np.linalg.norm(c.velocity_mps) <= 0.02 * (1 + 1e-9)
        assert np.cross(c.velocity_mps, target)[2] == pytest.approx(0.0, abs=1e-12)


def test_pose_smoother_reaches_target_and_reports_finished(settings: MotionSettings) -> None:
    smoother = PoseSmoother(settings, DT)
    start = np.array([0.3, 0.1, 0.2])
    smoother.reset(start, np.array([0.0, 0.0, 0.1]), ZERO, ZERO)
    goal, goal_rot = start + np.array([0.02, -0.01, 0.0]), np.array([0.0, 0.05, 0.1])
    smoother.set_target(goal, goal_rot, 0.01)
    cmds = []
    for _ in range(1000):
        cmds.append(smoother.update())
        if cmds[-1].finished:
            break
    assert cmds[-1].finished and cmds[-1].error == ""
    assert cmds[-1].position_m == pytest.approx(goal, abs=1e-9)
    assert cmds[-1].rotvec_rad == pytest.approx(goal_rot, abs=1e-9)
    assert max(np.linalg.norm(c.velocity_mps) for c in cmds) <= 0.01 * (1 + 1e-6)
    assert_within_limits(cmds, settings.max_linear_acceleration_mps2, settings.max_linear_jerk_mps3)
    assert not any(c.finished for c in cmds[:-1])


def test_velocity_smoother_brakes_on_nan_target(settings: MotionSettings) -> None:
    smoother = VelocitySmoother(settings, DT)
    for _ in range(50):
        moving = smoother.update(np.array([0.02, 0.0, 0.0]), 0.05)
    cmds = [smoother.update(np.array([math.nan, 0.0, 0.0]), 0.05)]
    assert "braking" in cmds[0].error
    # Sticky: a valid target does not resume motion until reset.
    cmds += [smoother.update(np.array([0.02, 0.0, 0.0]), 0.05) for _ in range(50)]
    assert all(c.error for c in cmds) and not any(c.finished for c in cmds)
    assert cmds[-1].velocity_mps == pytest.approx(ZERO, abs=1e-12)
    assert_within_limits(
        cmds,
        settings.max_linear_acceleration_mps2,
        settings.max_linear_jerk_mps3,
        moving.velocity_mps,
    )
    smoother.reset(cmds[-1].position_m, cmds[-1].velocity_mps, cmds[-1].acceleration_mps2)
    assert smoother.update(np.array([0.02, 0.0, 0.0]), 0.05).error == ""


def test_velocity_smoother_brakes_on_bad_speed_limit(settings: MotionSettings) -> None:
    smoother = VelocitySmoother(settings, DT)
    assert smoother.update(np.array([0.01, 0.0, 0.0]), math.nan).error


def test_pose_smoother_brakes_on_nan_target(settings: MotionSettings) -> None:
    smoother = PoseSmoother(settings, DT)
    smoother.set_target(np.array([0.05, 0.0, 0.0]), ZERO, 0.02)
    for _ in range(40):
        moving = smoother.update()
    assert np.linalg.norm(moving.velocity_mps) > 0.01
    smoother.set_target(np.array([math.nan, 0.0, 0.0]), ZERO, 0.02)
    cmds = [smoother.update() for _ in range(60)]
    assert all("braking" in c.error for c in cmds) and not any(c.finished for c in cmds)
    assert cmds[-1].velocity_mps == pytest.approx(ZERO, abs=1e-12)
    assert np.all(np.isfinite(cmds[-1].position_m))
    assert_within_limits(
        cmds,
        settings.max_linear_acceleration_mps2,
        settings.max_linear_jerk_mps3,
        moving.velocity_mps,
    )


def test_bumpless_switch_between_smoothers(settings: MotionSettings) -> None:
    a_max, j_max = settings.max_linear_acceleration_mps2, settings.max_linear_jerk_mps3
    vel = VelocitySmoother(settings, DT)
    vel.reset(np.array([0.3, 0.0, 0.2]), ZERO, ZERO)
    for _ in range(5):  # still accelerating
        last = vel.update(np.array([0.0, 0.0, 0.02]), 0.05)
    assert np.linalg.norm(last.acceleration_mps2) > 0.0
    pose = PoseSmoother(settings, DT)
    pose.reset(last.position_m, ZERO, last.velocity_mps, last.acceleration_mps2)
    pose.set_target(last.position_m + np.array([0.0, 0.0, 0.01]), ZERO, 0.05)
    cmds = [pose.update() for _ in range(300)]
    assert_within_limits(cmds, a_max, j_max, last.velocity_mps)
    assert cmds[-1].finished
    # And back: the velocity smoother continues from the pose smoother's command.
    mid = cmds[20]
    vel.reset(mid.position_m, mid.velocity_mps, mid.acceleration_mps2)
    back = [vel.update(ZERO, 0.05) for _ in range(100)]
    assert_within_limits(back, a_max, j_max, mid.velocity_mps)
    assert back[-1].velocity_mps == pytest.approx(ZERO, abs=1e-12)
