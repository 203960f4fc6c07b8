"""Landmark providers measured on rendered faces and real photographs (not collected by pytest).

    python tests/bench_landmarks.py PROVIDER [faces] [--json]   # PROVIDER: dlib, mediapipe

Rendered: ``faces`` stand-alone scenes of ``hal_sim.face.random_scene`` (seeds 1..faces, the
lips' plane square to the throat, as tests/test_position.py), each through the provider and
then ``detect_frame`` with the ``[position]`` settings: found (one face), the mouth landmarks'
(48-67) median pixel error against the renderer's, the lips' centre error (mm) and the axis
error (deg), the provider's time per frame. Photographs (tests/face_photos.py): found, each
marked point's error and the mouth centre's, px. Numbers, not pass/fail.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hal_sim.face import FaceRenderer, random_scene
from swabd.app.registry import load
from swabd.sensing.position.detect import FrameDetection, Intrinsics, detect_frame
from swabd.sensing.position.landmarks import make_provider
from tests.face_photos import MARKED_IBUG, MOUTH_MARKS_PX, load_photo, marks, mouth_centre

CONFIG = Path(__file__).resolve().parents[1] / "config.toml"


def axis_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def main(argv: list[str]) -> int:
    as_json = "--json" in argv
    args = [a for a in argv if a != "--json"]
    name, n = args[0], int(args[1]) if len(args) > 1 else 10
    config = load(CONFIG)
    p = config.position
    provider = make_provider(name, None, p)
    sim = dataclasses.replace(
        config.sim, face=dataclasses.replace(config.sim.face, lip_plane_tilt_std_deg=0.0)
    )
    renderer = FaceRenderer(config.sim.face, p.camera_intrinsics_px, p.camera_image_size_px)
    intrinsics = Intrinsics.from_settings(p)
    rendered = []
    for seed in range(1, n + 1):
        rng = np.random.default_rng(seed)
        frame = renderer.render(random_scene(sim, rng), rng)
        t0 = time.perf_counter()
        faces = provider.faces(frame.rgb)
        dt_ms = (time.perf_counter() - t0) * 1e3
        row: dict[str, object] = {"seed": seed, "faces": len(faces), "ms": round(dt_ms, 1)}
        if len(faces) == 1:
            lm = faces[0]
            row["mouth_px"] = round(
                float(np.median(np.linalg.norm(lm[48:68] - frame.landmarks_px[48:68], axis=1))), 2
            )
            res = detect_frame(frame.depth_m, faces, intrinsics, p, 0.0)
            if isinstance(res, FrameDetection):
                row["point_mm"] = round(
                    float(np.linalg.norm(res.lips_centre_m - frame.lips_centre_m)) * 1e3, 2
                )
                row["axis_deg"] = round(axis_error_deg(res.axis, frame.insertion_axis), 2)
            else:
                row["rejected"] = f"{res.kind}: {res.reason}"
        rendered.append(row)
    photos = []
    for photo in MOUTH_MARKS_PX:
        rgb = load_photo(photo)
        if rgb is None:
            photos.append({"photo": photo, "skipped": "package not installed"})
            continue
        faces = provider.faces(rgb)
        row = {"photo": photo, "faces": len(faces)}
        if faces:
            truth = marks(photo)
            got = faces[0][list(MARKED_IBUG)]
            row["points_px"] = [round(float(e), 1) for e in np.linalg.norm(got - truth, axis=1)]
            row["centre_px"] = round(
                float(np.linalg.norm(mouth_centre(got) - mouth_centre(truth))), 1
            )
        photos.append(row)
    if as_json:
        print(json.dumps({"provider": name, "rendered": rendered, "photos": photos}))
        return 0
    for row in rendered:
        print(row)
    for row in photos:
        print(row)
    found = [r for r in rendered if r["faces"] == 1]
    located = [r for r in found if "point_mm" in r]

    def med(key: str, rows: list[dict[str, object]]) -> str:
        v = [float(r[key]) for r in rows]  # type: ignore[arg-type]
        return f"median {np.median(v):.2f} max {max(v):.2f}" if v else "-"

    print(
        f"{name}: found {len(found)}/{n}, located {len(located)}/{n}; mouth landmarks px "
        f"{med('mouth_px', found)}; point mm {med('point_mm', located)}; axis deg "
        f"{med('axis_deg', located)}; ms/frame {med('ms', rendered)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
