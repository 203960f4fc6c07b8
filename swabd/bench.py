"""`swabd bench cycle`: the cycle's compute time, stage by stage, on rendered 640x480 frames.

Runs seeded simulated samplings (contact with every wall) and times every cycle's stages
(sense, perceive, decide, guard, smooth, act, record) with ``perf_counter_ns``. The simulator
renders each frame *before* the cycle asks for it, so the figures are the controller's own
work: cycles that process a new frame (extraction + Kalman update) and cycles that only
predict are reported separately. Prints numbers; asserts nothing (the machine is shared).
"""

from __future__ import annotations

import json
import statistics

import numpy as np

from swabd.config import Config
from swabd.cycle import STAGES
from swabd.simulate import Episode, load_calibration


def _ms(values: list[float]) -> dict[str, float]:
    a = np.array(values) / 1e6
    return {
        "median": round(float(np.median(a)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "max": round(float(a.max()), 4),
    }


def bench_cycle(config: Config, min_cycles: int, seed: int) -> dict[str, object]:
    calibration = load_calibration(config)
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
        "cycles": len(with_frame) + len(without),
        "frame_cycles": len(with_frame),
        "episodes": episode,
        "total_ms": _ms(frame_totals),
        "no_frame_ms": _ms(plain_totals),
        "stages": stages,
    }


def run_cli(config: Config, what: str, cycles: int, seed: int, as_json: bool) -> int:
    if what != "cycle":
        print(f"swabd: bench {what!r}: not available (cycle)")
        return 2
    result = bench_cycle(config, cycles, seed)
    if not as_json:
        t, n = result["total_ms"], result["no_frame_ms"]
        print(f"{result['cycles']} cycles ({result['frame_cycles']} with a new 640x480 frame)")
        print(f"with a new frame  median {t['median']} ms  p99 {t['p99']} ms  max {t['max']} ms")
        print(f"predict only      median {n['median']} ms  p99 {n['p99']} ms  max {n['max']} ms")
        for name, s in result["stages"].items():
            print(
                f"  {name:<9} {s['frame_median_ms']:.4f} ms (frame)  "
                f"{s['no_frame_median_ms']:.4f} ms (predict)"
            )
    print(json.dumps(result))
    return 0
