"""Simulated sampling-position detection: rendered RGB-D frames through the real detector.

Behind :class:`swabd.core.hal.MouthLocator`: from the first ``locate`` call on, the simulated RGB-D
camera (``[position]`` intrinsics and pose, ``[sim.face] fps_hz``) renders the patient's face
(:mod:`hal_sim.face`) from the world's current mouth pose (so a moving head moves in the
frames too), and every frame goes through :class:`swabd.sensing.position.detect.MouthDetector` and
:class:`~swabd.sensing.position.detect.TargetAverager`: the code and settings the daemon uses. The
landmarks are the renderer's truth plus a detector's error: a per-patient part (a shift of
the whole mouth and a per-landmark offset, drawn once: a detector is wrong consistently for
one face) and a per-frame jitter. The target is available ``latency_s`` after the frame that
completed it, in world coordinates through the ``[position]`` extrinsics. The first
``frames_averaged`` frames are rendered and detected when the locator is built (outside the
control cycles: the daemon's locator only reads a cached value, so the simulator's rendering
must not be charged to a cycle) and used while the head is where it was then; once it has
moved, each frame is rendered when it is due.

Rejected frames and head-jump aborts are counted in ``rejections`` (by kind) and the newest
reason kept in ``last_rejection``; the locator keeps trying (the sequencer's LOCATE timeout
bounds it).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from swabd.core.config import ConfigError, param, parse_section
from swabd.core.hal import MouthPose
from swabd.sensing.position import PositionSettings
from swabd.sensing.position.detect import (
    CameraExtrinsics,
    FrameDetection,
    Intrinsics,
    MouthDetector,
    Rejection,
    Target,
    TargetAverager,
)
from swabd.sensing.position.landmarks import GivenLandmarks

from .face import FaceFrame, FaceRenderer, mouth_from_geometry, scene_in_camera, tilt_rotation

if TYPE_CHECKING:
    from .settings import SimSettings
    from .world import SimWorld


@dataclass(frozen=True)
class LocatorSettings:
    """[sim.locator]: the landmark detector's error and the detection latency."""

    landmark_shift_std_px: float = param("per patient: the whole mouth, per axis", min=0.0)
    landmark_bias_std_px: float = param("per patient: each landmark, per axis", min=0.0)
    landmark_noise_std_px: float = param("per frame: each landmark, per axis", min=0.0)
    latency_s: float = param("from the last frame to the detection", min=0.0, max=5.0)


class LocatorConfig(Protocol):
    """What :meth:`SimMouthLocator.for_config` reads: ``[sim]``, and ``[position]`` from a
    ``position`` section if the configuration has one, else from the file (``raw``)."""

    @property
    def path(self) -> Path: ...
    @property
    def raw(self) -> dict[str, Any]: ...
    @property
    def sim(self) -> SimSettings: ...


def position_settings(config: LocatorConfig) -> PositionSettings:
    """``[position]``, also when the caller loaded only some sections (``hal_sim serve``)."""
    position = getattr(config, "position", None)  # not in LocatorConfig: optional
    if isinstance(position, PositionSettings):
        return position
    raw = config.raw.get("position")
    if not isinstance(raw, dict):
        raise ConfigError(f"{config.path}: [position]: missing section (the simulated camera)")
    try:
        return parse_section(PositionSettings, raw, "position")
    except ConfigError as exc:
        raise ConfigError(f"{config.path}: {exc}") from None


class SimMouthLocator:
    """The mouth detection of one simulated patient (see the module docstring)."""

    @classmethod
    def for_config(
        cls, world: SimWorld, config: LocatorConfig, rng: np.random.Generator
    ) -> SimMouthLocator:
        return cls(world, config.sim, position_settings(config), rng)

    def __init__(
        self,
        world: SimWorld,
        sim: SimSettings,
        position: PositionSettings,
        rng: np.random.Generator,
    ) -> None:
        self.world = world
        self.settings = sim.locator
        self._rng = np.random.default_rng(int(rng.integers(0, 2**62)))
        s = sim.locator
        r = self._rng
        self.landmark_error_px = r.normal(0.0, s.landmark_shift_std_px, 2) + r.normal(
            0.0, s.landmark_bias_std_px, (68, 2)
        )
        self.throat_from_face = tilt_rotation(r, sim.face.lip_plane_tilt_std_deg)
        self.renderer = FaceRenderer(
            sim.face, position.camera_intrinsics_px, position.camera_image_size_px
        )
        self.extrinsics = CameraExtrinsics.from_settings(position)
        self.provider = GivenLandmarks()
        self.detector = MouthDetector(position, Intrinsics.from_settings(position), self.provider)
        self.averager = TargetAverager.from_settings(position)
        self._period_s = 1.0 / sim.face.fps_hz
        self._mouth = mouth_from_geometry(world.geometry)
        self._next_frame_s = math.nan
        self.frames_rendered = 0
        self.rejections: Counter[str] = Counter()
        self.last_rejection: Rejection | None = None
        self.target: Target | None = None  # camera frame
        self.last_frame: FaceFrame | None = None
        self.detection: MouthPose | None = None  # the target, world frame
        self._ready_s = math.nan
        # The frames are rendered and detected now, outside the control cycles, so the
        # simulator's rendering is not charged to the cycle that asks (the daemon's locator
        # only reads a cached value); they are used only while the head has not moved.
        self._prepared_key = self._pose_key()
        self._prepared = [self._process() for _ in range(position.frames_averaged)]

    # --- MouthLocator ----------------------------------------------------------------------
    def locate(self, time_s: float) -> MouthPose | None:
        if self.target is None:
            if math.isnan(self._next_frame_s):
                self._next_frame_s = time_s  # the camera streams: the next frame is due now
            while self.target is None and self._next_frame_s <= time_s + 1e-12:
                self._frame(self._next_frame_s)
                self._next_frame_s += self._period_s
        if self.detection is None or time_s < self._ready_s:
            return None
        return self.detection

    # --- for serve and evaluation ------------------------------------------------------------
    def detect_now(self, max_frames: int = 100) -> MouthPose | None:
        """Render frames back to back at the world's current state until a target is found
        (``hal_sim serve`` answers ``/mouth`` from it); None if none within ``max_frames``."""
        t = self.world.time_s
        for _ in range(max_frames):
            if self.target is not None:
                break
            self._frame(t)
            t += self._period_s
        return self.detection

    def render(self) -> FaceFrame:
        """The RGB-D frame of the face as the world is now (truth landmarks, no error)."""
        truth = self.world.mouth_pose_world()
        e = self.extrinsics
        scene = scene_in_camera(
            truth.world_from_throat,
            truth.position_m,
            e.rotation,
            e.position_m,
            self.throat_from_face,
            self._mouth,
        )
        self.frames_rendered += 1
        return self.renderer.render(scene, self._rng)

    def _pose_key(self) -> np.ndarray:
        truth = self.world.mouth_pose_world()
        return np.concatenate((truth.position_m, truth.world_from_throat.ravel()))

    def _process(self) -> FrameDetection | Rejection:
        """Render the face as the world is now, add the landmark error, detect."""
        frame = self.render()
        self.last_frame = frame
        noise = self._rng.normal(0.0, self.settings.landmark_noise_std_px, (68, 2))
        self.provider.set([frame.landmarks_px + self.landmark_error_px + noise])
        return self.detector.detect(frame.rgb, frame.depth_m)

    def _frame(self, time_s: float) -> None:
        """The camera frame captured at ``time_s``: prepared if the head is where it was."""
        if self._prepared and not np.array_equal(self._pose_key(), self._prepared_key):
            self._prepared.clear()  # the head moved: render what the camera sees now
        detected = self._prepared.pop(0) if self._prepared else self._process()
        result: FrameDetection | Target | Rejection | None
        result = dataclasses.replace(detected, time_s=time_s)
        if isinstance(result, FrameDetection):
            result = self.averager.add(result)
        if isinstance(result, Rejection):
            self.rejections[result.kind] += 1
            self.last_rejection = result
        elif isinstance(result, Target):
            self.target = result
            self.detection = self.extrinsics.pose_to_world(result.pose())
            self._ready_s = result.time_s + self.settings.latency_s


def detection_error(locator: SimMouthLocator) -> tuple[float, float, float]:
    """(lips' centre error mm, axis error deg, deepest point error mm) of the locator's target
    against the world's mouth now (NaN before a target)."""
    target, pose = locator.target, locator.detection
    if target is None or pose is None:
        return math.nan, math.nan, math.nan
    truth = locator.world.mouth_pose_world()
    point = float(np.linalg.norm(pose.point_m - truth.position_m)) * 1e3
    cos = float(np.clip(pose.axis @ truth.insertion_axis, -1.0, 1.0))
    e = locator.extrinsics
    deepest_world = e.rotation @ target.sampling_point_m + e.position_m
    wall = truth.position_m + locator.world.geometry.depth_m * truth.insertion_axis
    return point, math.degrees(math.acos(cos)), float(np.linalg.norm(deepest_world - wall)) * 1e3
