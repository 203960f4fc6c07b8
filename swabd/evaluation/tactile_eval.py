"""`swabd tactile evaluate`: a contact extractor's figures on a labelled dataset, beside a
simple reference-difference baseline in the same run.

Each frame is judged on its own, by an extractor built fresh for the frame's reference (the
dataset's frames are in no particular order: the frozen, replay and lighting-jump checks, which
compare a frame with the ones before it, have nothing to compare with). The extractor is reached
through its public interface only (``extractor_factory(settings)(reference).extract(frame)``),
so any extractor the configuration can name is evaluated the same way.

Figures per method (the labels are the truth):

- ``detection_rate``: labelled contacts reported CONTACT / labelled contacts;
- ``centre_error_px`` and ``centre_error_fraction`` (over the detected contacts): median and
  p90 of the distance from the labelled centre, in px and as a fraction of the labelled radius;
- ``radius_error_px``: median and p90 of |reported - labelled| equivalent radius, and the
  median signed error (bias);
- ``false_contacts``: no-contact frames reported CONTACT;
- ``invalid``: frames reported INVALID, with their reasons (the reason's words before any
  figures in parentheses, counted);
- ``time_per_frame_ms``: median and p90 of the ``extract`` call alone (wall clock: the only
  figures that are not deterministic).

``accepted`` applies issue 14's acceptance: detection >= 0.98, median centre error <= 0.1 x the
radius, no false contact (docs/calibration.md, "Commissioning the tactile sensor").

The baseline (:class:`ReferenceDifference`): the colour difference magnitude from the
reference (every channel, both signs), a Gaussian blur, a threshold above the film's own
difference level (its median over the sensing area, sampled on every 4th pixel, plus a
margin), an erosion and dilation (an opening: specks go, the blob's size stays), the largest
external contour, an ellipse fit (OpenCV). It has no validity or plausibility checks: it is
the yardstick a technician could write in an afternoon, not a safety channel.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from swabd.core.errors import DataError
from swabd.core.hal import TactileFrame
from swabd.evaluation.tactile_dataset import ContactLabel, TactileDataset, label_counts
from swabd.sensing.blob import BlobMeasurement, ContactStatus, no_blob
from swabd.sensing.tactile import ReferenceFrame, TactileSettings, film_geometry
from swabd.sensing.tactile_fcn import extractor_factory

#: issue 14's acceptance of a commissioned extractor
ACCEPT_DETECTION_RATE = 0.98
ACCEPT_CENTRE_MEDIAN_FRACTION = 0.1
ACCEPT_FALSE_CONTACTS = 0

#: baseline: blur of the difference magnitude (std, px)
BASELINE_BLUR_SIGMA_PX = 2.0
#: baseline: threshold = the film's median difference + this (colour levels) ...
BASELINE_MARGIN_LEVELS = 18.0
#: ... or + this many robust standard deviations (1.4826 MAD) of it, whichever is larger
BASELINE_MARGIN_SIGMAS = 8.0
#: baseline: opening kernel (px, square) and iterations
BASELINE_KERNEL_PX = 3
BASELINE_OPEN_ITERATIONS = 2
#: baseline: the threshold's statistics on every this-th pixel (rows and columns)
BASELINE_STATS_STEP = 4
BASELINE_NAME = "baseline"


class Extractor(Protocol):
    def extract(self, frame: TactileFrame) -> BlobMeasurement: ...


ExtractorFactory = Callable[[ReferenceFrame], Extractor]


class ReferenceDifference:
    """The reference-difference baseline (module docstring), as an extractor."""

    def __init__(self, settings: TactileSettings, reference: ReferenceFrame) -> None:
        self.settings = settings
        self.reference = reference.image.astype(np.float32)
        # the extractors' own eroded sensing area (a configured polygon or mask included), so
        # the baseline judges the same film
        mask = (film_geometry(settings).mask > 0).astype(np.uint8) * 255
        self.mask = mask
        # the film's difference statistics on every STATS_STEP-th pixel (~9000 samples: the
        # same median to a fraction of a level, in a tenth of the time of all pixels)
        self._inside_sample = mask[::BASELINE_STATS_STEP, ::BASELINE_STATS_STEP] > 0
        self._kernel = np.ones((BASELINE_KERNEL_PX, BASELINE_KERNEL_PX), np.uint8)

    def extract(self, frame: TactileFrame) -> BlobMeasurement:
        image = frame.image
        if image.shape != self.reference.shape or image.dtype != np.uint8:
            return no_blob(ContactStatus.INVALID, frame, "not a frame of the reference's size")
        diff = cv2.subtract(image, self.reference, dtype=cv2.CV_32F)
        magnitude = cv2.sqrt(cv2.transform(diff * diff, np.ones((1, 3), np.float32)))
        blurred = cv2.GaussianBlur(magnitude, (0, 0), BASELINE_BLUR_SIGMA_PX)
        step = BASELINE_STATS_STEP
        film = blurred[::step, ::step][self._inside_sample]
        median = float(np.median(film))
        mad = float(np.median(np.abs(film - median)))
        threshold = median + max(BASELINE_MARGIN_LEVELS, BASELINE_MARGIN_SIGMAS * 1.4826 * mad)
        binary = cv2.compare(blurred, threshold, cv2.CMP_GT)  # type: ignore[call-overload]  # OpenCV takes a scalar src2
        binary = cv2.bitwise_and(binary, self.mask)
        binary = cv2.erode(binary, self._kernel, iterations=BASELINE_OPEN_ITERATIONS)
        binary = cv2.dilate(binary, self._kernel, iterations=BASELINE_OPEN_ITERATIONS)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return no_blob(ContactStatus.NO_CONTACT, frame)
        largest = max(contours, key=cv2.contourArea)
        area = float(cv2.contourArea(largest))
        if area < self.settings.min_blob_area_px2 or len(largest) < 5:
            return no_blob(ContactStatus.NO_CONTACT, frame)
        (x, y), (major, minor), _ = cv2.fitEllipse(largest)
        return BlobMeasurement(
            status=ContactStatus.CONTACT,
            x_px=float(x),
            y_px=float(y),
            r_px=0.5 * math.sqrt(float(major) * float(minor)),
            area_px=area,
            contrast=float(np.max(blurred) / threshold),
            reason="",
            frame_sequence=frame.sequence,
            capture_time_s=frame.capture_time_s,
        )


@dataclass(frozen=True, slots=True)
class Judged:
    """One frame: its label and what the method reported, and how long it took."""

    label: ContactLabel | None
    measurement: BlobMeasurement
    time_s: float


def _quantiles(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None}
    array = np.asarray(values, np.float64)
    return {
        "median": round(float(np.median(array)), 4),
        "p90": round(float(np.percentile(array, 90.0)), 4),
    }


def _reason(text: str) -> str:
    """The reason's words without its figures: 'blob not round (roundness 0.62)' -> 'blob not
    round'."""
    return re.sub(r"\s*\(.*\)\s*$", "", text) or "(no reason)"


def figures(judged: Sequence[Judged]) -> dict[str, Any]:
    """The method's figures over its judged frames (module docstring)."""
    contacts = [j for j in judged if j.label is not None]
    bare = [j for j in judged if j.label is None]
    detected = [j for j in contacts if j.measurement.status is ContactStatus.CONTACT]
    centre_px, centre_fraction, radius_abs, radius_signed = [], [], [], []
    for j in detected:
        label = j.label
        assert label is not None
        error = math.hypot(j.measurement.x_px - label.x_px, j.measurement.y_px - label.y_px)
        centre_px.append(error)
        centre_fraction.append(error / label.r_px)
        radius_signed.append(j.measurement.r_px - label.r_px)
        radius_abs.append(abs(radius_signed[-1]))
    invalid = [j for j in judged if j.measurement.status is ContactStatus.INVALID]
    reasons = Counter(_reason(j.measurement.reason) for j in invalid)
    false_contacts = sum(1 for j in bare if j.measurement.status is ContactStatus.CONTACT)
    times_ms = [1e3 * j.time_s for j in judged]
    detection = len(detected) / len(contacts) if contacts else None
    centre_fraction_q = _quantiles(centre_fraction)
    accepted = (
        detection is not None
        and detection >= ACCEPT_DETECTION_RATE
        and centre_fraction_q["median"] is not None
        and centre_fraction_q["median"] <= ACCEPT_CENTRE_MEDIAN_FRACTION
        and false_contacts <= ACCEPT_FALSE_CONTACTS
    )
    return {
        "frames": len(judged),
        "contact_frames": len(contacts),
        "no_contact_frames": len(bare),
        "detected": len(detected),
        "detection_rate": None if detection is None else round(detection, 4),
        "missed_as_no_contact": sum(
            1 for j in contacts if j.measurement.status is ContactStatus.NO_CONTACT
        ),
        "centre_error_px": _quantiles(centre_px),
        "centre_error_fraction": centre_fraction_q,
        "radius_error_px": {
            **_quantiles(radius_abs),
            "bias_median": _quantiles(radius_signed)["median"],
        },
        "false_contacts": false_contacts,
        "invalid": len(invalid),
        "invalid_reasons": dict(sorted(reasons.items())),
        "time_per_frame_ms": _quantiles(times_ms),
        "accepted": accepted,
    }


def judge(dataset: TactileDataset, factory: ExtractorFactory) -> list[Judged]:
    """Run one method over every frame of the dataset (a fresh extractor per frame)."""
    references = {name: dataset.load_reference(name) for name in dataset.references}
    out = []
    for index, image in enumerate(dataset.images):
        pixels = dataset.load_image(image)
        extractor = factory(references[image.reference])
        frame = TactileFrame(pixels, index + 1, float(index + 1))
        start = time.perf_counter()
        measurement = extractor.extract(frame)
        elapsed = time.perf_counter() - start
        out.append(Judged(image.label, measurement, elapsed))
    return out


def check_dataset(dataset: TactileDataset, settings: TactileSettings) -> None:
    """One line if the dataset cannot be judged under these settings."""
    if not dataset.labelled:
        raise DataError(
            f"{dataset.root}: not labelled yet: label it (swabd tactile export, a labelling "
            "tool, swabd tactile import) first"
        )
    if not dataset.images:
        raise DataError(f"{dataset.root}: holds no frames")
    size = (settings.image_width_px, settings.image_height_px)
    for image in dataset.images:
        if (image.width_px, image.height_px) != size:
            raise DataError(
                f"{dataset.root}: {image.file_name} is {image.width_px}x{image.height_px}, "
                f"[tactile] expects {size[0]}x{size[1]}"
            )


def evaluate(
    dataset: TactileDataset,
    settings: TactileSettings,
    extractor: str,
    rows: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The configured extractor (``extractor`` overrides [tactile] extractor when given) and
    the baseline on ``dataset``: one summary object; ``rows``, when given, receives one row
    per frame and method (:func:`frame_rows`)."""
    check_dataset(dataset, settings)
    if extractor:
        settings = dataclasses.replace(settings, extractor=extractor)
    methods: dict[str, ExtractorFactory] = {
        settings.extractor: extractor_factory(settings),
        BASELINE_NAME: lambda reference: ReferenceDifference(settings, reference),
    }
    contact, bare = label_counts(dataset.images)
    judged = {name: judge(dataset, f) for name, f in methods.items()}
    if rows is not None:
        rows.extend(frame_rows(dataset, judged))
    return {
        "dataset": str(dataset.root),
        "frames": len(dataset.images),
        "contact_frames": contact,
        "no_contact_frames": bare,
        "extractor": settings.extractor,
        "acceptance": {
            "detection_rate_min": ACCEPT_DETECTION_RATE,
            "centre_error_median_fraction_max": ACCEPT_CENTRE_MEDIAN_FRACTION,
            "false_contacts_max": ACCEPT_FALSE_CONTACTS,
        },
        "methods": {name: figures(j) for name, j in judged.items()},
    }


def _r(value: float) -> float | str:
    return "" if math.isnan(value) else round(value, 4)


def frame_rows(dataset: TactileDataset, judged: dict[str, list[Judged]]) -> list[dict[str, Any]]:
    """Per frame and method: the label, what was reported, the centre error (px) and the
    reason, to find the frames a method gets wrong."""
    rows = []
    for name, results in judged.items():
        for image, j in zip(dataset.images, results, strict=True):
            m, label = j.measurement, j.label
            error = (
                math.hypot(m.x_px - label.x_px, m.y_px - label.y_px)
                if label is not None and m.status is ContactStatus.CONTACT
                else math.nan
            )
            rows.append(
                {
                    "method": name,
                    "file": image.file_name,
                    "label_x_px": "" if label is None else label.x_px,
                    "label_y_px": "" if label is None else label.y_px,
                    "label_r_px": "" if label is None else round(label.r_px, 4),
                    "status": m.status.value,
                    "x_px": _r(m.x_px),
                    "y_px": _r(m.y_px),
                    "r_px": _r(m.r_px),
                    "centre_error_px": _r(error),
                    "reason": m.reason,
                    "time_ms": round(1e3 * j.time_s, 4),
                }
            )
    return rows


def summary_lines(result: dict[str, Any]) -> list[str]:
    """The human-readable lines of :func:`evaluate`'s result."""
    lines = [
        f"{result['dataset']}: {result['frames']} frames ({result['contact_frames']} contacts, "
        f"{result['no_contact_frames']} without)"
    ]
    for name, f in result["methods"].items():
        ce, cf, re_ = f["centre_error_px"], f["centre_error_fraction"], f["radius_error_px"]

        def fmt(value: float | None, spec: str = ".3f") -> str:
            return "-" if value is None else format(value, spec)

        reasons = ", ".join(f"{k} {v}" for k, v in f["invalid_reasons"].items())
        lines.append(
            f"{name:>9}: detection {fmt(f['detection_rate'])}, centre error median "
            f"{fmt(ce['median'], '.2f')} px ({fmt(cf['median'])} r), p90 {fmt(ce['p90'], '.2f')} "
            f"px ({fmt(cf['p90'])} r), radius error median {fmt(re_['median'], '.2f')} px "
            f"(bias {fmt(re_['bias_median'], '+.2f')}), false contacts {f['false_contacts']}, "
            f"invalid {f['invalid']}{f' ({reasons})' if reasons else ''}, "
            f"{fmt(f['time_per_frame_ms']['median'], '.2f')} ms/frame: "
            f"{'ACCEPTED' if f['accepted'] else 'not accepted'}"
        )
    return lines
