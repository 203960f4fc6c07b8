"""Figures of a contact FCN on a held-out labelled set, without torch: ``swabd tactile
evaluate``'s (:mod:`swabd.evaluation.tactile_eval`: detection, centre error median / p90 in px
and over the radius, radius error, false contacts, INVALID reasons, time per frame, beside the
reference-difference baseline), on

- a rendered held-out set: ``swabd tactile render --model photometric --lighting varied
  --shape ellipse`` with a seed far from the training seeds (film appearances, strips and
  rear-end shapes the network never saw), written to a temporary folder; or
- a dataset folder (e.g. labelled real frames held out from fine-tuning).
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Any

from swabd.evaluation.tactile_dataset import load_dataset
from swabd.evaluation.tactile_eval import evaluate as evaluate_dataset
from swabd.evaluation.tactile_render import render_dataset
from training import data

#: held-out seeds are far from the training seeds (training uses seed, seed + 1 for val)
HELD_OUT_SEED_OFFSET = 1000


def held_out(
    config: Path, out: Path, seed: int, frames: int, looks: int, shape: str = "ellipse"
) -> Path:
    """Render the held-out photometric set into ``out``."""
    tactile, renderer = data.load_settings(config)
    render_dataset(
        out,
        tactile,
        dataclasses.replace(renderer, model="photometric"),
        frames=frames,
        seed=seed + HELD_OUT_SEED_OFFSET,
        no_contact_fraction=0.2,
        lighting="varied",
        shape=shape,
        devices=looks,
    )
    return out


def evaluate(
    config: Path,
    model: Path,
    backend: str,
    seed: int,
    frames: int,
    looks: int,
    dataset: Path | None = None,
) -> dict[str, Any]:
    """The fcn extractor with ``model`` (and the baseline) on ``dataset`` or a rendered
    held-out set."""
    tactile, _ = data.load_settings(config)
    settings = dataclasses.replace(
        tactile, extractor="fcn", fcn_model_file=str(model), fcn_backend=backend
    )
    if dataset is not None:
        return evaluate_dataset(load_dataset(dataset), settings, "fcn")
    with tempfile.TemporaryDirectory(prefix="fcn_held_out_") as tmp:
        root = held_out(config, Path(tmp) / "held_out", seed, frames, looks)
        result = evaluate_dataset(load_dataset(root), settings, "fcn")
    result["dataset"] = (
        f"rendered: photometric, lighting varied ({looks} looks), shape ellipse, "
        f"seed {seed + HELD_OUT_SEED_OFFSET}, {frames} frames"
    )
    return result
