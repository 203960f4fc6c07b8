"""Train the contact FCN on rendered tactile frames, export it to ONNX with its sidecar.

    nice -n 10 python -m training.train_contact_fcn            # train, export, evaluate
    python -m training.train_contact_fcn --evaluate            # metrics of the shipped model
    python -m training.train_contact_fcn --smoke --out /tmp/m.onnx   # one tiny epoch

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
from swabd.sensing.tactile_fcn import (
    DEFAULT_MODEL,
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
MODEL_VERSION = "1"


def _network(widths: tuple[int, int]):
    """The FCN: a stride-2 3x3 convolution, two dilated 3x3 convolutions (dilation 2 and 4:
    receptive field 27 cells, ~220 px, context to tell a disc from a crease), a 1x1 classifier
    and a bilinear x2 upsampling back to the input cells (FCN-style). Four convolutions: in
    OpenCV's DNN module the per-layer overhead, not the arithmetic, sets the time. Defined
    when called: ``nn.Module`` exists only with the training extra."""
    a, b = widths

    class ContactFcn(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            # the relative change is ~0.1-0.5 where pressed: scaled to ~1 for training, folded
            # into the first convolution's weights before export (no extra layer)
            self.register_buffer("scale", torch.tensor([5.0, 1.0]).reshape(1, 2, 1, 1))
            self.scaled = True  # False once the scale is folded into ``down``
            self.upsample = True  # False for export: the extractor upsamples (cv2.resize)
            self.down = nn.Conv2d(2, a, 3, stride=2, padding=1)
            self.dilated2 = nn.Conv2d(a, b, 3, padding=2, dilation=2)
            self.dilated4 = nn.Conv2d(b, b, 3, padding=4, dilation=4)
            self.classify = nn.Conv2d(b, 1, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = torch.relu(self.down(x * self.scale if self.scaled else x))
            y = torch.relu(self.dilated2(y))
            y = torch.relu(self.dilated4(y))
            y = self.classify(y)
            if not self.upsample:
                return y
            return nn.functional.interpolate(
                y, scale_factor=2.0, mode="bilinear", align_corners=False
            )

        def fold_scale(self) -> None:
            with torch.no_grad():
                self.down.weight *= self.scale.reshape(1, 2, 1, 1)
            self.scaled = False

    return ContactFcn()


def _loss(logits, target, pos_weight: float):
    """Binary cross-entropy on the soft cell coverage (contact cells weighted ``pos_weight``)
    + soft Dice of the contact class (the blob covers ~1 % of the cells; both keep small blobs
    from being ignored)."""
    weight = 1.0 + (pos_weight - 1.0) * target
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, weight=weight)
    p = torch.sigmoid(logits)
    inter = (p * target).sum()
    dice = 1.0 - (2.0 * inter + 1.0) / (p.sum() + target.sum() + 1.0)
    return bce + 0.5 * dice


def train(args: argparse.Namespace) -> dict[str, Any]:
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    tactile, renderer = data.load_settings(args.config)
    t0 = time.perf_counter()
    samples, devices = data.dataset(tactile, renderer, args.seed, args.train, args.devices)
    x, y = data.arrays(samples, devices)
    val_samples, val_devices = data.dataset(tactile, renderer, args.seed + 1, args.val, 2)
    xv, yv = data.arrays(val_samples, val_devices)
    t_data = time.perf_counter() - t0
    print(f"data: {len(x)} train + {len(xv)} val frames in {t_data:.0f} s", flush=True)
    net = _network(tuple(args.widths))
    params = sum(p.numel() for p in net.parameters())
    optimiser = torch.optim.Adam(net.parameters(), lr=args.lr)
    steps = args.epochs * max(1, len(x) // args.batch)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=args.lr, total_steps=steps)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    xvt, yvt = torch.from_numpy(xv), torch.from_numpy(yv)
    generator = torch.Generator().manual_seed(args.seed)
    history = []
    t1 = time.perf_counter()
    for epoch in range(args.epochs):
        net.train()
        order = torch.randperm(len(xt), generator=generator)
        total = 0.0
        for k in range(max(1, len(xt) // args.batch)):
            idx = order[k * args.batch : (k + 1) * args.batch]
            optimiser.zero_grad()
            loss = _loss(net(xt[idx]), yt[idx], args.pos_weight)
            loss.backward()
            optimiser.step()
            schedule.step()
            total += loss.item()
        net.eval()
        with torch.no_grad():
            logits = net(xvt)
            val = float(_loss(logits, yvt, args.pos_weight))
            pred, truth = logits > 0, yvt > 0.5
            iou = float((pred & truth).sum() / max(int((pred | truth).sum()), 1))
        history.append({"epoch": epoch + 1, "val_loss": round(val, 5), "val_iou": round(iou, 4)})
        print(
            f"epoch {epoch + 1:3d}/{args.epochs}  train {total / max(1, k + 1):.4f}  "
            f"val {val:.4f}  val IoU {iou:.4f}  ({time.perf_counter() - t1:.0f} s)",
            flush=True,
        )
    t_train = time.perf_counter() - t1
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    _export(net, x[:1], out)
    return {
        "seed": args.seed,
        "train_frames": len(x),
        "val_frames": len(xv),
        "devices": args.devices,
        "epochs": args.epochs,
        "batch": args.batch,
        "learning_rate": args.lr,
        "optimiser": "Adam, one-cycle schedule",
        "loss": f"BCE(soft cell coverage, contact weight {args.pos_weight}) + 0.5 soft Dice",
        "threads": args.threads,
        "data_seconds": round(t_data, 1),
        "train_seconds": round(t_train, 1),
        "torch": torch.__version__,
        "parameters": int(params),
        "widths": list(args.widths),
        "history": history[-5:],
    }


def _export(net, example: np.ndarray, out: Path) -> None:
    """ONNX (opset 13, height and width dynamic) without the input scale (folded into the
    first convolution) and without the final x2 upsampling (OpenCV's DNN Resize layer cost
    ~20 us, cv2.resize 4 us; ContactModel.run upsamples, sidecar ``output_stride``); checked
    against torch through that same path."""
    x = torch.from_numpy(example)
    net.eval()
    with torch.no_grad():
        expected = net(x).numpy()
    net.fold_scale()
    net.upsample = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            net,
            (x,),
            str(out),
            input_names=["input"],
            output_names=["logits"],
            dynamic_axes={"input": {2: "height", 3: "width"}, "logits": {2: "height", 3: "width"}},
            opset_version=13,
            dynamo=False,
        )
    net.upsample = True
    _sidecar(out, {}, {})  # provisional, so that ContactModel can load it
    with torch.no_grad():
        folded = net(x).numpy()
    logits = ContactModel(out, "opencv").run(example)
    difference = max(
        float(np.abs(logits - expected[0, 0]).max()), float(np.abs(folded - expected).max())
    )
    if difference > 1e-4:
        raise RuntimeError(f"exported model differs from torch by {difference}")


def _sidecar(out: Path, training: dict[str, Any], metrics: dict[str, Any]) -> None:
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    sidecar = {
        "format_version": SIDECAR_FORMAT_VERSION,
        "model_version": MODEL_VERSION,
        "file": out.name,
        "sha256": digest,
        "description": "contact segmentation of the CoTac film (swabd/sensing/tactile_fcn.py)",
        "input": {
            "name": "input",
            "layout": "NCHW float32, N = 1, H and W multiples of size_multiple",
            "channels": [
                "relative change s (1 - I / (g R)): I, R coarse frame and reference grey, "
                "g the global gain (median ratio), s = +1 for polarity 'darker', -1 'brighter'; "
                "clipped to [-1, 1], 0 outside the sensing circle, averaged over each cell",
                "fraction of the cell inside the sensing circle",
            ],
            "cell_px": data.CELL_PX,
            "size_multiple": data.SIZE_MULTIPLE,
            "grid": "the sensing circle's bounding square (swabd.sensing.tactile_fcn.InputGrid)",
        },
        "output": {
            "name": "logits",
            "meaning": "contact logit (p = sigmoid) per output cell",
            "output_stride": 2,
            "upsampling": "bilinear x2 to the input cells (cv2.resize INTER_LINEAR, "
            "= torch bilinear, align_corners False)",
            "threshold_logit": 0.0,
        },
        "architecture": (
            "conv3x3 stride 2 (2->a) relu, conv3x3 dilation 2 (a->b) relu, "
            "conv3x3 dilation 4 (b->b) relu, conv1x1 (b->1); bilinear x2 upsampling "
            "outside the ONNX graph"
        ),
        "training": training,
        "metrics": metrics,
    }
    sidecar_path(out).write_text(json.dumps(sidecar, indent=2) + "\n", encoding="utf-8")


def _summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """The sidecar's metrics: segmentation per hard case, extraction errors and statuses."""
    seg = metrics["segmentation"]
    ext = metrics.get("extraction", {})
    summary: dict[str, Any] = {
        "held_out_frames": metrics["held_out_frames"],
        "held_out_seed": metrics["seed"],
        "pixel_accuracy": seg["all"]["pixel_accuracy"],
        "film_pixel_accuracy": seg["all"]["film_pixel_accuracy"],
        "iou": seg["all"]["iou"],
        "per_kind": {k: v for k, v in seg.items() if k != "all"},
    }
    for name, e in ext.items():
        summary[name] = {
            "statuses": e["statuses"],
            "centre_error_px": e["centre_error_px"],
            "radius_error_px": e["radius_error_px"],
        }
    return summary


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train_contact_fcn", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=str(ROOT / "config.toml"), help="config.toml to render by")
    p.add_argument("--out", default=str(DEFAULT_MODEL), help="ONNX file to write")
    p.add_argument("--seed", type=int, default=1, help="training seed (default 1)")
    p.add_argument("--train", type=int, default=4000, help="training frames")
    p.add_argument("--val", type=int, default=500, help="validation frames")
    p.add_argument("--devices", type=int, default=8, help="film appearances in training")
    p.add_argument("--epochs", type=int, default=60, help="epochs (paper: 60)")
    p.add_argument("--batch", type=int, default=64, help="batch size")
    p.add_argument("--lr", type=float, default=4e-3, help="peak learning rate")
    p.add_argument("--pos-weight", type=float, default=4.0, help="BCE weight of contact cells")
    p.add_argument("--widths", type=int, nargs=2, default=(8, 16), help="channel widths a b")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--per-kind", type=int, default=100, help="held-out frames per hard case")
    p.add_argument("--eval-devices", type=int, default=3, help="film appearances held out")
    p.add_argument("--smoke", action="store_true", help="one tiny epoch (tests)")
    p.add_argument("--evaluate", action="store_true", help="only evaluate --model (no torch)")
    p.add_argument("--model", default=str(DEFAULT_MODEL), help="--evaluate: the ONNX model")
    p.add_argument("--backend", default="opencv", choices=("opencv", "onnxruntime"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.evaluate:
            result = evaluate(
                Path(args.config),
                Path(args.model),
                args.backend,
                args.seed,
                args.per_kind,
                args.eval_devices,
            )
            print(json.dumps(result))
            return 0
        if args.smoke:
            args.train, args.val, args.epochs, args.devices, args.batch = 32, 8, 1, 1, 16
            args.per_kind, args.eval_devices = 2, 1
        if TORCH_MISSING:
            print(f"train_contact_fcn: {TORCH_MISSING}", file=sys.stderr)
            return 2
        training = train(args)
        _sidecar(Path(args.out), training, {})  # the evaluation loads the model with it
        metrics = evaluate(
            Path(args.config),
            Path(args.out),
            "opencv",
            args.seed,
            args.per_kind,
            args.eval_devices,
        )
        _sidecar(Path(args.out), training, _summary(metrics))
        seg = metrics["segmentation"]["all"]
        print(json.dumps({"out": args.out, "training": training, "segmentation": seg}))
        return 0
    except (ConfigError, ValueError) as exc:
        print(f"train_contact_fcn: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
