"""`swabd run` start-up with devices that are missing (issue 12 item 3), through the real
command: every device that cannot be opened is one line naming its config key and the OS
error, all of them at once; the threads already started are stopped; exit 2; no traceback,
no ``terminate called``; promptly (well inside ``[daemon] startup_timeout_s`` + the camera's
join: nothing waits for a device that did not open)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from hal_sim.camera_source import write_tactile_video
from swabd.app.registry import load

ROOT = Path(__file__).resolve().parents[1]
MISSING_TTY = "/dev/swabd-test-missing-tty"
MISSING_CAMERA = "/dev/v4l/by-id/usb-swabd-test-missing-video-index0"
PROMPT_S = 4.0  # far below startup_timeout_s (5 s) plus the camera thread's join (5 s)


def _config(tmp_path: Path, arm_driver: str = "piper") -> Path:
    """config.toml with the state and logs in tmp_path, the repository's calibration files."""
    text = (ROOT / "config.toml").read_text()
    for old, new in (
        ('log_dir = "logs"', f'log_dir = "{tmp_path / "logs"}"'),
        ('state_file = "swabd.state"', f'state_file = "{tmp_path / "swabd.state"}"'),
        ('driver = "piper"', f'driver = "{arm_driver}"'),
    ):
        assert old in text
        text = text.replace(old, new, 1)
    text = text.replace('= "calibration/', f'= "{ROOT}/calibration/')  # relative to the file
    path = tmp_path / "config.toml"
    path.write_text(text)
    return path


def _run(tmp_path: Path, paths: dict[str, str], arm_driver: str = "piper"):
    devices = tmp_path / "devices.json"
    devices.write_text(json.dumps(paths))
    command = [sys.executable, "-m", "swabd", "run", "--config", str(_config(tmp_path, arm_driver))]
    started = time.monotonic()
    done = subprocess.run(
        [*command, "--devices", str(devices)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
        timeout=60,
    )
    return done, time.monotonic() - started


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    config = load(ROOT / "config.toml")
    path = tmp_path_factory.mktemp("startup") / "tactile.avi"
    write_tactile_video(path, config.sim.renderer, 1.0, 30.0, np.random.default_rng(3))
    return path


def _assert_clean_failure(done: subprocess.CompletedProcess, seconds: float) -> list[str]:
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    assert "terminate called" not in done.stderr
    assert seconds < PROMPT_S, seconds
    return done.stderr.splitlines()


CAMERA_LINE = f"swabd: camera.source = '{MISSING_CAMERA}': cannot open: No such file or directory"
PUMPS_LINE = f"swabd: pumps.port = '{MISSING_TTY}': cannot open: No such file or "
ARM_LINE = "swabd: arm.channel = 'swabdtest9' (socketcan): cannot open: "


@pytest.fixture
def tty() -> Iterator[str]:
    """A serial port that opens (a pseudo-terminal) and on which no pump MCU answers."""
    master, slave = os.openpty()
    yield os.ttyname(slave)
    os.close(slave)
    os.close(master)


@pytest.mark.parametrize(
    ("camera", "pumps", "arm", "expected"),
    [
        ("missing", "tty", "sim", [CAMERA_LINE]),
        ("video", "missing", "sim", [PUMPS_LINE]),
        ("video", "tty", "missing", [ARM_LINE]),
        ("missing", "missing", "missing", [CAMERA_LINE, PUMPS_LINE, ARM_LINE]),
    ],
)
def test_each_missing_device_is_one_line_naming_its_key_exit_2(
    tmp_path: Path, video: Path, tty: str, camera: str, pumps: str, arm: str, expected: list[str]
) -> None:
    paths = {
        "camera_source": MISSING_CAMERA if camera == "missing" else str(video),
        "pumps_port": MISSING_TTY if pumps == "missing" else tty,
    }
    if arm == "missing":
        paths["arm_interface"], paths["arm_channel"] = "socketcan", "swabdtest9"
    done, seconds = _run(tmp_path, paths, arm_driver="sim" if arm == "sim" else "piper")
    lines = _assert_clean_failure(done, seconds)
    assert len(lines) == len(expected), done.stderr
    for line, start in zip(lines, expected, strict=True):
        assert line.startswith(start), (line, start)


def test_camera_open_then_pumps_fail_stops_the_camera_thread(tmp_path: Path, video: Path) -> None:
    """The camera opens (its capture thread runs), the pumps cannot: one line, the camera is
    closed (its thread joined) before the process exits: no ``terminate called``."""
    paths = {"camera_source": str(video), "pumps_port": MISSING_TTY}
    done, seconds = _run(tmp_path, paths, arm_driver="sim")
    lines = _assert_clean_failure(done, seconds)
    assert len(lines) == 1 and lines[0].startswith(PUMPS_LINE), done.stderr
    assert "closing the" not in done.stderr


def test_a_device_that_opens_but_stays_silent_is_one_line_naming_its_key_exit_2(
    tmp_path: Path, video: Path, tty: str
) -> None:
    """Every device opens, the pump MCU never answers on its port: after startup_timeout_s
    (5 s; the devices are waited for together) one line names the port, exit 2."""
    done, seconds = _run(tmp_path, {"camera_source": str(video), "pumps_port": tty}, "sim")
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and "terminate called" not in done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"swabd: pumps.port = {tty!r}: no pump telemetry since"), lines
    assert seconds < 5.0 + PROMPT_S, seconds
