"""`swabd calibrate reference`: the calibrated bare-film reference, and the daemon's check of
each fresh PREPARE capture against it.

Capture (nothing presses the film: the gripper is off). The sensor vacuum is set, then:

1. **vacuum**: the sensor pressure stays within ``[sequencer] pressure_tolerance_kpa`` of its
   setpoint for ``vacuum_settle_s`` (the film takes its shape); leaving the band restarts;
2. **lights and camera**: over ``stable_frames`` consecutive frames, the mean brightness of
   every ``block_px`` block of the film changes by at most ``frame_change_max_fraction`` of
   the film's mean level from the older half of the frames to the newer half (:func:`spread`:
   the LED strip and the camera's exposure have settled; block and half-window means average
   the pixel noise away, so the test sees slow trends and local changes alike);
3. **averaging**: ``[tactile] reference_frames`` valid frames (:class:`ReferenceBuilder`'s
   checks) are averaged while the same two conditions keep holding (else back to 1 or 2).

The file (.npz, no pickles): ``kind`` "swabd-bare-film-reference", ``format_version`` 1, the
float32 image, the camera settings and a JSON ``provenance``; :meth:`ReferenceFrame.load` reads
it too. The check (:class:`ReferenceCheck`) is what the daemon does with it: the daemon still
takes a fresh reference in every PREPARE (lighting drifts over a day; the fresh one is the
better baseline for extraction), and refuses one that is not the same bare film
(docs/calibration.md explains why).
"""

from __future__ import annotations

import io
import json
import math
import time
import zipfile
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from swabd.calibration.common import CalibrationConfig, check_provenance, sha256_bytes, write_atomic
from swabd.calibration.settings import ReferenceCalibrationSettings
from swabd.core.errors import ConfigError, DataError, DeviceError
from swabd.core.hal import Camera, Pumps
from swabd.sensing.tactile import ReferenceBuilder, ReferenceFrame, TactileSettings

KIND = "swabd-bare-film-reference"
FORMAT_VERSION = 1
#: how often the capture looks for a new frame and new telemetry, s: a quarter of a 60 fps frame
#: period, so no frame is missed; a poll interval, not configuration ([calibration.reference]
#: timeout_s bounds the capture)
POLL_S = 0.004


class Clock(Protocol):
    def now(self) -> float: ...

    def wait(self, dt_s: float) -> None: ...


class CaptureError(DeviceError):
    """The devices did not settle (one line: which condition, the last value)."""


@dataclass(frozen=True)
class CalibratedReference:
    """The bare-film reference of `swabd calibrate reference` and where it came from."""

    frame: ReferenceFrame
    provenance: dict[str, Any]
    sha256: str = ""  # of the file it was loaded from ("" when made, not loaded)

    def save(self, path: Path) -> None:
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer,
            kind=np.array(KIND),
            format_version=np.array(FORMAT_VERSION),
            image=self.frame.image.astype(np.float32, copy=False),
            camera_settings=np.array(json.dumps(self.frame.camera_settings, sort_keys=True)),
            provenance=np.array(json.dumps(self.provenance, sort_keys=True)),
        )
        write_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> CalibratedReference:
        """Read a file written by :meth:`save`; anything else: DataError, one line naming it."""
        path = Path(path)
        try:
            raw = path.read_bytes()  # once: parsed, and hashed for the log's metadata
            with np.load(io.BytesIO(raw), allow_pickle=False) as data:
                kind = str(data["kind"]) if "kind" in data else ""
                if kind != KIND:
                    raise DataError(
                        f"not a calibrated bare-film reference (kind {kind!r}, expected {KIND!r})"
                    )
                version = data["format_version"]
                if version.shape != () or version.dtype.kind not in "iu":
                    raise DataError("format_version must be an integer")
                if int(version) != FORMAT_VERSION:
                    raise DataError(
                        f"format_version {int(version)} not supported (this swabd reads "
                        f"{FORMAT_VERSION}): re-run `swabd calibrate reference`"
                    )
                image = np.array(data["image"])
                settings = json.loads(str(data["camera_settings"]))
                made = check_provenance(json.loads(str(data["provenance"])))
        except FileNotFoundError:
            raise DataError(
                f"{path}: no calibrated reference: run `swabd calibrate reference`"
            ) from None
        except (OSError, KeyError, EOFError, zipfile.BadZipFile, TypeError) as exc:
            raise DataError(f"{path}: not a readable reference file ({exc})") from None
        except ValueError as exc:
            raise DataError(f"{path}: {exc}") from None
        if image.dtype != np.float32 or image.ndim != 3 or image.shape[2] != 3:
            raise DataError(
                f"{path}: reference image must be float32 HxWx3, got {image.dtype} {image.shape}"
            )
        if not np.all(np.isfinite(image)) or image.min() < 0.0 or image.max() > 255.0:
            raise DataError(f"{path}: reference image values must be finite grey levels 0-255")
        if not isinstance(settings, dict):
            raise DataError(f"{path}: camera_settings must be a table")
        return cls(ReferenceFrame(image=image, camera_settings=settings), made, sha256_bytes(raw))


# -- capture -----------------------------------------------------------------------------------
class BlockMeans:
    """Mean grey level of each ``block_px`` block lying inside the film."""

    def __init__(self, tactile: TactileSettings, block_px: int) -> None:
        self._b = block_px
        self._w, self._h = tactile.image_width_px, tactile.image_height_px
        cols, rows = self._w // block_px, self._h // block_px
        if cols < 1 or rows < 1:
            raise ConfigError(
                f"[calibration.reference] block_px = {block_px}: larger than the image"
            )
        cu, cv = tactile.sensing_centre_px
        u = (np.arange(cols) + 0.5) * block_px
        v = (np.arange(rows) + 0.5) * block_px
        dist = np.hypot(u[None, :] - cu, v[:, None] - cv)
        self._inside = dist + block_px * math.sqrt(0.5) <= tactile.sensing_radius_px
        if not self._inside.any():
            raise ConfigError(
                f"[calibration.reference] block_px = {block_px}: no block fits the film"
            )

    def __call__(self, image: np.ndarray) -> np.ndarray:
        b = self._b
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        rows, cols = self._inside.shape
        crop = grey[: rows * b, : cols * b].astype(np.float32)
        # exact block means (cv2.resize INTER_AREA on uint8 would round them to whole levels)
        return crop.reshape(rows, b, cols, b).mean(axis=(1, 3))[self._inside]


def spread(window: deque[np.ndarray]) -> float:
    """How much the image changed over ``window``: the largest change of a block's mean from
    the older half of the frames to the newer half, relative to the film's mean level.

    Half-window means average the pixel noise away (a max - min over single frames would
    mostly measure noise), so what is left is the trend: warming lights, exposure, film."""
    stack = np.stack(window)
    half = len(stack) // 2
    level = max(float(stack.mean()), 1.0)
    change = stack[half:].mean(axis=0) - stack[:half].mean(axis=0)
    return float(np.max(np.abs(change))) / level


@dataclass(frozen=True)
class CaptureReport:
    vacuum_settled_s: float  # from the start, when the vacuum had settled (last time)
    lights_settled_s: float  # when the frames had settled (last time)
    finished_s: float
    frames_seen: int
    restarts: int  # averaging restarted because a condition stopped holding
    spread_fraction: float  # over the last stable_frames frames
    sensor_kpa: float  # last telemetry


def capture_reference(
    camera: Camera,
    pumps: Pumps,
    clock: Clock,
    config: CalibrationConfig,
    progress: Callable[[str], None],
) -> tuple[np.ndarray, CaptureReport]:
    """The averaged bare-film image once vacuum, lights and camera have settled."""
    s = config.calibration.reference
    tactile = config.tactile
    target = config.sequencer.sensor_vacuum_kpa
    tolerance = config.sequencer.pressure_tolerance_kpa
    blocks = BlockMeans(tactile, s.block_px)
    pumps.set_pressures(0.0, target)  # gripper off: nothing may press the film
    start = clock.now()
    window: deque[np.ndarray] = deque(maxlen=s.stable_frames)
    builder: ReferenceBuilder | None = None
    vacuum_since = lights_since = math.nan
    last_sequence: int | None = None
    frames = restarts = 0
    last_kpa = math.nan
    stage = "vacuum"

    def restart(why: str) -> None:
        nonlocal builder, restarts
        if builder is not None:
            restarts += 1
            progress(f"{why}: averaging restarts")
        builder = None

    while True:
        now = clock.now()
        if now - start > s.timeout_s:
            raise CaptureError(
                _timeout_reason(
                    stage, s, target, tolerance, last_kpa, window, builder, camera, pumps
                )
            )
        clock.wait(POLL_S)
        state = pumps.state()
        last_kpa = math.nan if state is None else state.sensor_kpa
        if not abs(last_kpa - target) <= tolerance:
            if not math.isnan(vacuum_since):
                restart(f"sensor vacuum left its band ({last_kpa:.2f} kPa)")
                window.clear()
            vacuum_since = math.nan
            stage = "vacuum"
            continue
        if math.isnan(vacuum_since):
            vacuum_since = now
        if now - vacuum_since < s.vacuum_settle_s:
            continue
        if stage == "vacuum":
            stage = "lights"
            progress(f"sensor vacuum settled at {last_kpa:.2f} kPa ({now - start:.2f} s)")
        frame = camera.latest()
        if frame is None or frame.sequence == last_sequence:
            continue
        last_sequence = frame.sequence
        frames += 1
        image = frame.image
        if image.shape != (tactile.image_height_px, tactile.image_width_px, 3):
            raise CaptureError(
                f"camera frame is {image.shape[1]}x{image.shape[0]}, [tactile] expects "
                f"{tactile.image_width_px}x{tactile.image_height_px}"
            )
        window.append(blocks(image))
        stable = len(window) == s.stable_frames and spread(window) <= s.frame_change_max_fraction
        if builder is None:
            if stable:
                builder = ReferenceBuilder(tactile)
                lights_since = now
                stage = "averaging"
                progress(
                    f"lights and camera settled ({now - start:.2f} s, spread "
                    f"{100 * spread(window):.2f} %): averaging {tactile.reference_frames} frames"
                )
            continue
        if not stable:
            restart(f"the image changed (spread {100 * spread(window):.2f} %)")
            stage = "lights"
            continue
        if builder.add(frame):
            report = CaptureReport(
                vacuum_settled_s=vacuum_since - start + s.vacuum_settle_s,
                lights_settled_s=lights_since - start,
                finished_s=now - start,
                frames_seen=frames,
                restarts=restarts,
                spread_fraction=spread(window),
                sensor_kpa=last_kpa,
            )
            return builder.result({}).image, report


def _timeout_reason(
    stage: str,
    s: ReferenceCalibrationSettings,
    target: float,
    tolerance: float,
    last_kpa: float,
    window: deque[np.ndarray],
    builder: ReferenceBuilder | None,
    camera: Camera,
    pumps: Pumps,
) -> str:
    within = f"within {s.timeout_s} s"
    if stage == "vacuum":
        fault = pumps.link_fault()
        last = "no telemetry" if math.isnan(last_kpa) else f"last {last_kpa:.2f} kPa"
        why = f"; {fault}" if fault else ""
        return (
            f"sensor vacuum not within {tolerance} kPa of {target} kPa for {s.vacuum_settle_s} s "
            f"{within} ({last}{why})"
        )
    if not window:
        fault = camera.link_fault()
        return f"no camera frame {within}" + (f" ({fault})" if fault else "")
    if builder is None:
        return (
            f"lights/camera did not settle {within}: block brightness spread "
            f"{100 * spread(window):.2f} % > {100 * s.frame_change_max_fraction:.2f} % over "
            f"{len(window)} frames"
        )
    return (
        f"only {builder.count} valid frames averaged {within} "
        f"(last rejected: {builder.last_reason or 'none'})"
    )


class WallClock:
    """The device's clock: the drivers stamp frames and telemetry with time.monotonic."""

    def now(self) -> float:
        return time.monotonic()

    def wait(self, dt_s: float) -> None:
        time.sleep(dt_s)


# -- the daemon's check --------------------------------------------------------------------------
class ReferenceCheck:
    """Is a fresh bare-film reference the same film, camera and view as the calibrated one?

    On the coarse grid (every ``[tactile] coarse_step_px``-th pixel) of the film and its rim:
    fit the lighting change as ``fresh = gain * calibrated + offset`` (least squares, refitted
    without outliers), then count the pixels whose residual exceeds ``check_change_fraction`` of
    the film's mean level. The call returns '' or the one-line reason; it costs a few ms (once
    per PREPARE, when nothing moves).
    """

    def __init__(
        self,
        calibrated: CalibratedReference,
        tactile: TactileSettings,
        settings: ReferenceCalibrationSettings,
    ) -> None:
        image = calibrated.frame.image
        h, w = tactile.image_height_px, tactile.image_width_px
        if image.shape[:2] != (h, w):
            raise DataError(
                f"calibrated reference is {image.shape[1]}x{image.shape[0]}, [tactile] expects "
                f"{w}x{h}: re-run `swabd calibrate reference`"
            )
        self.settings = settings
        self.provenance, self.sha256 = calibrated.provenance, calibrated.sha256
        step = tactile.coarse_step_px
        self._step = step
        v, u = np.mgrid[0:h:step, 0:w:step]
        cu, cv = tactile.sensing_centre_px
        dist = np.hypot(u - cu, v - cv)
        self._mask = dist <= tactile.sensing_radius_px + tactile.mask_margin_px  # film + rim
        self._ref = self._grey(image)
        self._level = float(self._ref[dist <= tactile.sensing_radius_px].mean())
        self._count = int(self._mask.sum())
        # once at start-up: the first least-squares fit of a process sets up BLAS (~10 ms in a
        # daemon with locked memory), which would otherwise land in the cycle judging a capture
        self(calibrated.frame)

    def _grey(self, image: np.ndarray) -> np.ndarray:
        step = self._step
        # per pixel, so the coarse grid first: 1/step^2 of the work, in the cycle that
        # completes a reference
        coarse = np.ascontiguousarray(image[::step, ::step], dtype=np.float32)
        return cv2.cvtColor(coarse, cv2.COLOR_BGR2GRAY)

    def __call__(self, fresh: ReferenceFrame) -> str:
        s = self.settings
        grey = self._grey(fresh.image)
        if grey.shape != self._ref.shape:
            h, w = fresh.image.shape[:2]
            return f"the camera's {w}x{h} image differs in size from the calibrated reference"
        ref, new = self._ref[self._mask], grey[self._mask]
        design = np.column_stack((ref, np.ones_like(ref)))
        limit = s.check_change_fraction * self._level
        keep = np.ones(ref.shape, bool)
        gain = offset = 0.0
        for _ in range(2):  # the second pass leaves a blob or a shifted rim out of the fit
            (gain, offset), *_ = np.linalg.lstsq(design[keep], new[keep], rcond=None)
            keep = np.abs(new - (gain * ref + offset)) <= limit
            if keep.sum() < 0.5 * keep.size:
                break
        if abs(gain - 1.0) > s.check_max_gain_change_fraction:
            return (
                f"lighting differs from the calibrated reference (gain {gain:.2f}): "
                "LED strip, exposure or camera changed"
            )
        changed = np.zeros(self._ref.shape, np.uint8)
        changed[self._mask] = np.abs(new - (gain * ref + offset)) > limit
        fraction = float(changed.sum()) / self._count
        if fraction > s.check_max_changed_fraction:
            return (
                f"bare film differs from the calibrated reference over {100 * fraction:.1f} % "
                "of the film (camera moved, wrong camera or film damaged)"
            )
        if changed.any():
            _, _, stats, centroids = cv2.connectedComponentsWithStats(changed, connectivity=8)
            largest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            area = float(stats[largest, cv2.CC_STAT_AREA]) * self._step**2
            if area > s.check_max_spot_area_px2:
                cu, cv = centroids[largest] * self._step
                return (
                    f"a {area:.0f} px^2 patch at ({cu:.0f}, {cv:.0f}) px differs from the "
                    "calibrated reference (something on the film, or the film damaged)"
                )
        return ""
