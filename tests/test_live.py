"""Live driving (use/live.py, use/web/live.js): frames of landmarks in, the avatar's pose and expression out, as
``render --drive`` transfers another person's motion. The Python reference on synthetic faces; the page held to
it in headless Chromium; the page's webcam path, fed a shared clip through Chromium's fake camera, against
``render --drive``'s coefficients for the same frames."""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from PIL import Image
from helpers import centred_correlation
from webpage import MEAN_POSE, SIZE, export_random_field, page_image, python_image

from avatarmav.app.browser import chromium, page_report
from avatarmav.app.webcam import FACE_MESH, TASKS_VISION, webcam_files
from avatarmav.capture.config import PrepareConfig, PreprocessConfig
from avatarmav.capture.prepare import prepare_dataset
from avatarmav.capture.tracking import STABLE_LANDMARKS, FaceModel, expression_signals
from avatarmav.core.blendshapes import LANDMARKER_MODEL, BlendshapeScorer
from avatarmav.core.dataset import FACE_MODEL_FILE, load_arkit, load_dataset
from avatarmav.core.facemesh import N_LANDMARKS
from avatarmav.core.geometry import FRONTAL_ROTATION, axis_angle_to_matrix
from avatarmav.core.metrics import mse, psnr
from avatarmav.core.video import read_frames, write_y4m
from avatarmav.use.export import load_export
from avatarmav.use.live import LiveDriver, quaternion, rotation_of
from avatarmav.use.semantic import Calibration, LiveScores, ScoreMap, retarget
from avatarmav.use.transfer import TransferTarget, transfer_shapes

VIDEOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "videos"
needs_browser = pytest.mark.skipif(chromium() is None, reason="needs Debian's chromium (.ci/run installs it)")
E = 4


def synthetic_face_model(rng) -> FaceModel:
    """Points on the front of an ellipsoid, and E modes moving the points that do not hold the pose."""
    theta, phi = rng.uniform(-1.2, 1.2, N_LANDMARKS), rng.uniform(-1.0, 1.0, N_LANDMARKS)
    neutral = np.stack([0.75 * np.sin(theta) * np.cos(phi), 0.95 * np.sin(phi), 0.8 * np.cos(theta) * np.cos(phi)], 1)
    moving = np.setdiff1d(np.arange(N_LANDMARKS), STABLE_LANDMARKS)
    basis = np.zeros((E, N_LANDMARKS, 3))
    for k in range(E):
        basis[k, moving] = rng.normal(0, 0.03 / (k + 1), (len(moving), 3))
    return FaceModel(neutral, basis)


def camera_landmarks(model: FaceModel, theta: np.ndarray, rotvec: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """``(478, 3)`` landmarks as a face mesh gives them (pixels, weak perspective: z scaled like x) of the model's
    shape at ``theta``, turned by ``rotvec`` from frontal, 100 px per head unit, at ``shift`` pixels."""
    rotation = np.array(FRONTAL_ROTATION) @ axis_angle_to_matrix(torch.tensor(rotvec)).double().numpy()
    return 100.0 * model.shape(theta[None])[0] @ rotation.T + shift


@pytest.fixture(scope="module")
def sequence():
    """A face model, its own coefficients, and frames of that face moving its head and its expression."""
    rng = np.random.default_rng(0)
    model = synthetic_face_model(rng)
    own = rng.normal(0, 1, (200, E))
    frames = 60
    theta = np.stack([np.sin(0.3 * np.arange(frames) + k) * (1.5 - 0.2 * k) for k in range(E)], 1)
    rotvecs = np.stack([0.15 * np.sin(0.1 * np.arange(frames)), 0.3 * np.sin(0.07 * np.arange(frames)),
                        np.zeros(frames)], 1)
    shifts = np.stack([320 + 20 * np.sin(0.05 * np.arange(frames)), 240 + np.zeros(frames), np.zeros(frames)], 1)
    landmarks = np.stack([camera_landmarks(model, t, r, s) for t, r, s in zip(theta, rotvecs, shifts)])
    return model, own, theta, rotvecs, landmarks


def test_quaternions_round_trip():
    for rotvec in ([0.0, 0.0, 0.0], [3.1, 0.0, 0.1], [0.3, -2.0, 1.0], [0.0, 0.0, -3.0]):
        rotation = axis_angle_to_matrix(torch.tensor(rotvec, dtype=torch.float64)).numpy()
        q = quaternion(rotation)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(rotation_of(q), rotation, atol=1e-12)


def test_the_avatar_driven_by_its_own_face_follows_its_expression_and_head(sequence):
    """The driver is the avatar's own face: the coefficients come back (up to the prior's pull towards the mean
    of its own), and the head turns as the driver's does relative to its mean pose."""
    model, own, theta, rotvecs, landmarks = sequence
    driver = LiveDriver(TransferTarget.of(model, own), MEAN_POSE)
    for frame in landmarks:  # the running neutral and mean pose settle over a first pass
        driver.step(frame)
    results, heads = [], []
    for frame in landmarks:
        results.append(driver.step(frame))
        # the driver's head in camera space: the pose relative to the avatar's mean, on the running mean's
        mean = rotation_of(np.linalg.eigh(driver.quaternion_moment)[1][:, -1])
        heads.append(results[-1].pose.rotation.double().numpy() @ MEAN_POSE.rotation.double().numpy().T @ mean)
    got = np.stack([r.theta for r in results])
    for k in range(E):
        assert np.corrcoef(got[:, k], theta[:, k])[0, 1] > 0.99, k
    for head, rotvec in zip(heads, rotvecs):
        truth = np.array(FRONTAL_ROTATION) @ axis_angle_to_matrix(torch.tensor(rotvec)).double().numpy()
        assert np.allclose(head, truth, atol=1e-6)


def test_the_running_neutral_is_the_mean_shape_so_a_still_face_is_the_avatars_mean(sequence):
    model, own, _, _, landmarks = sequence
    driver = LiveDriver(TransferTarget.of(model, own), MEAN_POSE)
    still = [driver.step(landmarks[0]) for _ in range(5)]
    target = TransferTarget.of(model, own)
    assert np.allclose(still[-1].theta, transfer_shapes(target, still[-1].aligned, still[-1].aligned[None])[0])
    driver.reset()
    assert driver.count == 0


@needs_browser
def test_the_page_drives_the_avatar_as_the_python_reference(sequence, tmp_path):
    """The same landmarks through live.js in the page and through LiveDriver: the same pose and coefficients,
    and the page draws the last frame as the Python renderer does."""
    model, own, _, _, landmarks = sequence
    target = TransferTarget.of(model, own)
    folder = export_random_field(tmp_path / "web", "sum", torch.from_numpy(own[:20]).float(), target=target)
    (folder / "landmarks.json").write_text(json.dumps(landmarks[:12].tolist()))
    report, _ = page_report(folder, f"width={SIZE}&live_input=landmarks.json")
    exported = load_export(folder)
    reference = LiveDriver(exported.target, MEAN_POSE)
    expected = [reference.step(frame) for frame in landmarks[:12]]
    assert len(report["live"]) == 12
    for page, python in zip(report["live"], expected):
        assert np.allclose(page["theta"], python.theta, atol=1e-6)
        assert np.allclose(np.reshape(page["rotation"], (3, 3)), python.pose.rotation.numpy(), atol=1e-6)
        assert np.allclose(page["translation"], python.pose.translation.numpy(), atol=1e-5)
    assert np.std([p["theta"] for p in report["live"]], axis=0).min() > 0.05  # the coefficients moved
    last = expected[-1]
    drawn = python_image(folder, 0.0, 0.0, last.theta, last.pose)
    assert psnr(mse(page_image(report), drawn)) >= 35.0


@needs_browser
def test_the_page_fetches_its_live_input_only_beside_itself(sequence, tmp_path):
    """A test hook's address names another origin: the page refuses it rather than fetch from there."""
    model, own, _, _, landmarks = sequence
    folder = export_random_field(tmp_path / "web", "sum", torch.from_numpy(own[:20]).float(),
                                 target=TransferTarget.of(model, own))
    report, paths = page_report(folder, f"width={SIZE}&live_input=//attacker.example/landmarks.json")
    assert any("live_input must be a file beside the page" in e for e in report["errors"]), report["errors"]
    assert "live" not in report


# ------------------------------------------------------------------------------ the webcam, from a shared clip
FRAMES = 40  # of each clip: a few seconds
# The fake camera shows each frame for HOLD_S seconds: the page (software WebGL, wasm) takes 0.6-1.4 s a step
# here, so it sees most frames; each still it scores is matched to the frame it shows.
HOLD_S = 2
LOOP_S = FRAMES * HOLD_S
# The page calibrates the driver by the frames it has seen (LiveScores): after one loop of the clip by all of it, as
# render --drive does by the whole video. It is measured on the second loop (on the first, having seen a third of
# the clip, it read 0.86-0.90 where it reads 0.97 after).
WARMUP_S = LOOP_S
LIVE_S = WARMUP_S + LOOP_S


def prepared(tmp_path_factory, name: str) -> Path:
    out = tmp_path_factory.mktemp(name.split(".")[0]) / "data"
    prepare_dataset(VIDEOS / name, out, PrepareConfig(image=PreprocessConfig(size=256, max_frames=FRAMES)),
                    progress=False)
    return out


def camera_rgb(path: Path) -> list[np.ndarray]:
    """A .y4m's frames as Chromium's fake camera shows them: YUV of limited range read as BT.709."""
    with av.open(str(path)) as container:
        return [frame.reformat(format="rgb24", src_colorspace="ITU709", src_color_range="MPEG").to_ndarray()
                for frame in container.decode(video=0)]


def still_rgb(data_url: str) -> np.ndarray:
    """A PNG data URL the page sent -> ``(H, W, 3)`` uint8."""
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(data_url.split(",", 1)[1]))).convert("RGB"))


@needs_browser
@pytest.mark.skipif(not VIDEOS.is_dir(), reason="../shared/data/videos not present")
@pytest.mark.skipif(any(p.installed() is None for p in (FACE_MESH, TASKS_VISION, LANDMARKER_MODEL)),
                    reason="needs the files live driving serves (avatarmav get-models; .ci/run)")
def test_webcam_driving_follows_render_drive(tmp_path_factory, tmp_path):
    """lp_d3's avatar driven by mt_wojtek: mt_wojtek's frames played by Chromium's fake camera, the page's ARKit
    blendshapes (tasks-vision) against Python's, and its expression against render --drive's of mt_wojtek's
    tracked dataset, frame by frame (each still the page scored matched to the clip's frame it shows)."""
    avatar_data, driver_data = prepared(tmp_path_factory, "lp_d3.mp4"), prepared(tmp_path_factory, "mt_wojtek.mp4")
    avatar = load_dataset(avatar_data, progress=False)
    train = avatar.train_indices
    target = TransferTarget.of(FaceModel.load(avatar_data / FACE_MODEL_FILE), avatar.expressions[train].numpy())
    own, driver_scores = load_arkit(avatar_data, avatar).scores, load_arkit(driver_data).scores
    score_map, calibration = ScoreMap.fit(own[train], avatar.expressions[train].numpy()), Calibration.of(own[train])
    # what render --drive gives the avatar for each of the driver's frames (through the blendshapes, its default)
    reference = score_map(retarget(driver_scores, Calibration.of(driver_scores), calibration))

    camera = tmp_path / "camera.y4m"
    source = np.load(driver_data / "landmarks.npz")["frames"]  # each dataset frame's index in the video
    frames = {i: rgb for i, rgb in read_frames(VIDEOS / "mt_wojtek.mp4", 0, int(source.max()) + 1, 1, None)}
    write_y4m(camera, (frames[i] for i in source for _ in range(HOLD_S)), 1)

    folder = export_random_field(tmp_path / "web", "sum", avatar.expressions[:20], expression_dim=avatar.expression_dim,
                                 target=target, score_map=score_map, calibration=calibration)
    report, paths = page_report(folder, f"width={SIZE}&live={LIVE_S}&stills=2", camera=camera, timeout=600,
                                assets=webcam_files())
    assert not report["errors"], report["errors"]
    assert all(r.startswith("http://127.0.0.1:") for r in report["resources"])

    # The page's ARKit blendshapes (tasks-vision, the same model file) against Python's (core/blendshapes.py), on
    # the faces' squares the page scored (every 2nd step sends its own), read in the same order: the same numbers
    page = [f for f in report["live"] if f["time"] >= WARMUP_S]
    stills = [(k, np.array(f["scores"]), still_rgb(f["still"]), still_rgb(f["square"])) for k, f in enumerate(page)
              if "still" in f and f["scores"]]
    assert len(stills) >= 20
    got = np.stack([s for _, s, _, _ in stills])
    with BlendshapeScorer() as scorer:
        again = np.stack([scorer(square) for _, _, _, square in stills])
    print(f"ARKit scores of the page's squares, page against Python: correlation "
          f"{centred_correlation(got, again):.4f}, largest difference {np.abs(got - again).max():.4f}")
    # 0.999 measured (largest difference 0.02; 0.995-0.998 with three looks): Python saw every other square the page
    # saw, and each look starts where the last found the face
    assert centred_correlation(got, again) >= 0.99 and np.abs(got - again).max() < 0.1

    # Against the driver's dataset (what preprocessing read from the clip), for the frame each still shows (the
    # clip's frame nearest in pixels, as the fake camera shows it: BT.709): through the camera, the page's face mesh
    # and its square of the face, the same scores as through the video's decoder and preprocessing's
    frames_shown = camera_rgb(camera)[::HOLD_S]
    shown = [int(np.argmin([np.abs(rgb.astype(np.int16) - f).mean() for f in frames_shown]))
             for _, _, rgb, _ in stills]
    score_correlation = centred_correlation(got, driver_scores[shown])
    print(f"ARKit scores through the camera against the dataset's: correlation {score_correlation:.4f} over "
          f"{len(stills)} stills of {len(set(shown))} frames, "
          f"mean difference {np.abs(got - driver_scores[shown]).mean():.4f}")
    # 0.995 measured; 0.9897-0.996 with three looks at the square, where the stills' framing showed (at one still
    # per frame, as on a loaded machine, 0.989-0.991 of the stills taken; 0.993-0.995 with five)
    assert score_correlation >= 0.99  # the target

    # The page's expression: LiveScores (use/semantic.py) of its own scores, step by step since the start
    exported = load_export(folder)
    replay = LiveScores(exported.score_map, exported.calibration)
    steps = [(f["theta"], replay.step(np.array(f["scores"]))) for f in report["live"] if f["scores"]]
    assert max(float(np.abs(np.array(a) - b).max()) for a, b in steps) < 1e-3

    # ... against render --drive's for the frame each still shows, through what the coefficients do: the
    # avatar's face-model landmarks they move (a coefficient weighs as much as the motion it makes)
    got_theta, expected_theta = np.array([page[k]["theta"] for k, _, _, _ in stills]), reference[shown]
    got_motion, expected_motion = (target.model.shape(t.astype(np.float64)) for t in (got_theta, expected_theta))
    correlation = centred_correlation(got_motion, expected_motion)
    signals = [np.corrcoef(a, b)[0, 1] for a, b in zip(expression_signals(got_motion).T,
                                                      expression_signals(expected_motion).T)]
    print(f"webcam against render --drive: motion correlation {correlation:.3f}, eyes, mouth, gaze "
          f"{np.round(signals, 3)}, {len(page)} steps in {page[-1]['time'] - page[0]['time']:.0f} s")
    # 0.975 measured, 0.962 with the map of 2026-12-24 (the target: 0.95). What is left: the page's scores
    # of a frame are the dataset's at 0.996, and the avatar's map amplifies the difference
    assert correlation >= 0.93
