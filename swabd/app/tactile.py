"""`swabd tactile record|render|export|import|evaluate`: commissioning the tactile perception of
a real device (docs/calibration.md, "Commissioning the tactile sensor").

- ``record``: frames with their reference into a dataset folder, from the configured camera
  (the daemon's driver; the reference as ``swabd calibrate reference`` takes it, the film under
  its vacuum, or with ``--no-pumps`` from the first bare-film frames) or out of an MCAP log
  that holds lossless frames (``[log] lossless_frames = true``; a log with only the JPEG
  images is refused: JPEG's blocks would be labelled and judged as the film);
- ``render``: a labelled dataset from hal_sim's renderer and its truth (seeded);
- ``export`` / ``import``: the labels to and from Label Studio's JSON or COCO (CVAT);
- ``evaluate``: the extractor's figures beside the reference-difference baseline.

The dataset format is :mod:`swabd.evaluation.tactile_dataset`.
"""

from __future__ import annotations

import argparse
import base64
import csv
import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from hal_sim.rig import SensorBench
from swabd.app.devices import make_camera, make_pumps, read_devices_file
from swabd.app.registry import Config
from swabd.calibration.common import Progress
from swabd.calibration.reference import Clock, WallClock, capture_reference
from swabd.core.errors import DataError, DeviceError, LogError
from swabd.core.hal import Camera, Lifecycle, Pumps, TactileFrame
from swabd.evaluation.tactile_dataset import (
    DatasetWriter,
    TactileDataset,
    label_counts,
    labels_from_coco,
    labels_from_label_studio,
    load_dataset,
    read_json,
    save_annotations,
    to_coco,
    to_label_studio,
    write_json,
)
from swabd.evaluation.tactile_eval import evaluate, summary_lines
from swabd.evaluation.tactile_render import LIGHTINGS, MODELS, SHAPES, render_dataset
from swabd.log.reader import LogReader
from swabd.log.topics import TOPIC_FRAME, TOPIC_IMAGE
from swabd.sensing.tactile import EXTRACTORS, ReferenceBuilder, ReferenceFrame

FORMATS = ("label-studio", "coco")
#: a camera that delivers no new frame for this long is a failed device
FRAME_TIMEOUT_S = 5.0
POLL_S = 0.002


def add_parser(sub: Any, add_config: Callable[[argparse.ArgumentParser], None]) -> None:
    tactile = sub.add_parser("tactile", help="commission the tactile sensor: record, label, judge")
    tools = tactile.add_subparsers(
        dest="tactile_command", required=True, metavar="{record,render,export,import,evaluate}"
    )

    p = tools.add_parser("record", help="frames and their reference into a dataset folder")
    add_config(p)
    p.add_argument("out", help="dataset folder to create")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--camera", action="store_true", help="from the configured camera")
    where.add_argument("--log", metavar="FILE.mcap", help="out of a log with lossless frames")
    p.add_argument(
        "--frames", type=int, default=0, help="frames to keep (camera default 200, log default all)"
    )
    p.add_argument("--every", type=int, default=1, help="keep every N-th frame (default 1: all)")
    p.add_argument("--devices", help="--camera: device paths from `swabd sim-serve` (JSON)")
    p.add_argument(
        "--sim", action="store_true", help="--camera: the simulated sensor bench (bare film)"
    )
    p.add_argument("--seed", type=int, default=1, help="--sim: bench seed (default 1)")
    p.add_argument(
        "--no-pumps",
        action="store_true",
        help="--camera: no vacuum; the reference from the first bare-film frames",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")

    p = tools.add_parser("render", help="a labelled dataset from hal_sim's renderer")
    add_config(p)
    p.add_argument("out", help="dataset folder to create")
    p.add_argument("--frames", type=int, default=200, help="frames (default 200)")
    p.add_argument("--seed", type=int, default=1, help="seed (default 1)")
    p.add_argument(
        "--no-contact", type=float, default=0.2, help="share of bare-film frames (default 0.2)"
    )
    p.add_argument("--lighting", choices=LIGHTINGS, default="configured", help="film appearance")
    p.add_argument("--shape", choices=SHAPES, default="disc", help="contact shapes")
    p.add_argument(
        "--looks", type=int, default=4, help="--lighting varied: film appearances (default 4)"
    )
    p.add_argument(
        "--model",
        choices=MODELS,
        help="image model (default: [sim.renderer] model): grey or photometric (RGB-lit film)",
    )
    p.add_argument(
        "--not-contacts",
        action="store_true",
        help="only frames that are no contact: the reference, noisy copies, lighting changes",
    )

    p = tools.add_parser("export", help="a dataset's frames and labels for a labelling tool")
    add_config(p)
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--to", choices=FORMATS, required=True, help="the tool's format")
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument(
        "--image-prefix",
        default="",
        help="label-studio: prefix of each image's basename in data.image (where Label Studio "
        "serves the folder's images/, e.g. /data/local-files/?d=DATASET/images/)",
    )

    p = tools.add_parser("import", help="a labelling tool's labels into a dataset")
    add_config(p)
    p.add_argument("dataset", help="dataset folder (its frames are the ones labelled)")
    p.add_argument("labels", help="the tool's JSON export")
    p.add_argument("--from", dest="source", choices=FORMATS, help="format (default: detected)")

    p = tools.add_parser("evaluate", help="an extractor's figures beside the baseline")
    add_config(p)
    p.add_argument("dataset", help="labelled dataset folder")
    p.add_argument(
        "--extractor",
        choices=EXTRACTORS,
        help="contact extractor (default: [tactile] extractor)",
    )
    p.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    p.add_argument("--frames-csv", metavar="FILE", help="also write one row per frame and method")


def run_cli(config: Config, args: argparse.Namespace) -> int:
    command = args.tactile_command
    if command == "record":
        progress = Progress("tactile record", args.quiet)
        if args.frames < 0:
            raise DataError(f"--frames {args.frames}: must be >= 0")
        if args.every < 1:
            raise DataError(f"--every {args.every}: must be >= 1")
        if args.log:
            dataset = record_log(config, args.log, args.out, args.frames, progress, args.every)
        else:
            devices = record_devices(
                config, args.devices, not args.no_pumps, args.seed if args.sim else None
            )
            dataset = record_camera(
                config, args.out, args.frames or 200, devices, progress, args.every
            )
        print(
            f"{dataset.root}: {len(dataset.images)} frames recorded, not labelled yet "
            f"(swabd tactile export {dataset.root} --to label-studio|coco --out FILE)"
        )
        return 0
    if command == "render":
        dataset = render_dataset(
            args.out,
            config.tactile,
            (
                dataclasses.replace(config.sim.renderer, model=args.model)
                if args.model
                else config.sim.renderer
            ),
            frames=args.frames,
            seed=args.seed,
            no_contact_fraction=args.no_contact,
            lighting=args.lighting,
            shape=args.shape,
            devices=args.looks,
            not_contacts=args.not_contacts,
        )
        contact, bare = label_counts(dataset.images)
        print(f"{dataset.root}: {contact} contact and {bare} bare-film frames rendered, labelled")
        return 0
    if command == "export":
        dataset = load_dataset(args.dataset)
        tool: Any = (
            to_label_studio(dataset, args.image_prefix)
            if args.to == "label-studio"
            else to_coco(dataset, basenames=True)
        )
        write_json(args.out, tool)
        what = "with its labels" if dataset.labelled else "to label"
        print(f"{args.out}: {len(dataset.images)} frames of {dataset.root} {what} ({args.to})")
        return 0
    if command == "import":
        dataset = load_dataset(args.dataset)
        source = args.source or _detect(Path(args.labels))
        read = labels_from_label_studio if source == "label-studio" else labels_from_coco
        labelled = dataset.with_labels(read(args.labels, dataset))
        save_annotations(labelled)
        contact, bare = label_counts(labelled.images)
        print(f"{dataset.root}: {contact} contacts and {bare} bare-film frames from {args.labels}")
        return 0
    rows: list[dict[str, Any]] = []
    # every method on OpenCV's threads as the daemon's cycle has them ([loop] opencv_threads):
    # the time per frame is the cycle's, and a shared machine's idle core is not the device's
    cv2.setNumThreads(config.loop.opencv_threads)
    result = evaluate(load_dataset(args.dataset), config.tactile, args.extractor or "", rows)
    if args.frames_csv:
        _write_csv(Path(args.frames_csv), rows)
    for line in summary_lines(result):
        print(line)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    return 0


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    try:
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    except OSError as exc:
        raise DataError(f"{path}: cannot write ({exc.strerror or exc})") from None


def _detect(path: Path) -> str:
    """Label Studio exports a list of tasks, COCO an object."""
    return "label-studio" if isinstance(read_json(path), list) else "coco"


# -- record ---------------------------------------------------------------------------------


def _next_frame(camera: Camera, last: int | None, clock: Clock) -> TactileFrame:
    """The camera's next new frame (a new sequence number), waiting for it."""
    deadline = clock.now() + FRAME_TIMEOUT_S
    while True:
        frame = camera.latest()
        if frame is not None and frame.sequence != last:
            return frame
        if clock.now() > deadline:
            raise DeviceError(f"camera: no new frame for {FRAME_TIMEOUT_S:.0f} s")
        clock.wait(POLL_S)


def record_devices(
    config: Config, devices_file: str | None, with_pumps: bool, sim_seed: int | None
) -> tuple[Camera, Pumps | None, Clock, str]:
    """The camera (and pumps) ``record --camera`` runs on: the configured drivers, built as the
    daemon builds them, or with ``sim_seed`` the simulated sensor bench (bare film only)."""
    if sim_seed is not None:
        bench = SensorBench(config.sim, np.random.default_rng(sim_seed))
        sim_pumps: Pumps | None = bench.pumps if with_pumps else None
        return bench.camera, sim_pumps, bench, f"hal_sim sensor bench, seed {sim_seed}"
    paths = read_devices_file(devices_file) if devices_file else {}
    driver = make_camera(config, paths)
    pumps: Pumps | None = make_pumps(config, paths) if with_pumps else None
    return driver, pumps, WallClock(), f"camera {driver.settings.source}"


def record_camera(
    config: Config,
    out: str,
    frames: int,
    devices: tuple[Camera, Pumps | None, Clock, str],
    progress: Callable[[str], None],
    every: int = 1,
) -> TactileDataset:
    """``frames`` new camera frames after the reference (every ``every``-th): with pumps, the
    film is held under its vacuum and the reference is taken as ``swabd calibrate reference``
    takes it (vacuum, lights and camera settled); without, from the first ``[tactile]
    reference_frames`` valid frames (keep off the film until 'press now')."""
    camera, pumps, clock, source_name = devices
    writer = DatasetWriter(out)
    timeout_s = config.daemon.startup_timeout_s
    try:
        camera.open()
        if pumps is not None:
            pumps.open()
            reason = pumps.wait_ready(timeout_s)
            if reason:
                raise DeviceError(f"pumps: {reason}")
        reason = camera.wait_ready(timeout_s)
        if reason:
            raise DeviceError(f"camera: {reason}")
        camera.activate()
        last: int | None = None
        if pumps is not None:
            pumps.activate()
            image, _ = capture_reference(camera, pumps, clock, config, progress)
            reference = ReferenceFrame(image, dict(camera.negotiated()))
        else:
            builder = ReferenceBuilder(config.tactile)
            progress(f"keep off the film: {config.tactile.reference_frames} reference frames")
            while True:
                frame = _next_frame(camera, last, clock)
                last = frame.sequence
                if builder.add(frame):
                    break
                if builder.rejected > 10 * config.tactile.reference_frames:
                    raise DeviceError(f"camera: frames rejected ({builder.last_reason})")
            reference = builder.result(dict(camera.negotiated()))
        name = writer.add_reference(reference)
        progress(f"reference taken; press now: recording {frames} frames")
        for index in range(frames):
            for _ in range(every):  # every N-th new frame
                frame = _next_frame(camera, last, clock)
                last = frame.sequence
            source = {"sequence": frame.sequence, "capture_time_s": frame.capture_time_s}
            writer.add_frame(frame.image, name, None, source)
            if (index + 1) % max(1, frames // 10) == 0:
                progress(f"{index + 1}/{frames} frames")
    finally:
        if pumps is not None:
            if pumps.lifecycle is Lifecycle.ACTIVE:
                pumps.set_pressures(0.0, 0.0)
            pumps.close()
        camera.close()
    info = {"tool": "swabd tactile record", "source": source_name}
    return writer.finish(labelled=False, info=info)


def _decode(path: str, message: dict[str, Any]) -> TactileFrame:
    try:
        data = base64.b64decode(message["data"], validate=True)
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        sequence, time_s = int(message["sequence"]), float(message["capture_time_s"])
    except (KeyError, TypeError, ValueError) as exc:
        raise LogError(f"{path}: a {TOPIC_FRAME} message is malformed ({exc})") from None
    if image is None:
        raise LogError(f"{path}: the lossless frame {sequence} does not decode")
    return TactileFrame(cast("NDArray[np.uint8]", image), sequence, time_s)


def record_log(
    config: Config,
    path: str,
    out: str,
    frames: int,
    progress: Callable[[str], None],
    every: int = 1,
) -> TactileDataset:
    """The log's lossless frames: the first ``[tactile] reference_frames`` valid ones (the
    sampling starts on the bare film: the daemon takes its reference from them too) make the
    reference, then every ``every``-th of the rest, ``frames`` of them (0: all)."""
    reader = LogReader(path)
    builder = ReferenceBuilder(config.tactile)
    writer: DatasetWriter | None = None
    name = ""
    images = kept = seen = 0
    for message in reader.messages([TOPIC_FRAME, TOPIC_IMAGE]):
        if message.topic == TOPIC_IMAGE:
            images += 1
            continue
        frame = _decode(path, message.json())
        if not builder.complete:
            builder.add(frame)
            continue
        if writer is None:
            writer = DatasetWriter(out)
            name = writer.add_reference(builder.result({"source": f"log {path}"}))
        if frames and kept >= frames:
            break
        seen += 1
        if (seen - 1) % every:
            continue
        source = {"sequence": frame.sequence, "capture_time_s": frame.capture_time_s}
        writer.add_frame(frame.image, name, None, source)
        kept += 1
    if reader.warning:
        progress(reader.warning)
    if writer is None:
        if builder.count == 0 and images:
            raise LogError(
                f"{path}: holds its tactile frames only as JPEG ({images} on {TOPIC_IMAGE}, "
                "lossy): record the log with [log] lossless_frames = true"
            )
        if builder.count == 0:
            raise LogError(f"{path}: holds no tactile frames")
        raise LogError(
            f"{path}: {builder.count} valid lossless frames, fewer than the "
            f"{config.tactile.reference_frames} of a reference ([tactile] reference_frames)"
        )
    if kept == 0:
        raise LogError(f"{path}: no lossless frame after the reference's")
    info = {"tool": "swabd tactile record", "source": f"log {path}"}
    return writer.finish(labelled=False, info=info)
