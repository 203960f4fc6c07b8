"""Benchmark: the CPU time of ``extract`` on the frames of `swabd bench cycle`'s episodes.

Run ``python tests/bench_perceive.py [--extractor colour|classical|fcn] [--episodes 1]``.
Runs the seeded episodes `swabd bench cycle` runs (the configured renderer, seed 1), keeps
their frames and the bare-film reference the daemon's perception captured, then extracts
every frame again with a fresh extractor (tracking as in the cycle) and prints the median and
p99 of the calling thread's CPU time (``time.thread_time_ns``) per frame, tracked frames and
acquisitions apart. The CPU time, unlike `swabd bench cycle`'s wall clock, leaves out the
waits of a loaded shared machine (other processes' time slices). Not a pytest test: timings
are for reading, not asserting.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from swabd.app.registry import load
from swabd.calibration.files import load_force
from swabd.control.cycle import CycleRecord
from swabd.core.hal import TactileFrame
from swabd.evaluation.simulate import Episode
from swabd.sensing.perception import Perception
from swabd.sensing.tactile import ReferenceFrame
from swabd.sensing.tactile_fcn import extractor_factory

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--extractor", default="", help="default: [tactile] extractor")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    config = load(ROOT / "config.toml")
    if args.extractor:
        config = config.replace("tactile", extractor=args.extractor)
    cv2.setNumThreads(config.loop.opencv_threads)  # as the daemon and `swabd bench cycle`
    references: list[ReferenceFrame] = []
    frames: list[tuple[int, TactileFrame]] = []
    set_reference = Perception.set_reference

    def keep_reference(self: Perception, reference: ReferenceFrame) -> None:
        references.append(reference)
        set_reference(self, reference)

    def keep_frame(record: CycleRecord, _world: object) -> None:
        if record.frame is not None and references:
            frames.append((len(references) - 1, record.frame))

    Perception.set_reference = keep_reference  # type: ignore[method-assign]
    try:
        calibration = load_force(config)
        for episode in range(args.episodes):
            Episode(config, calibration, args.seed, episode).run(keep_frame, prerender=True)
    finally:
        Perception.set_reference = set_reference  # type: ignore[method-assign]
    make = extractor_factory(config.tactile)
    for _run in range(2):  # the first run warms up (imports, the model's first inference)
        times: list[int] = []
        tracked: list[bool] = []
        statuses: dict[str, int] = {}
        current, extractor = -1, None
        for index, frame in frames:
            if index != current:
                current, extractor = index, make(references[index])
            assert extractor is not None
            start = time.thread_time_ns()
            m = extractor.extract(frame)
            times.append(time.thread_time_ns() - start)
            tracked.append(bool(getattr(extractor, "tracked", False)))
            statuses[m.status.value] = statuses.get(m.status.value, 0) + 1
    ms = np.asarray(times) / 1e6
    on = np.asarray(tracked)
    print(f"extractor {config.tactile.extractor}: {len(ms)} frames {statuses}, tracked {on.sum()}")
    for name, part in (("all", ms), ("tracked", ms[on]), ("acquired", ms[~on])):
        if part.size:
            print(
                f"  {name:9s} CPU ms per frame: median {np.median(part):.3f}"
                f"  p99 {np.percentile(part, 99):.3f}  (n {part.size})"
            )


if __name__ == "__main__":
    main()
