"""`swabd bench cycle`: the cycle's compute time, stage by stage, on rendered 640x480 frames.

Runs seeded simulated samplings (contact with every wall) and times every cycle's stages
(sense, perceive, decide, guard, smooth, act, record) with ``perf_counter_ns``. The simulator
renders each frame *before* the cycle asks for it, so the figures are the controller's own
work: cycles that process a new frame (extraction + Kalman update) and cycles that only
predict are reported separately. Prints numbers; asserts nothing (the machine is shared).
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.camera import OpenCvCamera
from hal_sim.camera_source import write_tactile_video
from swabd.app.registry import Config
from swabd.calibration.files import load_force
from swabd.control.cycle import STAGES
from swabd.control.loop import RealTimeLoop, RunningStats, prepare_process
from swabd.evaluation.simulate import Episode
from swabd.log.schemas import CYCLE_FIELDS
from swabd.log.topics import TOPIC_CYCLE
from swabd.log.writer import LogWriter
from swabd.sensing.perception import Capture, Perception


def _ms(values: list[float]) -> dict[str, float]:
    a = np.array(values) / 1e6
    return {
        "median": round(float(np.median(a)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "max": round(float(a.max()), 4),
    }


def bench_cycle(config: Config, min_cycles: int, seed: int) -> dict[str, object]:
    calibration = load_force(config)
    with_frame: list[list[int]] = []
    without: list[list[int]] = []
    episode = 0
    while len(with_frame) + len(without) < min_cycles:

        def on_record(record, _world) -> None:
            target = with_frame if record.percept.measurement is not None else without
            target.append(list(record.stage_ns))

        Episode(config, calibration, seed, episode).run(on_record, prerender=True)
        episode += 1
    frame_totals = [sum(s) for s in with_frame]
    plain_totals = [sum(s) for s in without]
    stages = {
        name: {
            "frame_median_ms": round(statistics.median(s[i] for s in with_frame) / 1e6, 4),
            "no_frame_median_ms": round(statistics.median(s[i] for s in without) / 1e6, 4),
        }
        for i, name in enumerate(STAGES)
    }
    return {
        "extractor": config.tactile.extractor,
        "cycles": len(with_frame) + len(without),
        "frame_cycles": len(with_frame),
        "episodes": episode,
        "total_ms": _ms(frame_totals),
        "no_frame_ms": _ms(plain_totals),
        "stages": stages,
    }


class _LoopWork:
    """One cycle's worth of real work for the loop benchmark: perception on the newest camera
    frame (extraction + Kalman) and, with logging, one cycle-sized record and its image."""

    def __init__(self, config: Config, camera, writer, perception) -> None:
        self.camera, self.writer, self.perception = camera, writer, perception
        sample = {"number": 0.125, "integer": 1, "boolean": False, "string": ""}
        self.template = {name: sample[kind] for name, kind in CYCLE_FIELDS.items()}
        self.sequence = 0

    def __call__(self, time_s: float) -> bool:
        frame = self.camera.latest()
        self.perception.step(time_s, frame, Capture.NONE)
        if self.writer is not None:
            self.sequence += 1
            t_ns = time.time_ns()
            message = dict(self.template, cycle=self.sequence, time_s=time_s)
            self.writer.log(TOPIC_CYCLE, t_ns, self.sequence, message)
            if frame is not None:
                self.writer.image(t_ns, self.sequence, frame.image)
        return True


def _period_ms(stats) -> dict[str, float]:
    s = stats.summary()
    return {k: round(s[k] / 1e3, 4) for k in ("median", "p99", "p999", "max")}


def bench_loop(config: Config, seconds: float) -> dict[str, object]:
    period = config.cycle.period_s
    cycles = int(seconds / period)
    results: dict[str, object] = {"seconds": seconds, "period_ms": period * 1e3}
    with tempfile.TemporaryDirectory() as tmp:
        video = Path(tmp) / "tactile.avi"
        write_tactile_video(
            video, config.sim.renderer, 4.0, config.camera.fps, np.random.default_rng(1)
        )
        camera_settings = dataclasses.replace(config.camera, source=str(video), loop_file=True)
        status = prepare_process(config.loop)
        results["realtime"] = status.line()
        with OpenCvCamera(camera_settings) as camera:
            perception = Perception(
                config.tactile, config.force, load_force(config), camera.negotiated()
            )
            # the bare-film reference is captured before timing, as PREPARE does before motion
            while perception.reference is None:
                perception.step(time.monotonic(), camera.latest(), Capture.REFERENCE)
                time.sleep(0.005)
            for name, logging_on in (("loop", True), ("no_logging", False), ("naive", True)):
                writer = None
                if logging_on:
                    writer = LogWriter(Path(tmp) / f"{name}.mcap", config.log, {})
                    writer.start()
                work = _LoopWork(config, camera, writer, perception)
                if name == "naive":
                    stats = RunningStats(config.loop.stats_max_us, config.loop.stats_bin_us)
                    previous = time.monotonic()
                    missed = 0
                    for _ in range(cycles):
                        time.sleep(period)
                        now = time.monotonic()
                        stats.add(abs(now - previous - period) * 1e6)
                        missed += (
                            int((now - previous) / period) - 1 if now - previous > 2 * period else 0
                        )
                        previous = now
                        work(now)
                    results[name] = {
                        "period_error_ms": _period_ms(stats),
                        "missed_deadlines": missed,
                    }
                else:
                    loop = RealTimeLoop(period, config.loop)
                    if writer is not None:
                        writer.gate = loop.wait_for_slack  # as the daemon does
                    loop_stats = loop.run(work, cycles=cycles)
                    results[name] = {
                        "period_error_ms": _period_ms(loop_stats.period_error_us),
                        "missed_deadlines": loop_stats.missed_deadlines,
                        "compute_ms": _period_ms(loop_stats.compute_us),
                    }
                if writer is not None:
                    writer.finish()
                    results[name]["log_dropped"] = writer.dropped  # type: ignore[index]  # results: JSON of object, this a dict
    ours, naive = results["loop"], results["naive"]
    ratio = naive["period_error_ms"]["p99"] / max(ours["period_error_ms"]["p99"], 1e-6)  # type: ignore[index]  # JSON of object: dicts
    results["naive_over_ours_p99"] = round(ratio, 1)
    return results


def run_cli(
    config: Config,
    what: str,
    cycles: int,
    seed: int,
    as_json: bool,
    seconds: float,
    extractor: str,
) -> int:
    if extractor:  # --extractor: override [tactile] extractor (the model loads as configured)
        config = config.replace("tactile", extractor=extractor)
    if what == "loop":
        result = bench_loop(config, seconds)
        if not as_json:
            for name in ("loop", "no_logging", "naive"):
                r = result[name]
                e = r["period_error_ms"]
                print(
                    f"{name:<11} period error p50 {e['median']} p99 {e['p99']} "
                    f"p99.9 {e['p999']} max {e['max']} ms, missed {r['missed_deadlines']}"
                )
        print(json.dumps(result))
        return 0
    result = bench_cycle(config, cycles, seed)
    if not as_json:
        t, n = result["total_ms"], result["no_frame_ms"]
        print(
            f"{result['cycles']} cycles ({result['frame_cycles']} with a new 640x480 frame), "
            f"{result['extractor']} extractor"
        )
        print(f"with a new frame  median {t['median']} ms  p99 {t['p99']} ms  max {t['max']} ms")
        print(f"predict only      median {n['median']} ms  p99 {n['p99']} ms  max {n['max']} ms")
        for name, s in result["stages"].items():
            print(
                f"  {name:<9} {s['frame_median_ms']:.4f} ms (frame)  "
                f"{s['no_frame_median_ms']:.4f} ms (predict)"
            )
    print(json.dumps(result))
    return 0
