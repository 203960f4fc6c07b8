"""hal_sim/face.py: the rendered RGB-D face and its truth agree with the simulated world."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hal_sim.face import FaceRenderer, FaceScene, MouthGeometry, random_scene
from hal_sim.locator import SimMouthLocator
from hal_sim.patient import random_patient
from hal_sim.world import SimWorld
from swabd.app.registry import load
from swabd.evaluation.sim_locate import GivenLandmarkDetection
from swabd.sensing.position.detect import OUTER_LIPS, valid_depth

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def config():
    return load(ROOT / "config.toml")


def renderer_for(config, **changes) -> FaceRenderer:
    face = dataclasses.replace(config.sim.face, **changes)
    p = config.position
    return FaceRenderer(face, p.camera_intrinsics_px, p.camera_image_size_px)


CLEAN = {"depth_noise_at_1m_mm": 0.0, "dropout_fraction": 0.0, "hole_count": 0.0}


def test_truth_is_the_worlds_mouth_pose_seen_from_the_configured_camera(config) -> None:
    rng = np.random.default_rng([4, 0])
    world = SimWorld(config.sim, random_patient(config.sim, rng), rng)
    p = config.position
    locator = SimMouthLocator(world, p, GivenLandmarkDetection(p), rng)
    frame = locator.render()
    rotation, position_m = locator.camera_rotation, locator.camera_position_m
    truth = world.mouth_pose_world()
    assert rotation @ frame.lips_centre_m + position_m == pytest.approx(truth.position_m)
    assert rotation @ frame.insertion_axis == pytest.approx(truth.insertion_axis)
    wall = truth.position_m + world.geometry.depth_m * truth.insertion_axis
    assert rotation @ frame.sampling_point_m + position_m == pytest.approx(wall)
    # the image shows the face of that patient: the mouth is inside the image
    lips = frame.landmarks_px[48:68]
    h, w = frame.depth_m.shape
    assert np.all((lips[:, 0] > 0) & (lips[:, 0] < w) & (lips[:, 1] > 0) & (lips[:, 1] < h))


def test_depth_at_the_lip_landmarks_is_the_lips_and_the_mouth_is_deep(config) -> None:
    r = renderer_for(config, lip_plane_tilt_std_deg=0.0, **CLEAN)
    fx, fy, cx, cy = r.intrinsics
    for seed in range(5):
        rng = np.random.default_rng(seed)
        scene = random_scene(dataclasses.replace(config.sim, face=r.settings), rng)
        frame = r.render(scene, rng)
        normal, centre = frame.insertion_axis, frame.lips_centre_m
        for u, v in frame.landmarks_px[OUTER_LIPS]:
            z = frame.depth_m[round(v), round(u)]
            point = z * np.array([(round(u) - cx) / fx, (round(v) - cy) / fy, 1.0])
            assert abs((point - centre) @ normal) < 1e-3  # on the lip plane
        # the middle of the opening looks into the mouth, at least the teeth' depth behind
        u, v = np.round(frame.landmarks_px[60:68].mean(axis=0)).astype(int)
        point = frame.depth_m[v, u] * np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        assert (point - centre) @ normal > scene.mouth.lip_depth_m


def test_render_is_seeded_and_has_the_sensors_format(config) -> None:
    r = renderer_for(config)
    frames = []
    for _ in range(2):
        rng = np.random.default_rng(11)
        frames.append(r.render(random_scene(config.sim, rng), rng))
    a, b = frames
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m)
    w, h = config.position.camera_image_size_px
    assert a.rgb.shape == (h, w, 3) and a.rgb.dtype == np.uint8
    assert a.depth_m.shape == (h, w) and a.depth_m.dtype == np.float32
    assert a.landmarks_px.shape == (68, 2)
    rng = np.random.default_rng(12)
    c = r.render(random_scene(config.sim, rng), rng)
    assert not np.array_equal(a.depth_m, c.depth_m)  # another seed, another frame


def test_noise_and_holes_only_when_configured(config) -> None:
    scene = random_scene(config.sim, np.random.default_rng(3))
    clean = renderer_for(config, **CLEAN, max_view_angle_deg=90.0)
    noisy = renderer_for(config, hole_count=20.0, dropout_fraction=0.05)
    a = clean.render(scene, np.random.default_rng(0))
    b = noisy.render(scene, np.random.default_rng(0))
    face = a.depth_m < config.sim.face.background_distance_m - 0.01
    assert valid_depth(a.depth_m)[face].all()  # nothing missing without degradations
    missing = ~valid_depth(b.depth_m) & face
    assert 0.05 < missing.mean() / face.mean() < 0.5
    both = face & valid_depth(b.depth_m)
    residual = (b.depth_m - a.depth_m)[both]
    z = float(np.median(a.depth_m[face]))
    expected = config.sim.face.depth_noise_at_1m_mm * 1e-3 * z * z
    assert float(np.std(residual)) == pytest.approx(expected, rel=0.2)


def test_a_face_outside_the_view_renders_only_background(config) -> None:
    r = renderer_for(config)
    mouth = MouthGeometry(0.025, 0.018, 0.01, -0.013, 0.015, 0.017, 0.03, 0.085)
    scene = FaceScene(
        camera_from_throat=np.diag([-1.0, -1.0, 1.0]),
        lips_centre_camera_m=np.array([2.0, 0.0, 0.4]),  # far to the side
        throat_from_face=np.eye(3),
        mouth=mouth,
    )
    frame = r.render(scene, np.random.default_rng(0))
    assert np.all(frame.depth_m == np.float32(config.sim.face.background_distance_m))
