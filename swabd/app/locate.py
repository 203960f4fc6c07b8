"""``swabd locate``: the sampling point and insertion direction of one RGB-D frame.

``swabd locate --rgb IMG --depth DEPTH.npy --intrinsics fx,fy,cx,cy [--landmarks FILE]
[--provider given|dlib|mediapipe] [--json]`` prints the lips' centre, the insertion direction
and the deepest point (camera frame, metres) or the rejection reason (exit 2). One frame, so no
averaging; the ``[position]`` thresholds apply. ``swabd locate --render-sim OUTDIR --seed S``
writes a rendered example (``rgb.png``, ``depth.npy``, ``landmarks.json``, ``truth.json``)
and prints the command that locates it. ``swabd locate --eval-sim N --seed S [--json]`` runs
the simulated LOCATE of the patients of ``swabd sim --episodes N --seed S`` and prints the
detection error against the simulator's truth.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal_sim.face import FaceRenderer, random_scene
from swabd.app.registry import Config
from swabd.calibration.files import load_force
from swabd.core.errors import DataError
from swabd.evaluation.sim_locate import detection_error
from swabd.evaluation.simulate import Episode
from swabd.sensing.position.detect import Intrinsics, MouthDetector, Rejection
from swabd.sensing.position.landmarks import make_provider

FILES = ("rgb.png", "depth.npy", "landmarks.json", "truth.json")


def add_parser(sub: Any, add_config: Callable[[argparse.ArgumentParser], None]) -> None:
    p = sub.add_parser("locate", help="sampling point + insertion direction of an RGB-D frame")
    add_config(p)
    p.add_argument("--rgb", help="colour image (PNG/JPEG)")
    p.add_argument("--depth", help="registered depth, .npy float metres (0/NaN: none)")
    p.add_argument("--intrinsics", help="fx,fy,cx,cy of the RGB camera, px")
    p.add_argument("--landmarks", help="68-point landmarks, .json or .npy (provider 'given')")
    p.add_argument(
        "--provider",
        choices=("given", "dlib", "mediapipe"),
        help="default: given if --landmarks, else [position] landmark_provider",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--render-sim", metavar="OUTDIR", help="write a rendered example frame")
    p.add_argument(
        "--eval-sim",
        type=int,
        metavar="N",
        help="detection error on the patients of `swabd sim --episodes N --seed S`",
    )
    p.add_argument("--seed", type=int, default=1, help="--render-sim/--eval-sim seed (default 1)")


def run_cli(config: Config, args: argparse.Namespace) -> int:
    if args.render_sim or args.eval_sim is not None:
        if args.rgb or args.depth or args.landmarks or (args.render_sim and args.eval_sim):
            raise DataError("locate: --render-sim and --eval-sim take no other input")
        if args.render_sim:
            return _render(config, Path(args.render_sim), args.seed)
        return _evaluate(config, args.eval_sim, args.seed, args.json)
    missing = [f"--{n}" for n in ("rgb", "depth", "intrinsics") if not getattr(args, n)]
    if missing:
        raise DataError(f"locate: {', '.join(missing)} required (or --render-sim OUTDIR)")
    provider_name = args.provider or (
        "given" if args.landmarks else config.position.landmark_provider
    )
    if provider_name != "given" and args.landmarks:
        raise DataError("locate: --landmarks is for --provider given")
    intrinsics = Intrinsics.parse(args.intrinsics)
    rgb = _read_rgb(Path(args.rgb))
    depth = _read_depth(Path(args.depth))
    provider = make_provider(provider_name, args.landmarks, config.position)
    detector = MouthDetector(config.position, intrinsics, provider)
    result = detector.detect(rgb, depth, math.nan)  # image files: no capture time
    if isinstance(result, Rejection):
        if args.json:
            print(json.dumps({"ok": False, "kind": result.kind, "reason": result.reason}))
        raise DataError(f"locate: rejected ({result.kind}): {result.reason}")
    out = {
        "ok": True,
        "frame": "camera (x right, y down, z forward)",
        "lips_centre_m": _floats(result.lips_centre_m),
        "direction": _floats(result.axis),
        "sampling_point_m": _floats(result.sampling_point_m),
        "mouth_depth_m": round(result.mouth_depth_m, 5),
        "face_angle_deg": round(result.face_angle_deg, 2),
        "valid_depth_fraction": round(result.valid_depth_fraction, 3),
        "lip_points": result.lip_points,
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"lips' centre (camera frame): {_vec(result.lips_centre_m)} m")
    print(f"insertion direction:         {_vec(result.axis, 4)}")
    print(
        f"deepest point:               {_vec(result.sampling_point_m)} m "
        f"({result.mouth_depth_m * 1e3:.0f} mm behind the lips)"
    )
    print(
        f"face angle {result.face_angle_deg:.1f} deg, depth valid in "
        f"{result.valid_depth_fraction:.0%} of the mouth rectangle, "
        f"{result.lip_points} of 12 lip points in the plane"
    )
    return 0


def _floats(v: np.ndarray) -> list[float]:
    return [round(float(x), 6) for x in v]


def _vec(v: np.ndarray, digits: int = 4) -> str:
    return "[" + ", ".join(f"{float(x):+.{digits}f}" for x in v) + "]"


def _read_rgb(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DataError(f"{path}: not an image OpenCV can read")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _read_depth(path: Path) -> np.ndarray:
    try:
        depth = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DataError(f"{path}: no such depth file") from None
    except (OSError, ValueError, EOFError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise DataError(f"{path}: not a .npy depth image: {first}") from None
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        raise DataError(f"{path}: depth must be a 2-D array (H x W), got shape {depth.shape}")
    if depth.dtype.kind != "f":
        raise DataError(
            f"{path}: depth must be float metres, got {depth.dtype} (millimetres? divide by 1000)"
        )
    return depth


def _render(config: Config, out: Path, seed: int) -> int:
    p = config.position
    renderer = FaceRenderer(config.sim.face, p.camera_intrinsics_px, p.camera_image_size_px)
    rng = np.random.default_rng(seed)
    frame = renderer.render(random_scene(config.sim, rng), rng)
    try:
        out.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out / "rgb.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        np.save(out / "depth.npy", frame.depth_m)
        faces = {
            "faces": [[[round(float(x), 3), round(float(y), 3)] for x, y in frame.landmarks_px]]
        }
        (out / "landmarks.json").write_text(json.dumps(faces) + "\n", encoding="utf-8")
        truth = {
            "seed": seed,
            "frame": "camera (x right, y down, z forward)",
            "intrinsics_px": list(renderer.intrinsics),
            "lips_centre_m": _floats(frame.lips_centre_m),
            "direction": _floats(frame.insertion_axis),
            "sampling_point_m": _floats(frame.sampling_point_m),
        }
        (out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    except OSError as exc:
        raise DataError(f"{out}: cannot write the example: {exc.strerror}") from None
    k = ",".join(f"{v:g}" for v in renderer.intrinsics)
    print(f"wrote {', '.join(str(out / f) for f in FILES)}")
    print(
        f"try: swabd locate --rgb {out / 'rgb.png'} --depth {out / 'depth.npy'} "
        f"--intrinsics {k} --landmarks {out / 'landmarks.json'}"
    )
    return 0


def _evaluate(config: Config, episodes: int, seed: int, as_json: bool) -> int:
    """The simulated LOCATE of ``swabd sim`` episodes: detection error against the truth."""
    if episodes < 1:
        raise DataError(f"locate: --eval-sim {episodes}: must be >= 1")
    calibration = load_force(config)
    rows = []
    for index in range(episodes):
        episode = Episode(config, calibration, seed, index)
        locator, detection = episode.locator, episode.mouth_detector
        t, pose = 0.0, locator.locate(0.0)
        while pose is None and t < config.sequencer.phase_timeout_s:
            t += config.cycle.period_s
            pose = locator.locate(t)
        error = detection_error(episode.world, detection)
        rows.append(
            (
                pose is not None,
                t,
                locator.frames_rendered,
                sum(detection.rejections.values()),
                *error,
            )
        )
        if not as_json:
            found = f"{t:.3f} s" if pose is not None else "none"
            print(
                f"episode {index:4d} detection {found}  point {error[0]:5.2f} mm  axis "
                f"{error[1]:4.2f} deg  deepest {error[2]:5.1f} mm  frames {locator.frames_rendered}"
                f"  rejected {dict(detection.rejections) or 0}"
            )
    ok = [r for r in rows if r[0]]
    point, axis, deepest = (np.array([r[k] for r in ok]) for k in (4, 5, 6))
    frames = sum(r[2] for r in rows)

    def stats(v: np.ndarray) -> dict[str, float | None]:
        if v.size == 0:
            return {"median": None, "p95": None, "max": None}  # no NaN in JSON
        return {
            "median": round(float(np.median(v)), 3),
            "p95": round(float(np.percentile(v, 95)), 3),
            "max": round(float(v.max()), 3),
        }

    summary = {
        "episodes": episodes,
        "detected": len(ok),
        "point_error_mm": stats(point),
        "axis_error_deg": stats(axis),
        "deepest_point_error_mm": stats(deepest),
        "time_to_detection_s": stats(np.array([r[1] for r in ok])),
        "frames_rendered": frames,
        "frames_rejected": sum(r[3] for r in rows),
    }
    if as_json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:24s}{value}")
    return 0 if len(ok) == episodes else 1
