"""Unsafe configurations are refused by `swabd check-config` with one line (issue 12, item 7).

Every safety-relevant key has an absolute ceiling and floor (param(min=, max=)), and the rules
across sections (target force < soft limit < hard limit; the sequencer's depths, speeds and
pressures within the supervisor's; the motion smoother's cap within its speed limits) name
both keys. Each case runs the CLI's check-config on an edited copy of config.toml; each bound
is tested at the boundary: the value on it passes, the next one past it fails.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from swabd.app.cli import main

ROOT = Path(__file__).resolve().parents[1]
TEXT = (ROOT / "config.toml").read_text()
_HEADER = re.compile(r"^\[([A-Za-z0-9_.]+)\]")

#: A hair past a bound (float bounds); an integer bound's next value is one past it.
EPS = 1e-7


def edited(changes: dict[str, object]) -> str:
    """config.toml with each ``section.key`` of ``changes`` set to its value."""
    lines, section, left = [], "", dict(changes)
    for line in TEXT.splitlines():
        header = _HEADER.match(line)
        if header:
            section = header.group(1)
        key = line.split("=", 1)[0].strip() if "=" in line and not line.startswith("#") else ""
        path = f"{section}.{key}"
        if path in left:
            value = left.pop(path)
            literal = repr(list(value)) if isinstance(value, tuple) else repr(value)
            line = f"{key} = {literal}"
        lines.append(line)
    assert not left, f"not in config.toml: {left}"
    return "\n".join(lines) + "\n"


def check_config(tmp_path: Path, changes: dict[str, object], capsys) -> tuple[int, str]:
    path = tmp_path / "edited.toml"
    path.write_text(edited(changes))
    calibration = tmp_path / "calibration"  # the calibration files check-config opens
    if not calibration.exists():
        calibration.symlink_to(ROOT / "calibration")
    capsys.readouterr()
    # the robot's devices are not on this machine: their checks are tests/test_check_config.py's
    status = main(["check-config", "--config", str(path), "--skip-devices"])
    captured = capsys.readouterr()
    return status, captured.err.replace(f"swabd: {path}: ", "", 1)


#: The unsafe configurations the review found, and the one line each gets.
UNSAFE = [
    (
        {"safety.soft_force_limit_n": 20.0, "safety.hard_force_limit_n": 50.0},
        "safety.soft_force_limit_n = 20.0: must be <= 0.5",
    ),
    (
        {"safety.speed_limit_outside_mps": 50.0, "safety.speed_limit_inside_mps": 40.0},
        "safety.speed_limit_outside_mps = 50.0: must be <= 0.25",
    ),
    (
        {"safety.speed_limit_inside_mps": 40.0},
        "safety.speed_limit_inside_mps = 40.0: must be <= 0.1",
    ),
    (
        {"safety.speed_limit_inside_mps": -0.06},
        "safety.speed_limit_inside_mps = -0.06: must be >= 0.001",
    ),
    (
        {"safety.speed_limit_outside_mps": -0.15},
        "safety.speed_limit_outside_mps = -0.15: must be >= 0.001",
    ),
    ({"safety.max_depth_m": 5}, "safety.max_depth_m = 5: must be <= 0.13"),
    (
        {"safety.max_consecutive_deadline_misses": 100000},
        "safety.max_consecutive_deadline_misses = 100000: must be <= 10",
    ),
    (  # a target force above the soft limit
        {"safety.soft_force_limit_n": 0.2},
        "sequencer.target_force_n = 0.22: must be below safety.soft_force_limit_n = 0.2",
    ),
    (  # an insert depth beyond the safety depth
        {"sequencer.max_insert_depth_m": 0.12},
        "sequencer.max_insert_depth_m = 0.12: must not exceed safety.max_depth_m = 0.115",
    ),
    (  # the arm at half speed: its 0.5 m/s^2 is Ruckig's own, it lags every planned move
        {"arm.speed_percent": 50},
        "arm.speed_percent = 50: the arm's tcp_max_accel_mps2 = 1.0 scaled to 0.5 is below "
        "arm.motion_limit_margin = 2.0 x motion.max_linear_acceleration_mps2 = 0.5 (1): the arm "
        "could not follow the planned trajectory",
    ),
]


@pytest.mark.parametrize(("changes", "message"), UNSAFE, ids=[m.split(" ")[0] for _, m in UNSAFE])
def test_an_unsafe_configuration_is_one_line_exit_2(
    tmp_path: Path,
    capsys,
    changes: dict[str, object],
    message: str,
) -> None:
    status, err = check_config(tmp_path, changes, capsys)
    assert (status, err) == (2, message + "\n")


def test_check_config_refuses_it_from_the_command_line(tmp_path: Path) -> None:
    path = tmp_path / "deep.toml"
    path.write_text(edited({"safety.max_depth_m": 5}))
    result = subprocess.run(
        [sys.executable, "-m", "swabd.app.cli", "check-config", "--config", str(path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr == f"swabd: {path}: safety.max_depth_m = 5: must be <= 0.13\n"


def test_the_shipped_configuration_passes(capsys) -> None:
    assert main(["check-config", "--config", str(ROOT / "config.toml"), "--skip-devices"]) == 0
    assert capsys.readouterr().err == ""


#: (the changes that put a value on its bound, the key and value just past it, the error).
#: Other keys move along where the bound itself needs room (the hard limit above the soft).
CEILINGS: list[tuple[dict[str, object], str, object, str]] = [
    (
        {"safety.soft_force_limit_n": 0.5, "safety.hard_force_limit_n": 0.6},
        "safety.soft_force_limit_n",
        0.5 + EPS,
        "must be <= 0.5",
    ),
    ({"safety.hard_force_limit_n": 1.0}, "safety.hard_force_limit_n", 1.0 + EPS, "must be <= 1.0"),
    (
        {"safety.speed_limit_outside_mps": 0.25},
        "safety.speed_limit_outside_mps",
        0.25 + EPS,
        "must be <= 0.25",
    ),
    (
        {"safety.speed_limit_inside_mps": 0.1},
        "safety.speed_limit_inside_mps",
        0.1 + EPS,
        "must be <= 0.1",
    ),
    (
        {
            "safety.backoff_speed_mps": 0.06,
            "safety.speed_limit_inside_mps": 0.1,
            "safety.speed_limit_outside_mps": 0.15,
        },
        "safety.backoff_speed_mps",
        0.01 - EPS,
        "must be >= 0.01",
    ),
    ({"safety.max_depth_m": 0.13}, "safety.max_depth_m", 0.13 + EPS, "must be <= 0.13"),
    ({"safety.max_lateral_m": 0.1}, "safety.max_lateral_m", 0.1 + EPS, "must be <= 0.1"),
    ({"safety.min_depth_m": -1.0}, "safety.min_depth_m", -1.0 - EPS, "must be >= -1.0"),
    (
        {"safety.max_consecutive_deadline_misses": 10},
        "safety.max_consecutive_deadline_misses",
        11,
        "must be <= 10",
    ),
    (
        {"safety.max_consecutive_deadline_misses": 1},
        "safety.max_consecutive_deadline_misses",
        0,
        "must be >= 1",
    ),
    ({"safety.max_arm_age_s": 0.05}, "safety.max_arm_age_s", 0.05 + EPS, "must be <= 0.05"),
    ({"safety.max_pump_age_s": 0.25}, "safety.max_pump_age_s", 0.25 + EPS, "must be <= 0.25"),
    ({"safety.max_invalid_frames": 5}, "safety.max_invalid_frames", 6, "must be <= 5"),
    (
        {"safety.gripper_band_kpa": (16.0, 40.0)},
        "safety.gripper_band_kpa",
        (16.0, 40.0 + EPS),
        "must be <= 40.0",
    ),
    (
        {"safety.sensor_band_kpa": (-10.0, -3.0)},
        "safety.sensor_band_kpa",
        (-10.0 - EPS, -3.0),
        "must be >= -10.0",
    ),
    ({"safety.speed_tolerance": 2.0}, "safety.speed_tolerance", 2.0 + EPS, "must be <= 2.0"),
    (
        {"sequencer.target_force_n": 0.29, "safety.soft_force_limit_n": 0.35},
        "sequencer.target_force_n",
        0.35 + EPS,
        "must be <= 0.35",
    ),
    ({"sequencer.touch_force_n": 0.15}, "sequencer.touch_force_n", 0.15 + EPS, "must be <= 0.15"),
    ({"sequencer.gripper_kpa": 19.0}, "sequencer.gripper_kpa", 40.0 + EPS, "must be <= 40.0"),
    (
        {"sequencer.sensor_vacuum_kpa": -5.0},
        "sequencer.sensor_vacuum_kpa",
        -10.0 - EPS,
        "must be >= -10.0",
    ),
    ({"sequencer.standoff_m": 0.005}, "sequencer.standoff_m", 0.005 - EPS, "must be >= 0.005"),
    ({"sequencer.wall_backoff_m": 0.0}, "sequencer.wall_backoff_m", -EPS, "must be >= 0.0"),
    ({"sequencer.middle_backoff_m": 0.0}, "sequencer.middle_backoff_m", -EPS, "must be >= 0.0"),
    (
        {"sequencer.approach_speed_mps": 0.15, "safety.speed_limit_outside_mps": 0.25},
        "sequencer.approach_speed_mps",
        0.25 + EPS,
        "must be <= 0.25",
    ),
    (
        {"motion.max_linear_velocity_mps": 0.1},
        "motion.max_linear_velocity_mps",
        0.25 + EPS,
        "must be <= 0.25",
    ),
    (
        {"motion.max_linear_acceleration_mps2": 2.0, "arm.tcp_max_accel_mps2": 5.0},
        "motion.max_linear_acceleration_mps2",
        2.0 + EPS,
        "must be <= 2.0",
    ),
    (
        {"motion.backoff_linear_acceleration_mps2": 5.0},
        "motion.backoff_linear_acceleration_mps2",
        5.0 + EPS,
        "must be <= 5.0",
    ),
    ({"arm.max_speed_mps": 0.25}, "arm.max_speed_mps", 0.25 + EPS, "must be <= 0.25"),
]


@pytest.mark.parametrize(
    ("inside", "key", "past", "words"), CEILINGS, ids=[f"{c[1]}={c[2]}" for c in CEILINGS]
)
def test_each_bound_passes_on_it_and_fails_past_it(
    tmp_path: Path,
    capsys,
    inside: dict[str, object],
    key: str,
    past: object,
    words: str,
) -> None:
    assert check_config(tmp_path, inside, capsys) == (0, "")
    status, err = check_config(tmp_path, {**inside, key: past}, capsys)
    assert status == 2 and err.count("\n") == 1, err
    assert err.startswith(f"{key}") and err.rstrip().endswith(words), err


#: Rules across sections: (on the boundary: passes, one step past it: this one line).
ACROSS: list[tuple[dict[str, object], dict[str, object], str]] = [
    (
        {"safety.soft_force_limit_n": 0.22 + EPS},
        {"safety.soft_force_limit_n": 0.22},
        "sequencer.target_force_n = 0.22: must be below safety.soft_force_limit_n = 0.22",
    ),
    (
        {"sequencer.max_insert_depth_m": 0.115},
        {"sequencer.max_insert_depth_m": 0.115 + EPS},
        f"sequencer.max_insert_depth_m = {0.115 + EPS}: must not exceed safety.max_depth_m = 0.115",
    ),
    (
        {"sequencer.insert_slow_depth_m": 0.11},
        {"sequencer.insert_slow_depth_m": 0.11 + EPS},
        f"sequencer: insert_slow_depth_m = {0.11 + EPS}: must not exceed max_insert_depth_m = 0.11",
    ),
    (
        {"sequencer.approach_speed_mps": 0.15},
        {"sequencer.approach_speed_mps": 0.15 + EPS},
        f"sequencer.approach_speed_mps = {0.15 + EPS}: must not exceed "
        "safety.speed_limit_outside_mps = 0.15",
    ),
    (
        {
            "sequencer.regrip_speed_mps": 0.05,
            "safety.speed_limit_outside_mps": 0.05,
            "safety.speed_limit_inside_mps": 0.05,
            "safety.backoff_speed_mps": 0.05,
            "sequencer.approach_speed_mps": 0.05,
            "sequencer.insert_speed_mps": 0.05,
            "sequencer.transfer_speed_mps": 0.05,
            "motion.max_linear_velocity_mps": 0.05,
        },
        {
            "sequencer.regrip_speed_mps": 0.05,
            "safety.speed_limit_outside_mps": 0.05 - EPS,
            "safety.speed_limit_inside_mps": 0.04,
            "safety.backoff_speed_mps": 0.04,
            "sequencer.approach_speed_mps": 0.04,
            "sequencer.insert_speed_mps": 0.04,
            "sequencer.transfer_speed_mps": 0.04,
            "motion.max_linear_velocity_mps": 0.04,
        },
        "sequencer.regrip_speed_mps = 0.05: must not exceed "
        f"safety.speed_limit_outside_mps = {0.05 - EPS}",
    ),
    *[
        (
            {f"sequencer.{key}": 0.06},
            {f"sequencer.{key}": 0.06 + EPS},
            f"sequencer.{key} = {0.06 + EPS}: must not exceed safety.speed_limit_inside_mps = 0.06",
        )
        for key in (
            "insert_speed_mps",
            "insert_slow_speed_mps",
            "stroke_speed_mps",
            "transfer_speed_mps",
        )
    ],
    (
        {"safety.backoff_speed_mps": 0.06},
        {"safety.backoff_speed_mps": 0.06 + EPS},
        f"safety: backoff_speed_mps = {0.06 + EPS}: must not exceed speed_limit_inside_mps = 0.06",
    ),
    (
        {"motion.max_linear_velocity_mps": 0.15},
        {"motion.max_linear_velocity_mps": 0.15 + EPS},
        f"motion.max_linear_velocity_mps = {0.15 + EPS}: must not exceed "
        "safety.speed_limit_outside_mps = 0.15",
    ),
    (
        {"sequencer.gripper_kpa": 22.0},
        {"sequencer.gripper_kpa": 22.0 + EPS},
        f"sequencer.gripper_kpa = {22.0 + EPS}: must lie in safety.gripper_band_kpa = [16.0, 22.0]",
    ),
    (
        {"sequencer.sensor_vacuum_kpa": -7.0},
        {"sequencer.sensor_vacuum_kpa": -7.0 - EPS},
        f"sequencer.sensor_vacuum_kpa = {-7.0 - EPS}: must lie in safety.sensor_band_kpa = "
        "[-7.0, -3.0]",
    ),
    (
        {"sequencer.safe_retract_standoff_m": 0.05, "safety.min_depth_m": -0.05},
        {"sequencer.safe_retract_standoff_m": 0.05 + EPS, "safety.min_depth_m": -0.05},
        f"sequencer.safe_retract_standoff_m = {0.05 + EPS}: must not exceed "
        "-safety.min_depth_m = 0.05",
    ),
    (
        {"safety.max_frame_age_periods": 5.0, "safety.camera_period_s": 0.02},
        {"safety.max_frame_age_periods": 5.001, "safety.camera_period_s": 0.02},
        "safety: max_frame_age_periods x camera_period_s = 0.10002 s: must be <= 0.1 s",
    ),
    (  # the arm's scaled acceleration against the smoother's, with the margin
        {"arm.speed_percent": 100},
        {"arm.speed_percent": 99},
        "arm.speed_percent = 99: the arm's tcp_max_accel_mps2 = 1.0 scaled to 0.99 is below "
        "arm.motion_limit_margin = 2.0 x motion.max_linear_acceleration_mps2 = 0.5 (1): the arm "
        "could not follow the planned trajectory",
    ),
    (  # and its speed against the smoother's cap
        {"arm.tcp_max_speed_mps": 0.2},
        {"arm.tcp_max_speed_mps": 0.199},
        "arm.speed_percent = 100: the arm's tcp_max_speed_mps = 0.199 scaled to 0.199 is below "
        "arm.motion_limit_margin = 2.0 x motion.max_linear_velocity_mps = 0.1 (0.2): the arm "
        "could not follow the planned trajectory",
    ),
]


@pytest.mark.parametrize(
    ("inside", "past", "message"), ACROSS, ids=[m.split(" ")[0] for _, _, m in ACROSS]
)
def test_each_rule_across_sections_names_both_keys(
    tmp_path: Path,
    capsys,
    inside: dict[str, object],
    past: dict[str, object],
    message: str,
) -> None:
    status, err = check_config(tmp_path, inside, capsys)
    if inside.get("sequencer.gripper_kpa", 19.0) != 19.0:
        # the configuration is within its rules; the shipped force calibration, made at 19 kPa,
        # is not for it, and check-config opens it (issue 15): that one line and nothing else
        assert status == 2 and err.count("\n") == 1 and "made at 19.0 kPa" in err, err
    else:
        assert (status, err) == (0, "")
    assert check_config(tmp_path, past, capsys) == (2, message + "\n")
