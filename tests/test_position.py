"""swabd/position: lips' centre, insertion direction and rejections on rendered RGB-D faces."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from hal_sim.face import FACING_CAMERA, FaceRenderer, FaceScene, random_scene
from hal_sim.locator import SimMouthLocator
from hal_sim.patient import random_patient
from hal_sim.world import SimWorld
from swabd.app import cli
from swabd.app.registry import load
from swabd.core.errors import DataError
from swabd.core.hal import MouthPose
from swabd.evaluation import simulate
from swabd.evaluation.sim_locate import GivenLandmarkDetection, detection_error
from swabd.sensing.position.detect import (
    CameraExtrinsics,
    FrameDetection,
    Intrinsics,
    MouthDetector,
    Rejection,
    Target,
    TargetAverager,
    detect_frame,
    fit_plane,
    nearest_by_timestamp,
    pair_frames,
)
from swabd.sensing.position.landmarks import (
    MEDIAPIPE_TO_IBUG68,
    DlibLandmarks,
    GivenLandmarks,
    MediaPipeLandmarks,
    ProviderUnavailableError,
    find_dlib_model,
    load_landmarks,
    make_provider,
)
from tests import face_photos

ROOT = Path(__file__).resolve().parents[1]
CONFIG_PATH = ROOT / "config.toml"


@pytest.fixture(scope="module")
def config():
    return load(CONFIG_PATH)


@pytest.fixture(scope="module")
def renderer(config) -> FaceRenderer:
    p = config.position
    return FaceRenderer(config.sim.face, p.camera_intrinsics_px, p.camera_image_size_px)


@pytest.fixture(scope="module")
def intrinsics(config) -> Intrinsics:
    return Intrinsics.from_settings(config.position)


def square_lips(config):
    """[sim] with the lips' plane square to the throat: the detector's own error only."""
    return dataclasses.replace(
        config.sim, face=dataclasses.replace(config.sim.face, lip_plane_tilt_std_deg=0.0)
    )


def axis_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, float(a @ b))))


def frame_for(config, renderer, seed: int, scene: FaceScene | None = None):
    rng = np.random.default_rng(seed)
    scene = scene if scene is not None else random_scene(square_lips(config), rng)
    return renderer.render(scene, rng)


def test_rendered_faces_are_located_within_millimetres_and_degrees(
    config, renderer, intrinsics
) -> None:
    for seed in range(12):
        frame = frame_for(config, renderer, seed)
        # a detector's landmark error: 1.5 px per landmark
        noise = np.random.default_rng(100 + seed).normal(0.0, 1.5, (68, 2))
        result = detect_frame(
            frame.depth_m, [frame.landmarks_px + noise], intrinsics, config.position, 0.25
        )
        assert isinstance(result, FrameDetection), result
        assert np.linalg.norm(result.lips_centre_m - frame.lips_centre_m) < 3e-3
        assert axis_error_deg(result.axis, frame.insertion_axis) < 3.0
        assert result.axis[2] > 0.0  # into the mouth: away from the camera
        # the deepest region is on the far wall: about the throat's depth behind the lips
        depth = frame.sampling_point_m - frame.lips_centre_m
        assert result.mouth_depth_m == pytest.approx(float(depth @ frame.insertion_axis), abs=8e-3)
        assert result.time_s == 0.25 and result.lip_points >= config.position.min_lip_points


def test_detector_reads_the_landmarks_from_its_provider(config, renderer, intrinsics) -> None:
    frame = frame_for(config, renderer, 3)
    provider = GivenLandmarks([frame.landmarks_px])
    result = MouthDetector(config.position, intrinsics, provider).detect(
        frame.rgb, frame.depth_m, 0.5
    )
    assert isinstance(result, FrameDetection) and result.time_s == 0.5
    assert np.linalg.norm(result.lips_centre_m - frame.lips_centre_m) < 1e-3


def test_no_face_and_several_faces_are_rejected(config, renderer, intrinsics) -> None:
    frame = frame_for(config, renderer, 1)
    none = detect_frame(frame.depth_m, [], intrinsics, config.position, 1.0)
    assert isinstance(none, Rejection) and none.kind == "no_face" and none.time_s == 1.0
    other = frame.landmarks_px + np.array([180.0, 0.0])
    two = detect_frame(frame.depth_m, [frame.landmarks_px, other], intrinsics, config.position, 1.0)
    assert isinstance(two, Rejection) and two.kind == "several_faces"
    assert "2 faces" in two.reason


def test_holes_in_the_mouth_rectangle_are_rejected(config, renderer, intrinsics) -> None:
    frame = frame_for(config, renderer, 2)
    depth = frame.depth_m.copy()
    (x0, y0), (x1, y1) = frame.landmarks_px[48:68].min(0), frame.landmarks_px[48:68].max(0)
    rows = np.arange(int(y0), int(y1) + 1)
    depth[rows[: int(0.6 * rows.size)], int(x0) : int(x1) + 1] = np.nan  # 60 % missing
    result = detect_frame(depth, [frame.landmarks_px], intrinsics, config.position, 1.0)
    assert isinstance(result, Rejection) and result.kind == "depth"
    assert "too little valid depth in the mouth rectangle" in result.reason
    # depth missing only around the lips (the inside of the mouth is fine): also rejected
    depth = frame.depth_m.copy()
    for u, v in frame.landmarks_px[48:60]:
        depth[round(v) - 5 : round(v) + 6, round(u) - 5 : round(u) + 6] = 0.0
    result = detect_frame(depth, [frame.landmarks_px], intrinsics, config.position, 1.0)
    assert isinstance(result, Rejection) and result.kind == "depth"
    assert "at the lips" in result.reason


def test_a_face_turned_from_the_camera_is_rejected(config, renderer, intrinsics) -> None:
    base = random_scene(square_lips(config), np.random.default_rng(5))
    turn = math.radians(config.position.max_face_angle_deg + 10.0)
    ry = np.array(
        [
            [math.cos(turn), 0.0, math.sin(turn)],
            [0.0, 1.0, 0.0],
            [-math.sin(turn), 0, math.cos(turn)],
        ]
    )
    scene = dataclasses.replace(
        base,
        camera_from_throat=FACING_CAMERA @ ry,
        lips_centre_camera_m=np.array([0.0, 0.0, 0.42]),
    )
    frame = frame_for(config, renderer, 5, scene)
    result = detect_frame(frame.depth_m, [frame.landmarks_px], intrinsics, config.position, 1.0)
    assert isinstance(result, Rejection) and result.kind == "turned"
    assert "face turned" in result.reason


def test_a_closed_mouth_is_rejected(config, renderer, intrinsics) -> None:
    frame = frame_for(config, renderer, 6)
    lips = frame.landmarks_px[48:60]
    lips_z = float(np.median([frame.depth_m[round(v), round(u)] for u, v in lips]))
    depth = frame.depth_m.copy()
    (x0, y0), (x1, y1) = frame.landmarks_px[48:68].min(0), frame.landmarks_px[48:68].max(0)
    box = depth[int(y0) : int(y1) + 1, int(x0) : int(x1) + 1]
    box[box > lips_z + 0.002] = lips_z  # nothing to see behind the lips
    result = detect_frame(depth, [frame.landmarks_px], intrinsics, config.position, 1.0)
    assert isinstance(result, Rejection) and result.kind == "mouth_closed"
    assert "mouth not open" in result.reason


def detection(time_s: float, centre_m, axis=(0.0, 0.0, 1.0)) -> FrameDetection:
    a = np.asarray(axis, dtype=float)
    c = np.asarray(centre_m, dtype=float)
    return FrameDetection(time_s, c, a / np.linalg.norm(a), c + 0.08 * a, 0.08, 10.0, 0.9, 12)


def test_frames_are_averaged_and_a_head_jump_aborts() -> None:
    avg = TargetAverager(frames=3, head_jump_limit_m=0.01)
    assert avg.add(detection(0.0, [0.0, 0.0, 0.4], [0.1, 0.0, 1.0])) is None
    assert avg.add(detection(0.033, [0.002, 0.0, 0.4], [-0.1, 0.0, 1.0])) is None
    target = avg.add(detection(0.066, [0.004, 0.0, 0.4], [0.0, 0.0, 1.0]))
    assert isinstance(target, Target) and target.frames == 3 and target.time_s == 0.066
    assert target.lips_centre_m == pytest.approx([0.002, 0.0, 0.4])
    assert target.axis == pytest.approx([0.0, 0.0, 1.0])  # unit vectors averaged
    pose = target.pose()
    assert isinstance(pose, MouthPose) and pose.capture_time_s == 0.066
    # a jump of 15 mm between accepted frames aborts and starts over from the new frame
    assert avg.add(detection(0.1, [0.0, 0.0, 0.4])) is None
    jump = avg.add(detection(0.133, [0.015, 0.0, 0.4]))
    assert isinstance(jump, Rejection) and jump.kind == "head_jump"
    assert "15 mm" in jump.reason and avg.collected == 1


def test_head_jump_between_rendered_frames(config, renderer, intrinsics) -> None:
    scene = random_scene(square_lips(config), np.random.default_rng(8))
    moved = dataclasses.replace(
        scene, lips_centre_camera_m=scene.lips_centre_camera_m + np.array([0.02, 0.0, 0.0])
    )
    avg = TargetAverager.from_settings(config.position)
    results = []
    for k, s in enumerate((scene, scene, moved)):
        frame = frame_for(config, renderer, 20 + k, s)
        d = detect_frame(frame.depth_m, [frame.landmarks_px], intrinsics, config.position, k / 30)
        assert isinstance(d, FrameDetection)
        results.append(avg.add(d))
    assert results[:2] == [None, None]
    assert isinstance(results[2], Rejection) and results[2].kind == "head_jump"


def test_rgb_and_depth_are_paired_by_nearest_timestamp_within_tolerance() -> None:
    depth_t = [0.000, 0.034, 0.066, 0.101]
    assert nearest_by_timestamp([0.001, 0.030, 0.083, 0.200], depth_t, 0.01) == [0, 1, None, None]
    assert nearest_by_timestamp([0.05], [], 0.01) == [None]
    pairs = pair_frames([(0.001, "rgb0"), (0.084, "rgb1")], [(t, f"d{t}") for t in depth_t], 0.01)
    first, second = pairs
    assert first.depth == "d0.0" and first.offset_s == pytest.approx(-0.001)
    assert isinstance(second, Rejection) and second.kind == "unpaired"
    assert "nearest 17 ms" in second.reason


def test_plane_fit_ignores_outliers_and_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    normal = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    c = np.array([0.01, 0.0, 0.4])
    theta = np.radians(np.arange(12) * 30.0)
    pts = c + 0.03 * np.cos(theta)[:, None] * u + 0.02 * np.sin(theta)[:, None] * v
    pts += rng.normal(0.0, 2e-4, pts.shape)
    pts[[2, 7, 9]] += 0.02 * normal  # three landmarks that read the mouth behind the lips
    n, centre, inliers = fit_plane(pts, 0.003)
    assert inliers.tolist() == [i not in (2, 7, 9) for i in range(12)]
    assert axis_error_deg(n if n @ normal > 0 else -n, normal) < 1.0
    again = fit_plane(pts, 0.003)
    assert np.array_equal(again[0], n) and np.array_equal(again[1], centre)
    with pytest.raises(ValueError):
        fit_plane(pts[:2], 0.003)
    # measured lips on a line are bad data (the detection rejects the frame), not a bug
    line = np.outer(np.linspace(0.0, 0.03, 12), [1.0, 0.0, 0.0]) + np.array([0.0, 0.0, 0.4])
    with pytest.raises(DataError, match="collinear"):
        fit_plane(line, 0.003)


def test_extrinsics_map_the_camera_pose_to_the_world(config) -> None:
    e = CameraExtrinsics.from_settings(config.position)
    assert e.rotation @ e.rotation.T == pytest.approx(np.eye(3))
    pose = MouthPose(np.array([0.0, 0.0, 0.4]), np.array([0.0, 0.0, 1.0]), 1.0)
    world = e.pose_to_world(pose)
    # the configured camera looks at the nominal lips: 0.4 m ahead lies near them
    nominal = np.array(config.sim.patient.mouth_nominal_world_m)
    assert np.linalg.norm(world.point_m - nominal) < 0.02 and world.capture_time_s == 1.0


def test_sim_locate_goes_through_the_rendered_rgbd_frames(config) -> None:
    rng = np.random.default_rng([1, 0])
    world = SimWorld(config.sim, random_patient(config.sim, rng), rng)
    detection = GivenLandmarkDetection(config.position)
    locator = SimMouthLocator(world, config.position, detection, rng)
    period = 1.0 / config.sim.face.fps_hz
    n = config.position.frames_averaged
    t, pose = 0.0, None
    while pose is None and t < 2.0:
        pose = locator.locate(t)
        t += 0.008
    assert pose is not None and locator.frames_rendered == n
    # the detection waits for the frames and the latency
    assert t >= (n - 1) * period + config.sim.locator.latency_s
    assert pose.capture_time_s == pytest.approx((n - 1) * period)
    point_mm, axis_deg, _ = detection_error(world, detection)
    assert 0.0 < point_mm < 6.0 and 0.0 < axis_deg < 10.0
    # a depth camera that sees nothing: the same code rejects every frame, no detection
    render = FaceRenderer.render

    def no_depth(self, scene, r):
        frame = render(self, scene, r)
        return dataclasses.replace(frame, depth_m=np.zeros_like(frame.depth_m))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(FaceRenderer, "render", no_depth)
        rng = np.random.default_rng([1, 0])
        world = SimWorld(config.sim, random_patient(config.sim, rng), rng)
        rejecting = GivenLandmarkDetection(config.position)
        blind = SimMouthLocator(world, config.position, rejecting, rng)
        assert all(blind.locate(k * 0.008) is None for k in range(100))
    assert rejecting.rejections["depth"] == blind.frames_rendered > n
    assert rejecting.last_rejection is not None
    assert "valid depth" in rejecting.last_rejection.reason
    assert all(math.isnan(v) for v in detection_error(world, rejecting))  # no target


def test_sim_locate_follows_a_moving_head(config) -> None:
    rng = np.random.default_rng([1, 0])
    world = SimWorld(config.sim, random_patient(config.sim, rng), rng)
    locator = SimMouthLocator(world, config.position, GivenLandmarkDetection(config.position), rng)
    prepared = locator.frames_rendered
    world.move_head(np.array([0.05, 0.0, 0.0]))  # 50 mm/s away from the arm
    t, pose = 0.0, None
    while pose is None and t < 2.0:
        world.advance(t)
        pose = locator.locate(t)
        t += 0.008
    assert pose is not None and locator.frames_rendered > prepared  # rendered as it moved
    truth = world.mouth_pose_world().position_m
    assert np.linalg.norm(pose.point_m - truth) < 0.015  # it lags by the averaging window


def test_sim_episode_constructs_the_rendering_locator(config, monkeypatch) -> None:
    full = load(CONFIG_PATH)
    monkeypatch.setattr(simulate, "Cycle", lambda *args, **kwargs: None)  # no calibration
    episode = simulate.Episode(full, None, seed=1, index=0)
    assert isinstance(episode.locator, SimMouthLocator)
    assert episode.locator.world is episode.world
    assert episode.locator.detector is episode.mouth_detector  # the daemon's detection


# --- landmarks files and providers -------------------------------------------------------
def test_landmark_files_json_and_npy(tmp_path) -> None:
    face = np.arange(136, dtype=float).reshape(68, 2)
    (tmp_path / "one.json").write_text(json.dumps(face.tolist()))
    (tmp_path / "faces.json").write_text(json.dumps({"faces": [face.tolist(), face.tolist()]}))
    np.save(tmp_path / "one.npy", face)
    np.save(tmp_path / "none.npy", np.zeros((0, 68, 2)))
    assert len(load_landmarks(tmp_path / "one.json")) == 1
    assert len(load_landmarks(tmp_path / "faces.json")) == 2
    assert np.array_equal(load_landmarks(tmp_path / "one.npy")[0], face)
    assert load_landmarks(tmp_path / "none.npy") == []
    (tmp_path / "bad.json").write_text(json.dumps({"faces": [[[1, 2]] * 5]}))
    with pytest.raises(ValueError, match="shape"):
        load_landmarks(tmp_path / "bad.json")


def test_dlib_provider_says_what_to_install_when_missing(config, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "dlib", None)  # as if not installed
    with pytest.raises(ProviderUnavailableError, match="dlib is not installed"):
        DlibLandmarks(None, config.position.dlib_upsample)


def test_dlib_model_is_found_without_importing_its_package() -> None:
    try:
        path = find_dlib_model()
    except ProviderUnavailableError as exc:
        assert "face_recognition_models" in str(exc) and "\n" not in str(exc)
    else:
        assert path.name == "shape_predictor_68_face_landmarks.dat" and path.is_file()
    assert "face_recognition_models" not in sys.modules


def test_dlib_finds_the_rendered_face(config, renderer) -> None:
    pytest.importorskip("dlib")
    try:
        provider = DlibLandmarks(None, config.position.dlib_upsample)
    except ProviderUnavailableError as exc:
        pytest.skip(str(exc))
    frame = frame_for(config, renderer, 1)
    faces = provider.faces(frame.rgb)
    assert len(faces) == 1
    error = np.linalg.norm(faces[0][48:68] - frame.landmarks_px[48:68], axis=1)
    assert float(np.median(error)) < 25.0  # a cartoon face: coarse, but the right mouth


def test_mediapipe_provider_says_what_to_install_when_missing(config, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # as if not installed
    monkeypatch.setitem(sys.modules, "mediapipe.python.solutions", None)
    with pytest.raises(ProviderUnavailableError, match=r"pip install 'swabd\[mediapipe\]'"):
        make_provider("mediapipe", None, config.position)


def test_mediapipe_mesh_points_stand_for_68_distinct_ibug_points() -> None:
    index = np.array(MEDIAPIPE_TO_IBUG68)
    assert index.shape == (68,) and len(set(index.tolist())) == 68
    assert index.min() >= 0 and index.max() < 468  # the face mesh without the iris points
    # the mouth's corners and midlines (the detector's points)
    assert (index[48], index[54], index[51], index[57], index[62], index[66]) == (
        61,
        291,
        0,
        17,
        13,
        14,
    )


@pytest.fixture(scope="module")
def mediapipe_provider(config) -> MediaPipeLandmarks:
    pytest.importorskip("mediapipe")
    provider = make_provider("mediapipe", None, config.position)
    assert isinstance(provider, MediaPipeLandmarks)
    return provider


def test_mediapipe_finds_the_mouth_on_rendered_faces(
    config, renderer, intrinsics, mediapipe_provider
) -> None:
    for seed in (1, 2):
        frame = frame_for(config, renderer, seed)
        faces = mediapipe_provider.faces(frame.rgb)
        assert len(faces) == 1
        error = np.linalg.norm(faces[0][48:68] - frame.landmarks_px[48:68], axis=1)
        assert float(np.median(error)) < 10.0  # measured 3-7 px (docs/position.md)
        result = detect_frame(frame.depth_m, faces, intrinsics, config.position, 0.0)
        assert isinstance(result, FrameDetection), result
        assert np.linalg.norm(result.lips_centre_m - frame.lips_centre_m) < 5e-3
        assert axis_error_deg(result.axis, frame.insertion_axis) < 3.0


def test_mediapipe_finds_the_mouth_on_a_real_photograph(mediapipe_provider) -> None:
    rgb = face_photos.load_photo("grace_hopper")  # ships with matplotlib
    assert rgb is not None
    faces = mediapipe_provider.faces(rgb)
    assert len(faces) == 1
    truth = face_photos.marks("grace_hopper")
    got = faces[0][list(face_photos.MARKED_IBUG)]
    assert np.all(np.linalg.norm(got - truth, axis=1) < 10.0)  # measured 2-5 px
    centre = face_photos.mouth_centre(got) - face_photos.mouth_centre(truth)
    assert float(np.linalg.norm(centre)) < 6.0  # measured 3.2 px
    assert mediapipe_provider.faces(np.zeros_like(rgb)) == []  # no face: none made up


# --- swabd locate ------------------------------------------------------------------------
def run(capsys, *args: str) -> tuple[int, str, str]:
    code = cli.main(["locate", "--config", str(CONFIG_PATH), *args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def example(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("locate") / "example"
    assert cli.main(["locate", "--config", str(CONFIG_PATH), "--render-sim", str(out)]) == 0
    return out


def test_locate_cli_prints_the_point_and_direction(example, capsys) -> None:
    k = ",".join(
        f"{v:g}" for v in json.loads((example / "truth.json").read_text())["intrinsics_px"]
    )
    files = ("--rgb", str(example / "rgb.png"), "--depth", str(example / "depth.npy"))
    lm = ("--landmarks", str(example / "landmarks.json"))
    code, out, _ = run(capsys, *files, "--intrinsics", k, *lm)
    assert code == 0 and "lips' centre (camera frame)" in out and "insertion direction" in out
    code, out, _ = run(capsys, *files, "--intrinsics", k, *lm, "--json")
    assert code == 0
    result = json.loads(out.strip().splitlines()[-1])
    truth = json.loads((example / "truth.json").read_text())
    assert np.linalg.norm(np.subtract(result["lips_centre_m"], truth["lips_centre_m"])) < 3e-3
    # the truth axis includes the patient's lip-plane tilt ([sim.face]): a few degrees
    assert axis_error_deg(np.array(result["direction"]), np.array(truth["direction"])) < 8.0


def test_locate_cli_finds_the_landmarks_with_the_configured_provider(example, capsys) -> None:
    pytest.importorskip("mediapipe")  # [position] landmark_provider
    truth = json.loads((example / "truth.json").read_text())
    k = ",".join(f"{v:g}" for v in truth["intrinsics_px"])
    files = ("--rgb", str(example / "rgb.png"), "--depth", str(example / "depth.npy"))
    code, out, _ = run(capsys, *files, "--intrinsics", k, "--json")  # no --landmarks
    assert code == 0, out
    result = json.loads(out.strip().splitlines()[-1])
    assert np.linalg.norm(np.subtract(result["lips_centre_m"], truth["lips_centre_m"])) < 5e-3
    assert axis_error_deg(np.array(result["direction"]), np.array(truth["direction"])) < 8.0


def test_render_sim_writes_the_example_files(example) -> None:
    for name in ("rgb.png", "depth.npy", "landmarks.json", "truth.json"):
        assert (example / name).is_file()
    assert np.load(example / "depth.npy").dtype == np.float32


def test_locate_cli_bad_input_is_one_line_and_exit_2(example, tmp_path, capsys) -> None:
    rgb, depth = str(example / "rgb.png"), str(example / "depth.npy")
    lm = str(example / "landmarks.json")
    np.save(tmp_path / "mm.npy", (np.load(depth) * 1000).astype(np.uint16))
    np.save(tmp_path / "small.npy", np.zeros((10, 10), np.float32))
    (tmp_path / "noface.json").write_text('{"faces": []}')
    (tmp_path / "junk.json").write_text("{not json")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    k = "615,615,320,240"
    cases = [
        (
            ("--rgb", rgb, "--depth", depth, "--intrinsics", "615,615,320", "--landmarks", lm),
            "intrinsics",
        ),
        (("--rgb", rgb, "--depth", depth), "--intrinsics required"),
        (
            (
                "--rgb",
                str(tmp_path / "x.png"),
                "--depth",
                depth,
                "--intrinsics",
                k,
                "--landmarks",
                lm,
            ),
            "no such image",
        ),
        (
            (
                "--rgb",
                str(tmp_path / "junk.png"),
                "--depth",
                depth,
                "--intrinsics",
                k,
                "--landmarks",
                lm,
            ),
            "not an image",
        ),
        (
            (
                "--rgb",
                rgb,
                "--depth",
                str(tmp_path / "mm.npy"),
                "--intrinsics",
                k,
                "--landmarks",
                lm,
            ),
            "millimetres",
        ),
        (
            (
                "--rgb",
                rgb,
                "--depth",
                str(tmp_path / "small.npy"),
                "--intrinsics",
                k,
                "--landmarks",
                lm,
            ),
            "registered",
        ),
        (
            (
                "--rgb",
                rgb,
                "--depth",
                depth,
                "--intrinsics",
                k,
                "--landmarks",
                str(tmp_path / "junk.json"),
            ),
            "JSON",
        ),
        (
            (
                "--rgb",
                rgb,
                "--depth",
                depth,
                "--intrinsics",
                k,
                "--landmarks",
                str(tmp_path / "noface.json"),
            ),
            "no face",
        ),
        (
            ("--rgb", rgb, "--depth", depth, "--intrinsics", k, "--provider", "given"),
            "landmarks file",
        ),
    ]
    for args, words in cases:
        code, out, err = run(capsys, *args)
        assert code == 2, (args, out, err)
        assert len(err.strip().splitlines()) == 1 and words in err, err
        assert "Traceback" not in err
