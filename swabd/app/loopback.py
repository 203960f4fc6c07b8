"""`swabd loopback` (`make loopback`): one full sampling in real time through the real drivers.

Starts ``swabd sim-serve`` (the simulated patient and hardware behind the pump pseudo-terminal,
the Piper on slcan over a pseudo-terminal, the MJPEG camera stream and the mouth endpoint),
then ``swabd run --devices`` (the daemon with its real drivers, in its own working directory
so its relative ``[daemon] state_file`` is the run's own), waits for the start-up preparation
(IDLE), sends ``start`` over the control socket, waits for DONE or HOLD, stops the daemon with
SIGTERM and the server, and prints the same summary as ``swabd sim``.

The summary is computed the way :meth:`swabd.evaluation.simulate.Episode.run` computes
it, with the same :class:`swabd.evaluation.simulate.EpisodeScore`, from two sources joined
on CLOCK_MONOTONIC (system-wide): the daemon's MCAP log (each cycle record's ``time_s`` is
its deadline on the monotonic clock) and the ground-truth trace ``swabd sim-serve`` records
(``GET /trace``: world chunks and rendered frames; evaluation only, the daemon never reads
it). docs/daemon.md ("The loopback summary") says how each field is measured and which cannot be.

The waits here (start-up, HTTP, process exits) are limits of the test harness, not
configuration: config.toml configures the daemon and the simulator under test.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hal_sim.serve import decode_table
from swabd.app.ctl import ControlClient, ControlError
from swabd.app.cycle_fields import FIELD_INDEX, FIELDS
from swabd.app.registry import Config
from swabd.app.stalls import STALL_WINDOW_S, fault_after_stall, stale_limits
from swabd.control.sequencer import Phase
from swabd.core.faults import FaultCode, code_of, stops_at_once
from swabd.evaluation.simulate import EpisodeResult, EpisodeScore, human_summary, summarise
from swabd.log.info import info
from swabd.log.reader import LogReader, payload_object
from swabd.log.topics import TOPIC_CYCLE

RESTING = ("done", "hold")
_I = FIELD_INDEX


class LoopbackError(RuntimeError):
    """A loopback run could not be carried out (one line)."""


# -- processes ------------------------------------------------------------------------------


@dataclass
class ServeProcess:
    """A ``swabd sim-serve`` subprocess and the device paths it wrote."""

    proc: subprocess.Popen
    paths: dict[str, Any]
    paths_file: Path


@dataclass
class DaemonProcess:
    """A ``swabd run`` subprocess; stdout and stderr go to files in its working directory
    (a pipe nobody reads could fill up and block the daemon)."""

    proc: subprocess.Popen
    socket: Path
    cwd: Path
    stdout_path: Path
    stderr_path: Path

    def log_path(self) -> str:
        """The log the daemon opened (its ``ready; log PATH`` line), '' before that."""
        with contextlib.suppress(OSError):
            for line in self.stdout_path.read_text().splitlines():
                if line.startswith("ready; log "):
                    return line.split("ready; log ", 1)[1].strip()
        return ""

    def stderr_lines(self) -> list[str]:
        with contextlib.suppress(OSError):
            return [line for line in self.stderr_path.read_text().splitlines() if line.strip()]
        return []


def start_serve(
    config: Config, seed: int, work: Path, timeout_s: float = 30.0, pumps: str = "emulator"
) -> ServeProcess:
    """``swabd sim-serve`` for patient ``seed``; ``pumps``: its pump backend (``--pumps``)."""
    paths_file = work / "paths.json"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swabd",
            "sim-serve",
            "--config",
            str(config.path.resolve()),
            "--seed",
            str(seed),
            "--paths-file",
            str(paths_file),
            "--pumps",
            pumps,
        ],
        stdout=subprocess.DEVNULL,
    )
    try:
        _wait_for(paths_file, proc, timeout_s, "swabd sim-serve")
        paths = json.loads(paths_file.read_text())
    except BaseException:
        stop_process(proc)
        raise
    return ServeProcess(proc, paths, paths_file)


def start_daemon(
    config: Config,
    paths_file: Path,
    socket: Path,
    log_dir: Path,
    cwd: Path,
    timeout_s: float = 30.0,
    env: Mapping[str, str] | None = None,
    extra_args: Sequence[str] = (),
) -> DaemonProcess:
    """``swabd run`` against ``swabd sim-serve``'s devices, in working directory ``cwd`` (where
    a relative ``[daemon] state_file`` lives), with ``env`` added to this process's environment
    (a test's ``NOTIFY_SOCKET``) and ``extra_args`` on its command line (``--live-socket``);
    returns once its control socket exists."""
    cwd.mkdir(parents=True, exist_ok=True)
    out, err = cwd / "daemon.out", cwd / "daemon.err"
    with out.open("w") as stdout, err.open("w") as stderr:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "swabd.app.cli",
                "run",
                "--config",
                str(config.path.resolve()),
                "--devices",
                str(paths_file.resolve()),
                "--control-socket",
                str(socket.resolve()),
                "--log-dir",
                str(log_dir.resolve()),
                *extra_args,
            ],
            stdout=stdout,
            stderr=stderr,
            cwd=cwd,
            env=None if env is None else {**os.environ, **env},
        )
    daemon = DaemonProcess(proc, socket, cwd, out, err)
    try:
        _wait_for(socket, proc, timeout_s, "swabd run", daemon.stderr_lines)
    except BaseException:
        stop_process(proc)
        raise
    return daemon


def _wait_for(path: Path, proc: subprocess.Popen, timeout_s: float, what: str, why=None) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            last = (why() or [""])[-1] if why is not None else ""
            raise LoopbackError(
                f"{what} did not come up (exit {proc.poll()})" + (f": {last}" if last else "")
            )
        time.sleep(0.05)


def stop_process(proc: subprocess.Popen | None, timeout_s: float = 30.0) -> int | None:
    """SIGTERM, wait, SIGKILL if it does not end; the exit status (None if never started)."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


class Operator:
    """``swabd ctl`` over the daemon's socket; every failure is a :class:`LoopbackError`."""

    def __init__(self, socket: Path, timeout_s: float = 5.0) -> None:
        self._client = ControlClient(str(socket), timeout_s)

    def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        try:
            return self._client.request(cmd, **args)
        except ControlError as exc:
            raise LoopbackError(str(exc)) from None

    def wait_phase(
        self, phases: Iterable[str], timeout_s: float, poll_s: float = 0.1
    ) -> dict[str, Any]:
        """Poll ``status`` until its phase is one of ``phases`` (and no stop in the mouth may
        still resume its retract); the last status either way."""
        wanted = set(phases)
        deadline = time.monotonic() + timeout_s
        status = self.request("status")
        while (
            status.get("phase") not in wanted or status.get("resume_pending")
        ) and time.monotonic() < deadline:
            time.sleep(poll_s)
            status = self.request("status")
        return status


def get_json(url: str, timeout_s: float = 10.0) -> Any:
    with urllib.request.urlopen(url, timeout=timeout_s) as reply:
        return json.loads(reply.read())


def post_json(url: str, body: dict[str, Any], timeout_s: float = 10.0) -> dict[str, Any]:
    """POST a JSON object; an HTTP error's JSON reply is returned as well (``ok`` false)."""
    request = urllib.request.Request(
        url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}
    )
    try:
        with urllib.request.urlopen(request, timeout=timeout_s) as reply:
            return json.loads(reply.read())
    except urllib.error.HTTPError as exc:
        try:
            return json.loads(exc.read())
        except ValueError:
            return {"ok": False, "error": f"HTTP {exc.code}"}


# -- ground truth ---------------------------------------------------------------------------


@dataclass
class Trace:
    """``swabd sim-serve``'s ``/trace`` of one episode, on CLOCK_MONOTONIC."""

    state_s: np.ndarray  # the instant each world state is for (t0 + world time / rtf)
    world_s: np.ndarray
    wall_s: np.ndarray  # when the world thread computed it
    force_n: np.ndarray
    force_tool_n: np.ndarray  # (n, 3)
    frame_served_s: np.ndarray  # each rendered capture, right after rendering
    frame_xy_px: np.ndarray  # (m, 2): the rendered blob centre, NaN for a bare film
    frame_period_s: float
    #: the arm emulator's feedback ticks that ran late (its thread stalled): when, how late
    arm_late_at_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    arm_late_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def from_json(cls, trace: dict[str, Any], fps: float) -> Trace:
        try:
            force, frames = decode_table(trace["force"]), decode_table(trace["frames"])
            arm_late = decode_table(trace["arm_late"])
            t0, rtf = float(trace["t0_monotonic_s"]), float(trace["real_time_factor"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"trace: malformed ({exc})") from None
        return cls(
            state_s=t0 + force["world_time_s"] / rtf,
            world_s=force["world_time_s"],
            wall_s=force["wall_monotonic_s"],
            force_n=force["force_n"],
            force_tool_n=np.column_stack((force["fx_n"], force["fy_n"], force["fz_n"])),
            frame_served_s=frames["served_monotonic_s"],
            frame_xy_px=np.column_stack((frames["x_px"], frames["y_px"])),
            frame_period_s=1.0 / fps,
            arm_late_at_s=arm_late["monotonic_s"],
            arm_late_s=arm_late["late_s"],
        )

    def covers(self, begin_s: float, end_s: float) -> bool:
        t = self.state_s
        return bool(len(t) >= 2 and t[0] <= begin_s and end_s <= t[-1])

    def force_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True force magnitude and tool-frame vector at ``t_s`` (linear between world
        chunks; NaN outside the trace)."""
        t, nan = self.state_s, math.nan
        magnitude = np.interp(t_s, t, self.force_n, left=nan, right=nan)
        vector = np.column_stack(
            [np.interp(t_s, t, self.force_tool_n[:, i], left=nan, right=nan) for i in range(3)]
        )
        return magnitude, vector

    def blob_at(self, capture_s: float) -> np.ndarray | None:
        """The rendered blob centre of the frame the camera driver stamped at ``capture_s``:
        the newest frame served before that stamp, if it left less than one frame period
        before it (else unmatched: None); NaN for a bare film."""
        i = int(np.searchsorted(self.frame_served_s, capture_s, side="right")) - 1
        if i < 0 or capture_s - self.frame_served_s[i] > self.frame_period_s:
            return None
        return self.frame_xy_px[i]

    def realtime_factor(self, begin_s: float, end_s: float) -> float:
        """World seconds per wall second over the chunks computed in [begin, end]."""
        inside = (self.wall_s >= begin_s) & (self.wall_s <= end_s)
        wall, world = self.wall_s[inside], self.world_s[inside]
        if len(wall) < 2 or wall[-1] <= wall[0]:
            return math.nan
        return float((world[-1] - world[0]) / (wall[-1] - wall[0]))

    def max_lag_s(self, begin_s: float, end_s: float) -> float:
        """The simulator's worst stall over [begin, end]: how late the world thread computed
        a state (wall time minus the instant it is for), or the arm emulator ran a feedback
        tick (0: none)."""
        inside = (self.state_s >= begin_s) & (self.state_s <= end_s)
        world_lag = self.wall_s[inside] - self.state_s[inside]
        arm = (self.arm_late_at_s >= begin_s) & (self.arm_late_at_s <= end_s)
        lags = np.concatenate((world_lag, self.arm_late_s[arm]))
        return float(np.max(lags)) if len(lags) else 0.0

    def peak_force_n(self, begin_s: float, end_s: float) -> float:
        """The largest true force of any world chunk in [begin, end] (between cycles too)."""
        inside = (self.state_s >= begin_s) & (self.state_s <= end_s)
        return float(np.max(self.force_n[inside])) if np.any(inside) else math.nan


# -- the daemon's log -----------------------------------------------------------------------


def read_cycles(log_path: str | Path) -> list[tuple[Any, ...]]:
    """The cycle records of a log (finished, recovered or still being written), as tuples
    of :data:`FIELDS` (None where a value is missing)."""
    reader = LogReader(log_path)
    records = []
    for message in reader.messages([TOPIC_CYCLE]):
        rec = payload_object(message)
        if rec is not None and isinstance(rec.get("time_s"), int | float):
            records.append(tuple(rec.get(name) for name in FIELDS))
    return records


def samplings(records: list[tuple[Any, ...]]) -> list[tuple[int, int]]:
    """(first, last) record index of each sampling: from the cycle that left IDLE for the
    task (an accepted start) to the DONE or HOLD it came to rest in, inclusive (or the last
    record when it never got there). A HOLD left again for SAFE_RETRACT (a stop whose cause
    cleared: the retract resumed) is not the end. The start-up preparation (before the first
    IDLE) and a fault while idle (IDLE -> HOLD) are not samplings."""
    phase = _I["phase"]
    found = []
    begin = rest = -1
    for k in range(1, len(records)):
        now, before = records[k][phase], records[k - 1][phase]
        if begin < 0:
            if before == "idle" and now not in ("idle", *RESTING):
                begin, rest = k, -1
        elif now in RESTING:
            rest = k if rest < 0 else rest
        elif now == "safe_retract":
            rest = -1  # the retract resumed: the sampling goes on
        elif rest >= 0:  # left its rest for anything else (a reset): it ended there
            found.append((begin, rest))
            begin = -1
    if begin >= 0:
        found.append((begin, rest if rest >= 0 else len(records) - 1))
    return found


def _final_stop(window: list[tuple[Any, ...]]) -> int | None:
    """The index of the cycle that stopped the arm where it was (a "stop" fault of the fault
    table, or an escalation during SAFE_RETRACT) with no resumed retract after it; None if the
    sampling did not end stopped."""
    code_i, escalation_i, phase = _I["fault_code"], _I["escalation_code"], _I["phase"]
    for k in range(len(window) - 1, -1, -1):  # the last stop
        rec = window[k]
        if rec[escalation_i] or stops_at_once(code_of(rec[code_i] or "")):
            resumed = any(later[phase] == "safe_retract" for later in window[k + 1 :])
            return None if resumed else k
    return None


def stopped_in_place(window: list[tuple[Any, ...]]) -> bool:
    """Did the sampling end with the arm stopped where it was, no retract resumed after it?
    Then the swab may be in the mouth by design."""
    return _final_stop(window) is not None


def resumed_retracts(window: list[tuple[Any, ...]]) -> int:
    """How often a stop's retract resumed (HOLD -> SAFE_RETRACT) in the sampling."""
    phase = _I["phase"]
    return sum(
        1
        for before, now in itertools.pairwise(window)
        if before[phase] == "hold" and now[phase] == "safe_retract"
    )


def stop_in_place(window: list[tuple[Any, ...]], truth: dict[str, Any]) -> dict[str, Any] | None:
    """The cycle that stopped the arm where it was and that no resumed retract followed
    (:func:`_final_stop`), None if none: its ``code``, ``escalation`` (whether it stopped a
    retract), ``phase``, ``tip_depth_m`` (the nominal tip there, None unknown), and how far the
    true TCP at the end (``truth``) is from the newest measured TCP the cycle had:
    ``travel_m``, with that measurement's age ``arm_age_s`` (None without a finite one). What
    a test compares with a braking distance: "stop" means the arm held where it was."""
    k = _final_stop(window)
    if k is None:
        return None
    rec = window[k]
    escalated = code_of(rec[_I["escalation_code"]] or "")
    code = escalated or code_of(rec[_I["fault_code"]] or "")
    travel_m = arm_age_s = None
    end = truth.get("tcp_position_world_m")
    measured = next((r for r in reversed(window[: k + 1]) if _finite_position(r) is not None), None)
    if end and measured is not None:
        position = _finite_position(measured)
        travel_m = math.dist(end, position) if position is not None else None
        arm_age_s = rec[_I["time_s"]] - _nan(measured[_I["arm_time_s"]])
    tip = rec[_I["tip_z_m"]]
    return {
        "code": code.value if code is not None else "",
        "escalation": escalated is not None,
        "phase": rec[_I["phase"]],
        "tip_depth_m": tip if isinstance(tip, int | float) else None,
        "arm_age_s": arm_age_s,
        "travel_m": travel_m,
    }


def _finite_position(rec: tuple[Any, ...]) -> list[float] | None:
    values = [rec[_I[f"arm_{axis}_m"]] for axis in "xyz"]
    if all(isinstance(v, int | float) and math.isfinite(v) for v in values):
        return [float(v) for v in values]
    return None


def escalations(window: list[tuple[Any, ...]]) -> list[str]:
    """The faults that stopped a SAFE_RETRACT where the arm was, in order (each once)."""
    found = [rec[_I["escalation"]] for rec in window if rec[_I["escalation"]]]
    return list(dict.fromkeys(found))


def escalation_codes(window: list[tuple[Any, ...]]) -> list[str]:
    """The codes of :func:`escalations`, in order (each once)."""
    found = [rec[_I["escalation_code"]] for rec in window if rec[_I["escalation_code"]]]
    return list(dict.fromkeys(found))


def area_strokes(window: list[tuple[Any, ...]], strokes_per_area: int) -> dict[str, int]:
    """Strokes counted per area, as the sequencer's results hold them. A record carries the
    strokes of its area so far; the stroke that completes an area is decided in the cycle that
    already moves on (next area, or RETRACT), so an area left that way has completed its
    ``strokes_per_area`` (the only way the sequencer leaves an area but by a fault)."""
    p, a, n = _I["phase"], _I["area"], _I["stroke"]
    counts: dict[str, int] = {}
    for k, rec in enumerate(window):
        if rec[p] != "sample" or not rec[a]:
            continue
        area = rec[a]
        counts[area] = max(counts.get(area, 0), int(rec[n] or 0))
        following = window[k + 1] if k + 1 < len(window) else None
        if following is not None and (
            following[p] == "retract" or (following[p] == "sample" and following[a] != area)
        ):
            counts[area] = max(counts[area], strokes_per_area)
    return counts


def _nan(value: Any) -> float:
    return (
        float(value) if isinstance(value, int | float) and not isinstance(value, bool) else math.nan
    )


def score_sampling(
    config: Config,
    window: list[tuple[Any, ...]],
    trace: Trace,
    episode: int,
    seed: int,
    timed_out: bool = False,
) -> EpisodeResult:
    """One sampling's :class:`~swabd.evaluation.simulate.EpisodeResult` from its cycle records
    and the truth (see docs/daemon.md for each field)."""
    score = EpisodeScore(config)
    times = np.array([rec[_I["time_s"]] for rec in window], dtype=float)
    truth_n, truth_tool_n = trace.force_at(times)
    for k, rec in enumerate(window):
        try:
            phase = Phase(rec[_I["phase"]])
        except ValueError:
            continue
        blob_error = math.nan
        if rec[_I["meas_status"]] == "contact":
            truth = trace.blob_at(_nan(rec[_I["meas_capture_time_s"]]))
            if truth is not None and np.all(np.isfinite(truth)):
                blob_error = math.hypot(
                    _nan(rec[_I["meas_x_px"]]) - truth[0], _nan(rec[_I["meas_y_px"]]) - truth[1]
                )
        estimate = np.array([_nan(rec[_I[f"force_{a}_n"]]) for a in "xyz"])
        score.add_cycle(
            float(times[k]),
            phase,
            rec[_I["step"]] or "",
            rec[_I["area"]] or "",
            _nan(rec[_I["t_total_us"]]) * 1e-6,
            float(truth_n[k]),
            truth_tool_n[k],
            estimate,
            _nan(rec[_I["force_n"]]),
            blob_error,
        )
    last = window[-1]
    begin_s, end_s = float(times[0]), float(times[-1])
    phase, fault = last[_I["phase"]], last[_I["fault"]] or ""
    code = code_of(last[_I["latched_code"]] or "")
    if timed_out and phase not in RESTING and not fault:
        fault = f"loopback timeout: still in {phase} after {end_s - begin_s:.1f} s"
        code = FaultCode.TASK
    counts = area_strokes(window, config.sequencer.strokes_per_area)
    wall_s = end_s - begin_s
    return score.result(
        episode=episode,
        seed=seed,
        phase=phase,
        fault=fault,
        fault_code=code,
        area_strokes=counts,
        start_time_s=begin_s,
        end_time_s=end_s,
        sim_time_s=trace.realtime_factor(begin_s, end_s) * wall_s,
        wall_time_s=wall_s,
    )


# -- one sampling ---------------------------------------------------------------------------


@contextlib.contextmanager
def rig(
    config: Config,
    seed: int,
    work: Path,
    log_subdir: str,
    pumps: str = "emulator",
    daemon_args: Sequence[str] = (),
) -> Iterator[tuple[ServeProcess, DaemonProcess, Operator]]:
    """`swabd sim-serve` + `swabd run` against it (``daemon_args`` added to its command
    line), the daemon IDLE and ready; both stopped (and the daemon's stderr printed) on the
    way out, whatever happened."""
    log_dir = Path(config.daemon.log_dir).resolve() / log_subdir
    serve = start_serve(config, seed, work, pumps=pumps)
    daemon = None
    try:
        daemon = start_daemon(
            config,
            serve.paths_file,
            work / "control.sock",
            log_dir,
            work / "daemon",
            extra_args=daemon_args,
        )
        operator = Operator(daemon.socket)
        ready = operator.wait_phase(("idle", "hold"), 30.0)
        if ready.get("phase") != "idle":
            raise LoopbackError(
                f"daemon not ready: {ready.get('phase')} {ready.get('fault', '')}".strip()
            )
        yield serve, daemon, operator
    finally:
        if daemon is not None:
            stop_process(daemon.proc)
            for line in daemon.stderr_lines():
                print(line, file=sys.stderr)
        stop_process(serve.proc)


def run_loopback(
    config: Config, seed: int, timeout_s: float, sigterm_in: str = "", pumps: str = "emulator"
) -> dict[str, Any]:
    """One sampling; ``sigterm_in`` names a phase in which the daemon gets SIGTERM instead.

    Returns ``summary`` (what ``swabd sim`` reports, for this one sampling), ``result`` (the
    :class:`~swabd.evaluation.simulate.EpisodeResult`) and the loopback's own keys (daemon exit,
    log, loop statistics, truth at the end)."""
    with (
        tempfile.TemporaryDirectory(prefix="swabd-loopback-") as tmp,
        rig(config, seed, Path(tmp), "loopback", pumps) as (serve, daemon, operator),
    ):
        reply = operator.request("start")
        if not reply.get("ok"):
            raise LoopbackError(f"start refused: {reply.get('error')}")
        status = operator.wait_phase((*RESTING, sigterm_in or "done"), timeout_s)
        timed_out = status.get("phase") not in (*RESTING, sigterm_in or "done")
        if not sigterm_in:
            status = operator.request("status")  # the loop's statistics at the end
        daemon_exit = stop_process(daemon.proc)
        truth = get_json(serve.paths["truth_url"])
        trace = Trace.from_json(get_json(serve.paths["trace_url"]), config.sim.camera.fps)
        log_path = daemon.log_path()
    if not log_path:
        raise LoopbackError("the daemon never said which log it opened")
    log_info, _ = info(log_path)
    records = read_cycles(log_path)
    windows = samplings(records)
    if not windows:
        raise LoopbackError(f"{log_path}: no sampling in the log")
    first, last = windows[0]
    window = records[first : last + 1]
    result = score_sampling(config, window, trace, 0, seed, timed_out)
    begin_s, end_s = window[0][_I["time_s"]], window[-1][_I["time_s"]]
    loop = status.get("loop") or {}
    return {
        "summary": summarise([result]),
        "result": result,
        "success": result.success and not timed_out,
        "phase": result.phase,
        "fault": result.fault,
        "final_phase": log_info.get("final_phase"),
        "daemon_exit": daemon_exit,
        "log": log_path,
        "log_status": log_info.get("status"),
        "dropped_records": log_info.get("dropped_records"),
        "dropped_bytes": log_info.get("dropped_bytes"),
        "max_consecutive_deadline_misses": log_info.get("max_deadline_misses"),
        "missed_deadlines": loop.get("missed_deadlines"),
        "loop_cycles": loop.get("cycles"),
        "period_error_ms": loop.get("period_error_ms"),
        "peak_force_n": result.peak_force_n,
        # unrounded: a test compares it with the cycles' peak, which it must never be below
        "peak_force_world_n": _finite_or_none(trace.peak_force_n(begin_s, end_s)),
        "trace_complete": trace.covers(begin_s, end_s),
        "surfaces_touched": truth.get("surfaces_touched", []),
        "tip_depth_m": tip_depth(truth),
        "stopped_in_place": stopped_in_place(window),
        "resumed_retracts": resumed_retracts(window),
        "escalations": escalations(window),
        "fault_code": "" if result.fault_code is None else result.fault_code.value,
        "escalation_codes": escalation_codes(window),
        "stop": stop_in_place(window, truth),
        # what stalled right before the first fault ("" when nothing did, or no fault)
        "after_stall": fault_after_stall(window, trace, stale_limits(config)),
        "pumps": pumps,
        "pressures": pressure_figures(window),
        "pump_mcu": truth.get("mcu", {}),
    }


#: the steady error is taken from this long after a setpoint step on
STEADY_AFTER_S = 1.0


def pressure_figures(window: list[tuple[Any, ...]]) -> dict[str, dict[str, float | None]]:
    """Per pump channel, as the daemon measured it (telemetry in the cycle records): its first
    step to a non-zero setpoint in the sampling (the setpoint, the 10-90 % rise time, the
    overshoot) and the mean |error| over every cycle at least STEADY_AFTER_S after the
    setpoint last changed (a setpoint in force when the sampling began counts as settled);
    None where the sampling gives no such span."""
    t_i = _I["time_s"]
    out: dict[str, dict[str, float | None]] = {}
    for name in ("gripper", "sensor"):
        p_i, sp_i = _I[f"{name}_kpa"], _I[f"{name}_setpoint_kpa"]
        rows = [r for r in window if r[p_i] is not None and r[sp_i] is not None]
        figures: dict[str, float | None] = dict.fromkeys(
            ("setpoint_kpa", "rise_s", "overshoot_kpa", "steady_error_kpa", "settled_s")
        )
        # settled since before the sampling, unless its first cycle is far from its setpoint
        changed_s = -math.inf
        if rows and abs(rows[0][sp_i] - rows[0][p_i]) >= 0.5:
            changed_s = rows[0][t_i]
        steady: list[float] = []
        for k, r in enumerate(rows):
            if k and r[sp_i] != rows[k - 1][sp_i]:
                changed_s = r[t_i]
            if r[sp_i] != 0.0 and r[t_i] >= changed_s + STEADY_AFTER_S:
                steady.append(abs(r[p_i] - r[sp_i]))
        if steady:
            figures["steady_error_kpa"] = round(sum(steady) / len(steady), 4)
            figures["settled_s"] = round(len(steady) / max(len(rows), 1), 3)
        # the first cycle counts as a step when its setpoint is far from its pressure (the
        # grip's setpoint is set in the cycle that starts the sampling)
        step = next(
            (
                k
                for k in range(len(rows))
                if (k == 0 or rows[k][sp_i] != rows[k - 1][sp_i])
                and rows[k][sp_i] != 0.0
                and abs(rows[k][sp_i] - rows[max(k - 1, 0)][p_i]) >= 0.5
            ),
            None,
        )
        if step is not None:
            sp, p0 = rows[step][sp_i], rows[max(step - 1, 0)][p_i]
            held = rows[step:]
            held = held[: next((k for k, r in enumerate(held) if r[sp_i] != sp), len(held))]
            fracs = [(r[t_i], (r[p_i] - p0) / (sp - p0)) for r in held]
            t10 = next((t for t, f in fracs if f >= 0.1), None)
            t90 = next((t for t, f in fracs if f >= 0.9), None)
            figures["setpoint_kpa"] = sp
            figures["rise_s"] = None if t10 is None or t90 is None else round(t90 - t10, 4)
            figures["overshoot_kpa"] = round(max((f - 1.0) * abs(sp - p0) for _, f in fracs), 3)
        out[name] = figures
    return out


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def tip_depth(truth: dict[str, Any]) -> float | None:
    """How far the true tip is beyond the lips along the true insertion axis (< 0: outside)."""
    mouth = truth.get("mouth_true")
    tip = truth.get("tip_position_world_m")
    if not mouth or not tip:
        return None
    offset = [t - p for t, p in zip(tip, mouth["point_m"], strict=True)]
    return round(sum(o * a for o, a in zip(offset, mouth["axis"], strict=True)), 4)


#: the loopback's own keys, after the summary (JSON keys and human lines)
EXTRAS = (
    "fault",
    "daemon_exit",
    "log",
    "log_status",
    "dropped_records",
    "dropped_bytes",
    "missed_deadlines",
    "max_consecutive_deadline_misses",
    "loop_cycles",
    "period_error_ms",
    "peak_force_world_n",
    "trace_complete",
    "surfaces_touched",
    "tip_depth_m",
    "stopped_in_place",
    "resumed_retracts",
    "escalations",
    "fault_code",
    "escalation_codes",
    "stop",
    "after_stall",
    "pumps",
    "pressures",
    "pump_mcu",
)


def _shown(value: float | None, digits: int = 6) -> float | None:
    return None if value is None else round(value, digits)


def _stall(period_error_ms: dict[str, Any]) -> str:
    """The longest stall the loop saw: its largest period error (how late one cycle started;
    the misses in a row are that lateness in periods)."""
    late_ms = period_error_ms.get("max")
    return "" if late_ms is None else f"; longest stall {late_ms} ms: the latest cycle start"


def extra_lines(result: dict[str, Any]) -> list[str]:
    """The loopback's own lines, in the summary's layout."""
    p = result.get("period_error_ms") or {}
    lines = [f"fault reason        {result['fault']}"] if result["fault"] else []
    if result["after_stall"]:
        lines.append(
            f"after a stall       {result['after_stall']} (within {STALL_WINDOW_S} s before the "
            "fault: this machine stalled, the fault table reacted)"
        )
    lines += [
        f"daemon exit         {result['daemon_exit']}",
        f"log                 {result['log']} ({result['log_status']}, "
        f"{result['dropped_records']} dropped records, {result['dropped_bytes']} bytes of frames)",
        f"deadline misses     {result['missed_deadlines']} over {result['loop_cycles']} cycles "
        f"(max {result['max_consecutive_deadline_misses']} in a row{_stall(p)})",
        f"period error        p50 {p.get('p50')} ms, p99 {p.get('p99')} ms, "
        f"p99.9 {p.get('p999')} ms, max {p.get('max')} ms",
        f"true peak force     {_shown(result['peak_force_world_n'])} N (any world step, not only "
        "at cycles)",
        f"surfaces touched    {', '.join(result['surfaces_touched']) or 'none'}",
        f"tip depth at end    {result['tip_depth_m']} m (< 0: out of the mouth)"
        + ("; stopped in place (a stop fault or escalation)" if result["stopped_in_place"] else ""),
    ]
    lines += [f"retract stopped     {reason}" for reason in result["escalations"]]
    if result["resumed_retracts"]:
        lines.append(
            f"retract resumed     {result['resumed_retracts']} times (a stop's cause cleared)"
        )
    stop = result["stop"]
    if stop is not None and stop["travel_m"] is not None:
        lines.append(
            f"stop                {stop['code']} in {stop['phase']}: the arm moved "
            f"{stop['travel_m'] * 1e3:.1f} mm after it (feedback {stop['arm_age_s'] * 1e3:.0f} ms "
            "old then)"
        )
    lines.append(f"pump backend        {result['pumps']}")
    for name, f in result["pressures"].items():
        step = (
            f"step to {f['setpoint_kpa']} kPa: rise {f['rise_s']} s (10-90 %), overshoot "
            f"{f['overshoot_kpa']} kPa; "
            if f["setpoint_kpa"] is not None
            else ""
        )
        lines.append(
            f"{name + ' pressure':<20}{step}steady error {f['steady_error_kpa']} kPa (measured, "
            f"{STEADY_AFTER_S} s after a change; {f['settled_s']} of the sampling)"
        )
    if not result["trace_complete"]:
        lines.append("truth trace         incomplete: fields it could not cover are null")
    return lines


def _plain(value: object) -> object:
    """numpy scalars (bool_, float64, int64) as the JSON types they stand for."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def run_cli(
    config: Config, seed: int, timeout_s: float, as_json: bool, pumps: str = "emulator"
) -> int:
    try:
        result = run_loopback(config, seed, timeout_s, pumps=pumps)
    except (LoopbackError, OSError, ValueError) as exc:
        print(f"swabd: loopback: {exc}", file=sys.stderr)
        return 1
    if as_json:
        extras = {key: result[key] for key in EXTRAS}
        print(json.dumps({**result["summary"], **extras}, allow_nan=False, default=_plain))
    else:
        print(human_summary(result["summary"]))
        print("\n".join(extra_lines(result)))
    return 0 if result["success"] and result["daemon_exit"] == 0 else 1


__all__ = [
    "DaemonProcess",
    "LoopbackError",
    "Operator",
    "ServeProcess",
    "Trace",
    "read_cycles",
    "run_loopback",
    "samplings",
    "score_sampling",
    "start_daemon",
    "start_serve",
    "stop_process",
]
