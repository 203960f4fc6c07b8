"""Benchmark: renderer and contact extraction speed and accuracy at the configured resolution.

Run ``python tests/bench_tactile.py [frames]``. Prints median/p99/max times (ms) of
``TactileRenderer.render``, ``ContactExtractor.extract`` and ``BlobFilter.step`` over a moving,
growing blob with noise and lighting drift on, and the centre/radius errors against the
renderer's truth. Not a pytest test: timings on shared machines are for reading, not asserting.
"""

from __future__ import annotations

import math
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from hal_sim.renderer import BlobTruth, TactileRenderer
from hal_sim.settings import RendererSettings
from swabd.core.config import parse_section
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import BlobFilter, ContactExtractor, ReferenceBuilder, TactileSettings

ROOT = Path(__file__).resolve().parents[1]


def _stats(name: str, seconds: list[float]) -> None:
    ms = np.asarray(seconds) * 1e3
    print(
        f"{name:8s} median {np.median(ms):.3f} ms  p99 {np.percentile(ms, 99):.3f} ms  "
        f"max {ms.max():.3f} ms"
    )


def main(frames: int = 2000) -> None:
    raw = tomllib.loads((ROOT / "config.toml").read_text(encoding="utf-8"))
    tactile = parse_section(TactileSettings, raw["tactile"], "tactile")
    rset = parse_section(RendererSettings, raw["sim"]["renderer"], "sim.renderer")
    renderer = TactileRenderer(rset, np.random.default_rng(7))
    fps = 60.0
    builder = ReferenceBuilder(tactile)
    seq = 0
    while not builder.add(TactileFrame(renderer.render(None, seq / fps), seq, seq / fps)):
        seq += 1
    extractor = ContactExtractor(tactile, builder.result({"exposure": 100.0}))
    kalman = BlobFilter(tactile)
    cu, cv = tactile.sensing_centre_px
    reach = tactile.sensing_radius_px - tactile.mask_margin_px
    t_render, t_extract, t_filter = [], [], []
    err_c, err_r, statuses = [], [], {s: 0 for s in ContactStatus}
    for _ in range(frames):
        seq += 1
        t = seq / fps
        r = 8.0 + 16.0 * (1.0 + math.sin(0.7 * t))  # 8..40 px
        ring = max(reach - r - 3.0, 0.0) * (0.5 + 0.5 * math.sin(0.31 * t))
        truth = BlobTruth(cu + ring * math.cos(1.3 * t), cv + ring * math.sin(1.3 * t), r)
        a = time.perf_counter()
        image = renderer.render(truth, t)
        b = time.perf_counter()
        m = extractor.extract(TactileFrame(image, seq, t))
        c = time.perf_counter()
        kalman.step(t + 0.004, m)
        d = time.perf_counter()
        t_render.append(b - a)
        t_extract.append(c - b)
        t_filter.append(d - c)
        statuses[m.status] += 1
        if m.status is ContactStatus.CONTACT:
            err_c.append(math.hypot(m.x_px - truth.x_px, m.y_px - truth.y_px))
            err_r.append(abs(m.r_px - truth.r_px))
    print(f"{frames} frames {rset.image_width_px}x{rset.image_height_px}, blob r 8-40 px")
    _stats("render", t_render)
    _stats("extract", t_extract)
    _stats("filter", t_filter)
    ec, er = np.asarray(err_c), np.asarray(err_r)
    print(f"status   {', '.join(f'{k.value} {v}' for k, v in statuses.items())}")
    print(
        f"centre error median {np.median(ec):.3f} px  p99 {np.percentile(ec, 99):.3f} px  "
        f"max {ec.max():.3f} px"
    )
    print(
        f"radius error median {np.median(er):.3f} px  p99 {np.percentile(er, 99):.3f} px  "
        f"max {er.max():.3f} px"
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000)
