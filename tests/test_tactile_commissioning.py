"""Commissioning the tactile sensor (issue 14 item 3): the labelled dataset format, its Label
Studio and COCO round trips, the one-line refusals of bad input, `swabd tactile evaluate`'s
figures against hand computation, the baseline, and `swabd tactile record` from a log and a
camera."""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from hal_sim.camera_source import write_tactile_video
from swabd.app import tactile as tactile_app
from swabd.app.cli import main
from swabd.app.registry import load
from swabd.core.errors import DataError, LogError
from swabd.core.hal import TactileFrame
from swabd.evaluation.tactile_dataset import (
    ANNOTATIONS,
    ContactLabel,
    TactileDataset,
    labels_from_coco,
    labels_from_label_studio,
    load_dataset,
    save_annotations,
    to_coco,
    to_label_studio,
    write_json,
)
from swabd.evaluation.tactile_eval import (
    Judged,
    ReferenceDifference,
    evaluate,
    figures,
)
from swabd.evaluation.tactile_render import NOT_CONTACTS, render_dataset
from swabd.log.writer import LogWriter
from swabd.sensing.blob import BlobMeasurement, ContactStatus

from .test_log_writer import make_settings

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 12


@pytest.fixture(scope="module")
def config():
    """The shipped configuration, with a short reference and a small noise bank (speed)."""
    c = load(ROOT / "config.toml")
    c = c.replace("tactile", reference_frames=4)
    return c


def _render(config, out: Path, **changes) -> TactileDataset:
    options = dict(
        frames=FRAMES,
        seed=5,
        no_contact_fraction=0.25,
        lighting="varied",
        shape="ellipse",
        devices=2,
    )
    options.update(changes)
    # the grey model: these tests run the classical extractor, which is built for it
    renderer = dataclasses.replace(config.sim.renderer, model="grey", noise_bank_size=3)
    return render_dataset(out, config.tactile, renderer, **options)


@pytest.fixture(scope="module")
def rendered(config, tmp_path_factory) -> TactileDataset:
    return _render(config, tmp_path_factory.mktemp("tactile") / "set")


def _copy(dataset: TactileDataset, to: Path) -> TactileDataset:
    shutil.copytree(dataset.root, to)
    return load_dataset(to)


def _labels(dataset: TactileDataset) -> dict[str, ContactLabel | None]:
    return {image.basename: image.label for image in dataset.images}


# -- the format ---------------------------------------------------------------------------------


def test_render_writes_a_labelled_dataset_with_its_truth(rendered: TactileDataset) -> None:
    again = load_dataset(rendered.root)
    assert again.labelled and len(again.images) == FRAMES
    assert sum(i.label is None for i in again.images) == 3  # 0.25 of 12
    assert len(again.references) == 2  # --lighting varied, 2 looks
    for image in again.images:
        pixels = again.load_image(image)
        assert pixels.shape == (480, 640, 3) and pixels.dtype == np.uint8
        if image.label is not None:  # the label is the renderer's truth
            truth = image.source["truth"]
            assert image.label.x_px == pytest.approx(truth["x_px"], abs=1e-4)
            assert image.label.r_px == pytest.approx(truth["r_px"], abs=1e-3)
    reference = again.load_reference(again.images[0].reference)
    assert reference.image.dtype == np.float32 and reference.image.shape == (480, 640, 3)


def test_render_is_deterministic(config, rendered: TactileDataset, tmp_path: Path) -> None:
    twin = _render(config, tmp_path / "twin")
    assert _labels(twin) == _labels(rendered)
    for a, b in zip(twin.images, rendered.images, strict=True):
        assert np.array_equal(twin.load_image(a), rendered.load_image(b))


def test_coco_is_valid_and_round_trips(rendered: TactileDataset, tmp_path: Path) -> None:
    coco = to_coco(rendered, basenames=True)
    assert coco["categories"] == [{"id": 1, "name": "contact", "supercategory": "tactile"}]
    ids = [image["id"] for image in coco["images"]]
    assert len(set(ids)) == len(ids) == FRAMES
    labelled = {a["image_id"] for a in coco["annotations"]}
    assert len(labelled) == len(coco["annotations"]) == FRAMES - 3  # no-contact: no annotation
    for annotation in coco["annotations"]:
        image = coco["images"][annotation["image_id"] - 1]
        x, y, w, h = annotation["bbox"]
        assert x >= 0 and y >= 0
        assert x + w <= image["width"] and y + h <= image["height"]
        polygon = np.array(annotation["segmentation"][0]).reshape(-1, 2)
        assert len(polygon) == 64
        # the polygon keeps the ellipse's area (shoelace) and its centre
        px, py = polygon[:, 0], polygon[:, 1]
        shoelace = 0.5 * abs(np.dot(px, np.roll(py, 1)) - np.dot(py, np.roll(px, 1)))
        assert shoelace == pytest.approx(annotation["area"], rel=1e-4)
        assert px.mean() == pytest.approx(annotation["attributes"]["centre_x"], abs=1e-3)
        assert annotation["iscrowd"] == 0 and annotation["category_id"] == 1
    path = tmp_path / "coco.json"
    write_json(path, coco)
    assert labels_from_coco(path, rendered) == _labels(rendered)
    # a tool's export without swabd's attributes: the ellipse from the polygon's moments
    for annotation in coco["annotations"]:
        del annotation["attributes"]
    write_json(path, coco)
    for name, label in labels_from_coco(path, rendered).items():
        truth = _labels(rendered)[name]
        if truth is None:
            assert label is None
            continue
        assert label is not None
        assert (label.x_px, label.y_px) == pytest.approx((truth.x_px, truth.y_px), abs=2e-3)
        assert label.r_px == pytest.approx(truth.r_px, rel=2e-4)


def test_label_studio_round_trip(rendered: TactileDataset, tmp_path: Path) -> None:
    """render -> export Label Studio -> import: the same labels, to the digit."""
    copy_ = _copy(rendered, tmp_path / "copy")
    out = tmp_path / "ls.json"
    assert (
        main(
            [
                "tactile",
                "export",
                str(copy_.root),
                "--to",
                "label-studio",
                "--out",
                str(out),
                "--config",
                str(ROOT / "config.toml"),
            ]
        )
        == 0
    )
    tasks = json.loads(out.read_text())
    assert len(tasks) == FRAMES
    regions = [r for t in tasks for a in t["annotations"] for r in a["result"]]
    assert {r["type"] for r in regions} == {"ellipselabels"}
    assert all(r["value"]["ellipselabels"] == ["contact"] for r in regions)
    # the labels wiped, then imported back through the command line
    save_annotations(
        dataclasses.replace(
            copy_, images=[dataclasses.replace(i, label=None) for i in copy_.images], labelled=False
        )
    )
    assert (
        main(
            ["tactile", "import", str(copy_.root), str(out), "--config", str(ROOT / "config.toml")]
        )
        == 0
    )
    assert _labels(load_dataset(copy_.root)) == _labels(rendered)


def _ls_task(image: str, region: dict | None) -> dict:
    result = [] if region is None else [region]
    return {"id": 1, "data": {"image": image}, "annotations": [{"id": 1, "result": result}]}


def test_label_studio_documented_example(rendered: TactileDataset, tmp_path: Path) -> None:
    """Label Studio's documented EllipseLabels result (labelstud.io/tags/ellipselabels: x, y,
    radiusX, radiusY in percent, original_width/height, image_rotation), read as it says."""
    example = {
        "original_width": 1920,
        "original_height": 1280,
        "image_rotation": 0,
        "value": {"x": 3.1, "y": 8.2, "radiusX": 20, "radiusY": 16, "ellipselabels": ["Car"]},
    }
    first = rendered.images[0].basename
    tasks = [_ls_task(f"/data/upload/1/0a1b2c3d-{first}", None)]
    tasks += [_ls_task(i.basename, None) for i in rendered.images[1:]]
    path = tmp_path / "ls.json"
    # as documented: another label name and another image size are refused, one line each
    region = copy.deepcopy(example)
    region["type"] = "ellipselabels"
    tasks[0]["annotations"][0]["result"] = [region]
    write_json(path, tasks)
    with pytest.raises(DataError, match=r"label \['Car'\] is not \['contact'\]"):
        labels_from_label_studio(path, rendered)
    region["value"]["ellipselabels"] = ["contact"]
    write_json(path, tasks)
    with pytest.raises(DataError, match=r"original_width 1920 but .* is 640x480"):
        labels_from_label_studio(path, rendered)
    region.update(original_width=640, original_height=480)
    region["value"].update(ellipselabels=["contact"], x=50.0, y=40.0, radiusX=2.5, radiusY=5.0)
    write_json(path, tasks)
    label = labels_from_label_studio(path, rendered)[first]  # Label Studio's upload prefix
    assert label == ContactLabel(319.5, 191.5, 16.0, 24.0, 0.0)  # percent -> px, centre - 0.5


def _one_line(capsys, argv: list[str]) -> str:
    assert main([*argv, "--config", str(ROOT / "config.toml")]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swabd: ")
    return lines[0]


def test_bad_input_is_one_line_naming_the_file(
    rendered: TactileDataset, tmp_path: Path, capsys
) -> None:
    broken = _copy(rendered, tmp_path / "broken")
    labels = tmp_path / "labels.json"
    labels.write_text("[{not json")
    line = _one_line(capsys, ["tactile", "import", str(broken.root), str(labels)])
    assert str(labels) in line and "not valid JSON" in line
    # a label reaching outside its image
    coco = to_coco(rendered, basenames=True)
    coco["annotations"][0]["attributes"]["centre_x"] = 638.0
    write_json(labels, coco)
    line = _one_line(capsys, ["tactile", "import", str(broken.root), str(labels)])
    assert str(labels) in line and "reaches outside the 640x480 image" in line
    # an image the labels name that the dataset does not have
    tasks = to_label_studio(rendered, "")
    tasks[2]["data"]["image"] = "/data/upload/1/elsewhere.png"
    write_json(labels, tasks)
    line = _one_line(capsys, ["tactile", "import", str(broken.root), str(labels)])
    assert "'/data/upload/1/elsewhere.png' is not in the dataset" in line
    # a frame missing from the dataset folder
    (broken.root / broken.images[3].file_name).unlink()
    line = _one_line(capsys, ["tactile", "evaluate", str(broken.root)])
    assert str(broken.root / ANNOTATIONS) in line and "f000003.png is missing" in line
    # the dataset's own file malformed
    (broken.root / ANNOTATIONS).write_text('{"images": 3}')
    line = _one_line(capsys, ["tactile", "evaluate", str(broken.root)])
    assert str(broken.root / ANNOTATIONS) in line and "lacks 'categories'" in line


# -- evaluate -----------------------------------------------------------------------------------


def _m(
    status: ContactStatus,
    x: float = math.nan,
    y: float = math.nan,
    r: float = math.nan,
    reason: str = "",
) -> BlobMeasurement:
    return BlobMeasurement(status, x, y, r, 0.0, 1.0, reason, 0, 0.0)


def test_figures_match_hand_computation() -> None:
    disc = ContactLabel(100.0, 100.0, 10.0, 10.0)
    wide = ContactLabel(200.0, 100.0, 40.0, 10.0)  # equivalent radius 20
    judged = [
        Judged(disc, _m(ContactStatus.CONTACT, 103.0, 104.0, 11.0), 0.001),  # 5 px, 0.5 r
        Judged(disc, _m(ContactStatus.CONTACT, 100.0, 101.0, 9.0), 0.002),  # 1 px, 0.1 r
        Judged(wide, _m(ContactStatus.CONTACT, 200.0, 104.0, 22.0), 0.003),  # 4 px, 0.2 r
        Judged(disc, _m(ContactStatus.NO_CONTACT), 0.004),
        Judged(disc, _m(ContactStatus.INVALID, reason="blob not round (roundness 0.61)"), 0.005),
        Judged(None, _m(ContactStatus.CONTACT, 50.0, 50.0, 5.0), 0.006),  # a false contact
        Judged(None, _m(ContactStatus.INVALID, reason="blob not round (roundness 0.70)"), 0.007),
        Judged(None, _m(ContactStatus.NO_CONTACT), 0.008),
    ]
    f = figures(judged)
    assert (f["frames"], f["contact_frames"], f["no_contact_frames"]) == (8, 5, 3)
    assert f["detection_rate"] == 0.6 and f["missed_as_no_contact"] == 1
    assert f["centre_error_px"] == {"median": 4.0, "p90": 4.8}  # of 5, 1, 4
    assert f["centre_error_fraction"] == {"median": 0.2, "p90": 0.44}  # of 0.5, 0.1, 0.2
    assert f["radius_error_px"] == {"median": 1.0, "p90": 1.8, "bias_median": 1.0}  # 1, -1, 2
    assert f["false_contacts"] == 1
    assert f["invalid"] == 2 and f["invalid_reasons"] == {"blob not round": 2}
    assert f["time_per_frame_ms"] == {"median": 4.5, "p90": 7.3}
    assert f["accepted"] is False


def test_evaluate_sees_a_known_label_offset(
    config, rendered: TactileDataset, tmp_path: Path, capsys
) -> None:
    """Labels moved by (3, 4) px: the centre error is 5 px (to the extractor's own error),
    and 5 / r as a fraction; the baseline detects every rendered contact, no false one."""
    result = evaluate(rendered, config.tactile, "classical")
    exact = result["methods"]["classical"]
    assert exact["detection_rate"] == 1.0 and exact["false_contacts"] == 0
    assert exact["centre_error_px"]["p90"] < 0.1 and exact["accepted"]
    baseline = result["methods"]["baseline"]
    assert baseline["detection_rate"] == 1.0 and baseline["false_contacts"] == 0
    assert baseline["invalid"] == 0 and baseline["centre_error_px"]["median"] < 0.5
    moved = _copy(rendered, tmp_path / "moved")
    labels = {
        i.basename: None if i.label is None else i.label.moved(3.0, 4.0) for i in moved.images
    }
    save_annotations(moved.with_labels(labels))
    rows = tmp_path / "frames.csv"
    argv = ["tactile", "evaluate", str(moved.root), "--extractor", "classical", "--json"]
    argv += ["--frames-csv", str(rows)]
    assert main([*argv, "--config", str(ROOT / "config.toml")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    with open(rows, newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 2 * FRAMES  # a row per frame and method
    for row in table:
        if row["method"] == "classical" and row["label_x_px"]:
            assert row["status"] == "contact"
            assert float(row["centre_error_px"]) == pytest.approx(5.0, abs=0.1)
    off = summary["methods"]["classical"]
    assert off["centre_error_px"]["median"] == pytest.approx(5.0, abs=0.1)
    radii = sorted(i.label.r_px for i in moved.images if i.label is not None)
    assert off["centre_error_fraction"]["median"] == pytest.approx(
        float(np.median([5.0 / r for r in radii])), rel=0.02
    )
    assert off["accepted"] is False  # 5 px is far beyond 0.1 r
    assert set(summary["methods"]) == {"classical", "baseline"}


def test_baseline_finds_nothing_on_the_bare_film(rendered: TactileDataset, config) -> None:
    bare = [i for i in rendered.images if i.label is None]
    for image in bare:
        reference = rendered.load_reference(image.reference)
        frame = TactileFrame(rendered.load_image(image), 1, 0.0)
        m = ReferenceDifference(config.tactile, reference).extract(frame)
        assert m.status is ContactStatus.NO_CONTACT
    # and the reference itself, rounded to 8 bits, is no contact either
    image = np.rint(reference.image).astype(np.uint8)
    m = ReferenceDifference(config.tactile, reference).extract(TactileFrame(image, 2, 0.0))
    assert m.status is ContactStatus.NO_CONTACT


# -- record -------------------------------------------------------------------------------------


def _log(path: Path, frames: list[np.ndarray], lossless: bool) -> None:
    settings = make_settings(image_rate_hz=1000.0, lossless_frames=lossless)
    with LogWriter(path, settings, {}, cycle_fields={"cycle": "integer"}) as writer:
        for i, image in enumerate(frames):
            t_ns = 1_000_000_000 + i * 16_666_667
            writer.image(t_ns, i, image)
            if lossless:
                writer.frame(t_ns, i + 1, i / 60.0, image)


def test_record_from_a_log_needs_lossless_frames(config, rendered, tmp_path: Path) -> None:
    frames = [rendered.load_image(i) for i in rendered.images]
    lossy = tmp_path / "lossy.mcap"
    _log(lossy, frames, lossless=False)
    with pytest.raises(LogError, match=r"only as JPEG .* lossless_frames = true"):
        tactile_app.record_log(config, str(lossy), str(tmp_path / "no"), 0, lambda _: None)
    lossless = tmp_path / "lossless.mcap"
    _log(lossless, frames, lossless=True)
    out = tmp_path / "from_log"
    dataset = tactile_app.record_log(config, str(lossless), str(out), 5, lambda _: None)
    assert not dataset.labelled and len(dataset.images) == 5
    # the frames after the reference's, bit for bit (lossless)
    for k, image in enumerate(load_dataset(out).images):
        assert np.array_equal(
            dataset.load_image(image), frames[config.tactile.reference_frames + k]
        )
        assert image.source["sequence"] == config.tactile.reference_frames + k + 1
    with pytest.raises(DataError, match="not labelled yet"):
        evaluate(load_dataset(out), config.tactile, "")
    sparse = tactile_app.record_log(config, str(lossless), str(tmp_path / "s"), 3, print, every=3)
    first = config.tactile.reference_frames + 1
    assert [i.source["sequence"] for i in sparse.images] == [first, first + 3, first + 6]


def test_record_from_the_camera(config, tmp_path: Path) -> None:
    """The daemon's camera driver on a video file (a bare start, then a moving contact)."""
    video = tmp_path / "tactile.avi"
    write_tactile_video(video, config.sim.renderer, 0.5, 60.0, np.random.default_rng(2))
    c = config.replace("camera", source=str(video), fps=60.0, loop_file=True)
    out = tmp_path / "from_camera"
    devices = tactile_app.record_devices(c, None, False, None)
    dataset = tactile_app.record_camera(c, str(out), 6, devices, lambda _: None)
    again = load_dataset(out)
    assert len(again.images) == 6 and not again.labelled
    sequences = [i.source["sequence"] for i in again.images]
    assert len(set(sequences)) == 6  # new frames only
    assert dataset.load_image(again.images[0]).shape == (480, 640, 3)
    exported = tmp_path / "to_label.json"
    write_json(exported, to_label_studio(again, "/data/local-files/?d=images/"))
    assert all("annotations" not in t for t in json.loads(exported.read_text()))
    assert cv2.imread(str(out / again.images[0].file_name)) is not None


def test_record_with_the_pumps_holds_the_vacuum(config, tmp_path: Path) -> None:
    """With pumps (the simulated sensor bench), the reference is the calibrated procedure's and
    the film stays under its sampling vacuum while the frames are recorded."""
    devices = tactile_app.record_devices(config, None, True, 1)
    camera, pumps, _, _ = devices
    assert pumps is not None
    kpa: list[float] = []

    def progress(line: str) -> None:  # at each recorded frame's progress line
        state = pumps.state()
        if line.endswith("frames") and "/" in line and state is not None:
            kpa.append(state.sensor_kpa)

    recorded = tactile_app.record_camera(config, str(tmp_path / "bench"), 3, devices, progress)
    assert len(recorded.images) == 3
    target = config.sequencer.sensor_vacuum_kpa
    assert kpa and all(abs(k - target) <= config.sequencer.pressure_tolerance_kpa for k in kpa)
    assert pumps.lifecycle.value == "finalized" and camera.lifecycle.value == "finalized"


def test_rendered_not_contacts_stay_not_contacts(config, tmp_path: Path) -> None:
    """`swabd tactile render --not-contacts` on the shipped (photometric) film: the reference,
    its noisy copies and the lighting changes, each labelled no contact; the shipped (colour)
    extractor reports none of them CONTACT, and the lighting jump beyond
    gain_max_change_fraction INVALID."""
    renderer = dataclasses.replace(config.sim.renderer, noise_bank_size=2)
    frames = len(NOT_CONTACTS)
    dataset = render_dataset(
        tmp_path / "nc",
        config.tactile,
        renderer,
        frames=frames,
        seed=3,
        no_contact_fraction=0.0,
        lighting="configured",
        shape="disc",
        devices=1,
        not_contacts=True,
    )
    kinds = [image.source["not_contact"] for image in dataset.images]
    assert all(image.label is None for image in dataset.images)
    assert kinds[0] == "reference" and "lighting gain 0.6" in kinds and len(set(kinds)) == frames
    result = evaluate(dataset, config.tactile, "")
    colour = result["methods"]["colour"]
    assert colour["false_contacts"] == 0
    assert colour["invalid_reasons"].get("lighting changed", 0) >= 1
