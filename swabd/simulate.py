"""`swabd sim`: seeded samplings against simulated patients, in stepped simulated time.

Each episode draws a patient from its own seed, builds the simulated world and devices, and
drives the *same* :class:`swabd.cycle.Cycle` the daemon runs, with a stepped clock: advance
the world to t, run one cycle at t, t += period. Nothing here feeds the controller anything
but the hal devices; the simulator's truth is read only to score the episode.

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
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from swabd.config import Config, ConfigError
from swabd.cycle import Cycle, CycleRecord
from swabd.force import ForceCalibration
from swabd.sequencer import Phase, Step
from swabd.tactile import ContactStatus

FORCE_EVAL_RANGE_N = (0.05, 0.35)
MAX_EPISODE_S = 60.0
WARM_UP_S = 0.2  # devices streaming before the start command (the sampling is timed from it)


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    success: bool
    phase: str
    fault: str
    fault_kind: str
    duration_s: float  # sampling: from leaving the initial pose (APPROACH) to DONE
    task_duration_s: float  # from start, including PREPARE and GRIP
    peak_force_n: float
    mean_sampling_force_n: float
    area_forces_n: dict[str, float]
    area_strokes: dict[str, int]
    force_errors_n: list[float] = field(repr=False)
    blob_errors_px: list[float] = field(repr=False)
    sim_time_s: float
    wall_time_s: float
    cycle_compute_s: list[float] = field(repr=False)


def fault_kind(reason: str) -> str:
    """A short, stable category of a fault reason, for counting."""
    if not reason:
        return ""
    head = reason.split(":")[0] if ":" in reason else reason
    words = [w for w in head.replace("-", " ").split() if not any(c.isdigit() for c in w)]
    return "_".join(words[:4]).lower()


#: keys the simulated camera and the perception must agree on (the simulator renders the
#: sensor that [tactile] describes)
SHARED_GEOMETRY = ("image_width_px", "image_height_px", "sensing_centre_px", "sensing_radius_px")


def check_sim_matches_device(config: Config) -> None:
    """The renderer draws the sensor perception expects; a mismatch is a config error."""
    for key in SHARED_GEOMETRY:
        device, rendered = getattr(config.tactile, key), getattr(config.sim.renderer, key)
        if device != rendered:
            raise ConfigError(
                f"{config.path}: sim.renderer.{key} = {rendered!r} differs from "
                f"tactile.{key} = {device!r}: the simulator must render the configured sensor"
            )


def calibration_file(config: Config) -> Path:
    path = Path(config.force.calibration_file)
    return path if path.is_absolute() else config.path.resolve().parent / path


def load_calibration(config: Config) -> ForceCalibration:
    return ForceCalibration.load(calibration_file(config))


def camera_settings(config: Config) -> dict[str, float | str]:
    r = config.sim.renderer
    return {"source": "hal_sim", "width_px": r.image_width_px, "height_px": r.image_height_px}


class Episode:
    """One simulated sampling: world, devices, locator and the cycle, on a stepped clock."""

    def __init__(self, config: Config, calibration: ForceCalibration, seed: int, index: int):
        from hal_sim.devices import make_devices
        from hal_sim.locator import SimMouthLocator
        from hal_sim.patient import random_patient
        from hal_sim.world import SimWorld

        check_sim_matches_device(config)
        self.config = config
        self.seed, self.index = seed, index
        rng = np.random.default_rng([seed, index])
        self.patient = random_patient(config.sim, rng)
        self.world = SimWorld(config.sim, self.patient, rng)
        self.devices = make_devices(self.world, rng)
        self.locator = SimMouthLocator(self.world, config.sim.locator, rng)
        self.cycle = Cycle(
            config,
            self.devices.camera,
            self.devices.arm,
            self.devices.pumps,
            self.locator,
            calibration,
            camera_settings(config),
        )
        self.period_s = config.cycle.period_s

    def run(self, on_record=None, prerender: bool = False) -> EpisodeResult:
        """Run the episode; ``prerender`` renders each frame before the cycle asks for it, so
        the cycle's own compute time can be measured without the simulator's rendering."""
        world, cycle = self.world, self.cycle
        peak = 0.0
        force_errors: list[float] = []
        blob_errors: list[float] = []
        compute: list[float] = []
        sampling_force_sum, sampling_samples = 0.0, 0
        area_sums: dict[str, list[float]] = {}
        lo, hi = FORCE_EVAL_RANGE_N
        wall0 = time.perf_counter()
        t = 0.0
        record: CycleRecord | None = None
        started = False
        start_time = WARM_UP_S
        approach_time = math.nan
        for k in range(int(MAX_EPISODE_S / self.period_s)):
            t = k * self.period_s
            world.advance(t)
            if not started and t >= WARM_UP_S:
                # like the daemon: devices are checked first, then the operator starts
                refusal = cycle.start(t)
                if refusal:
                    cycle.sequencer.fault(refusal)
                started = True
                start_time = t
            if prerender:
                self.devices.camera.latest()
            record = cycle.step(t)
            compute.append(sum(record.stage_ns) * 1e-9)
            true_force = world.contact_force_magnitude_n
            peak = max(peak, true_force)
            measurement = record.percept.measurement
            if measurement is not None and measurement.status is ContactStatus.CONTACT:
                truth = self.devices.camera.latest_truth()
                if truth is not None:
                    blob_errors.append(
                        math.hypot(measurement.x_px - truth.x_px, measurement.y_px - truth.y_px)
                    )
            estimate = record.percept.force
            if lo <= true_force <= hi and math.isfinite(estimate.magnitude_n):
                error = estimate.force_n - world.contact_force_tool_n
                force_errors.append(float(np.linalg.norm(error)))
            decision = record.decision
            if decision.phase is Phase.APPROACH and math.isnan(approach_time):
                approach_time = t
            if decision.phase is Phase.SAMPLE and decision.step == Step.STROKES.value:
                sampling_force_sum += true_force
                sampling_samples += 1
                area_sums.setdefault(decision.area, [0.0, 0])
                area_sums[decision.area][0] += true_force
                area_sums[decision.area][1] += 1
            if on_record is not None:
                on_record(record, world)
            if decision.phase in (Phase.DONE, Phase.HOLD):
                break
        wall = time.perf_counter() - wall0
        assert record is not None
        sequencer = cycle.sequencer
        if sequencer.phase not in (Phase.DONE, Phase.HOLD) and not sequencer.fault_reason:
            sequencer.fault(f"episode timeout: still in {sequencer.phase.value} at {t:.1f} s")
        fault = sequencer.fault_reason
        area_forces = {a: s / n for a, (s, n) in area_sums.items() if n}
        area_strokes = {r.name: r.strokes for r in sequencer.results}
        band_lo, band_hi = self.config.sequencer.force_band_n
        success = (
            sequencer.phase is Phase.DONE
            and not fault
            and all(
                area_strokes.get(a, 0) >= self.config.sequencer.strokes_per_area
                and band_lo <= area_forces.get(a, math.nan) <= band_hi
                for a in self.config.sequencer.areas
            )
        )
        return EpisodeResult(
            episode=self.index,
            seed=self.seed,
            success=success,
            phase=sequencer.phase.value,
            fault=fault,
            fault_kind=fault_kind(fault),
            duration_s=record.time_s - (start_time if math.isnan(approach_time) else approach_time),
            task_duration_s=record.time_s - start_time,
            peak_force_n=peak,
            mean_sampling_force_n=(
                sampling_force_sum / sampling_samples if sampling_samples else math.nan
            ),
            area_forces_n=area_forces,
            area_strokes=area_strokes,
            force_errors_n=force_errors,
            blob_errors_px=blob_errors,
            sim_time_s=record.time_s,
            wall_time_s=wall,
            cycle_compute_s=compute,
        )


def episode_log_path(log: Path, index: int, episodes: int) -> Path:
    """One file per episode: PATH itself for a single episode, PATH-eNNNN.mcap otherwise."""
    if episodes == 1:
        return log
    return log.with_name(f"{log.stem}-e{index:04d}{log.suffix or '.mcap'}")


def _run_one(args: tuple[Config, ForceCalibration, int, int, Path | None]) -> EpisodeResult:
    config, calibration, seed, index, log_path = args
    episode = Episode(config, calibration, seed, index)
    if log_path is None:
        return episode.run()
    from swabd.log.cycle_logger import CycleLogger
    from swabd.log.writer import LogWriter, check_disk_budget, default_metadata

    refusal = check_disk_budget(log_path, config.log)
    if refusal:
        raise ValueError(f"{log_path}: {refusal}; not starting")
    metadata = default_metadata(
        config_path=config.path,
        calibration_path=calibration_file(config),
        session={"command": "swabd sim", "seed": seed, "episode": index},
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


def summarise(results: list[EpisodeResult]) -> dict[str, object]:
    scored = [r for r in results if r.success] or results
    durations = [r.duration_s for r in scored]
    task_durations = [r.task_duration_s for r in scored]
    force_errors = [e for r in results for e in r.force_errors_n]
    blob_errors = [e for r in results for e in r.blob_errors_px]
    compute = [c for r in results for c in r.cycle_compute_s]
    sampling = [r.mean_sampling_force_n for r in results if math.isfinite(r.mean_sampling_force_n)]
    successes = sum(r.success for r in results)
    faults = Counter(r.fault_kind for r in results if r.fault_kind)

    def clean(x: float) -> float | None:
        return round(x, 6) if math.isfinite(x) else None

    return {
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
        "blob_centre_error_px": clean(_percentile(blob_errors, 50)),
        "realtime_factor": clean(
            sum(r.sim_time_s for r in results) / sum(r.wall_time_s for r in results)
        ),
        "cycle_compute_ms": {
            "median": clean(_percentile(compute, 50) * 1e3),
            "p99": clean(_percentile(compute, 99) * 1e3),
        },
        "faults": dict(sorted(faults.items())),
    }


def run_episodes(
    config: Config,
    episodes: int,
    seed: int,
    jobs: int,
    progress=None,
    log: Path | None = None,
) -> list[EpisodeResult]:
    calibration = load_calibration(config)
    tasks = [
        (config, calibration, seed, i, None if log is None else episode_log_path(log, i, episodes))
        for i in range(episodes)
    ]
    jobs = jobs or (os.cpu_count() or 1)
    if jobs <= 1 or episodes <= 1:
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


def recover_unfinished(directory: Path) -> None:
    """The start-up scan: logs left unfinished (SIGKILL, power loss) become valid files."""
    from swabd.log.recover import find_unfinished, recover

    for path in find_unfinished(directory):
        try:
            print(recover(path).summary(), file=sys.stderr)
        except ValueError as exc:  # unreadable: say so, keep going
            print(f"swabd: {exc}", file=sys.stderr)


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
    config: Config, episodes: int, seed: int, jobs: int, as_json: bool, log: str | None = None
) -> int:
    if episodes < 1:
        print("swabd: --episodes must be >= 1", file=sys.stderr)
        return 2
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
        print(_human_summary(summary))
        if log_path is not None:
            first = episode_log_path(log_path, 0, episodes)
            more = f" (and {episodes - 1} more beside it)" if episodes > 1 else ""
            print(f"log                 {first}{more}")
    return 0 if summary["successes"] == summary["episodes"] else 1


def _human_summary(s: dict[str, object]) -> str:
    d, td, c = s["duration_s"], s["task_duration_s"], s["cycle_compute_ms"]
    assert isinstance(d, dict) and isinstance(td, dict) and isinstance(c, dict)
    lines = [
        f"episodes            {s['episodes']}  (successes {s['successes']}, "
        f"rate {s['success_rate']})",
        f"peak contact force  {s['peak_force_n']} N",
        f"mean sampling force {s['mean_sampling_force_n']} N",
        f"sampling duration   median {d['median']} s, max {d['max']} s (APPROACH to DONE)",
        f"task duration       median {td['median']} s, max {td['max']} s (from start)",
        f"force estimate MAE  {s['force_estimate_mae_n']} N",
        f"blob centre error   {s['blob_centre_error_px']} px (median)",
        f"cycle compute       median {c['median']} ms, p99 {c['p99']} ms",
        f"real-time factor    {s['realtime_factor']}x",
        f"faults              {s['faults'] or 'none'}",
    ]
    return "\n".join(lines)


__all__ = ["Episode", "EpisodeResult", "asdict", "run_cli", "run_episodes", "summarise"]
