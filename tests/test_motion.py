"""Ruckig smoothing (swabd/control/motion.py): limits, direction, completion, braking on errors,
and the motion object's bumpless switch between its pose and velocity smoothers."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from swabd.control.motion import (
    CommandInterface,
    Motion,
    MotionSettings,
    PoseSmoother,
    SmoothedCommand,
    VelocitySmoother,
)
from swabd.core.config import parse_section
from swabd.core.hal import ArmState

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


def arm_at(command: SmoothedCommand, rotvec_rad: np.ndarray = ZERO) -> ArmState:
    """An arm that follows the command exactly."""
    return ArmState(command.position_m, rotvec_rad, command.velocity_mps, True, 0.0)


def test_motion_switches_bumplessly_between_its_smoothers(settings: MotionSettings) -> None:
    a_max, j_max = settings.max_linear_acceleration_mps2, settings.max_linear_jerk_mps3
    motion = Motion(settings, DT)
    assert motion.interface is CommandInterface.VELOCITY and motion.command is None
    start = ArmState(np.array([0.3, 0.0, 0.2]), ZERO, ZERO, True, 0.0)
    cmds = [motion.to_velocity(np.array([0.0, 0.0, 0.02]), 0.05, False, start)]
    assert cmds[0].position_m[2] > 0.2  # integrated from the arm's position
    cmds += [motion.to_velocity(np.array([0.0, 0.0, 0.02]), 0.05, False, arm_at(cmds[-1]))]
    for _ in range(3):  # still accelerating
        cmds.append(motion.to_velocity(np.array([0.0, 0.0, 0.02]), 0.05, False, None))
    assert np.linalg.norm(cmds[-1].acceleration_mps2) > 0.0
    assert motion.pose_target_m is None and not motion.finished
    # to the position interface: from the arm's pose, with the command's velocity
    goal = cmds[-1].position_m + np.array([0.0, 0.0, 0.01])
    rotvec = np.array([0.0, 0.0, 0.1])
    arm = arm_at(cmds[-1], rotvec)
    pose = motion.to_pose(goal, rotvec, 0.05, arm)
    assert motion.interface is CommandInterface.POSITION
    assert motion.pose_target_m == pytest.approx(goal)
    assert pose.rotvec_rad == pytest.approx(rotvec)  # the arm's orientation, held
    cmds.append(pose)
    for _ in range(300):
        cmds.append(motion.to_pose(goal, rotvec, 0.05, arm_at(cmds[-1], rotvec)))
    assert_within_limits(cmds, a_max, j_max)
    assert motion.finished and cmds[-1].position_m == pytest.approx(goal, abs=1e-9)
    # and back to the velocity interface, mid-move
    far = goal + np.array([0.0, 0.02, 0.0])
    moving = [motion.to_pose(far, rotvec, 0.05, None) for _ in range(20)]
    assert not motion.finished
    back = [motion.to_velocity(ZERO, 0.05, False, arm_at(moving[-1])) for _ in range(100)]
    assert motion.interface is CommandInterface.VELOCITY
    assert motion.pose_target_m is None and not motion.finished
    assert back[0].position_m == pytest.approx(moving[-1].position_m, abs=1e-3)
    assert_within_limits(moving + back, a_max, j_max, cmds[-1].velocity_mps)
    assert back[-1].velocity_mps == pytest.approx(ZERO, abs=1e-12)


def test_motion_without_feedback_starts_from_its_last_command(settings: MotionSettings) -> None:
    motion = Motion(settings, DT)
    last = [motion.to_velocity(np.array([0.01, 0.0, 0.0]), 0.05, False, None) for _ in range(5)]
    pose = motion.to_pose(last[-1].position_m, ZERO, 0.05, None)
    a_max, j_max = settings.max_linear_acceleration_mps2, settings.max_linear_jerk_mps3
    assert_within_limits([*last, pose], a_max, j_max)  # no step from the last command
    assert pose.position_m[0] > last[-1].position_m[0]  # still moving on, braking


def test_motion_hold_stops_at_the_last_pose_and_resumes_from_rest(
    settings: MotionSettings,
) -> None:
    motion = Motion(settings, DT)
    start = ArmState(np.array([0.3, 0.0, 0.2]), ZERO, ZERO, True, 0.0)
    goal = np.array([0.3, 0.0, 0.15])
    moving = [motion.to_pose(goal, ZERO, 0.05, start) for _ in range(30)]
    held = motion.hold()
    assert held.position_m == pytest.approx(moving[-1].position_m)
    assert held.velocity_mps == pytest.approx(ZERO) and not held.finished
    assert motion.interface is CommandInterface.POSITION and motion.pose_target_m is None
    resumed = motion.to_pose(goal, ZERO, 0.05, start)
    # from rest at the held pose: one jerk-limited step, not the speed the move had
    assert np.linalg.norm(resumed.velocity_mps) <= settings.max_linear_jerk_mps3 * DT * DT * 2
    assert resumed.position_m == pytest.approx(held.position_m, abs=1e-6)
    assert motion.pose_target_m == pytest.approx(goal)


def test_motion_reports_a_smoother_error_to_the_supervisor(settings: MotionSettings) -> None:
    motion = Motion(settings, DT)
    motion.to_velocity(np.array([0.01, 0.0, 0.0]), 0.05, False, None)
    assert motion.take_error() == ""
    motion.to_velocity(np.array([math.nan, 0.0, 0.0]), 0.05, False, None)
    assert "braking" in motion.take_error()
    assert motion.take_error() == ""  # taken
    # a pose target resets the pose smoother: the switch clears the error
    motion.to_pose(np.array([0.0, 0.0, 0.0]), ZERO, 0.05, None)
    assert motion.take_error() == ""


def test_a_pose_move_after_a_surge_back_off_stays_within_its_limits(
    settings: MotionSettings,
) -> None:
    """A surge's back-off ramps at 3 m/s^2; the pose move that takes over (a transfer) starts
    from its velocity but not from an acceleration beyond its own limit: carried over, the
    pose smoother's 10 m/s^3 jerk took ~0.25 s to unwind it and the command raced to
    281 mm/s in the mouth (issue 13, a 40 ms camera)."""
    motion = Motion(settings, DT)
    arm = ArmState(np.array([0.3, 0.0, 0.2]), ZERO, ZERO, True, 0.0)
    pressing = [motion.to_velocity(np.array([0.02, 0.0, 0.0]), 0.06, False, arm)]
    for _ in range(100):  # pressing at 20 mm/s ...
        pressing.append(motion.to_velocity(np.array([0.02, 0.0, 0.0]), 0.06, False, None))
    backoff = [  # ... reversed by a surge, mid-ramp
        motion.to_velocity(np.array([-0.06, 0.0, 0.0]), 0.06, True, None, surge=True)
        for _ in range(2)
    ]
    assert abs(backoff[-1].acceleration_mps2[0]) > settings.max_linear_acceleration_mps2
    goal = backoff[-1].position_m + np.array([0.0, 0.02, 0.0])
    moves = [motion.to_pose(goal, ZERO, 0.06, arm_at(backoff[-1]))]
    for _ in range(400):
        moves.append(motion.to_pose(goal, ZERO, 0.06, arm_at(moves[-1])))
    speeds = [float(np.linalg.norm(c.velocity_mps)) for c in moves]
    start_speed = float(np.linalg.norm(backoff[-1].velocity_mps))
    assert max(speeds) <= max(start_speed, 0.06) * (1 + 1e-6)
    a_max = settings.max_linear_acceleration_mps2
    assert all(np.all(np.abs(c.acceleration_mps2) <= a_max * (1 + 1e-6)) for c in moves)
    assert motion.finished and moves[-1].position_m == pytest.approx(goal, abs=1e-9)
