"""The command line's error mapping: each SwabdError is one line and its exit status; anything
else is a bug and surfaces as one (traceback, exit 1)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from swabd.app import cli
from swabd.calibration.grip import NotCentredError
from swabd.calibration.reference import CaptureError
from swabd.core.config import ConfigError as FromConfig
from swabd.core.errors import (
    ConfigError,
    DataError,
    DeviceError,
    LogError,
    StartupError,
    SwabdError,
    exit_status,
)
from swabd.sensing.position.landmarks import ProviderUnavailableError

from .conftest import ROOT


def _raising(error: BaseException):
    def load(*_args: object, **_kwargs: object) -> None:
        raise error

    return load


@pytest.mark.parametrize(
    ("error", "status"),
    [
        (ConfigError("config.toml: avf.mass_kg = -1.0: must be >= 0.001"), 2),
        (DataError("calibration/force.json: invalid force calibration: not a JSON object"), 2),
        (LogError("run.mcap: not an MCAP file"), 2),
        (DeviceError("camera: no frame within 5.0 s (silent)"), 1),
        (CaptureError("sensor vacuum not settled (last -1.2 kPa)"), 1),  # a DeviceError
        (ProviderUnavailableError("dlib provider: dlib is not installed"), 2),  # a DataError
    ],
)
def test_each_error_is_one_line_and_its_exit_status(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], error, status: int
) -> None:
    monkeypatch.setattr(cli, "load", _raising(error))
    assert cli.main(["check-config", "--config", "any.toml"]) == status
    out, err = capsys.readouterr()
    assert out == "" and err == f"swabd: {error}\n"


def test_a_startup_error_is_one_line_per_device_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`swabd run`'s failed devices at start (issue 12 item 3): each its own `swabd:` line."""
    lines = [
        "camera.source = '/dev/video9': cannot open: No such file or directory",
        "pumps.port = '/dev/ttyACM9': cannot open: Permission denied",
    ]
    monkeypatch.setattr(cli, "load", _raising(StartupError(lines)))
    assert cli.main(["check-config", "--config", "any.toml"]) == 2
    assert isinstance(StartupError(lines), DeviceError)
    out, err = capsys.readouterr()
    assert out == "" and err == "".join(f"swabd: {line}\n" for line in lines)


def test_the_hierarchy_and_its_statuses() -> None:
    for kind in (ConfigError, DataError, DeviceError, LogError):
        assert issubclass(kind, SwabdError)
    # they were ValueErrors before the hierarchy: callers catching those keep working
    for kind in (ConfigError, DataError, LogError):
        assert issubclass(kind, ValueError)
    assert issubclass(NotCentredError, DeviceError) and issubclass(CaptureError, DeviceError)
    assert exit_status(SwabdError("x")) == 1
    assert FromConfig is ConfigError  # still importable where it was defined


@pytest.mark.parametrize("error", [ValueError("a bug"), RuntimeError("a bug"), KeyError("bug")])
def test_any_other_exception_is_not_taken_for_bad_input(
    monkeypatch: pytest.MonkeyPatch, error: BaseException
) -> None:
    monkeypatch.setattr(cli, "load", _raising(error))
    with pytest.raises(type(error)):
        cli.main(["check-config", "--config", "any.toml"])


def test_a_bug_surfaces_with_its_traceback_and_exit_1() -> None:
    """Through the entry point, as a user would see it: a plain ValueError (a programming
    error, e.g. a helper given a non-finite value) is not "bad input, exit 2"."""
    program = (
        "import sys\n"
        "import swabd.app.cli as cli\n"
        "def load(*args, **kwargs):\n"
        "    raise ValueError('pump setpoints must be finite: nan, -5.0')\n"
        "cli.load = load\n"
        "sys.exit(cli.main(['check-config']))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", program], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert done.returncode == 1
    assert "Traceback (most recent call last)" in done.stderr
    assert done.stderr.rstrip().endswith("ValueError: pump setpoints must be finite: nan, -5.0")


def test_bad_data_through_the_real_command_is_one_line_exit_2(tmp_path) -> None:
    """A broken force calibration named by the configuration: `swabd sim` says which file."""
    broken = tmp_path / "force.json"
    broken.write_text("{not json")
    text = (ROOT / "config.toml").read_text()
    key = 'calibration_file = "calibration/force.json"'
    assert key in text
    config = tmp_path / "config.toml"
    config.write_text(text.replace(key, f'calibration_file = "{broken}"', 1))
    done = subprocess.run(
        [sys.executable, "-m", "swabd", "sim", "--config", str(config), "--episodes", "1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith(f"swabd: {broken}: ") and done.stderr.count("\n") == 1
    assert "Traceback" not in done.stderr
