"""`swabd sim`: seeded samplings against simulated patients, in stepped simulated time.

Each episode draws a patient and a swab from its own seed, builds the simulated world and
devices, and drives the *same* :class:`swabd.control.cycle.Cycle` the daemon runs, with a
stepped clock: advance the world to t, run one cycle at t, t += period. Nothing here feeds the
controller anything but the hal devices; the simulator's truth is read only to score the
episode.

Scoring (the issue's definitions):

* success: DONE with no fault, every area sampled for its L strokes, and each area's mean
  *true* contact force while stroking inside the force band;
* force estimate error: |f_est - f_true| (vector norm, tool frame) over cycles whose true
  contact force is 0.05-0.35 N;
* blob-centre error: per new frame with contact, measured vs the renderer's truth.
"""

from __future__ import annotations

import json
import math
import os
import signal
import statistics
import sys
import time
import zlib
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, Self, TypedDict

import numpy as np

from drivers.piper import PiperArm, PiperSettings
from drivers.realsense import RealSenseSettings
from hal_sim.devices import make_devices
from hal_sim.locator import SimMouthLocator
from hal_sim.patient import random_patient
from hal_sim.piper_controller import SteppedPiper
from hal_sim.renderer import BlobTruth
from hal_sim.settings import SimSettings
from hal_sim.swab import random_swab
from hal_sim.world import SimWorld
from swabd.calibration.common import CalibrationConfig
from swabd.calibration.files import force_file, grip_centring, grip_file, load_force, load_grip
from swabd.control.cycle import Cycle, CycleConfig, CycleRecord
from swabd.control.sequencer import Phase, Step, TaskMode
from swabd.core import vec
from swabd.core.config import ConfigError
from swabd.core.errors import LogError
from swabd.core.faults import FaultCode
from swabd.core.hal import Arm, Camera, MouthLocator, Pumps
from swabd.evaluation.fault_injection import FAULT_KINDS, FaultInjector, FaultReport, plan_fault
from swabd.evaluation.sim_locate import make_detection
from swabd.log.cycle_logger import CycleLogger
from swabd.log.recover import recover_unfinished
from swabd.log.writer import LogSettings, LogWriter, check_disk_budget, default_metadata
from swabd.sensing.blob import ContactStatus
from swabd.sensing.force import ForceCalibration
from swabd.sensing.position import PositionSettings

# The evaluation's own conditions, not configuration: config.toml holds what is evaluated, these
# how it is judged, the same for every configuration so that runs compare.
FORCE_EVAL_RANGE_N = (0.05, 0.35)  # force accuracy is scored over the paper's range
#: the SAMPLE steps whose true force is scored against the target (force tracking)
_TRACKED_STEPS = (Step.PRESS.value, Step.STROKES.value)
MAX_EPISODE_S = 60.0  # an episode's time limit (simulated time)
WARM_UP_S = 0.2  # devices streaming before the start command (the sampling is timed from it)
AFTERMATH_S = 0.5  # with an injected fault, the world is watched this long after DONE/HOLD


def attach_stepped_piper(world: SimWorld, arm: PiperSettings) -> tuple[SteppedPiper, PiperArm]:
    """The daemon's own Piper driver (stepped: no threads) against the simulated Piper
    controller, attached to ``world``'s arm and clock: the arm every episode, the arm-lag
    bench and the tests drive, wired one way."""
    link = SteppedPiper(
        world.settings.arm,
        world.arm,
        arm.bitrate_bps,
        lambda: world.time_s,
        (arm.tcp_max_speed_mps, arm.tcp_max_accel_mps2),
    )
    world.attach_piper(link)
    return link, PiperArm(arm, link.host, lambda: world.time_s, stepped=True)


class EpisodeConfig(CycleConfig, CalibrationConfig, Protocol):
    """The sections a simulated episode reads (its cycle, calibrations, world, locator and
    log); the app's ``Config`` has them all, and pickles (the episodes of ``--jobs``)."""

    @property
    def sim(self) -> SimSettings: ...  # the simulated world and devices

    @property
    def position(self) -> PositionSettings: ...  # the simulated RGB-D camera and its detection

    @property
    def realsense(self) -> RealSenseSettings: ...  # the face camera ([sim.locator] through_sdk)

    @property
    def log(self) -> LogSettings: ...

    @property
    def arm(self) -> PiperSettings: ...  # the daemon's Piper driver, which the episodes drive

    def replace(self, name: str, **changes: Any) -> Self:
        """A copy with fields of section ``name`` changed (the compliance scenario)."""
        ...


class ScoredCamera(Camera, Protocol):
    """The camera an episode drives: a hal camera that also tells the blob it drew (the
    simulated one, or the fault injector's in front of it), read only to score."""

    def latest_truth(self) -> BlobTruth | None: ...


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    success: bool
    phase: str
    fault: str  # the latched fault's one-line reason ("" none)
    fault_code: FaultCode | None  # its code: what the summary counts
    duration_s: float  # sampling: from leaving the initial pose (APPROACH) to DONE
    task_duration_s: float  # from start, including PREPARE and GRIP
    peak_force_n: float
    mean_sampling_force_n: float
    area_forces_n: dict[str, float]
    area_strokes: dict[str, int]
    force_errors_n: list[float] = field(repr=False)
    # true normal force - target, one per PRESS / STROKES cycle of SAMPLE: force tracking
    tracking_errors_n: list[float] = field(repr=False)
    stroke_tracking_errors_n: list[float] = field(repr=False)  # the STROKES cycles among them
    blob_errors_px: list[float] = field(repr=False)
    sim_time_s: float
    wall_time_s: float
    cycle_compute_s: list[float] = field(repr=False)
    fault_report: FaultReport | None = None  # --faults: what was injected and seen
    #: the process's CPU time over the same span as wall_time_s (NaN: not measured, the
    #: loopback); on a machine shared with other work it measures the code, the wall the load
    cpu_time_s: float = math.nan


class EpisodeScore:
    """The scoring of one sampling, cycle by cycle (the definitions above), shared by the
    stepped simulation (:meth:`Episode.run`) and the loopback (``swabd/app/loopback.py``: the
    daemon's log joined with ``swabd sim-serve``'s trace), so both report the same numbers."""

    def __init__(self, config: CycleConfig) -> None:
        self.config = config
        self.peak_force_n = 0.0
        self.force_errors_n: list[float] = []
        self.tracking_errors_n: list[float] = []
        self.stroke_tracking_errors_n: list[float] = []
        self.blob_errors_px: list[float] = []
        self.compute_s: list[float] = []
        self.approach_time_s = math.nan
        self._sampling_sum_n, self._sampling_samples = 0.0, 0
        self._area_sums: dict[str, list[float]] = {}

    def add_world_force(self, true_force_n: float) -> None:
        """A cycle that did not run (a stall): only the peak sees the world."""
        self.peak_force_n = max(self.peak_force_n, true_force_n)

    def add_cycle(
        self,
        time_s: float,
        phase: Phase,
        step: str,
        area: str,
        compute_s: float,
        true_force_n: float,
        true_force_tool_n: np.ndarray,
        estimate_tool_n: np.ndarray,
        estimate_magnitude_n: float,
        blob_error_px: float = math.nan,
    ) -> None:
        """One cycle: its decision, compute time, the estimate and the truth at its time;
        ``blob_error_px`` for a new frame with contact whose truth is known (else NaN)."""
        self.compute_s.append(compute_s)
        self.peak_force_n = max(self.peak_force_n, true_force_n)
        if not math.isnan(blob_error_px):
            self.blob_errors_px.append(blob_error_px)
        lo, hi = FORCE_EVAL_RANGE_N
        if lo <= true_force_n <= hi and math.isfinite(estimate_magnitude_n):
            self.force_errors_n.append(vec.norm(estimate_tool_n - true_force_tool_n))
        if phase is Phase.APPROACH and math.isnan(self.approach_time_s):
            self.approach_time_s = time_s
        if phase is Phase.SAMPLE and step in _TRACKED_STEPS:
            # the true contact force (the tip touches one wall at a time) against the target
            self.tracking_errors_n.append(true_force_n - self.config.sequencer.target_force_n)
        if phase is Phase.SAMPLE and step == Step.STROKES.value:
            self.stroke_tracking_errors_n.append(self.tracking_errors_n[-1])
            self._sampling_sum_n += true_force_n
            self._sampling_samples += 1
            sums = self._area_sums.setdefault(area, [0.0, 0])
            sums[0] += true_force_n
            sums[1] += 1

    def result(
        self,
        *,
        episode: int,
        seed: int,
        phase: str,
        fault: str,
        fault_code: FaultCode | None,
        area_strokes: dict[str, int],
        start_time_s: float,
        end_time_s: float,
        sim_time_s: float,
        wall_time_s: float,
    ) -> EpisodeResult:
        """The episode's result; success: DONE, no fault, every area's strokes and mean true
        stroking force inside the band."""
        s = self.config.sequencer
        area_forces = {a: total / n for a, (total, n) in self._area_sums.items() if n}
        band_lo, band_hi = s.force_band_n
        success = (
            phase == Phase.DONE.value
            and not fault
            and all(
                area_strokes.get(a, 0) >= s.strokes_per_area
                and band_lo <= area_forces.get(a, math.nan) <= band_hi
                for a in s.areas
            )
        )
        approach = self.approach_time_s
        return EpisodeResult(
            episode=episode,
            seed=seed,
            success=success,
            phase=phase,
            fault=fault,
            fault_code=fault_code,
            duration_s=end_time_s - (start_time_s if math.isnan(approach) else approach),
            task_duration_s=end_time_s - start_time_s,
            peak_force_n=self.peak_force_n,
            mean_sampling_force_n=(
                self._sampling_sum_n / self._sampling_samples
                if self._sampling_samples
                else math.nan
            ),
            area_forces_n=area_forces,
            area_strokes=area_strokes,
            force_errors_n=self.force_errors_n,
            tracking_errors_n=self.tracking_errors_n,
            stroke_tracking_errors_n=self.stroke_tracking_errors_n,
            blob_errors_px=self.blob_errors_px,
            sim_time_s=sim_time_s,
            wall_time_s=wall_time_s,
            cycle_compute_s=self.compute_s,
        )


#: keys the simulated camera and the perception must agree on (the simulator renders the
#: sensor that [tactile] describes)
SHARED_GEOMETRY = ("image_width_px", "image_height_px", "sensing_centre_px", "sensing_radius_px")


def check_sim_matches_device(config: EpisodeConfig) -> None:
    """The renderer draws the sensor perception expects; a mismatch is a config error."""
    for key in SHARED_GEOMETRY:
        device, rendered = getattr(config.tactile, key), getattr(config.sim.renderer, key)
        if device != rendered:
            raise ConfigError(
                f"{config.path}: sim.renderer.{key} = {rendered!r} differs from "
                f"tactile.{key} = {device!r}: the simulator must render the configured sensor"
            )


class Episode:
    """One simulated sampling: world, devices, locator and the cycle, on a stepped clock."""

    def __init__(
        self,
        config: EpisodeConfig,
        calibration: ForceCalibration,
        seed: int,
        index: int,
        fault: str = "",
        task_mode: TaskMode = TaskMode.SAMPLING,
    ):
        check_sim_matches_device(config)
        self.config = config
        self.seed, self.index = seed, index
        self.task_mode = task_mode
        rng = np.random.default_rng([seed, index])
        self.patient = random_patient(config.sim, rng)
        self.swab = random_swab(config.sim, rng)  # this episode's swab, and its first grip
        self.world = SimWorld(config.sim, self.patient, rng, self.swab)
        world = self.world
        self.piper, self.piper_arm = attach_stepped_piper(world, config.arm)
        self.devices = make_devices(world, rng, self.piper_arm)
        self.mouth_detector = make_detection(config.position, config.sim, config.realsense)
        self.locator = SimMouthLocator(self.world, config.position, self.mouth_detector, rng)
        self.injector = None
        camera: ScoredCamera = self.devices.camera
        arm: Arm = self.devices.arm
        pumps: Pumps = self.devices.pumps
        locator: MouthLocator = self.locator
        if fault:
            fault_rng = np.random.default_rng([seed, index, zlib.crc32(fault.encode())])
            plan = plan_fault(fault, fault_rng, index)
            self.injector = FaultInjector(
                plan, self.world, self.devices, self.locator, config, fault_rng
            )
            camera, arm, pumps = self.injector.camera, self.injector.arm, self.injector.pumps
            locator = self.injector.locator
        self.camera = camera
        for device in (camera, arm, pumps, locator):  # the daemon's lifecycle, no I/O
            device.open()
            device.activate()
        self.cycle = Cycle(
            config,
            camera,
            arm,
            pumps,
            locator,
            calibration,
            camera.negotiated(),
            grip_centring(config, load_grip(config)),
        )
        if self.injector is not None:
            self.injector.attach(self.cycle)  # a bug inside a stage (stage_exception)
        self.period_s = config.cycle.period_s

    def run(
        self, on_record=None, prerender: bool = False, max_time_s: float = MAX_EPISODE_S
    ) -> EpisodeResult:
        """Run the episode; ``prerender`` renders each frame before the cycle asks for it, so
        the cycle's own compute time can be measured without the simulator's rendering."""
        world, cycle = self.world, self.cycle
        score = EpisodeScore(self.config)
        wall0, cpu0 = time.perf_counter(), time.process_time()
        t = 0.0
        record: CycleRecord | None = None
        started = False
        start_time = WARM_UP_S
        injector = self.injector
        stalled = 0
        end_s = math.inf  # with a fault: the aftermath of HOLD is watched a little longer
        for k in range(int(max_time_s / self.period_s)):
            t = k * self.period_s
            world.advance(t)
            if injector is not None:
                if not injector.before_cycle(t, cycle.sequencer.phase.value):
                    stalled += 1  # a CPU stall: the world goes on, the cycle does not run
                    score.add_world_force(world.contact_force_magnitude_n)
                    continue
                cycle.deadline_misses, stalled = stalled, 0  # the loop reports what it missed
                if injector.sigterm_due:
                    injector.sigterm_due = False
                    cycle.abort("SIGTERM")  # what the daemon's handler does
            if not started and t >= WARM_UP_S:
                # like the daemon: devices are checked first, then the operator starts
                refusal = cycle.start(t, self.task_mode)
                if refusal:
                    cycle.sequencer.fault(FaultCode.TASK, refusal)
                started = True
                start_time = t
            if prerender:
                self.camera.latest()
            record = cycle.step(t)
            if injector is not None:
                injector.after_cycle(record, cycle.safety.tracking)
            blob_error = math.nan
            measurement = record.percept.measurement
            if measurement is not None and measurement.status is ContactStatus.CONTACT:
                truth = self.camera.latest_truth()
                if truth is not None:
                    blob_error = math.hypot(
                        measurement.x_px - truth.x_px, measurement.y_px - truth.y_px
                    )
            decision, estimate = record.decision, record.percept.force
            score.add_cycle(
                t,
                decision.phase,
                decision.step,
                decision.area,
                sum(record.stage_ns) * 1e-9,
                world.contact_force_magnitude_n,
                world.contact_force_tool_n,
                estimate.force_n,
                estimate.magnitude_n,
                blob_error,
            )
            if on_record is not None:
                on_record(record, world)
            if decision.phase in (Phase.DONE, Phase.HOLD):
                if injector is None:
                    break
                # from the HOLD that lasts: a stop whose cause may still clear leaves it again
                # (the retract resumes, swabd/control/hold.py)
                end_s = math.inf if cycle.recovery.waiting else min(end_s, t + AFTERMATH_S)
            else:
                end_s = math.inf
            if t >= end_s:
                break
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        assert record is not None
        sequencer = cycle.sequencer
        if sequencer.phase not in (Phase.DONE, Phase.HOLD) and not sequencer.fault_reason:
            sequencer.fault(
                FaultCode.TASK, f"episode timeout: still in {sequencer.phase.value} at {t:.1f} s"
            )
        result = score.result(
            episode=self.index,
            seed=self.seed,
            phase=sequencer.phase.value,
            fault=sequencer.fault_reason,
            fault_code=sequencer.fault_code,
            area_strokes={r.name: r.strokes for r in sequencer.results},
            start_time_s=start_time,
            end_time_s=record.time_s,
            sim_time_s=record.time_s,
            wall_time_s=wall,
        )
        result.cpu_time_s = cpu
        if injector is not None:
            result.fault_report = injector.report(
                sequencer.phase.value, bool(world.tip_position_throat_m[2] < 0.0)
            )
        return result


def episode_log_path(log: Path, index: int, episodes: int) -> Path:
    """One file per episode: PATH itself for a single episode, PATH-eNNNN.mcap otherwise."""
    if episodes == 1:
        return log
    return log.with_name(f"{log.stem}-e{index:04d}{log.suffix or '.mcap'}")


#: One episode's task: config, calibration, seed, index, log path, fault kind (picklable).
EpisodeTask = tuple[EpisodeConfig, ForceCalibration, int, int, Path | None, str]


def _run_one(args: EpisodeTask) -> EpisodeResult:
    """One episode (a picklable task): config, calibration, seed, index, log path, fault kind."""
    config, calibration, seed, index, log_path, fault = args
    episode = Episode(config, calibration, seed, index, fault)
    if log_path is None:
        return episode.run()
    refusal = check_disk_budget(log_path, config.log)
    if refusal:
        raise LogError(f"{log_path}: {refusal}; not starting")
    metadata = default_metadata(
        config_path=config.path,
        calibration_path=force_file(config),
        session={"command": "swabd sim", "seed": seed, "episode": index},
        grip_path=grip_file(config),
    )
    # stepped time has no deadline: a full queue waits for the writer, nothing is dropped
    writer = LogWriter(log_path, config.log, metadata, overwrite=True, block_when_full=True)
    writer.start()
    limits = (config.safety.soft_force_limit_n, config.safety.hard_force_limit_n)
    logger = CycleLogger(writer, time.time_ns(), limits)
    try:
        return episode.run(lambda record, _world: logger.record(record))
    finally:
        writer.finish()
        if writer.error:
            print(f"swabd: {log_path}: {writer.error}", file=sys.stderr)


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def _rms(values: list[float]) -> float:
    return math.sqrt(statistics.fmean(v * v for v in values)) if values else math.nan


def summarise(results: list[EpisodeResult]) -> dict[str, object]:
    scored = [r for r in results if r.success] or results
    durations = [r.duration_s for r in scored]
    task_durations = [r.task_duration_s for r in scored]
    force_errors = [e for r in results for e in r.force_errors_n]
    tracking = [e for r in results for e in r.tracking_errors_n]
    stroke_tracking = [e for r in results for e in r.stroke_tracking_errors_n]
    blob_errors = [e for r in results for e in r.blob_errors_px]
    compute = [c for r in results for c in r.cycle_compute_s]
    sampling = [r.mean_sampling_force_n for r in results if math.isfinite(r.mean_sampling_force_n)]
    successes = sum(r.success for r in results)
    faults = Counter(r.fault_code.value for r in results if r.fault_code is not None)

    def clean(x: float) -> float | None:
        return round(x, 6) if math.isfinite(x) else None

    # what the durations span: APPROACH (the start where APPROACH was never reached) to the
    # phase each scored episode ended in (DONE for successes)
    begins = {"APPROACH" if r.duration_s < r.task_duration_s else "start" for r in scored}
    ends = sorted({r.phase.upper() for r in scored})
    return {
        "duration_span": f"{' or '.join(sorted(begins))} to {' or '.join(ends)}",
        "episodes": len(results),
        "successes": successes,
        "success_rate": clean(successes / len(results)),
        "peak_force_n": clean(max(r.peak_force_n for r in results)),
        "mean_sampling_force_n": clean(statistics.fmean(sampling) if sampling else math.nan),
        "duration_s": {
            "median": clean(statistics.median(durations)),
            "max": clean(max(durations)),
        },
        "task_duration_s": {
            "median": clean(statistics.median(task_durations)),
            "max": clean(max(task_durations)),
        },
        "force_estimate_mae_n": clean(statistics.fmean(force_errors) if force_errors else math.nan),
        "force_tracking_rms_n": clean(_rms(tracking)),
        "stroke_tracking_rms_n": clean(_rms(stroke_tracking)),
        "blob_centre_error_px": clean(_percentile(blob_errors, 50)),
        "realtime_factor": clean(
            sum(r.sim_time_s for r in results) / sum(r.wall_time_s for r in results)
        ),
        # simulated time per second of the process's CPU time (each episode's own process
        # with --jobs): what the code costs, whatever else the machine's cores are running
        "realtime_factor_cpu": clean(
            sum(r.sim_time_s for r in results) / sum(r.cpu_time_s for r in results)
        ),
        "cycle_compute_ms": {
            "median": clean(_percentile(compute, 50) * 1e3),
            "p99": clean(_percentile(compute, 99) * 1e3),
        },
        "faults": dict(sorted(faults.items())),
    }


def run_episodes(
    config: EpisodeConfig,
    episodes: int,
    seed: int,
    jobs: int,
    progress=None,
    log: Path | None = None,
    faults: tuple[str, ...] = (),
) -> list[EpisodeResult]:
    """``faults``: run ``episodes`` episodes for each named fault kind instead (no logs)."""
    calibration = load_force(config)
    tasks: list[EpisodeTask]
    if faults:
        tasks = [(config, calibration, seed, i, None, k) for k in faults for i in range(episodes)]
    else:
        tasks = [
            (
                config,
                calibration,
                seed,
                i,
                None if log is None else episode_log_path(log, i, episodes),
                "",
            )
            for i in range(episodes)
        ]
    return run_tasks(tasks, jobs, progress)


def run_tasks(
    tasks: list[EpisodeTask], jobs: int, progress: Callable[[EpisodeResult], None] | None = None
) -> list[EpisodeResult]:
    """The episodes of ``tasks``, in order, over ``jobs`` worker processes (0: one per core;
    1: in this process); ``progress`` sees each result as it arrives, in order."""
    jobs = jobs or (os.cpu_count() or 1)
    if jobs <= 1 or len(tasks) <= 1:
        results = []
        for task in tasks:
            results.append(_run_one(task))
            if progress:
                progress(results[-1])
        return results
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        results = []
        for result in pool.map(_run_one, tasks, chunksize=1):
            results.append(result)
            if progress:
                progress(result)
    return results


class FaultRow(TypedDict):
    """One fault kind's row of the ``--faults`` summary: counts over its episodes."""

    episodes: int
    injected: int
    observable: int
    detected: int
    detect_latency_cycles: float | None  # the worst (None: nothing detected)
    peak_force_n: float
    retracted: int
    hold: int
    detected_by: dict[str, int]  # episodes per first reaction
    targets: dict[str, int]  # injected episodes per stage / NaN field (empty: other kinds)


def summarise_faults(results: list[EpisodeResult]) -> dict[str, FaultRow]:
    """Per fault kind: injected, observable, detected, worst latency and force, outcomes."""
    out: dict[str, FaultRow] = {}
    for r in results:
        report = r.fault_report
        if report is None:
            continue
        row = out.setdefault(
            report["kind"],
            {
                "episodes": 0,
                "injected": 0,
                "observable": 0,
                "detected": 0,
                "detect_latency_cycles": None,
                "peak_force_n": 0.0,
                "retracted": 0,
                "hold": 0,
                "detected_by": {},
                "targets": {},
            },
        )
        row["episodes"] += 1
        row["peak_force_n"] = round(max(row["peak_force_n"], r.peak_force_n), 4)
        if not report["injected"]:
            continue
        row["injected"] += 1
        row["observable"] += int(report["observable"])
        row["retracted"] += int(report["retracted"])
        row["hold"] += int(report["hold"])
        if report["target"]:
            row["targets"][report["target"]] = row["targets"].get(report["target"], 0) + 1
        if report["detected"]:
            row["detected"] += 1
            by = row["detected_by"]
            by[report["detected_by"]] = by.get(report["detected_by"], 0) + 1
        latency = report["detect_latency_cycles"]
        if latency is not None:
            worst = row["detect_latency_cycles"]
            row["detect_latency_cycles"] = latency if worst is None else max(worst, latency)
    return out


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def _episode_line(r: EpisodeResult) -> str:
    areas = " ".join(
        f"{a}={r.area_forces_n.get(a, math.nan):.3f}N×{r.area_strokes.get(a, 0)}"
        for a in r.area_strokes
    )
    status = "ok  " if r.success else "FAIL"
    why = f"  fault: {r.fault}" if r.fault else ""
    return (
        f"episode {r.episode:4d} {status} {r.phase:<12} {r.duration_s:6.2f} s  "
        f"peak {r.peak_force_n:.3f} N  {areas}{why}"
    )


def run_cli(
    config: EpisodeConfig,
    episodes: int,
    seed: int,
    jobs: int,
    as_json: bool,
    log: str | None = None,
    faults: str = "",
) -> int:
    if episodes < 1:
        print("swabd: --episodes must be >= 1", file=sys.stderr)
        return 2
    if faults:
        return _run_faults_cli(config, episodes, seed, jobs, as_json, faults)
    verbose = not as_json or episodes <= 20

    def progress(result: EpisodeResult) -> None:
        if verbose:
            print(_episode_line(result), flush=True)

    log_path = None if log is None else Path(log)
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        recover_unfinished(log_path.parent)
    # SIGTERM ends the run like Ctrl-C: every open log is finished on the way out
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    results = run_episodes(config, episodes, seed, jobs, progress, log_path)
    summary = summarise(results)
    if as_json:
        print(json.dumps(summary, allow_nan=False))
    else:
        print(human_summary(summary))
        if log_path is not None:
            first = episode_log_path(log_path, 0, episodes)
            more = f" (and {episodes - 1} more beside it)" if episodes > 1 else ""
            print(f"log                 {first}{more}")
    return 0 if summary["successes"] == summary["episodes"] else 1


def _run_faults_cli(
    config: EpisodeConfig, episodes: int, seed: int, jobs: int, as_json: bool, faults: str
) -> int:
    kinds = FAULT_KINDS if faults == "all" else tuple(k.strip() for k in faults.split(","))
    unknown = [k for k in kinds if k not in FAULT_KINDS]
    if unknown:
        print(
            f"swabd: --faults: unknown kind {unknown[0]!r} (known: all, {', '.join(FAULT_KINDS)})",
            file=sys.stderr,
        )
        return 2
    signal.signal(signal.SIGTERM, _exit_on_sigterm)

    def progress(r: EpisodeResult) -> None:
        if not as_json and r.fault_report is not None:
            f = r.fault_report
            print(
                f"{f['kind'] + (':' + f['target'] if f['target'] else ''):<18} "
                f"episode {r.episode:3d} injected {f['injected']!s:<5} "
                f"detected {f['detected']!s:<5} by {f['detected_by'] or '-':<16} latency "
                f"{f['detect_latency_cycles']} cycles  peak {r.peak_force_n:.3f} N  "
                f"{r.phase}{'  (retracted)' if f['retracted'] else ''}",
                flush=True,
            )

    results = run_episodes(config, episodes, seed, jobs, progress, faults=kinds)
    table = summarise_faults(results)
    summary = {"episodes_per_kind": episodes, "seed": seed, "faults": table}
    print(json.dumps(summary, allow_nan=False))
    missed = [k for k, row in table.items() if row["detected"] != row["observable"]]
    return 1 if missed else 0


def _shown(value: object, unit: str) -> str:
    """A summary value with its unit; '-' for none (no such cycle in any episode)."""
    return "-" if value is None else f"{value} {unit}"


def _mean_sampling_line(mean_n: object) -> str:
    """The mean true contact force over the rubbing strokes (SAMPLE, step STROKES), averaged per
    episode; '-' when no episode reached a stroke (not 'None N')."""
    if mean_n is None:
        return "mean sampling force -  (no episode reached a stroke)"
    return f"mean sampling force {mean_n} N (true force during the strokes)"


def human_summary(s: dict[str, object]) -> str:
    """The summary as the lines `swabd sim` and `swabd loopback` print (the JSON is the data)."""
    d, td, c = s["duration_s"], s["task_duration_s"], s["cycle_compute_ms"]
    cpu_factor = s.get("realtime_factor_cpu")
    cpu = "-" if cpu_factor is None else f"{cpu_factor}x"  # None: not measured (the loopback)
    assert isinstance(d, dict) and isinstance(td, dict) and isinstance(c, dict)
    lines = [
        f"episodes            {s['episodes']}  (successes {s['successes']}, "
        f"rate {s['success_rate']})",
        f"peak contact force  {_shown(s['peak_force_n'], 'N')}",
        _mean_sampling_line(s["mean_sampling_force_n"]),
        f"sampling duration   median {d['median']} s, max {d['max']} s "
        f"({s.get('duration_span', 'APPROACH to DONE')})",
        f"task duration       median {td['median']} s, max {td['max']} s (from start)",
        f"force estimate MAE  {_shown(s['force_estimate_mae_n'], 'N')}",
        f"force tracking RMS  {_shown(s['force_tracking_rms_n'], 'N')} (PRESS and STROKES: "
        f"true - target), {_shown(s['stroke_tracking_rms_n'], 'N')} (STROKES)",
        f"blob centre error   {_shown(s['blob_centre_error_px'], 'px')} (median)",
        f"cycle compute       median {c['median']} ms, p99 {c['p99']} ms",
        f"real-time factor    {s['realtime_factor']}x (wall), {cpu} (CPU time)",
        f"faults              {s['faults'] or 'none'}",
    ]
    return "\n".join(lines)


__all__ = [
    "Episode",
    "EpisodeResult",
    "EpisodeTask",
    "asdict",
    "run_cli",
    "run_episodes",
    "run_tasks",
    "summarise",
]
