"""``avatarmav preprocess`` on real videos (skipped without ../shared/data/videos) and on bad input."""

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from avatarmav.avatar.config import PRESETS, ModelConfig, RunConfig
from avatarmav.avatar.train import Trainer
from avatarmav.app.report import _tracking
from avatarmav.capture.config import PrepareConfig, PreprocessConfig, TrackingConfig
from avatarmav.capture.coverage import clip_coverage, cut_off
from avatarmav.capture.prepare import _check_fit, prepare_dataset, score_square
from avatarmav.capture.preprocess import CropBox
from avatarmav.capture.tracking import FaceModel, align_rigidly, canonical_frame, crop_intrinsics, expression_signals
from avatarmav.core.arkit import INDEX
from avatarmav.core.blendshapes import BlendshapeScorer
from avatarmav.core.dataset import FACE_MODEL_FILE, load_arkit, load_dataset
from avatarmav.core.errors import AvatarMavError
from avatarmav.core.geometry import head_rotations
from avatarmav.core.video import probe_video, read_frames, write_video

VIDEOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "videos"
needs_videos = pytest.mark.skipif(not VIDEOS.is_dir(), reason="../shared/data/videos not present")

# Median landmark reprojection error bound at 256 px. Mediapipe's landmarks jitter by about 0.4 px per frame at
# 512 px (0.2 px at 256); the person-specific model with 32 coefficients fits them to 0.49 px median on the whole
# of mt_wojtek at 512 px. 1 px at 256 px leaves room for other faces while catching a broken fit (a wrong pose
# or camera gives several px).
MEDIAN_REPROJECTION_BOUND_PX = 1.0


def prepared(tmp_path_factory, name: str, frames: int, size: int = 256):
    out = tmp_path_factory.mktemp(name) / "dataset"
    cfg = PrepareConfig(image=PreprocessConfig(size=size, max_frames=frames))
    report = prepare_dataset(VIDEOS / name, out, cfg, progress=False)
    return out, report


@pytest.fixture(scope="module")
def wojtek(tmp_path_factory):
    return prepared(tmp_path_factory, "mt_wojtek.mp4", frames=80)


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(a @ b.T) - 1) / 2, -1, 1)))


@needs_videos
def test_wojtek_gives_a_valid_dataset_and_report(wojtek):
    out, report = wojtek
    ds = load_dataset(out, progress=False)
    assert ds.num_frames == 80 and ds.images.shape[1:] == (256, 256, 4) and ds.expression_dim == 32
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["frames_in"] == on_disk["frames_kept"] == 80 and on_disk["dropped"] == []
    assert set(on_disk["seconds"]) >= {"crop", "frames", "tracking", "writing", "total"}
    assert on_disk["reprojection_px"]["median"] < MEDIAN_REPROJECTION_BOUND_PX
    assert on_disk["reprojection_px"]["p95"] < 3 * MEDIAN_REPROJECTION_BOUND_PX
    for name in ("face_model.npz", "landmarks.npz", "contact_sheet.png"):
        assert (out / name).stat().st_size > 0
    assert probe_video(out / "overlay.mp4").frame_count == 80
    # Expressions ordered and scaled by importance: the first of unit variance, then smaller.
    std = ds.expressions.std(0)
    # eyes, mouth and gaze at unit variance, then the rest ordered and scaled by importance (docs/preprocessing.md)
    assert torch.allclose(std[:6], torch.ones(6), atol=0.02)
    assert (std[6:12] < 1.0).all() and (std[6:12].diff() <= 1e-3).all()
    assert len(ds.focus_boxes) == 80 and ds.focus_boxes.shape[1:] == (3, 4)
    assert ds.observed == (0.0, 0.0, 256.0, 256.0)  # mt_wojtek's head crop lies within the 512x512 frame


@needs_videos
def test_the_report_says_what_the_clip_shows(wojtek):
    out, report = wojtek
    ds = load_dataset(out, progress=False)
    learnt = len(ds.train_indices)
    landmarks = np.load(out / "landmarks.npz")["detected"][:learnt]
    shown = json.loads((out / "report.json").read_text())["coverage"]
    cut = cut_off(ds.images[:learnt, ..., 3].numpy(), ds.observed_at(256))
    again = clip_coverage(landmarks, ds.rotations[:learnt].numpy(), ds.fps, cut)  # the poses as stored: float32
    assert shown == report["coverage"] and shown["cut_off"] == {}  # the crop lies within his 512x512 frame
    assert "to learn from" in shown["advice"][0]  # 80 frames: 2.7 s
    assert shown["seconds"] == pytest.approx(learnt / 25.0) and shown["mouth_open_p95"] > 0.1  # he talks
    assert shown.pop("advice") == again.pop("advice") and shown.pop("cut_off") == again.pop("cut_off")
    assert shown == pytest.approx(again, abs=0.11)


@needs_videos
def test_every_frame_gets_its_arkit_blendshapes(wojtek):
    out, _ = wojtek
    ds = load_dataset(out, progress=False)
    take = load_arkit(out, ds)
    assert take.fps == ds.fps and take.present.all() and json.loads((out / "report.json").read_text())[
        "arkit_missing"] == 0
    jaw, blink = take.scores[:, INDEX["jawOpen"]], take.scores[:, INDEX["eyeBlinkLeft"]]
    assert np.ptp(jaw) > 0.05 and np.ptp(blink) > 0.05  # he talks and his lids move
    assert np.all(take.scores[:, INDEX["tongueOut"]] == 0)  # the model does not score it
    np.testing.assert_allclose(head_rotations(take.head), ds.rotations.numpy(), atol=1e-4)
    # the scores are those of the video's frames in the square around their landmarks, unmatted, in order
    source = ds.extra["source"]
    kept, crop = source["frames"], CropBox(**source["crop"])
    frames = dict(read_frames(VIDEOS / "mt_wojtek.mp4", 0, max(kept) + 1, 1, None))
    landmarks = np.load(out / "landmarks.npz")["detected"]
    with BlendshapeScorer() as scorer:
        again = np.stack([scorer(score_square(frames[i], crop.to_source(points[:, :2], ds.resolution)))
                          for i, points in zip(kept, landmarks)])
    np.testing.assert_allclose(again, take.scores, atol=1e-5)


@needs_videos
def test_background_is_white_and_head_opaque(wojtek):
    ds = load_dataset(wojtek[0], progress=False)
    corners = ds.images[:, [0, 0, -1, -1], [0, -1, 0, -1]]
    assert (corners[..., 3] == 0).all() and (corners[..., :3] == 255).all()
    # The face centre (projected canonical origin) is opaque in every frame.
    for i in range(0, ds.num_frames, 10):
        pose = ds.pose(i)
        centre = pose.to_camera(torch.tensor([0.0, 0.0, 0.5]))  # in front of the face-side midpoint
        u = int(ds.intrinsics.fx * centre[0] / centre[2] + ds.intrinsics.cx)
        v = int(ds.intrinsics.fy * centre[1] / centre[2] + ds.intrinsics.cy)
        assert ds.images[i, v, u, 3] == 255


@needs_videos
def test_head_poses_change_smoothly(wojtek):
    ds = load_dataset(wojtek[0], progress=False)
    rot, trans = ds.rotations.numpy(), ds.translations.numpy()
    steps = [rotation_angle_deg(rot[i + 1], rot[i]) for i in range(len(rot) - 1)]
    assert max(steps) < 3.0  # degrees per frame at 25 fps
    assert np.abs(np.diff(trans, axis=0)).max() < 0.05 * np.abs(trans[:, 2]).mean()


@needs_videos
def test_the_face_models_eyes_and_mouth_open_as_the_landmarks_do(wojtek):
    """The tracked shapes' openness follows the face mesh's own 3D landmarks (rigidly aligned, as in tracking
    step 1): fitted to the 2D landmarks alone, the model traded head pitch for mouth opening, and its eyes'
    and mouth's openness correlated 0.83 to 0.87 with the landmarks' on 60 frames of mt_wojtek."""
    data = wojtek[0]
    dataset, model = load_dataset(data, progress=False), FaceModel.load(data / FACE_MODEL_FILE)
    intr = crop_intrinsics(dataset.resolution, TrackingConfig().fov_degrees)
    detected = np.load(data / "landmarks.npz")["detected"].astype(np.float64) - np.array([intr.cx, intr.cy, 0.0])
    aligned, mean_shape = align_rigidly(detected)
    axes, origin, unit = canonical_frame(mean_shape)
    mesh = expression_signals((aligned - origin) @ axes / unit)
    fitted = expression_signals(model.shape(dataset.expressions.numpy().astype(np.float64)))
    for k in range(3):  # the right eye, the left eye, the mouth
        assert np.corrcoef(mesh[:, k], fitted[:, k])[0, 1] >= 0.95, k


@needs_videos
def test_wide_shot_is_cropped_around_the_head(tmp_path_factory):
    out, report = prepared(tmp_path_factory, "mt_duda.mp4", frames=40)
    assert report["frames_kept"] == 40
    assert report["crop"]["side"] < 0.5 * 1080  # a small region of the 1920x1080 frame
    assert report["reprojection_px"]["median"] < MEDIAN_REPROJECTION_BOUND_PX
    load_dataset(out, progress=False)


@needs_videos
def test_a_head_the_video_cuts_off_is_observed_only_within_the_frame(tmp_path_factory):
    """lp_d3's head fills its 512x512 frame: the head crop reaches beyond it on every side, and the dataset says
    which of its pixels the video saw (the padding is white with alpha 0, but no background)."""
    out, report = prepared(tmp_path_factory, "lp_d3.mp4", frames=12)
    ds = load_dataset(out, progress=False)
    crop, scale = report["crop"], 256 / report["crop"]["side"]
    assert crop["x0"] < 0 and crop["y0"] < 0 and crop["x0"] + crop["side"] > 512  # padded left, top and right
    u0, v0, u1, v1 = ds.observed
    assert (u0, v0) == pytest.approx((-crop["x0"] * scale, -crop["y0"] * scale), abs=1e-3)
    assert u1 == pytest.approx((512 - crop["x0"]) * scale, abs=1e-3) and 0 < u0 < u1 < 256 and 0 < v0 < v1
    c0, r0, c1, r1 = ds.observed_at(256)
    outside, inside = ds.images[:, :, : c0 - 1], ds.images[:, r0:r1, c0:c1]
    assert (outside[..., 3] == 0).all() and (outside[..., :3] == 255).all()
    assert (inside[..., 3] == 255).any()  # the head, up to the frame's edge
    assert (ds.images[:, r1 - 1, c0:c1, 3] > 0).any()  # the neck reaches the frame's lower edge: cut off by the video
    assert set(report["coverage"]["cut_off"]) == {"top", "left", "right"}  # the sides the crop passes


@needs_videos
def test_training_on_the_preprocessed_video_learns(wojtek, tmp_path):
    """A short CPU-preset run on 80 frames: the held-out PSNR rises well above the untrained model's."""
    out, _ = wojtek
    train = replace(PRESETS["cpu"].train, iterations=200, eval_every=200, preview_every=200)
    config = RunConfig(dataset=str(out), preset="cpu", model=ModelConfig(motion="sum"), train=train)
    trainer = Trainer.create(out, tmp_path / "run", config, torch.device("cpu"))
    before = trainer.monitor.evaluate(256)
    trainer.train(progress=False)
    after = trainer.monitor.evaluate(256)
    assert after > before + 8.0 and after > 22.0, (before, after)


def frames_of(name: str, count: int) -> list[np.ndarray]:
    return [rgb for _, rgb in read_frames(VIDEOS / name, max_frames=count)]


def cli(*args):
    return subprocess.run([sys.executable, "-m", "avatarmav", "preprocess", *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def assert_clean_failure(result, out: Path, fragment: str):
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr and fragment in result.stderr
    assert not out.exists() and not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_unreadable_inputs_fail_cleanly(tmp_path):
    out = tmp_path / "out" / "dataset"
    out.parent.mkdir()
    assert_clean_failure(cli(tmp_path / "missing.mp4", out), out, "does not exist")
    (tmp_path / "empty.mp4").write_bytes(b"")
    assert_clean_failure(cli(tmp_path / "empty.mp4", out), out, "empty")
    (tmp_path / "notes.mp4").write_text("not a video at all\n")
    assert_clean_failure(cli(tmp_path / "notes.mp4", out), out, "not a readable video")


def test_a_video_without_a_face_fails_cleanly(tmp_path):
    gradient = np.tile(np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None], (64, 1, 3))
    write_video(tmp_path / "noface.mp4", [np.roll(gradient, i, axis=1) for i in range(30)], fps=25)
    out = tmp_path / "out" / "dataset"
    out.parent.mkdir()
    assert_clean_failure(cli(tmp_path / "noface.mp4", out), out, "no face found")


@needs_videos
def test_too_short_and_too_few_faces_fail_cleanly(tmp_path):
    face = frames_of("mt_wojtek.mp4", 30)
    write_video(tmp_path / "short.mp4", face[:5], fps=25)
    blank = np.full_like(face[0], 200)
    write_video(tmp_path / "mostly_blank.mp4", face[:4] + [blank] * 26, fps=25)
    out = tmp_path / "out" / "dataset"
    out.parent.mkdir()
    assert_clean_failure(cli(tmp_path / "short.mp4", out), out, "has only 5 frame(s)")
    assert_clean_failure(cli(tmp_path / "mostly_blank.mp4", out), out, "in only 4 of 30 frames")


@pytest.mark.parametrize("fps, stride, max_fps, expected", [
    (25, 1, 30, 1), (30.02, 1, 30, 1), (44, 1, 30, 1), (50, 1, 30, 2), (60, 1, 30, 2), (120, 1, 30, 4),
    (60, 2, 30, 2), (120, 2, 30, 4), (60, 3, 30, 3), (60, 1, None, 1), (60, 2, None, 2), (24, 1, 10, 2),
])
def test_a_fast_clip_is_read_at_about_max_fps(fps, stride, max_fps, expected):
    cfg = PreprocessConfig(stride=stride, max_fps=max_fps)
    assert cfg.frame_stride(fps) == expected
    assert replace(cfg, stride=expected).frame_stride(fps) == expected  # the report's stride reads the same


@needs_videos
def test_a_60_fps_clip_is_read_every_second_frame(tmp_path):
    face = frames_of("mt_wojtek.mp4", 24)
    write_video(tmp_path / "fast.mp4", face, fps=60)
    report = prepare_dataset(tmp_path / "fast.mp4", tmp_path / "dataset", PrepareConfig(
        image=PreprocessConfig(size=128)), progress=False)
    assert report["frames_in"] == 12 and report["config"]["image"]["stride"] == 2
    ds = load_dataset(tmp_path / "dataset", progress=False)
    assert ds.num_frames == 12 and ds.fps == pytest.approx(30.0)  # the 24 frames' every second, at 30 fps
    rows = dict(_tracking({"preprocess": report, "contact_sheet": None, "overlay": None, "arkit": None})["rows"])
    assert rows["frames kept / read"] == "12 / 12 (one frame in 2 of the clip's 60 fps: 30 fps)"
    # a shared report's odd fields are no rate, not a traceback
    for config, video in (({}, report["video"]), ({"image": {"stride": "2"}}, report["video"]),
                          (report["config"], {"fps": "60"}), ({"image": []}, {})):
        odd = {**report, "config": config, "video": video}
        rows = dict(_tracking({"preprocess": odd, "contact_sheet": None, "overlay": None, "arkit": None})["rows"])
        assert rows["frames kept / read"] == "12 / 12"


def test_existing_output_is_not_replaced_without_overwrite(tmp_path):
    out = tmp_path / "dataset"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(AvatarMavError, match="already exists"):
        prepare_dataset(tmp_path / "whatever.mp4", out, progress=False)


def test_a_tracking_that_does_not_fit_is_refused():
    good = np.r_[np.full(95, 0.5), np.full(5, 3.0)]  # a few hard frames are fine
    _check_fit(good, 512, 20.0, "clip.mp4")
    with pytest.raises(AvatarMavError, match=r"does not fit .* 18 px \(median\)"):
        _check_fit(np.full(100, 18.0), 512, 20.0, "clip.mp4")
    with pytest.raises(AvatarMavError, match=r"18236 px \(95th percentile\) in a 512 px crop.*--fov \(80 degrees"):
        _check_fit(np.r_[np.full(90, 0.5), np.full(10, 18236.0)], 512, 80.0, "clip.mp4")
