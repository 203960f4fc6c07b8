"""Metrics of a contact FCN on a seeded, held-out rendered set, without torch.

- segmentation (the network alone, through the chosen backend): pixel accuracy over all cells
  and over film cells, IoU of the contact cells (over the frames with a blob), per hard case;
- extraction (the whole extractor, classical and fcn on the same frames): statuses per hard
  case, blob centre and radius error against the renderer's truth, time per frame.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from hal_sim.settings import RendererSettings
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import ContactExtractor, TactileSettings
from swabd.sensing.tactile_fcn import ContactModel, FcnContactExtractor
from training import data

#: Held-out seeds are far from the training seeds (training uses seed, seed + 1 for val).
HELD_OUT_SEED_OFFSET = 1000


def _round(x: float, n: int = 4) -> float:
    return round(float(x), n)


def segmentation_metrics(
    model: ContactModel, samples: list[data.Sample], devices: list[data.Device]
) -> dict[str, object]:
    """Pixel accuracy and IoU at the network's cells, threshold p = 0.5 (logit 0)."""
    total: dict[str, list[int]] = {}

    def add(kind: str, values: tuple[int, ...]) -> None:
        acc = total.setdefault(kind, [0, 0, 0, 0, 0, 0])
        for i, v in enumerate(values):
            acc[i] += v

    for s in samples:
        device = devices[s.device]
        blob, _ = device.extractor.network_input(s.image)
        predicted = model.run(blob) > 0.0
        truth = data.truth_cells(device.extractor, device.renderer_settings, s.truth) > 0.5
        film = blob[0, 1] > 0.5
        correct = predicted == truth
        values = (
            int(correct.sum()),
            int(correct.size),
            int(correct[film].sum()),
            int(film.sum()),
            int((predicted & truth).sum()) if s.truth is not None else 0,
            int((predicted | truth).sum()) if s.truth is not None else 0,
        )
        add("all", values)
        add(s.kind, values)
    out: dict[str, object] = {}
    for kind, (ok, n, ok_film, n_film, inter, union) in total.items():
        out[kind] = {
            "pixel_accuracy": _round(ok / n, 5),
            "film_pixel_accuracy": _round(ok_film / n_film, 5),
            "iou": _round(inter / union, 4) if union else None,
        }
    return out


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p95": None, "max": None}
    a = np.asarray(values)
    return {
        "median": _round(np.median(a)),
        "p95": _round(np.percentile(a, 95)),
        "max": _round(a.max()),
    }


def extraction_metrics(
    tactile: TactileSettings,
    model: ContactModel,
    samples: list[data.Sample],
    devices: list[data.Device],
) -> dict[str, object]:
    """Both extractors on the same frames: statuses, blob errors, time per frame (ms)."""
    results: dict[str, object] = {}
    for name in ("classical", "fcn"):
        extractors = [
            ContactExtractor(tactile, d.reference)
            if name == "classical"
            else FcnContactExtractor(tactile, d.reference, model)
            for d in devices
        ]
        statuses: dict[str, dict[str, int]] = {}
        centre: dict[str, list[float]] = {}
        radius: dict[str, list[float]] = {}
        times: list[float] = []
        for k, s in enumerate(samples):
            frame = TactileFrame(s.image, k + 1, (k + 1) / 60.0)
            t0 = time.perf_counter()
            m = extractors[s.device].extract(frame)
            times.append(time.perf_counter() - t0)
            counts = statuses.setdefault(s.kind, dict.fromkeys(("contact", "no_contact"), 0))
            key = m.status.value if m.status is not ContactStatus.INVALID else m.reason
            key = key.split(" (")[0]
            counts[key] = counts.get(key, 0) + 1
            if m.status is ContactStatus.CONTACT and s.truth is not None:
                err = math.hypot(m.x_px - s.truth.x_px, m.y_px - s.truth.y_px)
                centre.setdefault(s.kind, []).append(err)
                radius.setdefault(s.kind, []).append(abs(m.r_px - s.truth.r_px))
        ms = np.asarray(times) * 1e3
        results[name] = {
            "statuses": statuses,
            "centre_error_px": {k: _stats(v) for k, v in centre.items()},
            "radius_error_px": {k: _stats(v) for k, v in radius.items()},
            "time_ms": {
                "median": _round(np.median(ms)),
                "p99": _round(np.percentile(ms, 99)),
                "max": _round(ms.max()),
            },
        }
    return results


def held_out(
    tactile: TactileSettings, renderer: RendererSettings, seed: int, per_kind: int, devices: int
) -> tuple[list[data.Sample], list[data.Device]]:
    """``per_kind`` frames of each hard case (data.KINDS), on ``devices`` film appearances
    (the configured one and varied ones not seen in training)."""
    base = seed + HELD_OUT_SEED_OFFSET
    devs = data.make_devices(tactile, renderer, base, devices)
    rng = np.random.default_rng([base, 2])
    samples = [
        data.make_sample(rng, tactile, devs, kind) for kind in data.KINDS for _ in range(per_kind)
    ]
    return samples, devs


def evaluate(
    config: Path,
    model_file: Path,
    backend: str,
    seed: int,
    per_kind: int,
    devices: int,
    extraction: bool = True,
) -> dict[str, object]:
    tactile, renderer = data.load_settings(config)
    model = ContactModel(model_file, backend)
    samples, devs = held_out(tactile, renderer, seed, per_kind, devices)
    result: dict[str, object] = {
        "model": str(model_file),
        "backend": backend,
        "held_out_frames": len(samples),
        "per_kind": per_kind,
        "devices": devices,
        "seed": seed + HELD_OUT_SEED_OFFSET,
        "segmentation": segmentation_metrics(model, samples, devs),
    }
    if extraction:
        result["extraction"] = extraction_metrics(tactile, model, samples, devs)
    return result
