"""`swabd loopback` (`make loopback`): one full sampling in real time through the real drivers.

Starts ``hal_sim serve`` (the simulated patient and hardware behind the pump pseudo-terminal,
the Piper on slcan over a pseudo-terminal, the MJPEG camera stream and the mouth endpoint),
then ``swabd run --devices`` (the daemon with its real drivers), sends ``start`` over the
control socket, waits for DONE or HOLD, stops the daemon with SIGTERM and the server, and
prints a summary from the daemon's log and the simulator's truth endpoint (evaluation only).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from swabd.config import Config


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not come up (exit {proc.poll()})")
        time.sleep(0.05)


def run_loopback(
    config: Config, seed: int, timeout_s: float, sigterm_in: str = ""
) -> dict[str, object]:
    """One sampling; ``sigterm_in`` names a phase in which the daemon gets SIGTERM instead."""
    from swabd.control import ControlClient
    from swabd.log.tools import info

    python = sys.executable
    with tempfile.TemporaryDirectory(prefix="swabd-loopback-") as tmp:
        work = Path(tmp)
        paths_file, socket = work / "paths.json", work / "control.sock"
        log_dir = Path(config.daemon.log_dir) / "loopback"
        serve = subprocess.Popen(
            [
                python,
                "-m",
                "hal_sim",
                "serve",
                "--config",
                str(config.path),
                "--seed",
                str(seed),
                "--paths-file",
                str(paths_file),
            ],
            stdout=subprocess.DEVNULL,
        )
        daemon = None
        try:
            _wait_for(paths_file, serve, 30.0, "hal_sim serve")
            paths = json.loads(paths_file.read_text())
            daemon = subprocess.Popen(
                [
                    python,
                    "-m",
                    "swabd.cli",
                    "run",
                    "--config",
                    str(config.path),
                    "--devices",
                    str(paths_file),
                    "--control-socket",
                    str(socket),
                    "--log-dir",
                    str(log_dir),
                ],
                stdout=subprocess.PIPE,
                text=True,
            )
            _wait_for(socket, daemon, 30.0, "swabd run")
            client = ControlClient(str(socket), 2.0)
            reply = client.request("start")
            if not reply.get("ok"):
                raise RuntimeError(f"start refused: {reply.get('error')}")
            started = time.monotonic()
            status: dict = {}
            while time.monotonic() - started < timeout_s:
                status = client.request("status")
                if status.get("phase") in ("done", "hold") or status.get("phase") == sigterm_in:
                    break
                time.sleep(0.2)
            daemon.send_signal(signal.SIGTERM)
            out, _ = daemon.communicate(timeout=30)
            daemon_exit = daemon.returncode
            truth = json.loads(urllib.request.urlopen(paths["truth_url"], timeout=5).read())
        finally:
            for proc in (daemon, serve):
                if proc is not None and proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
                    try:
                        proc.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        proc.kill()
        log_line = next((line for line in out.splitlines() if "log " in line), "")
        log_path = log_line.split("log ", 1)[1].strip() if log_line else ""
        log_info, _ = info(log_path) if log_path else ({}, None)
    phases = {p["phase"]: p for p in log_info.get("phases", [])}
    duration = None
    if "approach" in phases and "done" in phases:
        duration = round(phases["done"]["start_s"] - phases["approach"]["start_s"], 3)
    return {
        "final_phase": log_info.get("final_phase"),
        "log_status": log_info.get("status"),
        "tip_depth_m": _tip_depth(truth),
        "phase": status.get("phase"),
        "fault": status.get("fault", ""),
        "success": status.get("phase") == "done" and not status.get("fault"),
        "daemon_exit": daemon_exit,
        "duration_s": duration,
        "peak_force_n": round(float(truth.get("max_contact_force_n", 0.0)), 4),
        "surfaces_touched": truth.get("surfaces_touched", []),
        "estimated_peak_force_n": log_info.get("peak_force_n"),
        "max_deadline_misses": log_info.get("max_deadline_misses"),
        "dropped_records": log_info.get("dropped_records"),
        "log": log_path,
    }


def _tip_depth(truth: dict) -> float | None:
    """How far the true tip is beyond the lips along the true insertion axis (< 0: outside)."""
    mouth = truth.get("mouth_true")
    tip = truth.get("tip_position_world_m")
    if not mouth or not tip:
        return None
    offset = [t - p for t, p in zip(tip, mouth["point_m"], strict=True)]
    return round(sum(o * a for o, a in zip(offset, mouth["axis"], strict=True)), 4)


def run_cli(config: Config, seed: int, timeout_s: float, as_json: bool) -> int:
    result = run_loopback(config, seed, timeout_s)
    if as_json:
        print(json.dumps(result))
    else:
        print(f"loopback sampling  {'ok' if result['success'] else 'FAIL'} ({result['phase']})")
        for key in (
            "fault",
            "duration_s",
            "peak_force_n",
            "surfaces_touched",
            "estimated_peak_force_n",
            "max_deadline_misses",
            "dropped_records",
            "daemon_exit",
            "log",
        ):
            print(f"{key:<22} {result[key]}")
    return 0 if result["success"] and result["daemon_exit"] == 0 else 1
