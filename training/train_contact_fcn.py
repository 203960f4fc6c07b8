"""Train the contact FCN on rendered tactile frames (or fine-tune it on a labelled dataset),
export it to ONNX with its sidecar.

    nice -n 10 python -m training.train_contact_fcn            # train, export, evaluate
    nice -n 10 python -m training.train_contact_fcn --fine-tune DATASET --out my.onnx
    python -m training.train_contact_fcn --evaluate [--model M] [--eval-dataset DATASET]
    python -m training.train_contact_fcn --smoke --out /tmp/m.onnx   # one tiny epoch

``--fine-tune`` takes a dataset folder as ``swabd tactile record`` writes it and ``swabd
tactile import`` labels it (COCO ``annotations.json``); it starts from the shipped model (or
``--init``), holds every 5th frame out for validation and mixes ``--mix`` rendered frames in.

Training needs the ``train`` extra (torch, onnx); ``--evaluate`` needs neither (OpenCV's DNN
module, or onnxruntime with ``--backend onnxruntime``). Deterministic for a seed on one
machine (torch's CPU kernels, 2 threads). docs/fcn.md has the architecture and the numbers.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from swabd.core.config import ConfigError
from swabd.core.errors import DataError
from swabd.sensing.tactile_fcn import (
    DEFAULT_MODEL,
    INPUT_CHANNELS,
    OUTPUT_CHANNELS,
    SIDECAR_FORMAT_VERSION,
    ContactModel,
    sidecar_path,
)
from training import data
from training.evaluate import evaluate

# torch is the `train` extra, imported here alone: --evaluate (and the tests) run without it,
# training says so in one line (main)
try:
    import torch
    from torch import nn
except ImportError:
    TORCH_MISSING = "training needs torch: pip install 'swabd[train]'"
else:
    TORCH_MISSING = ""

ROOT = Path(__file__).resolve().parents[1]
MODEL_VERSION = "2"
#: the input channels' scale in training (magnitude ~0.1-0.6 at a press's edge, grey change
#: ~0.1-0.4, film fraction 0-1): ~1 for the optimiser, folded into the first convolution
INPUT_SCALE = (3.0, 5.0, 1.0)


def _network(widths: tuple[int, int]):
    """The FCN: a stride-2 3x3 convolution, two dilated 3x3 convolutions (dilation 2 and 4:
    receptive field 27 input cells, ~220 px, context to tell a press from a fold or a lighting
    change), a 1x1 head: per output cell a contact logit and its vote (centre offset u, v,
    radius, in output cells). Four convolutions: in OpenCV's DNN module the per-layer overhead,
    not the arithmetic, sets the time. Defined when called: ``nn.Module`` exists only with the
    training extra."""
    a, b = widths

    class ContactFcn(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            scale = torch.tensor(INPUT_SCALE).reshape(1, len(INPUT_SCALE), 1, 1)
            self.register_buffer("scale", scale)
            self.scaled = True  # False once the scale is folded into ``down``
            self.down = nn.Conv2d(INPUT_CHANNELS, a, 3, stride=2, padding=1)
            self.dilated2 = nn.Conv2d(a, b, 3, padding=2, dilation=2)
            self.dilated4 = nn.Conv2d(b, b, 3, padding=4, dilation=4)
            self.head = nn.Conv2d(b, OUTPUT_CHANNELS, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = torch.relu(self.down(x * self.scale if self.scaled else x))
            y = torch.relu(self.dilated2(y))
            y = torch.relu(self.dilated4(y))
            return self.head(y)

        def fold_scale(self) -> None:
            with torch.no_grad():
                self.down.weight *= self.scale.reshape(1, -1, 1, 1)
            self.scaled = False

        def load_onnx(self, path: Path) -> None:
            """Weights from an exported model (its folded scale unfolded again)."""
            import onnx
            from onnx import numpy_helper

            weights = {
                i.name: numpy_helper.to_array(i) for i in onnx.load(str(path)).graph.initializer
            }
            state = self.state_dict()
            for name in state:
                if name == "scale":
                    continue
                if name not in weights:
                    raise ValueError(f"{path}: no weight {name!r} (another architecture?)")
                value = torch.from_numpy(weights[name].copy())
                if value.shape != state[name].shape:
                    raise ValueError(
                        f"{path}: {name} is {tuple(value.shape)}, the network's "
                        f"{tuple(state[name].shape)} (pass the same --widths)"
                    )
                state[name] = value
            state["down.weight"] = state["down.weight"] / self.scale.reshape(1, -1, 1, 1)
            self.load_state_dict(state)

    return ContactFcn()


def _loss(out, target, pos_weight: float, vote_weight: float):
    """Binary cross-entropy on the soft cell coverage (contact cells weighted ``pos_weight``)
    + soft Dice of the contact class (the blob covers ~1 % of the cells: both keep small blobs
    from being ignored) + ``vote_weight`` x the votes' smooth-L1 error over the contact cells
    (centre offset and radius, in output cells: 0.05 = 0.8 px)."""
    logits, cover = out[:, :1], target[:, :1]
    weight = 1.0 + (pos_weight - 1.0) * cover
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, cover, weight=weight)
    p = torch.sigmoid(logits)
    inter = (p * cover).sum()
    dice = 1.0 - (2.0 * inter + 1.0) / (p.sum() + cover.sum() + 1.0)
    w = target[:, 4:5]
    error = torch.nn.functional.smooth_l1_loss(
        out[:, 1:4], target[:, 1:4], reduction="none", beta=0.05
    )
    votes = (error * w).sum() / (3.0 * w.sum() + 1e-6)
    return bce + 0.5 * dice + vote_weight * votes


def _batches(groups, batch: int, generator) -> list[tuple[Any, Any]]:
    """Mini-batches of one window size each, in a random order."""
    out = []
    for x, y in groups.values():
        order = torch.randperm(len(x), generator=generator)
        for k in range(0, len(x), batch):
            idx = order[k : k + batch]
            out.append((x[idx], y[idx]))
    perm = torch.randperm(len(out), generator=generator).tolist()
    return [out[i] for i in perm]


def _tensors(groups):
    return {k: (torch.from_numpy(x), torch.from_numpy(y)) for k, (x, y) in groups.items()}


def _data(args: argparse.Namespace, tactile, renderer):
    """Training and validation groups: rendered frames, or a labelled dataset (fine-tuning,
    with ``--mix`` rendered frames beside it so the rendered cases are not forgotten)."""
    if args.fine_tune:
        samples, refs = data.from_dataset(args.fine_tune, tactile, args.seed, args.copies)
        # a held-out share of the dataset's frames for validation (every 5th frame)
        val = [s for i, s in enumerate(samples) if (i // args.copies) % 5 == 4]
        train = [s for i, s in enumerate(samples) if (i // args.copies) % 5 != 4]
        val = [s for i, s in enumerate(val) if i % args.copies == 0]  # as recorded
        groups = data.arrays(train, refs, tactile, args.seed, windows=True)
        if args.mix:
            more, more_refs = data.rendered(tactile, renderer, args.seed, args.mix, args.looks)
            for key, (x, y) in data.arrays(more, more_refs, tactile, args.seed, True).items():
                if key in groups:
                    x0, y0 = groups[key]
                    groups[key] = (np.concatenate((x0, x)), np.concatenate((y0, y)))
                else:
                    groups[key] = (x, y)
        val_groups = data.arrays(val or train[:1], refs, tactile, args.seed + 1, windows=True)
        return groups, val_groups
    samples, refs = data.rendered(tactile, renderer, args.seed, args.train, args.looks)
    groups = data.arrays(samples, refs, tactile, args.seed, windows=True)
    val, val_refs = data.rendered(tactile, renderer, args.seed + 1, args.val, 3)
    return groups, data.arrays(val, val_refs, tactile, args.seed + 1, windows=True)


def train(args: argparse.Namespace) -> dict[str, Any]:
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    tactile, renderer = data.load_settings(args.config)
    t0 = time.perf_counter()
    groups, val_groups = _data(args, tactile, renderer)
    n_train = sum(len(x) for x, _ in groups.values())
    n_val = sum(len(x) for x, _ in val_groups.values())
    t_data = time.perf_counter() - t0
    print(f"data: {n_train} train + {n_val} val inputs in {t_data:.0f} s", flush=True)
    net = _network(tuple(args.widths))
    if args.init:
        net.load_onnx(Path(args.init))
    params = sum(p.numel() for p in net.parameters())
    optimiser = torch.optim.Adam(net.parameters(), lr=args.lr)
    generator = torch.Generator().manual_seed(args.seed)
    train_t, val_t = _tensors(groups), _tensors(val_groups)
    per_epoch = len(_batches(train_t, args.batch, torch.Generator().manual_seed(0)))
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser, max_lr=args.lr, total_steps=args.epochs * per_epoch
    )
    history = []
    t1 = time.perf_counter()
    for epoch in range(args.epochs):
        net.train()
        total, steps = 0.0, 0
        for xb, yb in _batches(train_t, args.batch, generator):
            optimiser.zero_grad()
            loss = _loss(net(xb), yb, args.pos_weight, args.vote_weight)
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item()
            steps += 1
        net.eval()
        with torch.no_grad():
            val, inter, union, n = 0.0, 0, 0, 0
            for xv, yv in val_t.values():
                out = net(xv)
                val += float(_loss(out, yv, args.pos_weight, args.vote_weight)) * len(xv)
                n += len(xv)
                pred, truth = out[:, 0] > 0, yv[:, 0] > 0.5
                inter += int((pred & truth).sum())
                union += int((pred | truth).sum())
            val /= max(n, 1)
            iou = inter / max(union, 1)
        history.append({"epoch": epoch + 1, "val_loss": round(val, 5), "val_iou": round(iou, 4)})
        print(
            f"epoch {epoch + 1:3d}/{args.epochs}  train {total / max(1, steps):.4f}  "
            f"val {val:.4f}  val IoU {iou:.4f}  ({time.perf_counter() - t1:.0f} s)",
            flush=True,
        )
    t_train = time.perf_counter() - t1
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = next(iter(groups.values()))[0][:1]
    _export(net, example, out, args.vote_spread_max, args.threshold_logit)
    return {
        "seed": args.seed,
        "source": f"fine-tuned on {args.fine_tune} (+ {args.mix} rendered)"
        if args.fine_tune
        else "rendered (training/data.py)",
        "init": str(args.init or ""),
        "train_inputs": n_train,
        "val_inputs": n_val,
        "train_frames": args.train if not args.fine_tune else None,
        "looks": args.looks,
        "epochs": args.epochs,
        "batch": args.batch,
        "learning_rate": args.lr,
        "optimiser": "Adam, one-cycle schedule",
        "loss": f"BCE(soft cell coverage, contact weight {args.pos_weight}) + 0.5 soft Dice "
        f"+ {args.vote_weight} smooth-L1(votes, over the contact cells)",
        "threads": args.threads,
        "data_seconds": round(t_data, 1),
        "train_seconds": round(t_train, 1),
        "torch": torch.__version__,
        "parameters": int(params),
        "widths": list(args.widths),
        "history": history[-5:],
    }


def _export(
    net, example: np.ndarray, out: Path, vote_spread_max: float, threshold_logit: float
) -> None:
    """ONNX (opset 13, height and width dynamic) with the input scale folded into the first
    convolution; checked against torch through ContactModel (OpenCV's DNN module)."""
    x = torch.from_numpy(example)
    net.eval()
    with torch.no_grad():
        expected = net(x).numpy()
    net.fold_scale()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            net,
            (x,),
            str(out),
            input_names=["input"],
            output_names=["output"],
            dynamic_axes={"input": {2: "height", 3: "width"}, "output": {2: "height", 3: "width"}},
            opset_version=13,
            dynamo=False,
        )
    _sidecar(
        out, {}, {}, vote_spread_max, threshold_logit
    )  # provisional, so that ContactModel can load it
    got = ContactModel(out, "opencv").run(example)
    difference = float(np.abs(got - expected[0]).max())
    if difference > 1e-4:
        raise RuntimeError(f"exported model differs from torch by {difference}")


def _sidecar(
    out: Path,
    training: dict[str, Any],
    metrics: dict[str, Any],
    vote_spread_max: float,
    threshold_logit: float,
) -> None:
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    sidecar = {
        "format_version": SIDECAR_FORMAT_VERSION,
        "model_version": MODEL_VERSION,
        "file": out.name,
        "sha256": digest,
        "description": "contact segmentation and centre votes of the CoTac film "
        "(swabd/sensing/tactile_fcn.py, docs/fcn.md)",
        "input": {
            "name": "input",
            "layout": "NCHW float32, N = 1, C = 3, H and W multiples of size_multiple",
            "channels": [
                "colour difference magnitude |I - g R| / mean(R): I, R the frame's and the "
                "reference's coarse samples (every coarse_step_px-th pixel), g each channel's "
                "global gain (median ratio), mean(R) the reference's brightness (>= 8 levels); "
                "clipped to 2, 0 outside the sensing circle, averaged over each cell",
                "signed grey change s (1 - I / (g R)) in grey, s = +1 for polarity 'darker'; "
                "clipped to [-1, 1], 0 outside the sensing circle, averaged over each cell",
                "fraction of the cell inside the sensing circle",
            ],
            "cell_px": data.CELL_PX,
            "size_multiple": data.SIZE_MULTIPLE,
            "grid": "the sensing circle's bounding square or a tracking window of it "
            "(swabd.sensing.tactile_fcn.InputGrid)",
        },
        "output": {
            "name": "output",
            "output_stride": data.STRIDE,
            "channels": [
                "contact logit (p = sigmoid)",
                "the cell's vote for the contact centre: u offset from the cell's centre, "
                "in output cells (cell_px x output_stride px)",
                "the same for v",
                "the cell's vote for the contact's equivalent radius, in output cells",
            ],
            "threshold_logit": threshold_logit,
            "vote_spread_max_fraction": vote_spread_max,
        },
        "architecture": (
            "conv3x3 stride 2 (3->a) relu, conv3x3 dilation 2 (a->b) relu, "
            "conv3x3 dilation 4 (b->b) relu, conv1x1 (b->4)"
        ),
        "training": training,
        "metrics": metrics,
    }
    sidecar_path(out).write_text(json.dumps(sidecar, indent=2) + "\n", encoding="utf-8")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train_contact_fcn", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=str(ROOT / "config.toml"), help="config.toml to render by")
    p.add_argument("--out", default=str(DEFAULT_MODEL), help="ONNX file to write")
    p.add_argument("--seed", type=int, default=1, help="training seed (default 1)")
    p.add_argument("--train", type=int, default=4000, help="rendered training frames")
    p.add_argument("--val", type=int, default=400, help="rendered validation frames")
    p.add_argument("--looks", type=int, default=12, help="film appearances rendered")
    p.add_argument("--epochs", type=int, default=40, help="epochs")
    p.add_argument("--batch", type=int, default=64, help="batch size")
    p.add_argument("--lr", type=float, default=4e-3, help="peak learning rate")
    p.add_argument("--pos-weight", type=float, default=4.0, help="BCE weight of contact cells")
    p.add_argument("--vote-weight", type=float, default=2.0, help="weight of the votes' loss")
    p.add_argument("--widths", type=int, nargs=2, default=(12, 24), help="channel widths a b")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument(
        "--vote-spread-max",
        type=float,
        default=0.5,
        help="sidecar: votes' RMS spread / radius above which a blob is INVALID 'low confidence'",
    )
    p.add_argument(
        "--threshold-logit",
        type=float,
        default=-1.0,
        help="sidecar: a cell is contact above this logit (-1: p = 0.27; the blob must still "
        "pass the contrast floor, the plausibility and the votes' agreement)",
    )
    p.add_argument(
        "--update-sidecar",
        action="store_true",
        help="--evaluate: write the figures (and --threshold-logit, --vote-spread-max) into "
        "the model's sidecar",
    )
    p.add_argument(
        "--fine-tune",
        metavar="DATASET",
        help="train on a labelled dataset folder (swabd tactile record + import, COCO) "
        "instead of rendered frames; every 5th frame is held out for validation",
    )
    p.add_argument(
        "--init",
        metavar="MODEL",
        help="start from this ONNX model's weights (--fine-tune default: the shipped model)",
    )
    p.add_argument("--copies", type=int, default=4, help="--fine-tune: augmented copies per frame")
    p.add_argument(
        "--mix", type=int, default=1000, help="--fine-tune: rendered frames beside the dataset"
    )
    p.add_argument("--held-out", type=int, default=300, help="held-out frames rendered")
    p.add_argument("--eval-looks", type=int, default=4, help="film appearances held out")
    p.add_argument("--eval-dataset", metavar="DATASET", help="evaluate on this dataset folder")
    p.add_argument("--smoke", action="store_true", help="one tiny epoch (tests)")
    p.add_argument("--evaluate", action="store_true", help="only evaluate --model (no torch)")
    p.add_argument("--model", default=str(DEFAULT_MODEL), help="--evaluate: the ONNX model")
    p.add_argument("--backend", default="opencv", choices=("opencv", "onnxruntime"))
    return p


def _summary(result: dict[str, Any]) -> dict[str, Any]:
    """The sidecar's metrics: the evaluation's figures of both methods."""
    return {
        "dataset": result["dataset"],
        "frames": result["frames"],
        "contact_frames": result["contact_frames"],
        "no_contact_frames": result["no_contact_frames"],
        "methods": result["methods"],
    }


def _eval(args: argparse.Namespace, model: Path, backend: str) -> dict[str, Any]:
    return evaluate(
        Path(args.config),
        model,
        backend,
        args.seed,
        args.held_out,
        args.eval_looks,
        Path(args.eval_dataset) if args.eval_dataset else None,
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.evaluate:
            model = Path(args.model)
            if args.update_sidecar:
                raw = json.loads(sidecar_path(model).read_text(encoding="utf-8"))
                _sidecar(model, raw["training"], {}, args.vote_spread_max, args.threshold_logit)
            result = _eval(args, model, args.backend)
            if args.update_sidecar:
                _sidecar(
                    model,
                    raw["training"],
                    _summary(result),
                    args.vote_spread_max,
                    args.threshold_logit,
                )
            print(json.dumps(result, sort_keys=True))
            return 0
        if args.smoke:
            args.train, args.val, args.epochs, args.looks, args.batch = 24, 8, 1, 2, 16
            args.held_out, args.eval_looks, args.mix, args.copies = 6, 1, 8, 2
        if args.fine_tune and args.init is None:
            args.init = str(DEFAULT_MODEL)
        if TORCH_MISSING:
            print(f"train_contact_fcn: {TORCH_MISSING}", file=sys.stderr)
            return 2
        training = train(args)
        out = Path(args.out)
        spread, threshold = args.vote_spread_max, args.threshold_logit
        _sidecar(out, training, {}, spread, threshold)  # the evaluation loads it
        result = _eval(args, out, "opencv")
        _sidecar(out, training, _summary(result), spread, threshold)
        fcn = result["methods"]["fcn"]
        print(json.dumps({"out": args.out, "training": training, "fcn": fcn}))
        return 0
    except (ConfigError, DataError, ValueError) as exc:
        print(f"train_contact_fcn: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
