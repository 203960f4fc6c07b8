"""The labelled tactile dataset: lossless frames, their references and contact labels, on disk
in the formats labelling tools already speak (docs/calibration.md, "Commissioning the tactile
sensor").

A dataset is a folder::

    DATASET/
      annotations.json        COCO (images, one category "contact", one annotation per contact)
      images/f000000.png ...  the frames, lossless 8-bit BGR PNG
      references/r000.png     the bare-film reference of each frame: 16-bit PNG of 256 x the
                              float average (1/256 grey level: far below a camera's noise)

``annotations.json`` is plain COCO, so CVAT and the COCO tools read it: each contact is an
ellipse, written as its bounding box, an area-preserving 64-vertex polygon (``segmentation``)
and the exact ellipse in ``attributes`` (``centre_x``, ``centre_y``, ``radius_x``,
``radius_y``, ``rotation`` in degrees, from +x towards +y); a frame with no annotation shows no
contact. COCO coordinates are continuous (pixel i spans [i, i + 1)); swabd's are pixel centres
(the extractors', the renderer's: pixel i is at i), so a centre is ``coco - 0.5`` here. swabd's
own fields: per image ``swabd_reference`` (the reference file it is judged against) and
``swabd_source`` (how it was made: a camera sequence, the renderer's truth); at the top
``swabd`` (format version, whether the frames are labelled yet, the references' camera
settings, provenance). Tools ignore what they do not know.

Label Studio's JSON export (a list of tasks, each ``data.image`` and ``annotations[].result[]``
of ``ellipselabels`` regions: ``x``, ``y`` the centre, ``radiusX``, ``radiusY`` in percent of
the image's width and height, ``rotation`` in degrees) is read and written too.

Everything read is validated: a malformed file, a missing image, a label outside its image
raise :class:`DataError` with one line naming the file and what is wrong.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
from numpy.typing import NDArray

from swabd.core.errors import DataError
from swabd.sensing.tactile import ReferenceFrame

FORMAT_VERSION = 1
ANNOTATIONS = "annotations.json"
IMAGES_DIR = "images"
REFERENCES_DIR = "references"
CATEGORY = "contact"
CATEGORY_ID = 1
#: 16-bit reference PNG = round(256 x the float32 average)
REFERENCE_SCALE = 256.0
#: vertices of the polygon written for an ellipse
POLYGON_VERTICES = 64
#: decimals of a label in px (1e-4 px: far below any labelling tool's or extractor's precision;
#: the same rounding on every path makes round trips exact)
LABEL_DECIMALS = 4
#: COCO's continuous coordinates minus swabd's pixel-centre ones
COCO_OFFSET_PX = 0.5
#: how far a label may reach beyond its image (rounding), px
EDGE_TOLERANCE_PX = 1e-3


@dataclass(frozen=True, slots=True)
class ContactLabel:
    """One labelled contact: an ellipse in swabd's pixel coordinates (pixel centres at whole
    numbers). ``r_px`` is its equivalent radius (the disc of the same area), the radius every
    extractor reports."""

    x_px: float
    y_px: float
    rx_px: float  # semi-axis along the ellipse's own x (after the rotation)
    ry_px: float
    rotation_deg: float = 0.0  # from +u towards +v (clockwise on screen, as Label Studio)

    @property
    def r_px(self) -> float:
        return math.sqrt(self.rx_px * self.ry_px)

    def rounded(self) -> ContactLabel:
        d = LABEL_DECIMALS
        rotation = round(self.rotation_deg, d) % 360.0
        return ContactLabel(
            round(self.x_px, d),
            round(self.y_px, d),
            round(self.rx_px, d),
            round(self.ry_px, d),
            round(rotation, d) if rotation < 360.0 else 0.0,
        )

    def moved(self, dx_px: float, dy_px: float) -> ContactLabel:
        return replace(self, x_px=self.x_px + dx_px, y_px=self.y_px + dy_px)

    def half_extent_px(self) -> tuple[float, float]:
        """Half the axis-aligned bounding box's width and height."""
        c, s = math.cos(math.radians(self.rotation_deg)), math.sin(math.radians(self.rotation_deg))
        return (
            math.hypot(self.rx_px * c, self.ry_px * s),
            math.hypot(self.rx_px * s, self.ry_px * c),
        )

    def polygon(self, n: int = POLYGON_VERTICES) -> NDArray[np.float64]:
        """n vertices (x, y) in COCO coordinates, of the same area as the ellipse (the
        vertices lie slightly outside it, so a tool's area or moments match)."""
        t = np.arange(n) * (2.0 * math.pi / n)
        k = math.sqrt((2.0 * math.pi / n) / math.sin(2.0 * math.pi / n))
        c, s = math.cos(math.radians(self.rotation_deg)), math.sin(math.radians(self.rotation_deg))
        px, py = k * self.rx_px * np.cos(t), k * self.ry_px * np.sin(t)
        x = self.x_px + COCO_OFFSET_PX + px * c - py * s
        y = self.y_px + COCO_OFFSET_PX + px * s + py * c
        return np.stack((x, y), axis=1)


@dataclass(frozen=True)
class DatasetImage:
    """One frame of a dataset: its file, size, reference and label (None: no contact)."""

    file_name: str  # relative to the dataset folder, e.g. "images/f000000.png"
    width_px: int
    height_px: int
    reference: str  # relative to the dataset folder, e.g. "references/r000.png"
    label: ContactLabel | None
    source: dict[str, Any] = field(default_factory=dict)

    @property
    def basename(self) -> str:
        return Path(self.file_name).name


@dataclass(frozen=True)
class TactileDataset:
    """A dataset as read from (or about to be written to) its folder."""

    root: Path
    images: list[DatasetImage]
    references: dict[str, dict[str, float | str]]  # file -> its camera settings
    labelled: bool  # False: recorded, not labelled yet (every image reads as no contact)
    info: dict[str, Any]

    def image_path(self, image: DatasetImage) -> Path:
        return self.root / image.file_name

    def load_image(self, image: DatasetImage) -> NDArray[np.uint8]:
        """The frame's pixels (BGR uint8); DataError naming the file if it is not that."""
        path = self.image_path(image)
        pixels = _read_png(path, cv2.IMREAD_COLOR)
        if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3:
            raise DataError(f"{path}: not an 8-bit colour PNG")
        if pixels.shape[:2] != (image.height_px, image.width_px):
            raise DataError(
                f"{path}: is {pixels.shape[1]}x{pixels.shape[0]}, {ANNOTATIONS} says "
                f"{image.width_px}x{image.height_px}"
            )
        return cast("NDArray[np.uint8]", pixels)

    def load_reference(self, name: str) -> ReferenceFrame:
        path = self.root / name
        pixels = _read_png(path, cv2.IMREAD_UNCHANGED)
        if pixels.dtype != np.uint16 or pixels.ndim != 3 or pixels.shape[2] != 3:
            raise DataError(f"{path}: a reference must be a 16-bit colour PNG")
        image = (pixels.astype(np.float32) / np.float32(REFERENCE_SCALE)).astype(np.float32)
        return ReferenceFrame(image=image, camera_settings=dict(self.references[name]))

    def by_basename(self) -> dict[str, DatasetImage]:
        return {image.basename: image for image in self.images}

    def with_labels(self, labels: Mapping[str, ContactLabel | None]) -> TactileDataset:
        """The dataset labelled: ``labels`` maps every image's basename to its label."""
        images = [replace(image, label=labels[image.basename]) for image in self.images]
        return replace(self, images=images, labelled=True)


def _read_png(path: Path, flags: int) -> NDArray[Any]:
    if not path.is_file():
        raise DataError(f"{path}: no such image")
    data = np.fromfile(path, np.uint8)
    pixels = cv2.imdecode(data, flags) if data.size else None
    if pixels is None:
        raise DataError(f"{path}: not a readable image")
    return cast("NDArray[Any]", pixels)


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Writing


class DatasetWriter:
    """Builds a dataset folder: references and frames written as they come, the annotations
    at :meth:`finish` (so a folder without ``annotations.json`` is an unfinished one)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if (self.root / ANNOTATIONS).exists():
            raise DataError(f"{self.root}: already holds a dataset ({ANNOTATIONS}); give another")
        try:
            (self.root / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
            (self.root / REFERENCES_DIR).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DataError(f"{self.root}: cannot create the dataset folder ({exc})") from None
        self.images: list[DatasetImage] = []
        self.references: dict[str, dict[str, float | str]] = {}

    def add_reference(self, reference: ReferenceFrame) -> str:
        name = f"{REFERENCES_DIR}/r{len(self.references):03d}.png"
        scaled = np.rint(reference.image.astype(np.float64) * REFERENCE_SCALE)
        pixels = np.clip(scaled, 0, 65535).astype(np.uint16)
        _write_png(self.root / name, pixels)
        self.references[name] = dict(reference.camera_settings)
        return name

    def add_frame(
        self,
        image: NDArray[np.uint8],
        reference: str,
        label: ContactLabel | None,
        source: dict[str, Any] | None = None,
    ) -> DatasetImage:
        if reference not in self.references:
            raise ValueError(f"unknown reference {reference!r}")
        name = f"{IMAGES_DIR}/f{len(self.images):06d}.png"
        _write_png(self.root / name, image)
        entry = DatasetImage(
            name,
            int(image.shape[1]),
            int(image.shape[0]),
            reference,
            None if label is None else label.rounded(),
            dict(source or {}),
        )
        self.images.append(entry)
        return entry

    def finish(self, labelled: bool, info: dict[str, Any]) -> TactileDataset:
        dataset = TactileDataset(self.root, self.images, self.references, labelled, info)
        save_annotations(dataset)
        return dataset


def _write_png(path: Path, pixels: NDArray[Any]) -> None:
    ok, data = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise DataError(f"{path}: PNG encoding failed")
    path.write_bytes(data.tobytes())


def save_annotations(dataset: TactileDataset) -> None:
    """Write the dataset's ``annotations.json`` (atomically)."""
    coco = to_coco(dataset, basenames=False)
    coco["swabd"] = {
        "format_version": FORMAT_VERSION,
        "labelled": dataset.labelled,
        "references": {
            name: {"camera_settings": settings} for name, settings in dataset.references.items()
        },
        "info": dataset.info,
    }
    text = json.dumps(coco, indent=1, sort_keys=False) + "\n"
    _write_atomic(dataset.root / ANNOTATIONS, text.encode("utf-8"))


# ---------------------------------------------------------------------------------------------
# COCO


def _coco_annotation(label: ContactLabel, annotation_id: int, image_id: int) -> dict[str, Any]:
    ex, ey = label.half_extent_px()
    cx, cy = label.x_px + COCO_OFFSET_PX, label.y_px + COCO_OFFSET_PX
    d = LABEL_DECIMALS
    polygon = [round(float(v), d) for v in label.polygon().ravel()]
    return {
        "id": annotation_id,
        "image_id": image_id,
        "category_id": CATEGORY_ID,
        "bbox": [round(cx - ex, d), round(cy - ey, d), round(2 * ex, d), round(2 * ey, d)],
        "area": round(math.pi * label.rx_px * label.ry_px, d),
        "segmentation": [polygon],
        "iscrowd": 0,
        "attributes": {
            "centre_x": round(cx, d),
            "centre_y": round(cy, d),
            "radius_x": label.rx_px,
            "radius_y": label.ry_px,
            "rotation": label.rotation_deg,
        },
    }


def to_coco(dataset: TactileDataset, basenames: bool) -> dict[str, Any]:
    """The dataset as a COCO object; ``basenames``: file names without the folder (what a
    labelling tool that was given the image files knows them by)."""
    images: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    for index, image in enumerate(dataset.images):
        image_id = index + 1
        entry: dict[str, Any] = {
            "id": image_id,
            "file_name": image.basename if basenames else image.file_name,
            "width": image.width_px,
            "height": image.height_px,
            "swabd_reference": image.reference,
        }
        if image.source:
            entry["swabd_source"] = image.source
        images.append(entry)
        if image.label is not None:
            annotations.append(_coco_annotation(image.label, len(annotations) + 1, image_id))
    return {
        "info": {"description": "swabd tactile dataset", "version": str(FORMAT_VERSION)},
        "licenses": [],
        "categories": [{"id": CATEGORY_ID, "name": CATEGORY, "supercategory": "tactile"}],
        "images": images,
        "annotations": annotations,
    }


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a directory, not a JSON file") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise DataError(f"{path}: not UTF-8 text, not a JSON file") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None


def _number(value: Any, where: str, path: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DataError(f"{path}: {where} must be a finite number, got {value!r}")
    return float(value)


def _field(obj: Any, key: str, kind: type | tuple[type, ...], where: str, path: Path) -> Any:
    if not isinstance(obj, dict):
        raise DataError(f"{path}: {where} must be an object")
    if key not in obj:
        raise DataError(f"{path}: {where} lacks {key!r}")
    value = obj[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise DataError(f"{path}: {where}.{key} must be {names}, got {value!r}")
    return value


def _check_inside(label: ContactLabel, width: int, height: int, where: str, path: Path) -> None:
    if not (label.rx_px > 0.0 and label.ry_px > 0.0):
        raise DataError(f"{path}: {where}: the ellipse's radii must be > 0")
    ex, ey = label.half_extent_px()
    cx, cy = label.x_px + COCO_OFFSET_PX, label.y_px + COCO_OFFSET_PX
    tol = EDGE_TOLERANCE_PX
    if cx - ex < -tol or cy - ey < -tol or cx + ex > width + tol or cy + ey > height + tol:
        raise DataError(
            f"{path}: {where}: the label (centre {cx:.1f}, {cy:.1f}, radii {label.rx_px:.1f} x "
            f"{label.ry_px:.1f}) reaches outside the {width}x{height} image"
        )


def _label_from_polygon(points: list[Any], where: str, path: Path) -> ContactLabel:
    """The ellipse of a polygon's area moments (a hand-drawn outline or a tool's ellipse)."""
    if len(points) < 6 or len(points) % 2:
        raise DataError(f"{path}: {where}: a polygon needs >= 3 (x, y) pairs")
    xy = np.array([_number(v, where, path) for v in points], np.float64).reshape(-1, 1, 2)
    m = cv2.moments(xy.astype(np.float32))
    if m["m00"] <= 0.0:
        raise DataError(f"{path}: {where}: the polygon has no area")
    cx, cy = m["m10"] / m["m00"], m["m01"] / m["m00"]
    a, b, c = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
    # a uniform ellipse of semi-axes p, q has covariance eigenvalues p^2 / 4, q^2 / 4
    mean, half = 0.5 * (a + b), math.hypot(0.5 * (a - b), c)
    rotation = 0.5 * math.degrees(math.atan2(2.0 * c, a - b))
    return ContactLabel(
        cx - COCO_OFFSET_PX,
        cy - COCO_OFFSET_PX,
        2.0 * math.sqrt(mean + half),
        2.0 * math.sqrt(max(mean - half, 0.0)),
        rotation,
    ).rounded()


def _label_from_coco(annotation: dict[str, Any], where: str, path: Path) -> ContactLabel:
    """The ellipse of a COCO annotation: its ``attributes`` (swabd's, exact), else its polygon
    (a tool's outline), else the ellipse inscribed in its ``bbox``."""
    attributes = annotation.get("attributes")
    keys = ("centre_x", "centre_y", "radius_x", "radius_y")
    if isinstance(attributes, dict) and all(k in attributes for k in keys):
        values = [_number(attributes[k], f"{where}.attributes.{k}", path) for k in keys]
        rotation = _number(attributes.get("rotation", 0.0), f"{where}.attributes.rotation", path)
        return ContactLabel(
            values[0] - COCO_OFFSET_PX, values[1] - COCO_OFFSET_PX, values[2], values[3], rotation
        ).rounded()
    segmentation = annotation.get("segmentation")
    if isinstance(segmentation, list) and segmentation:
        polygons = [p for p in segmentation if isinstance(p, list)]
        if len(polygons) != len(segmentation):
            raise DataError(f"{path}: {where}.segmentation must be a list of polygons")
        largest = max(polygons, key=len)
        return _label_from_polygon(largest, f"{where}.segmentation", path)
    bbox = _field(annotation, "bbox", list, where, path)
    if len(bbox) != 4:
        raise DataError(f"{path}: {where}.bbox must be [x, y, width, height]")
    x, y, w, h = (_number(v, f"{where}.bbox", path) for v in bbox)
    if w <= 0.0 or h <= 0.0:
        raise DataError(f"{path}: {where}.bbox must have a positive width and height")
    return ContactLabel(
        x + 0.5 * w - COCO_OFFSET_PX, y + 0.5 * h - COCO_OFFSET_PX, 0.5 * w, 0.5 * h
    ).rounded()


@dataclass(frozen=True)
class _CocoImage:
    file_name: str
    width: int
    height: int
    extra: dict[str, Any]


def _parse_coco(
    path: Path, coco: Any
) -> tuple[list[_CocoImage], dict[int, ContactLabel | None], dict[int, int]]:
    """Images (in file order), the label of each image id, and image id -> list index."""
    if not isinstance(coco, dict):
        raise DataError(f"{path}: a COCO file must be a JSON object")
    categories = _field(coco, "categories", list, "the file", path)
    contact_ids = set()
    for i, category in enumerate(categories):
        cid = _field(category, "id", int, f"categories[{i}]", path)
        if _field(category, "name", str, f"categories[{i}]", path) == CATEGORY:
            contact_ids.add(cid)
    if not contact_ids:
        raise DataError(f"{path}: no category named {CATEGORY!r}")
    images: list[_CocoImage] = []
    index: dict[int, int] = {}
    for i, entry in enumerate(_field(coco, "images", list, "the file", path)):
        where = f"images[{i}]"
        image_id = _field(entry, "id", int, where, path)
        if image_id in index:
            raise DataError(f"{path}: {where}: image id {image_id} appears twice")
        name = _field(entry, "file_name", str, where, path)
        width = _field(entry, "width", int, where, path)
        height = _field(entry, "height", int, where, path)
        if width <= 0 or height <= 0:
            raise DataError(f"{path}: {where}: width and height must be > 0")
        index[image_id] = len(images)
        images.append(_CocoImage(name, width, height, entry))
    labels: dict[int, ContactLabel | None] = dict.fromkeys(index)
    for i, annotation in enumerate(_field(coco, "annotations", list, "the file", path)):
        where = f"annotations[{i}]"
        image_id = _field(annotation, "image_id", int, where, path)
        if image_id not in index:
            raise DataError(f"{path}: {where}: image_id {image_id} is not in images")
        category = _field(annotation, "category_id", int, where, path)
        if category not in contact_ids:
            raise DataError(f"{path}: {where}: category_id {category} is not {CATEGORY!r}")
        image = images[index[image_id]]
        if labels[image_id] is not None:
            raise DataError(
                f"{path}: {where}: {image.file_name} has a second contact (one at most)"
            )
        label = _label_from_coco(annotation, where, path)
        _check_inside(label, image.width, image.height, f"{where} ({image.file_name})", path)
        labels[image_id] = label
    return images, labels, index


def load_dataset(root: str | Path) -> TactileDataset:
    """Read a dataset folder; every image and reference it names must exist."""
    root = Path(root)
    path = root / ANNOTATIONS
    if not root.is_dir():
        raise DataError(f"{root}: no such dataset folder")
    coco = read_json(path)
    images, labels, index = _parse_coco(path, coco)
    meta = coco.get("swabd")
    if not isinstance(meta, dict):
        raise DataError(f"{path}: lacks the 'swabd' object (not a swabd dataset; import it)")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise DataError(f"{path}: swabd format_version {version!r} not supported")
    labelled = _field(meta, "labelled", bool, "swabd", path)
    references: dict[str, dict[str, float | str]] = {}
    for name, entry in _field(meta, "references", dict, "swabd", path).items():
        settings = _field(entry, "camera_settings", dict, f"swabd.references[{name!r}]", path)
        if not (root / name).is_file():
            raise DataError(f"{path}: reference {name} is missing from the folder")
        references[name] = settings
    out: list[DatasetImage] = []
    seen: set[str] = set()
    for image_id, i in index.items():
        image = images[i]
        where = f"images[{i}]"
        reference = _field(image.extra, "swabd_reference", str, where, path)
        if reference not in references:
            raise DataError(f"{path}: {where}: swabd_reference {reference!r} is not a reference")
        if not (root / image.file_name).is_file():
            raise DataError(f"{path}: {where}: image {image.file_name} is missing from the folder")
        base = Path(image.file_name).name
        if base in seen:
            raise DataError(f"{path}: {where}: a second image named {base}")
        seen.add(base)
        source = image.extra.get("swabd_source", {})
        if not isinstance(source, dict):
            raise DataError(f"{path}: {where}.swabd_source must be an object")
        out.append(
            DatasetImage(
                image.file_name, image.width, image.height, reference, labels[image_id], source
            )
        )
    if not labelled and any(image.label is not None for image in out):
        raise DataError(f"{path}: has labels but says labelled = false")
    info = meta.get("info", {})
    return TactileDataset(root, out, references, labelled, info if isinstance(info, dict) else {})


def labels_from_coco(path: str | Path, dataset: TactileDataset) -> dict[str, ContactLabel | None]:
    """The labels of a COCO file (a labelling tool's export), by image basename: every image of
    ``dataset`` must be in it, at its size."""
    path = Path(path)
    images, labels, index = _parse_coco(path, read_json(path))
    by_name: dict[str, ContactLabel | None] = {}
    for image_id, i in index.items():
        by_name[_matching(path, images[i].file_name, dataset)] = labels[image_id]
        _check_size(path, images[i].file_name, images[i].width, images[i].height, dataset)
    return _complete(path, by_name, dataset)


# ---------------------------------------------------------------------------------------------
# Label Studio


def to_label_studio(dataset: TactileDataset, image_prefix: str) -> list[dict[str, Any]]:
    """Label Studio tasks, one per frame: ``data.image`` is ``image_prefix`` + the basename
    (where Label Studio serves the images from); a labelled dataset's labels as the tasks'
    annotations (no contact: an annotation without regions)."""
    tasks = []
    for index, image in enumerate(dataset.images):
        task: dict[str, Any] = {
            "id": index + 1,
            "data": {"image": image_prefix + image.basename},
        }
        if dataset.labelled:
            result = []
            if image.label is not None:
                result.append(_ls_region(image.label, image, f"c{index + 1}"))
            task["annotations"] = [{"id": index + 1, "result": result, "was_cancelled": False}]
        tasks.append(task)
    return tasks


def _ls_region(label: ContactLabel, image: DatasetImage, region_id: str) -> dict[str, Any]:
    w, h = image.width_px, image.height_px
    return {
        "id": region_id,
        "type": "ellipselabels",
        "from_name": "label",
        "to_name": "image",
        "original_width": w,
        "original_height": h,
        "image_rotation": 0,
        "value": {
            "x": 100.0 * (label.x_px + COCO_OFFSET_PX) / w,
            "y": 100.0 * (label.y_px + COCO_OFFSET_PX) / h,
            "radiusX": 100.0 * label.rx_px / w,
            "radiusY": 100.0 * label.ry_px / h,
            "rotation": label.rotation_deg,
            "ellipselabels": [CATEGORY],
        },
    }


#: Label Studio prefixes an uploaded file's name with 8 hex digits and a dash
_LS_UPLOAD_PREFIX = 9


def _matching(path: Path, reference: str, dataset: TactileDataset) -> str:
    """The dataset image a tool's file name or URL refers to (its basename; Label Studio's
    upload prefix and a query string's ``?d=`` path are understood)."""
    names = dataset.by_basename()
    base = reference.replace("\\", "/").split("?d=")[-1].rsplit("/", 1)[-1]
    if base in names:
        return base
    trimmed = base[_LS_UPLOAD_PREFIX:]
    if len(base) > _LS_UPLOAD_PREFIX and base[_LS_UPLOAD_PREFIX - 1] == "-" and trimmed in names:
        return trimmed
    raise DataError(f"{path}: image {reference!r} is not in the dataset {dataset.root}")


def _check_size(path: Path, name: str, width: int, height: int, dataset: TactileDataset) -> None:
    image = dataset.by_basename()[_matching(path, name, dataset)]
    if (width, height) != (image.width_px, image.height_px):
        raise DataError(
            f"{path}: {name} is labelled as {width}x{height}, the dataset's frame is "
            f"{image.width_px}x{image.height_px}"
        )


def _complete(
    path: Path, labels: dict[str, ContactLabel | None], dataset: TactileDataset
) -> dict[str, ContactLabel | None]:
    missing = [image.basename for image in dataset.images if image.basename not in labels]
    if missing:
        raise DataError(
            f"{path}: {len(missing)} frame(s) of {dataset.root} are not labelled in it "
            f"(first: {missing[0]})"
        )
    return labels


def _ls_label(region: Any, where: str, path: Path, image: DatasetImage) -> ContactLabel | None:
    """The contact of one Label Studio result region (None: a region that is not a shape,
    e.g. a choice or a comment)."""
    if not isinstance(region, dict):
        raise DataError(f"{path}: {where} must be an object")
    kind = region.get("type")
    if kind not in ("ellipselabels", "ellipse"):
        if kind in ("rectanglelabels", "rectangle", "polygonlabels", "polygon", "brushlabels"):
            raise DataError(f"{path}: {where}: a {kind} region; label contacts as ellipses")
        return None
    value = _field(region, "value", dict, where, path)
    if kind == "ellipselabels":
        names = _field(value, "ellipselabels", list, f"{where}.value", path)
        if names != [CATEGORY]:
            raise DataError(f"{path}: {where}: label {names!r} is not [{CATEGORY!r}]")
    w, h = image.width_px, image.height_px
    for key, size in (("original_width", w), ("original_height", h)):
        if key in region and _number(region[key], f"{where}.{key}", path) != size:
            raise DataError(f"{path}: {where}: {key} {region[key]} but {image.basename} is {w}x{h}")
    if _number(region.get("image_rotation", 0), f"{where}.image_rotation", path) != 0:
        raise DataError(f"{path}: {where}: a rotated image (image_rotation) is not supported")
    x, y, rx, ry = (
        _number(_field(value, k, (int, float), f"{where}.value", path), f"{where}.value.{k}", path)
        for k in ("x", "y", "radiusX", "radiusY")
    )
    rotation = _number(value.get("rotation", 0.0), f"{where}.value.rotation", path)
    return ContactLabel(
        x * w / 100.0 - COCO_OFFSET_PX,
        y * h / 100.0 - COCO_OFFSET_PX,
        rx * w / 100.0,
        ry * h / 100.0,
        rotation,
    ).rounded()


def labels_from_label_studio(
    path: str | Path, dataset: TactileDataset
) -> dict[str, ContactLabel | None]:
    """The labels of a Label Studio JSON export, by image basename. Of a task's annotations
    the last one not cancelled (skipped) counts; a task without one is not labelled."""
    path = Path(path)
    tasks = read_json(path)
    if not isinstance(tasks, list):
        raise DataError(f"{path}: a Label Studio JSON export must be a list of tasks")
    labels: dict[str, ContactLabel | None] = {}
    names = dataset.by_basename()
    for i, task in enumerate(tasks):
        where = f"task {i}"
        data = _field(task, "data", dict, where, path)
        reference = data.get("image")
        if not isinstance(reference, str):
            raise DataError(f"{path}: {where}: data.image must be the image's URL or path")
        base = _matching(path, reference, dataset)
        if base in labels:
            raise DataError(f"{path}: {where}: {base} appears in a second task")
        where = f"task {i} ({base})"
        annotations = task.get("annotations", [])
        if not isinstance(annotations, list):
            raise DataError(f"{path}: {where}: annotations must be a list")
        done = [a for a in annotations if isinstance(a, dict) and not a.get("was_cancelled")]
        if not done:
            raise DataError(f"{path}: {where}: not labelled (no submitted annotation)")
        result = _field(done[-1], "result", list, f"{where}.annotations[-1]", path)
        found = []
        for j, region in enumerate(result):
            label = _ls_label(region, f"{where} result[{j}]", path, names[base])
            if label is not None:
                found.append(label)
        if len(found) > 1:
            raise DataError(f"{path}: {where}: {len(found)} contacts (one at most)")
        label = found[0] if found else None
        if label is not None:
            image = names[base]
            _check_inside(label, image.width_px, image.height_px, where, path)
        labels[base] = label
    return _complete(path, labels, dataset)


def write_json(path: str | Path, obj: Any) -> None:
    _write_atomic(Path(path), (json.dumps(obj, indent=1) + "\n").encode("utf-8"))


def label_counts(images: Iterable[DatasetImage]) -> tuple[int, int]:
    """(frames with a contact, frames without)."""
    images = list(images)
    contact = sum(1 for image in images if image.label is not None)
    return contact, len(images) - contact
