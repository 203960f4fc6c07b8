"""The daemon's mouth detection behind the simulator's RGB-D camera.

:class:`hal_sim.locator.SimMouthLocator` renders the patient's face and adds a landmark
detector's error; it imports no sensing code and takes its detection as an object, and
:class:`GivenLandmarkDetection` is that object: the daemon's ``MouthDetector`` on the landmarks
given with each frame, its ``TargetAverager`` and the ``[position]`` extrinsics
(:mod:`swabd.sensing.position.detect`, the daemon's settings), rejections counted by kind. The
stepped simulation (``swabd.evaluation.simulate.Episode``) and ``swabd sim-serve``
(``swabd.app.sim_serve``) compose the two.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np

from drivers.realsense import RealSenseCamera, RealSenseSettings
from hal_sim.realsense_sim import SoftwareRealSense
from hal_sim.settings import SimSettings
from hal_sim.world import SimWorld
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


class GivenLandmarkDetection:
    """``hal_sim.locator.MouthDetection``: the daemon's detector and averager, one camera."""

    def __init__(self, settings: PositionSettings) -> None:
        self.frames_averaged = settings.frames_averaged
        self.provider = GivenLandmarks()
        self.detector = MouthDetector(settings, Intrinsics.from_settings(settings), self.provider)
        self.averager = TargetAverager.from_settings(settings)
        self.extrinsics = CameraExtrinsics.from_settings(settings)
        self.rejections: Counter[str] = Counter()  # rejected frames and head jumps, by kind
        self.last_rejection: Rejection | None = None
        self.target: Target | None = None  # the newest, camera frame

    def detect(
        self, rgb: np.ndarray, depth_m: np.ndarray, landmarks_px: np.ndarray
    ) -> FrameDetection | Rejection:
        self.provider.set([landmarks_px])
        # no time yet: the locator renders frames ahead of their capture, add() stamps them
        return self.detector.detect(rgb, depth_m, math.nan)

    def add(self, frame: FrameDetection | Rejection, time_s: float) -> MouthPose | None:
        result: FrameDetection | Target | Rejection | None
        result = dataclasses.replace(frame, time_s=time_s)
        if isinstance(result, FrameDetection):
            result = self.averager.add(result)
        if isinstance(result, Rejection):
            self.rejections[result.kind] += 1
            self.last_rejection = result
        elif isinstance(result, Target):
            self.target = result
            return self.extrinsics.pose_to_world(result.pose())
        return None


class SdkRgbdDetection(GivenLandmarkDetection):
    """:class:`GivenLandmarkDetection` on the frames as the RealSense driver delivers them:
    each rendered frame is injected into pyrealsense2's ``software_device`` and read back by
    :class:`drivers.realsense.RealSenseCamera` (``[sim.locator] through_sdk``), so the
    detection sees the SDK's alignment, the z16 depth encoding and the device's intrinsics.

    The SDK's syncer hands a frame pair over when the next frame of the stream arrives, so
    each frame is followed by a copy of itself one period later, and the frame is read back
    by its frame number (the copies are dropped)."""

    def __init__(self, settings: PositionSettings, camera: RealSenseSettings, fps: int) -> None:
        super().__init__(settings)
        self.sdk = SoftwareRealSense(
            settings.camera_intrinsics_px, settings.camera_image_size_px, fps
        )
        self.camera = RealSenseCamera(
            dataclasses.replace(camera, fps=fps),
            settings.camera_image_size_px,
            device=self.sdk.device,
        )
        self.camera.open()
        self._period_ms = 1e3 / fps
        # the syncer locks on with its first frame (handed over alone): two blank frames first
        h, w = settings.camera_image_size_px[1], settings.camera_image_size_px[0]
        self._number = 2
        for k in (1, 2):
            blank_rgb, blank_depth = np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32)
            self.sdk.push(blank_rgb, blank_depth, k * self._period_ms, k)
        self.frames_through_sdk = 0

    def detect(
        self, rgb: np.ndarray, depth_m: np.ndarray, landmarks_px: np.ndarray
    ) -> FrameDetection | Rejection:
        n = self._number + 1
        self._number += 2
        for k in (n, n + 1):  # the frame, then its copy that releases it
            self.sdk.push(rgb, depth_m, k * self._period_ms, k)
        while True:
            frame = self.camera.wait_frame(5.0)
            if frame is None:
                raise RuntimeError(f"software_device: frame {n} not delivered by the SDK")
            if frame.frame_number == n:
                break
        self.frames_through_sdk += 1
        self.detector.intrinsics = Intrinsics(*frame.intrinsics_px)  # as the device says
        self.provider.set([landmarks_px])
        return self.detector.detect(frame.rgb, frame.depth_m, math.nan)

    def close(self) -> None:
        self.camera.close()


def make_detection(
    settings: PositionSettings, sim: SimSettings, camera: RealSenseSettings
) -> GivenLandmarkDetection:
    """The simulation's detection: through the RealSense SDK if ``[sim.locator] through_sdk``."""
    if sim.locator.through_sdk:
        return SdkRgbdDetection(settings, camera, round(sim.face.fps_hz))
    return GivenLandmarkDetection(settings)


def detection_error(
    world: SimWorld, detection: GivenLandmarkDetection
) -> tuple[float, float, float]:
    """(lips' centre error mm, axis error deg, deepest point error mm) of the detection's
    target against ``world``'s mouth now (NaN before a target)."""
    target = detection.target
    if target is None:
        return math.nan, math.nan, math.nan
    e = detection.extrinsics
    pose = e.pose_to_world(target.pose())
    truth = world.mouth_pose_world()
    point = float(np.linalg.norm(pose.point_m - truth.position_m)) * 1e3
    cos = float(np.clip(pose.axis @ truth.insertion_axis, -1.0, 1.0))
    deepest_world = e.rotation @ target.sampling_point_m + e.position_m
    wall = truth.position_m + world.geometry.depth_m * truth.insertion_axis
    return point, math.degrees(math.acos(cos)), float(np.linalg.norm(deepest_world - wall)) * 1e3
