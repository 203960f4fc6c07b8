"""Cost of LogWriter.log() in the cycle: median, p99 and max over 100k enqueues (prints numbers).

Run: .venv/bin/python tests/bench_log.py   (not collected by pytest)

The writer thread runs meanwhile (serialising, compressing, writing to a temporary file), so
the numbers include the interference it causes (GIL hand-overs) at 125 Hz-like load.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swabd.app.registry import load_section  # noqa: E402
from swabd.log.schemas import CYCLE_FIELDS  # noqa: E402
from swabd.log.topics import TOPIC_CYCLE  # noqa: E402
from swabd.log.writer import LogSettings, LogWriter  # noqa: E402


def main(n: int = 100_000) -> None:
    if "--switch-interval" in sys.argv:  # e.g. --switch-interval 0.0005, as a real-time process
        sys.setswitchinterval(float(sys.argv[sys.argv.index("--switch-interval") + 1]))
    print(f"sys.getswitchinterval() = {sys.getswitchinterval() * 1e3:.1f} ms")
    settings = load_section(ROOT / "config.toml", LogSettings)
    values = {"number": 0.125, "integer": 7, "boolean": True, "string": "sample"}
    base = {k: values[v] for k, v in CYCLE_FIELDS.items()}
    records = [dict(base, cycle=i) for i in range(1000)]  # built outside the timed region
    frame = np.full((480, 640, 3), 120, np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        writer = LogWriter(path, settings, {})
        writer.start()
        log, image, pose = writer.log, writer.image, writer.pose
        clock = time.perf_counter_ns
        log_ns = np.empty(n, np.int64)
        cycle_ns = np.empty(n, np.int64)
        t0 = time.time_ns()
        for i in range(n):
            t = t0 + i * 8_000_000
            a = clock()
            log(TOPIC_CYCLE, t, i, records[i % 1000])
            b = clock()
            pose(t, i, (0.1, 0.2, 0.3), (0.0, 0.0, 0.1))
            image(t, i, frame)
            c = clock()
            log_ns[i] = b - a
            cycle_ns[i] = c - a
            if i % 16 == 0:
                time.sleep(0.002)  # let the writer thread keep up (it does at 125 Hz)
        writer.finish()
        size = sum(p.stat().st_size for p in writer.paths)
        dropped = writer.dropped
    for name, values_ns in (("log()", log_ns), ("log()+pose()+image()", cycle_ns)):
        us = values_ns / 1000.0
        print(
            f"{name:>22}: median {np.median(us):.2f} us, p99 {np.percentile(us, 99):.2f} us, "
            f"max {us.max():.1f} us over {n} calls"
        )
    minutes = n * 0.008 / 60
    print(
        f"file: {size / 1e6:.1f} MB for {minutes:.1f} min of log time at 125 Hz "
        f"({size / 1e6 / minutes:.1f} MB/min, uniform test image), dropped {dropped}"
    )


if __name__ == "__main__":
    main()
