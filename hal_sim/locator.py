"""Simulated sampling-position detection: rendered RGB-D frames through an injected detector.

Behind :class:`swabd.core.hal.MouthLocator`: from the first ``locate`` call on, the simulated RGB-D
camera (``[position]`` intrinsics and pose, ``[sim.face] fps_hz``) renders the patient's face
(:mod:`hal_sim.face`) from the world's current mouth pose (so a moving head moves in the
frames too), and every frame goes through a :class:`MouthDetection`: the caller's, which is the
daemon's detector and averager with the daemon's settings (composed above hal_sim, which imports
no sensing code: ``swabd.evaluation.sim_locate``). The landmarks are the renderer's truth plus a
detector's error: a per-patient part (a shift of the whole mouth and a per-landmark offset,
drawn once: a detector is wrong consistently for one face) and a per-frame jitter. The target
is available ``latency_s`` after the frame that completed it, in world coordinates. The first
``frames_averaged`` frames are rendered and detected when the locator is built (outside the
control cycles: the daemon's locator only reads a cached value, so the simulator's rendering
must not be charged to a cycle) and used while the head is where it was then; once it has
moved, each frame is rendered when it is due.

Rejected frames are the detection's to count; the locator keeps trying (the sequencer's LOCATE
timeout bounds it).
"""

from __future__ import annotations

import math
from typing import Generic, Protocol, TypeVar

import numpy as np

from swabd.core.device import DeviceBase
from swabd.core.hal import MouthPose
from swabd.core.transforms import rotvec_to_matrix

from .face import FaceFrame, FaceRenderer, mouth_from_geometry, scene_in_camera, tilt_rotation
from .world import SimWorld

#: what :meth:`MouthDetection.detect` makes of one frame, handed back to :meth:`~MouthDetection.add`
FrameT = TypeVar("FrameT")


class RgbdCameraSettings(Protocol):
    """The RGB-D camera the simulator renders for: the one ``[position]`` configures
    (``swabd.sensing.position.PositionSettings`` is one), so the detector reads the frames of
    the camera it is configured for."""

    @property
    def camera_image_size_px(self) -> tuple[int, ...]: ...

    @property
    def camera_intrinsics_px(self) -> tuple[float, ...]: ...

    @property
    def camera_position_world_m(self) -> tuple[float, ...]: ...

    @property
    def camera_rotvec_rad(self) -> tuple[float, ...]: ...


class MouthDetection(Protocol[FrameT]):
    """The detection the simulated frames go through (camera frame in, world target out).

    A frame is detected apart from being timed and averaged, so the locator can detect frames
    before they are due (its first ones, outside the control cycles)."""

    @property
    def frames_averaged(self) -> int:
        """Accepted frames averaged into one target."""
        ...

    def detect(self, rgb: np.ndarray, depth_m: np.ndarray, landmarks_px: np.ndarray) -> FrameT:
        """One RGB-D frame and the 68 landmarks found in it (not yet timed)."""
        ...

    def add(self, frame: FrameT, time_s: float) -> MouthPose | None:
        """``frame`` as captured at ``time_s``, into the averaging: the target in the world
        frame once complete (``capture_time_s``: its newest frame's), else None."""
        ...


class SimMouthLocator(DeviceBase, Generic[FrameT]):
    """The mouth detection of one simulated patient (see the module docstring); its lifecycle
    (``swabd.core.device``) has nothing to open or wait for."""

    def __init__(
        self,
        world: SimWorld,
        camera: RgbdCameraSettings,
        detector: MouthDetection[FrameT],
        rng: np.random.Generator,
    ) -> None:
        super().__init__("locator")
        sim = world.settings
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
            sim.face, camera.camera_intrinsics_px, camera.camera_image_size_px
        )
        self.camera_rotation = rotvec_to_matrix(np.asarray(camera.camera_rotvec_rad, dtype=float))
        self.camera_position_m = np.asarray(camera.camera_position_world_m, dtype=float)
        self.detector = detector
        self._period_s = 1.0 / sim.face.fps_hz
        self._mouth = mouth_from_geometry(world.geometry)
        self._next_frame_s = math.nan
        self.frames_rendered = 0
        self.last_frame: FaceFrame | None = None
        self.detection: MouthPose | None = None  # the target, world frame
        self._ready_s = math.nan
        # The frames are rendered and detected now, outside the control cycles, so the
        # simulator's rendering is not charged to the cycle that asks (the daemon's locator
        # only reads a cached value); they are used only while the head has not moved.
        self._prepared_key = self._pose_key()
        self._prepared = [self._process() for _ in range(detector.frames_averaged)]

    # --- MouthLocator ----------------------------------------------------------------------
    def locate(self, time_s: float) -> MouthPose | None:
        if self.detection is None:
            if math.isnan(self._next_frame_s):
                self._next_frame_s = time_s  # the camera streams: the next frame is due now
            while self.detection is None and self._next_frame_s <= time_s + 1e-12:
                self._frame(self._next_frame_s)
                self._next_frame_s += self._period_s
        if self.detection is None or time_s < self._ready_s:
            return None
        return self.detection

    # --- for serve and evaluation ------------------------------------------------------------
    def detect_now(self, max_frames: int) -> MouthPose | None:
        """Render frames back to back at the world's current state until a target is found
        (``swabd sim-serve`` answers ``/mouth`` from it); None if none within ``max_frames``."""
        t = self.world.time_s
        for _ in range(max_frames):
            if self.detection is not None:
                break
            self._frame(t)
            t += self._period_s
        return self.detection

    def render(self) -> FaceFrame:
        """The RGB-D frame of the face as the world is now (truth landmarks, no error)."""
        truth = self.world.mouth_pose_world()
        scene = scene_in_camera(
            truth.world_from_throat,
            truth.position_m,
            self.camera_rotation,
            self.camera_position_m,
            self.throat_from_face,
            self._mouth,
        )
        self.frames_rendered += 1
        return self.renderer.render(scene, self._rng)

    def _pose_key(self) -> np.ndarray:
        truth = self.world.mouth_pose_world()
        return np.concatenate((truth.position_m, truth.world_from_throat.ravel()))

    def _process(self) -> FrameT:
        """Render the face as the world is now, add the landmark error, detect."""
        frame = self.render()
        self.last_frame = frame
        noise = self._rng.normal(0.0, self.settings.landmark_noise_std_px, (68, 2))
        landmarks_px = frame.landmarks_px + self.landmark_error_px + noise
        return self.detector.detect(frame.rgb, frame.depth_m, landmarks_px)

    def _frame(self, time_s: float) -> None:
        """The camera frame captured at ``time_s``: prepared if the head is where it was."""
        if self._prepared and not np.array_equal(self._pose_key(), self._prepared_key):
            self._prepared.clear()  # the head moved: render what the camera sees now
        detected = self._prepared.pop(0) if self._prepared else self._process()
        pose = self.detector.add(detected, time_s)
        if pose is not None:
            self.detection = pose
            self._ready_s = pose.capture_time_s + self.settings.latency_s
