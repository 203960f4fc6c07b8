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
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import cv2
import numpy as np

from drivers.camera import OpenCvCamera
from hal_sim.camera_source import write_tactile_video
from hal_sim.patient import nominal_patient
from hal_sim.world import SimWorld
from swabd.app.registry import Config
from swabd.calibration.arm_lag import ArmLagResult, measure_arm_lag
from swabd.calibration.files import load_force
from swabd.control.cycle import STAGES, CycleRecord
from swabd.control.loop import RealTimeLoop, RunningStats, prepare_process
from swabd.core.hal import Camera
from swabd.evaluation.simulate import Episode, attach_stepped_piper
from swabd.log.live import LiveFeed
from swabd.log.schemas import CYCLE_FIELDS
from swabd.log.topics import TOPIC_CYCLE
from swabd.log.writer import LogWriter
from swabd.sensing.perception import Capture, Perception


class Spread(TypedDict):
    """A distribution's median, 99th percentile and maximum, ms."""

    median: float
    p99: float
    max: float


class StageMedians(TypedDict):
    frame_median_ms: float
    no_frame_median_ms: float


class CycleBench(TypedDict):
    """`swabd bench cycle`'s JSON line."""

    extractor: str
    cycles: int
    frame_cycles: int
    episodes: int
    total_ms: Spread
    no_frame_ms: Spread
    stages: dict[str, StageMedians]  # per STAGES name


class PeriodSpread(TypedDict):
    """The loop's period error (or compute time), ms."""

    median: float
    p99: float
    p999: float
    max: float


class LoopRun(TypedDict):
    period_error_ms: PeriodSpread
    missed_deadlines: int
    compute_ms: NotRequired[PeriodSpread]  # the real-time loop's (not the naive one's)
    log_dropped: NotRequired[int]  # with logging
    log_dropped_bytes: NotRequired[int]  # their frame bytes
    live_sent_lines: NotRequired[int]  # --live: what the feed sent, and to whom
    live_superseded: NotRequired[int]
    live_clients: NotRequired[int]
    probe: NotRequired[dict[str, int]]  # what the console viewer and Foxglove client received


class LoopBench(TypedDict):
    """`swabd bench loop`'s JSON line."""

    seconds: float
    period_ms: float
    realtime: str
    loop: LoopRun
    no_logging: LoopRun
    naive: LoopRun
    naive_over_ours_p99: float
    live: NotRequired[LoopRun]  # --live: "loop" with the feed, a console and a Foxglove client
    live_over_loop_p99: NotRequired[float]
    live_minus_loop_p99_ms: NotRequired[float]


def _ms(values: Sequence[float]) -> Spread:
    a = np.array(values) / 1e6
    return {
        "median": round(float(np.median(a)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "max": round(float(a.max()), 4),
    }


def bench_cycle(config: Config, min_cycles: int, seed: int) -> CycleBench:
    # OpenCV's worker threads as the daemon sets them (prepare_process): 1 = the cycle's
    # thread alone; without it a split image operation waits on a worker the shared machine
    # has not scheduled (colour extractor, load ~12: perceive median 0.8 -> 8 ms)
    cv2.setNumThreads(config.loop.opencv_threads)
    calibration = load_force(config)
    with_frame: list[list[int]] = []
    without: list[list[int]] = []
    episode = 0
    while len(with_frame) + len(without) < min_cycles:

        def on_record(record: CycleRecord, _world: SimWorld) -> None:
            target = with_frame if record.percept.measurement is not None else without
            target.append(list(record.stage_ns))

        Episode(config, calibration, seed, episode).run(on_record, prerender=True)
        episode += 1
    frame_totals = [sum(s) for s in with_frame]
    plain_totals = [sum(s) for s in without]
    stages: dict[str, StageMedians] = {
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

    def __init__(
        self,
        config: Config,
        camera: Camera,
        writer: LogWriter | None,
        perception: Perception,
        feed: LiveFeed | None = None,
    ) -> None:
        self.camera, self.writer, self.perception = camera, writer, perception
        self.feed = feed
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
            if self.feed is not None:  # as CycleLogger hands the daemon's record to it
                image = None if frame is None else frame.image
                self.feed.offer(t_ns, self.sequence, message, image, _POSE)
        return True


_POSE = ((0.0, 0.0, 0.2), (0.0, 0.0, 0.0))  # the bench's arm pose for the live feed


def _start_clients(config: Config, feed_path: Path, tmp: Path) -> list[Any]:
    """``swabd console`` (with Foxglove) on the feed, and a probe process that loads it as a
    page and a Foxglove client do; returns once both are connected."""
    console = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "swabd",
            "console",
            "--config",
            str(config.path.resolve()),
            "--control-socket",
            str(tmp / "no-daemon.sock"),  # no daemon: the page shows it unreachable
            "--live-socket",
            str(feed_path),
            "--port",
            "0",
            "--foxglove-port",
            "0",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert console.stdout is not None
    url = console.stdout.readline().split()[-1]
    foxglove_url = console.stdout.readline().split()[-1]
    probe = subprocess.Popen(
        [sys.executable, "-m", "swabd.app.console_probe", url, foxglove_url],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert probe.stdout is not None
    probe.stdout.readline()  # "connected"
    return [console, probe]


def _period_ms(stats: RunningStats) -> PeriodSpread:
    s = stats.summary()
    return {
        "median": round(s["median"] / 1e3, 4),
        "p99": round(s["p99"] / 1e3, 4),
        "p999": round(s["p999"] / 1e3, 4),
        "max": round(s["max"] / 1e3, 4),
    }


def bench_loop(config: Config, seconds: float, live: bool = False) -> LoopBench:
    """The loop's period error: ours with logging, without, a naive sleep loop; with
    ``live`` also ours with logging and the live feed, a console and a Foxglove client
    connected (docs/console.md)."""
    period = config.cycle.period_s
    cycles = int(seconds / period)
    runs: dict[str, LoopRun] = {}
    with tempfile.TemporaryDirectory() as tmp:
        video = Path(tmp) / "tactile.avi"
        write_tactile_video(
            video, config.sim.renderer, 4.0, config.camera.fps, np.random.default_rng(1)
        )
        camera_settings = dataclasses.replace(config.camera, source=str(video), loop_file=True)
        status = prepare_process(config.loop)
        realtime = status.line()
        with OpenCvCamera(camera_settings) as camera:
            perception = Perception(
                config.tactile, config.force, load_force(config), camera.negotiated()
            )
            # the bare-film reference is captured before timing, as PREPARE does before motion
            while perception.reference is None:
                perception.step(time.monotonic(), camera.latest(), Capture.REFERENCE)
                time.sleep(0.005)
            names = [("loop", True), ("no_logging", False), ("naive", True)]
            if live:
                names.insert(1, ("live", True))  # beside "loop", under the same load
            for name, logging_on in names:
                writer: LogWriter | None = None
                if logging_on:
                    writer = LogWriter(Path(tmp) / f"{name}.mcap", config.log, {})
                    writer.start()
                feed: LiveFeed | None = None
                clients: list[Any] = []
                if name == "live":
                    live_settings = dataclasses.replace(
                        config.live, socket_path=str(Path(tmp) / "live.sock")
                    )
                    feed = LiveFeed(live_settings)
                    feed.start()
                    feed_path = Path(live_settings.socket_path)
                    clients = _start_clients(config, feed_path, Path(tmp))
                work = _LoopWork(config, camera, writer, perception, feed)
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
                    run: LoopRun = {
                        "period_error_ms": _period_ms(stats),
                        "missed_deadlines": missed,
                    }
                else:
                    loop = RealTimeLoop(period, config.loop)
                    if writer is not None:
                        writer.gate = loop.wait_for_slack  # as the daemon does
                    if feed is not None:
                        feed.gate = loop.wait_for_slack
                    loop_stats = loop.run(work, cycles=cycles)
                    run = {
                        "period_error_ms": _period_ms(loop_stats.period_error_us),
                        "missed_deadlines": loop_stats.missed_deadlines,
                        "compute_ms": _period_ms(loop_stats.compute_us),
                    }
                if writer is not None:
                    writer.finish()
                    run["log_dropped"] = writer.dropped
                    run["log_dropped_bytes"] = writer.dropped_bytes
                if feed is not None:
                    run["live_clients"] = feed.clients
                    run["live_sent_lines"] = feed.sent_lines
                    run["live_superseded"] = feed.superseded
                    console, probe = clients
                    probe.send_signal(signal.SIGTERM)  # it prints its counts and ends
                    out, _ = probe.communicate(timeout=30.0)
                    run["probe"] = json.loads(out.strip().splitlines()[-1])
                    console.terminate()
                    console.wait(30.0)
                    feed.close()
                runs[name] = run
    ours, naive = runs["loop"], runs["naive"]
    ratio = naive["period_error_ms"]["p99"] / max(ours["period_error_ms"]["p99"], 1e-6)
    result: LoopBench = {
        "seconds": seconds,
        "period_ms": period * 1e3,
        "realtime": realtime,
        "loop": ours,
        "no_logging": runs["no_logging"],
        "naive": naive,
        "naive_over_ours_p99": round(ratio, 1),
    }
    if live:
        with_live = runs["live"]
        result["live"] = with_live
        p99 = with_live["period_error_ms"]["p99"] / max(ours["period_error_ms"]["p99"], 1e-6)
        result["live_over_loop_p99"] = round(p99, 2)
        difference = with_live["period_error_ms"]["p99"] - ours["period_error_ms"]["p99"]
        result["live_minus_loop_p99_ms"] = round(difference, 4)  # a ratio of µs can mislead
    return result


def bench_arm_lag(config: Config, seed: int = 1) -> ArmLagResult:
    """`swabd bench arm-lag` against the simulated Piper: the daemon's driver (stepped, its
    [arm] follower_lag_s as configured) on the simulated controller, no patient in reach
    (the arm at home, 0.2 m before the mouth, moves away from it)."""
    world = SimWorld(config.sim, nominal_patient(config.sim), np.random.default_rng(seed))
    _link, arm = attach_stepped_piper(world, config.arm)
    arm.open()
    arm.activate()
    period_s = config.cycle.period_s
    world.advance(0.1)
    arm.enable()
    deadline_s = world.time_s + config.arm.enable_timeout_s
    while not ((state := arm.state()) is not None and state.enabled):
        if world.time_s > deadline_s:
            raise RuntimeError(f"arm-lag: the simulated arm did not enable ({arm.link_fault()})")
        world.advance(world.time_s + period_s)
    try:
        return measure_arm_lag(
            arm,
            lambda: world.time_s,
            world.advance,
            period_s,
            config.arm.follower_lag_s,
            config.safety.arm_response_delay_s,
        )
    finally:
        arm.close()


def run_cli(
    config: Config,
    what: str,
    cycles: int,
    seed: int,
    as_json: bool,
    seconds: float,
    extractor: str,
    live: bool = False,
) -> int:
    if extractor:  # --extractor: override [tactile] extractor (the model loads as configured)
        config = config.replace("tactile", extractor=extractor)
    if what == "arm-lag":
        lag = dataclasses.asdict(bench_arm_lag(config, seed))
        if not as_json:
            print(
                f"follower lag {lag['follower_lag_s'] * 1e3:.1f} ms ([arm] follower_lag_s = "
                f"{lag['lead_s']}): ramp lag {lag['ramp_lag_s'] * 1e3:.1f} ms - dead time "
                f"{lag['dead_time_s'] * 1e3:.1f} ms - hold {lag['hold_lag_s'] * 1e3:.1f} ms "
                f"+ lead; ramp error {lag['ramp_error_m'] * 1e3:.3f} mm"
            )
            print(
                f"velocity step: delay {lag['velocity_delay_s'] * 1e3:.0f} ms + lag "
                f"{lag['velocity_time_constant_s'] * 1e3:.0f} ms; with the tracking model's "
                f"delay {lag['response_delay_s'] * 1e3:.0f} ms: lag "
                f"{lag['velocity_time_constant_at_delay_s'] * 1e3:.0f} ms"
            )
        print(json.dumps({k: round(v, 6) for k, v in lag.items()}))
        return 0
    if what == "loop":
        loop = bench_loop(config, seconds, live)
        if not as_json:
            shown = [("loop", loop["loop"])]
            if "live" in loop:
                shown.append(("live", loop["live"]))
            shown += [("no_logging", loop["no_logging"]), ("naive", loop["naive"])]
            for name, r in shown:
                e = r["period_error_ms"]
                print(
                    f"{name:<11} period error p50 {e['median']} p99 {e['p99']} "
                    f"p99.9 {e['p999']} max {e['max']} ms, missed {r['missed_deadlines']}"
                )
        print(json.dumps(loop))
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
