"""`swabd check-config` opens every file the configuration names and looks at every device
(issue 15, item 1): each problem is one line naming its key, all of them at once."""

from __future__ import annotations

import shutil
import socket
from pathlib import Path

import pytest

from drivers.locator_http import HttpMouthLocator
from drivers.locator_unix import UnixMouthLocator
from swabd.app.cli import main
from swabd.app.devices import NoLocator, make_locator, where
from swabd.app.registry import load
from swabd.app.robot_config import write_robot_config
from swabd.core.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _config(tmp_path: Path, **values: str) -> Path:
    """config.toml with ``values`` (dotted keys), the calibration files copied beside it."""
    shutil.copytree(ROOT / "calibration", tmp_path / "calibration", dirs_exist_ok=True)
    path = tmp_path / "config.toml"
    write_robot_config(ROOT / "config.toml", path, values)
    return path


def _devices(tmp_path: Path) -> dict[str, str]:
    """Devices this machine has: a video file, a read/write file as the serial port, the
    loopback interface as the CAN channel, a locator URL."""
    video = tmp_path / "camera.avi"
    video.write_bytes(b"not opened by check-config")
    port = tmp_path / "ttyACM0"
    port.write_bytes(b"")
    return {
        "camera.source": str(video),
        "pumps.port": str(port),
        "arm.channel": "lo",
        "daemon.locator_url": "http://127.0.0.1:9/mouth",
    }


def _run(path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str, str]:
    capsys.readouterr()
    status = main(["check-config", "--config", str(path), *extra])
    out, err = capsys.readouterr()
    return status, out, err.replace(f"swabd: {path}: ", "")


def test_a_complete_installation_is_ok(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _config(tmp_path, **_devices(tmp_path))
    status, out, err = _run(path, capsys)
    assert (status, err) == (0, "")
    assert "3 files" in out and str(tmp_path / "calibration" / "force.json") in out
    assert "camera, pumps, arm, locator" in out


def test_each_missing_or_bad_file_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _config(tmp_path, **_devices(tmp_path))
    (tmp_path / "calibration" / "force.json").write_text("[1, 2]")
    (tmp_path / "calibration" / "grip.json").unlink()
    status, _, err = _run(path, capsys)
    lines = err.splitlines()
    assert status == 2 and len(lines) == 2, err
    assert lines[0].startswith("force.calibration_file: ") and "force.json" in lines[0]
    assert lines[1].startswith("calibration.grip_file: ") and "grip.json" in lines[1]


def test_the_fcn_model_is_opened(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    model = tmp_path / "model.onnx"
    model.write_bytes(b"not a model")
    values = {"tactile.extractor": "fcn", "tactile.fcn_model_file": str(model)}
    path = _config(tmp_path, **_devices(tmp_path), **values)
    status, _, err = _run(path, capsys)
    assert status == 2 and err.count("\n") == 1 and "fcn_model_file" in err, err


def test_each_device_problem_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The shipped configuration on a machine without the robot's devices."""
    path = _config(tmp_path)
    status, _, err = _run(path, capsys)
    lines = err.splitlines()
    assert status == 2 and len(lines) == 4, err
    assert lines[0].startswith("camera.source: camera device '/dev/v4l/by-id/")
    assert lines[1].startswith("pumps.port is empty")
    assert lines[2].startswith("arm.channel = 'can0' (socketcan): no such network interface")
    assert lines[3] == (
        "daemon.locator_socket and daemon.locator_url are empty: LOCATE can never find the mouth"
    )
    assert _run(path, capsys, "--skip-devices")[:2] == (
        0,
        f"{path}: ok (3 files: "
        + ", ".join(str(tmp_path / "calibration" / n) for n in ("force.json", "reference.npz"))
        + f", {tmp_path / 'calibration' / 'grip.json'}; devices not checked)\n",
    )


def test_a_device_without_permission_is_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    devices = _devices(tmp_path)
    path = _config(tmp_path, **devices)
    monkeypatch.setattr("os.access", lambda p, mode: p != devices["pumps.port"])
    status, _, err = _run(path, capsys)
    assert status == 2 and err.count("\n") == 1
    assert err.startswith(f"pumps.port: serial port {devices['pumps.port']!r}: no read/write")


def test_the_locator_socket_must_be_there(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    devices = _devices(tmp_path)
    devices["daemon.locator_url"] = ""
    devices["daemon.locator_socket"] = str(tmp_path / "locator.sock")
    path = _config(tmp_path, **devices)
    status, _, err = _run(path, capsys)
    assert status == 2
    assert err.strip() == (
        f"daemon.locator_socket = '{tmp_path / 'locator.sock'}': no such socket "
        "(the locator process makes it: systemctl start swabd-locator)"
    )
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(tmp_path / "locator.sock"))
    try:
        assert _run(path, capsys)[:3:2] == (0, "")
    finally:
        listener.close()


def test_a_url_and_a_socket_together_are_refused(tmp_path: Path) -> None:

    path = tmp_path / "config.toml"
    text = (ROOT / "config.toml").read_text()
    text = text.replace('locator_url = ""', 'locator_url = "http://127.0.0.1:9/mouth"', 1)
    text = text.replace('locator_socket = ""', 'locator_socket = "/run/x.sock"', 1)
    path.write_text(text)
    with pytest.raises(ConfigError, match="locator_url and locator_socket are both set"):
        load(path)


def test_the_locator_the_daemon_builds() -> None:

    config = load(ROOT / "config.toml")
    none = make_locator(config, {})
    assert isinstance(none, NoLocator)
    with none:
        assert none.link_fault() == (
            "locator: none configured (daemon.locator_socket and daemon.locator_url are empty)"
        )
    robot = config.replace("daemon", locator_socket="/run/swabd-locator/locator.sock")
    assert isinstance(make_locator(robot, {}), UnixMouthLocator)
    assert (
        where(robot, {})["locator"] == "daemon.locator_socket = '/run/swabd-locator/locator.sock'"
    )
    # a sim-serve paths file's URL replaces the configured socket, as its devices do
    served = make_locator(robot, {"locator_url": "http://127.0.0.1:9/mouth"})
    assert isinstance(served, HttpMouthLocator)
