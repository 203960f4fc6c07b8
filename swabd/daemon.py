"""`swabd run`: the daemon. Real drivers, the real-time loop, the log, the operator.

Start-up (nothing moves): build the drivers named in config (``[camera]``, ``[pumps]``,
``[arm]``, the mouth locator), wait for each to deliver fresh data, recover unfinished logs,
check the disk budget, prepare the process (gc freeze, SCHED_FIFO/mlockall where permitted,
one status line), open the log, tell systemd READY=1. Then the 125 Hz loop runs the same
:class:`swabd.cycle.Cycle` as the simulation, and waits for operator commands (start, abort,
reset, status) from the control socket; a restart never resumes motion by itself.

Every cycle: operator commands are polled without blocking; the systemd watchdog is pinged
only while the cycle is healthy (no consecutive deadline misses, fresh inputs); STATUS= follows
the phase. SIGTERM during a sampling aborts it (SAFE_RETRACT), the loop runs until the arm
holds outside the mouth, then the log is finished, STOPPING=1, exit 0.

``--devices FILE`` takes the device paths from a ``hal_sim serve`` paths file (loopback).
"""

from __future__ import annotations

import gc
import json
import math
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swabd.config import Config, ConfigError, param
from swabd.control import CommandQueue, ControlError, ControlServer
from swabd.cycle import Cycle
from swabd.loop import RealTimeLoop, prepare_process
from swabd.notify import Notifier
from swabd.sequencer import Phase

RESTING = (Phase.IDLE, Phase.DONE, Phase.HOLD)  # phases in which nothing moves


@dataclass(frozen=True)
class DaemonSettings:
    """[daemon]"""

    log_dir: str = param("directory of the MCAP logs (recovered at start-up)")
    locator_url: str = param("mouth detection endpoint (empty: none configured)")
    startup_timeout_s: float = param("each device must deliver data within this", min=0.1)
    stop_timeout_s: float = param("SIGTERM: longest safe retract before giving up", min=0.1)


class Daemon:
    def __init__(self, config: Config, devices: dict[str, str] | None = None) -> None:
        self.config = config
        self.devices = devices or {}
        self.commands = CommandQueue(config.control, status=self._status)
        self.stop_requested = False
        self.notifier = Notifier.from_env(unset_environment=True)
        self._phase: Phase | None = None
        self._stop_since = math.nan
        self._latest_status: dict[str, Any] = {"ok": True, "phase": "starting", "fault": ""}

    def _status(self) -> dict[str, Any]:
        """`ctl status`, answered from the control thread: a whole dict the loop replaces."""
        return dict(self._latest_status)

    # -- start-up -------------------------------------------------------------------------
    def build(self) -> None:
        from drivers.camera import OpenCvCamera
        from drivers.piper import PiperArm
        from drivers.pumps import SerialPumps
        from drivers.sim_arm import SimulatedArm
        from swabd.simulate import calibration_file, load_calibration

        c, d = self.config, self.devices
        camera_settings = c.camera
        if "camera_source" in d:
            camera_settings = _replace(camera_settings, source=d["camera_source"])
        arm_settings = c.arm
        if "arm_channel" in d:
            arm_settings = _replace(
                arm_settings, interface=d["arm_interface"], channel=d["arm_channel"]
            )
        self.camera = OpenCvCamera(camera_settings)
        self.pumps = SerialPumps(c.pumps, port=d.get("pumps_port", c.pumps.port))
        self.arm = (
            SimulatedArm(c.sim.arm) if arm_settings.driver == "sim" else PiperArm(arm_settings)
        )
        self.locator = _locator(d.get("locator_url", c.daemon.locator_url))
        self.calibration = load_calibration(c)
        self.calibration_path = calibration_file(c)
        self.cycle = Cycle(
            c,
            self.camera,
            self.arm,
            self.pumps,
            self.locator,
            self.calibration,
            self.camera.negotiated(),
        )

    def check_devices(self) -> str:
        """'' when every device delivered fresh data in time, else a one-line reason."""
        timeout = self.config.daemon.startup_timeout_s
        reason = self.pumps.wait_ready(timeout)
        if reason:
            return f"pumps: {reason}"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.arm.state() is not None and self.camera.latest() is not None:
                return ""
            time.sleep(0.02)
        if self.arm.state() is None:
            return f"arm: no feedback within {timeout} s ({self.arm.link_fault() or 'silent'})"
        return f"camera: no frame within {timeout} s ({self.camera.fault() or 'silent'})"

    def open_log(self) -> None:
        from swabd.log.cycle_logger import CycleLogger
        from swabd.log.writer import LogWriter, check_disk_budget, default_metadata
        from swabd.simulate import recover_unfinished

        log_dir = Path(self.config.daemon.log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        recover_unfinished(log_dir)
        path = log_dir / time.strftime("swabd-%Y%m%d-%H%M%S.mcap", time.gmtime())
        refusal = check_disk_budget(path, self.config.log)
        if refusal:
            raise RuntimeError(refusal)
        metadata = default_metadata(
            config_path=self.config.path,
            calibration_path=self.calibration_path,
            session={"command": "swabd run", "devices": json.dumps(self.devices)},
        )
        self.writer = LogWriter(path, self.config.log, metadata)
        self.writer.start()
        limits = (self.config.safety.soft_force_limit_n, self.config.safety.hard_force_limit_n)
        # log_time = Unix epoch; the cycle clock is monotonic: one offset taken at start
        offset_ns = time.time_ns() - round(time.monotonic() * 1e9)
        self.logger = CycleLogger(self.writer, offset_ns, limits)
        self.log_path = path

    # -- the loop -------------------------------------------------------------------------
    def body(self, time_s: float, dt_s: float) -> bool:
        cycle = self.cycle
        self._serve_operator(time_s)
        if self.stop_requested and cycle.sequencer.phase not in RESTING:
            cycle.abort("SIGTERM")
            if math.isnan(self._stop_since):
                self._stop_since = time_s
            elif time_s - self._stop_since > self.config.daemon.stop_timeout_s:
                print("swabd: safe retract did not finish in time: stopping here", file=sys.stderr)
                self.arm.stop()
                return False
        cycle.deadline_misses = self.loop.stats.consecutive_misses
        record = cycle.step(time_s)
        self.logger.record(record)
        phase = record.decision.phase
        if phase is not self._phase:
            self._phase = phase
            fault = f": {record.fault}" if record.fault else ""
            self.notifier.status(f"phase {phase.value}{fault}")
            self._latest_status = {"ok": True, "phase": phase.value, "fault": record.fault}
        if self.loop.stats.consecutive_misses == 0 and not _stale(record):
            self.notifier.watchdog_tick(time_s)  # only while the cycle is healthy
        # keep running until a requested stop finds the arm holding outside the mouth
        return not (self.stop_requested and cycle.sequencer.phase in RESTING)

    def _serve_operator(self, time_s: float) -> None:
        request = self.commands.poll()  # never blocks
        if request is not None:
            request.reply(self.command(request.cmd, request.reason, time_s))

    def command(self, cmd: str, reason: str, time_s: float) -> dict[str, Any]:
        seq = self.cycle.sequencer
        if cmd == "status":
            return {"ok": True, "phase": seq.phase.value, "fault": seq.fault_reason}
        if cmd == "start":
            refusal = self._link_faults()
            if refusal:
                return {"ok": False, "error": f"cannot start: {refusal}"}
            refusal = self.cycle.start(time_s)
            return {"ok": not refusal, "error": refusal} if refusal else {"ok": True}
        if cmd == "abort":
            self.cycle.abort(reason)
            return {"ok": True, "phase": seq.phase.value}
        if cmd == "reset":
            self.pumps.reset_fault()  # a latched pump-firmware fault is part of the reset
            ok = self.cycle.reset()
            return (
                {"ok": ok} if ok else {"ok": False, "error": f"cannot reset in {seq.phase.value}"}
            )
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def _link_faults(self) -> str:
        """A device link's own fault ('' when all are healthy): checked before motion starts."""
        for name, fault in (
            ("pumps", self.pumps.link_fault()),
            ("arm", self.arm.link_fault()),
            ("camera", self.camera.fault()),
        ):
            if fault:
                return f"{name}: {fault}"
        return ""

    def run(self) -> int:
        # the one-off heavy work first (collection, freeze, memory lock): done later, it would
        # starve the device threads (the pump firmware vents when its heartbeat stops)
        status = prepare_process(self.config.loop)
        print(status.line(), flush=True)
        self.build()
        reason = self.check_devices()
        if reason:
            print(f"swabd: {reason}", file=sys.stderr)
            return 1
        if self.config.loop.require_realtime and not status.realtime:
            print("swabd: real-time scheduling required by [loop] but not granted", file=sys.stderr)
            return 1
        self.open_log()
        try:
            server = ControlServer(self.config.control, self.commands.submit)
            server.start()
        except ControlError as exc:
            print(f"swabd: {exc}", file=sys.stderr)
            self.writer.finish()
            return 2
        signal.signal(signal.SIGTERM, self._on_sigterm)
        signal.signal(signal.SIGINT, self._on_sigterm)
        self.loop = RealTimeLoop(self.config.cycle.period_s, self.config.loop)
        self._latest_status = {"ok": True, "phase": "prepare", "fault": ""}
        # the bare-film reference is captured now (sensor vacuum on, gripper off, nothing
        # moves), so a start only checks it; a start during this preparation continues it
        self.cycle.standby()
        self.notifier.ready(f"preparing the sensor; log {self.log_path}")
        print(f"ready; log {self.log_path}", flush=True)
        try:
            self.loop.run(self.body)
        finally:
            self.notifier.stopping("stopping")
            server.close()
            self.writer.finish()
            for device in (self.arm, self.pumps, self.camera):
                device.close()
            # undo gc.freeze()/disable() so extension objects are freed before shutdown
            gc.unfreeze()
            gc.enable()
            del self.cycle
            gc.collect()
        return 0

    def _on_sigterm(self, signum: int, frame: object) -> None:
        self.stop_requested = True


def _stale(record) -> bool:
    fault = record.fault
    return bool(fault) and ("stale" in fault or "deadline" in fault)


def _replace(settings: Any, **changes: Any) -> Any:
    import dataclasses

    return dataclasses.replace(settings, **changes)


def _locator(url: str):
    if not url:
        return _NoLocator()
    from drivers.locator_http import HttpMouthLocator

    return HttpMouthLocator(url)


class _NoLocator:
    def locate(self, time_s: float):
        return None


def run_cli(config: Config, devices_file: str | None) -> int:
    devices = None
    if devices_file:
        try:
            devices = json.loads(Path(devices_file).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{devices_file}: cannot read device paths: {exc}") from None
    return Daemon(config, devices).run()
