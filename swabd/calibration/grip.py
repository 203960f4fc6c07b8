"""`swabd calibrate grip`: the paper's tactile-based gripping calibration.

The paper ("Swab Gripping Experiment", Fig. "gripping"): the swab waits at a fixed position,
yet every grip seats it a little off the device's centre; so after gripping, the position of
the swab's rear end in the tactile image is compared with the centre and *the gripping
position is adjusted* until the swab is centred. On the device "adjust" is a regrip: open the
gripper (the swab stays in its holder), move it by the correction, close it again. Pressure
does not centre a swab (it only stiffens the fingers) and a software offset leaves the swab
off-centre, where the blob reaches the film's rim sooner on one side.

The procedure (images only):

1. gripper open: average the bare film (the reference of this run);
2. grip; the zero-force blob (``[tactile] zero_blob_samples`` measurements, spread checked);
   its offset ``e`` (px) from ``[tactile] sensing_centre_px``;
3. centred when ``|e| <= tolerance_px``; else the correction: the blob moves ``A`` px per mm
   of swab placement (tool x, y), and a shift ``s`` of the open gripper moves the placement by
   ``-s``, so ``s = A^-1 e`` (at most ``max_shift_mm``). ``A`` starts from the force
   calibration's image->tool map (the camera mounting, already calibrated) times
   ``nominal_px_per_mm``, and each adjustment large enough to say something corrects it with
   the effect it had (Broyden's update);
4. release, move, back to 2; at most ``max_attempts`` grips (exit 2: not centred).

The result (JSON, ``format`` "swabd-grip-calibration", ``format_version`` 1): ``A`` as
refined, the total correction (where the swab holder sits relative to the gripper), the first
and the final offset (the residual) and the provenance.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from swabd.calibration.common import check_provenance, write_atomic
from swabd.calibration.settings import GripCalibrationSettings
from swabd.core.errors import DataError, DeviceError
from swabd.core.hal import TactileFrame
from swabd.sensing.blob import ContactStatus
from swabd.sensing.tactile import (
    ContactExtractor,
    ReferenceBuilder,
    TactileSettings,
    ZeroBlob,
    ZeroBlobBuilder,
)
from swabd.sensing.tactile_fcn import extractor_factory

FORMAT = "swabd-grip-calibration"
FORMAT_VERSION = 1


class GripStation(Protocol):
    """The gripper over the swab holder, and the sensor camera."""

    def grip(self) -> None: ...

    def release(self) -> None: ...

    def move_gripper(self, dx_m: float, dy_m: float) -> None:
        """Move the open gripper in the tool frame (the swab stays in its holder)."""
        ...

    def frame(self) -> TactileFrame:
        """The next camera frame (blocks until it is there)."""
        ...


class NotCentredError(DeviceError):
    """The swab could not be centred (one line)."""


@dataclass(frozen=True)
class GripCalibration:
    image_px_per_mm: np.ndarray  # (2, 2): blob (u, v) px per mm of placement (tool x, y)
    correction_mm: tuple[float, float]  # total shift of the open gripper that centred the swab
    initial_offset_px: tuple[float, float]  # blob - centre at the first grip
    residual_offset_px: tuple[float, float]  # blob - centre at the last grip
    tolerance_px: float
    attempts: int  # grips made, the first included
    centre_px: tuple[float, float]  # the sensing-area centre the swab was centred on
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def residual_px(self) -> float:
        return math.hypot(*self.residual_offset_px)

    def shift_for_offset_mm(self, du_px: float, dv_px: float) -> np.ndarray:
        """The open-gripper shift (tool x, y, mm) that centres a blob ``(du, dv)`` off-centre."""
        return np.linalg.solve(self.image_px_per_mm, np.array([du_px, dv_px]))

    def to_json(self) -> str:
        return json.dumps(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "provenance": self.provenance,
                "image_px_per_mm": self.image_px_per_mm.tolist(),
                "correction_mm": list(self.correction_mm),
                "initial_offset_px": list(self.initial_offset_px),
                "residual_offset_px": list(self.residual_offset_px),
                "residual_px": self.residual_px,
                "tolerance_px": self.tolerance_px,
                "attempts": self.attempts,
                "centre_px": list(self.centre_px),
            },
            indent=2,
        )

    def save(self, path: Path) -> None:
        write_atomic(path, (self.to_json() + "\n").encode())

    @classmethod
    def load(cls, path: str | Path) -> GripCalibration:
        """Read a file written by :meth:`save`; anything else: DataError, one line naming it."""
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise DataError(f"{path}: no grip calibration: run `swabd calibrate grip`") from None
        except (OSError, UnicodeDecodeError) as exc:
            why = getattr(exc, "strerror", None) or exc
            raise DataError(f"{path}: cannot read grip calibration: {why}") from None
        return cls.loads(text, path)

    @classmethod
    def loads(cls, text: str, path: str | Path) -> GripCalibration:
        """Parse the text of a grip calibration (a file, or a log's metadata) named ``path``."""
        try:
            data = json.loads(text)
            if not isinstance(data, dict) or data.get("format") != FORMAT:
                found = data.get("format") if isinstance(data, dict) else None
                raise DataError(f"unknown format {found!r} (expected {FORMAT!r})")
            version = data.get("format_version")
            if version != FORMAT_VERSION or isinstance(version, bool):
                raise DataError(
                    f"format_version {version!r} not supported (this swabd reads "
                    f"{FORMAT_VERSION}): re-run `swabd calibrate grip`"
                )
            matrix = np.array(data["image_px_per_mm"], dtype=float)
            if matrix.shape != (2, 2) or not np.all(np.isfinite(matrix)):
                raise DataError("image_px_per_mm must be a finite 2x2 matrix")
            if np.linalg.cond(matrix) > 1e3:
                raise DataError("image_px_per_mm is singular")
            attempts = data["attempts"]
            if not isinstance(attempts, int) or isinstance(attempts, bool) or attempts < 1:
                raise DataError(f"attempts = {attempts!r}: must be an integer >= 1")
            tolerance = float(data["tolerance_px"])
            if not (math.isfinite(tolerance) and tolerance >= 0.0):
                raise DataError(f"tolerance_px = {tolerance}: must be >= 0")
            return cls(
                image_px_per_mm=matrix,
                correction_mm=_pair(data, "correction_mm"),
                initial_offset_px=_pair(data, "initial_offset_px"),
                residual_offset_px=_pair(data, "residual_offset_px"),
                tolerance_px=tolerance,
                attempts=attempts,
                centre_px=_pair(data, "centre_px"),
                provenance=check_provenance(data.get("provenance")),
            )
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as exc:
            raise DataError(f"{path}: invalid grip calibration: {exc}") from None


def _pair(data: dict[str, Any], key: str) -> tuple[float, float]:
    value = data[key]
    if not isinstance(value, list) or len(value) != 2:
        raise DataError(f"{key} must be a list of 2 numbers")
    a, b = float(value[0]), float(value[1])
    if not (math.isfinite(a) and math.isfinite(b)):
        raise DataError(f"{key} must be finite")
    return a, b


@dataclass(frozen=True)
class Attempt:
    offset_px: tuple[float, float]  # blob - centre after this grip
    shift_mm: tuple[float, float] | None  # the adjustment that followed (None: centred / last)


def _zero_blob(
    station: GripStation,
    extractor: ContactExtractor,
    tactile: TactileSettings,
    settings: GripCalibrationSettings,
) -> ZeroBlob:
    builder = ZeroBlobBuilder(tactile)
    misses = 0
    while True:
        m = extractor.extract(station.frame())
        if m.status is not ContactStatus.CONTACT:
            misses += 1
            if misses > settings.max_no_contact_frames:
                why = f" ({m.reason})" if m.reason else ""
                raise NotCentredError(
                    f"no swab blob in {misses} frames after gripping{why}: is the swab there?"
                )
            continue
        if builder.add(m):
            break
    reason = builder.unstable_reason()
    if reason:
        raise NotCentredError(reason)
    return builder.result()


def centre_swab(
    station: GripStation,
    tactile: TactileSettings,
    settings: GripCalibrationSettings,
    image_to_tool: np.ndarray,
    progress: Callable[[str], None],
) -> tuple[np.ndarray, list[Attempt]]:
    """Grip, measure, adjust until centred (module doc). Returns ``A`` and the attempts;
    :class:`NotCentredError` when ``max_attempts`` grips did not centre the swab."""
    station.release()
    builder = ReferenceBuilder(tactile)
    while not builder.add(station.frame()):
        if builder.rejected > settings.max_reference_rejects:
            raise NotCentredError(f"no valid bare-film frames ({builder.last_reason})")
    extractor = extractor_factory(tactile)(builder.result({}))  # the configured extractor
    # image_to_tool points image offsets along the force on the tip; the rear end (the blob)
    # moves against the tip's deflection, so placement -> image is -image_to_tool^T (scaled)
    a0 = -settings.nominal_px_per_mm * np.asarray(image_to_tool, dtype=float).T
    a = a0.copy()
    centre = np.array(tactile.sensing_centre_px, dtype=float)
    # an adjustment that moves the blob less than this says more about the grip's scatter
    # than about A: it is not used to refine A
    informative_mm = 2.0 * settings.tolerance_px / settings.nominal_px_per_mm
    attempts: list[Attempt] = []
    previous: tuple[np.ndarray, np.ndarray] | None = None  # (shift, offset) before it
    for number in range(1, settings.max_attempts + 1):
        station.grip()
        zero = _zero_blob(station, extractor, tactile, settings)
        e = np.array([zero.x_px, zero.y_px]) - centre
        if previous is not None:
            s, e_before = previous
            if float(np.linalg.norm(s)) >= informative_mm:
                observed = -(e - e_before)  # = A s
                updated = a + np.outer(observed - a @ s, s) / float(s @ s)
                if np.linalg.cond(updated) < 1e2:
                    a = updated
        du, dv = float(e[0]), float(e[1])
        progress(
            f"grip {number}: blob {math.hypot(du, dv):.2f} px off-centre ({du:+.2f}, {dv:+.2f})"
        )
        if math.hypot(du, dv) <= settings.tolerance_px:
            attempts.append(Attempt((du, dv), None))
            return a, attempts
        if number == settings.max_attempts:
            attempts.append(Attempt((du, dv), None))
            raise NotCentredError(
                f"swab still {math.hypot(du, dv):.2f} px off-centre after {number} grips "
                f"(tolerance {settings.tolerance_px} px)"
            )
        shift = np.linalg.solve(a, e)
        size = float(np.linalg.norm(shift))
        if size > settings.max_shift_mm:
            shift *= settings.max_shift_mm / size
        attempts.append(Attempt((du, dv), (float(shift[0]), float(shift[1]))))
        progress(f"release, move the gripper by ({shift[0]:+.3f}, {shift[1]:+.3f}) mm, regrip")
        station.release()
        station.move_gripper(float(shift[0]) * 1e-3, float(shift[1]) * 1e-3)
        previous = (shift, e)
    raise AssertionError("unreachable")
