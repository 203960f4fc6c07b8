"""Benchmark (prints numbers, asserts nothing): the cost of logging in a stepped simulation.

For one logged sampling: the time the cycle spends handing its record to the log writer
(building the flat message and enqueuing it, the pose and the image), per cycle, and the log's
size per minute of sampling, images included.

    .venv/bin/python tests/bench_log_sim.py [--episodes N] [--seed S]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from swabd.app.registry import load
from swabd.calibration.files import force_file, load_force
from swabd.evaluation.simulate import Episode
from swabd.log.cycle_logger import CycleLogger
from swabd.log.writer import LogWriter, default_metadata

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    config = load(ROOT / "config.toml")
    calibration = load_force(config)
    costs: list[float] = []
    sizes, minutes = 0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(args.episodes):
            path = Path(tmp) / f"e{index}.mcap"
            meta = default_metadata(config_path=config.path, calibration_path=force_file(config))
            writer = LogWriter(path, config.log, meta)
            writer.start()
            limits = (config.safety.soft_force_limit_n, config.safety.hard_force_limit_n)
            logger = CycleLogger(writer, time.time_ns(), limits)

            def on_record(record, _world, logger=logger) -> None:
                t0 = time.perf_counter_ns()
                logger.record(record)
                costs.append((time.perf_counter_ns() - t0) / 1e3)

            result = Episode(config, calibration, args.seed, index).run(on_record)
            writer.finish()
            sizes += sum(p.stat().st_size for p in writer.paths)
            minutes += result.sim_time_s / 60.0
    c = np.array(costs)
    print(f"{len(c)} cycles logged over {args.episodes} episodes")
    print(
        f"per-cycle logging cost (message + pose + image, enqueue): median {np.median(c):.1f} us"
        f"  p99 {np.percentile(c, 99):.1f} us  max {c.max():.1f} us"
    )
    rate = config.log.image_rate_hz
    print(f"log size: {sizes / minutes / 1e6:.1f} MB per minute of sampling (images {rate} Hz)")


if __name__ == "__main__":
    main()
