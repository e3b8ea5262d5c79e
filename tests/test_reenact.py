"""Rendering a trained avatar: driven by a sequence (self and cross reenactment), novel views, the command."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from avatarmav.app.cli import build_parser, cmd_render
from avatarmav.avatar.config import ModelConfig, RunConfig, SynthConfig, TrainConfig
from avatarmav.avatar.render import render_image
from avatarmav.avatar.synth import BBOX_MAX, BBOX_MIN, render_scene, synth_motion, write_synthetic_dataset
from avatarmav.avatar.train import Trainer
from avatarmav.capture.tracking import FaceModel, expression_signals
from avatarmav.core.arkit import INDEX, ArkitTake, read_csv, write_csv
from avatarmav.core.dataset import ARKIT_FILE, TrackedDataset, load_dataset
from avatarmav.core.errors import AvatarMavError
from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics, axis_angle_to_matrix, project
from avatarmav.core.video import probe_video
from avatarmav.use import transfer
from avatarmav.use.config import ArkitDriveConfig, DriveConfig, OrbitConfig, ViewConfig
from avatarmav.use.poses import driven_poses, mean_pose, orbit_angles, view_pose
from avatarmav.use.reenact import (
    FACE_MODEL_FILE,
    Avatar,
    arkit_sequence,
    driving_sequence,
    render_arkit,
    render_driven,
    render_orbit,
    render_view,
)
from avatarmav.use.register import Move, moved_pose, origin_pixel
from avatarmav.use.transfer import transfer_expressions

SIZE = 24
EXPRESSION_DIM = 4  # only the four active coefficients of the scene (below)
# 24 frames at 5 fps (not 25) and motion seed 1: over the 20 training frames each of the four coefficients
# sweeps its whole range and no two correlate by more than 0.32, so the avatar can tell the jaw from the brows.
# With 32 coefficients (28 of them noise) 20 frames cannot separate them.
SYNTH = SynthConfig(frames=24, size=SIZE, samples=48, fps=5.0, seed=1, expression_dim=EXPRESSION_DIM)
TRAIN = TrainConfig(
    iterations=150, rays_per_batch=256, samples_per_ray=24, resolution_schedule=((0, SIZE),), log_every=50,
    eval_every=1000, preview_every=1000, checkpoint_every=1000,
)
# A 32-cell appearance grid: 3x cheaper iterations than 64 cells, and enough for a 24 px head.
MODEL = ModelConfig(motion="sum", expression_dim=EXPRESSION_DIM, appearance_resolution=32)
CPU = {"device": "cpu", "progress": False}


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    """(dataset, run) of an avatar trained for 150 iterations on the synthetic head."""
    root = tmp_path_factory.mktemp("reenact")
    write_synthetic_dataset(SYNTH, root / "data", progress=False)
    config = RunConfig(dataset=str(root / "data"), preset="cpu", model=MODEL, train=TRAIN)
    Trainer.create(root / "data", root / "run", config, torch.device("cpu")).train(progress=False)
    return root / "data", root / "run"


def write_driver(path: Path, active: int, expression_dim: int = EXPRESSION_DIM, frames: int = 12) -> Path:
    """Another synthetic sequence (motion seed 5, 16 px) in which only coefficient ``active`` moves."""
    cfg = SynthConfig(frames=frames, size=16, samples=16, fps=5.0, seed=5, expression_dim=expression_dim)
    expressions, rotations, translations = synth_motion(cfg)
    held = torch.zeros_like(expressions)  # every other coefficient stays at 0
    held[:, active] = expressions[:, active]  # sweeps about -1.6..1.6 over the 12 frames
    focal = 0.5 * cfg.size / math.tan(math.radians(cfg.fov_degrees) / 2)
    intr = Intrinsics(focal, focal, cfg.size / 2, cfg.size / 2, cfg.size, cfg.size)
    images = torch.stack(
        [render_scene(intr, HeadPose(rotations[i], translations[i], 1.0), held[i], cfg.samples) for i in range(frames)]
    )
    TrackedDataset(
        intr, images, rotations, translations, torch.ones(frames), held, torch.tensor(BBOX_MIN),
        torch.tensor(BBOX_MAX), eval_fraction=0.0, fps=cfg.fps,
    ).save(path)
    return path


def read_pngs(folder: Path) -> tuple[list[str], np.ndarray]:
    files = sorted(folder.glob("*.png"))
    return [f.name for f in files], np.stack([np.asarray(Image.open(f)) for f in files])


def face_box_variance(variance: np.ndarray, avatar: Avatar, y_range: tuple[float, float]) -> float:
    """Mean of an ``(H, W)`` map over the image box of the canonical face slab ``|x| <= 0.5``, ``y`` in
    ``y_range``, ``z = 0.7`` (the face surface), seen at the avatar's mean pose."""
    corners = torch.tensor([[-0.5, y_range[0], 0.7], [0.5, y_range[1], 0.7]])
    uv = project(avatar.intrinsics(None), avatar.mean_pose.to_camera(corners))
    (u0, u1), (v0, v1) = sorted(uv[:, 0].tolist()), sorted(uv[:, 1].tolist())
    v, u = np.mgrid[: variance.shape[0], : variance.shape[1]] + 0.5
    return float(variance[(u >= u0) & (u <= u1) & (v >= v0) & (v <= v1)].mean())


UPPER_FACE = (0.15, 0.7)  # eyes (y = 0.28) and brows (y = 0.47)
LOWER_FACE = (-0.75, -0.2)  # mouth (y = -0.38) and jaw, short of the chin's outline (y = -0.9)


def driven_variance(trained, tmp_path: Path, active: int) -> tuple[float, float, dict]:
    """Upper- and lower-face temporal variance of the avatar driven by a sequence that moves ``active`` only."""
    _, run = trained
    driver = write_driver(tmp_path / f"driver{active}", active)
    report = render_driven(run, driver, tmp_path / f"drive{active}.mp4",
                           DriveConfig(head_motion=False, png_dir=tmp_path / f"png{active}", **CPU))
    _, frames = read_pngs(tmp_path / f"png{active}")
    variance = (frames.astype(np.float64) / 255).var(axis=0).sum(axis=-1)  # (H, W), summed over RGB
    avatar = Avatar.load(run, "cpu", progress=False)
    return face_box_variance(variance, avatar, UPPER_FACE), face_box_variance(variance, avatar, LOWER_FACE), report


def test_driving_moves_the_parts_the_driver_moves(trained, tmp_path):
    # Measured over training seeds 0-3: lower/upper 7.5-12.6 for the jaw drive, 0.16-0.58 for the brow drive
    # (the jaw drive's lower-face variance 0.0056-0.0067). With the driver's expressions ignored every frame is
    # the same and the variances are 0; with theta_0 and theta_1 swapped the jaw drive's lower face stays still.
    upper, lower, report = driven_variance(trained, tmp_path, active=0)  # the jaw
    assert report["frames"] == 12 and report["expressions"] == "passed through" and not report["head_motion"]
    assert lower > 2e-3, "the jaw drive hardly changes the lower face"
    assert lower / upper > 3
    upper, lower, _ = driven_variance(trained, tmp_path, active=1)  # the brows
    assert upper > 1e-4, "the brow drive hardly changes the upper face"
    assert lower / upper < 1


def test_view_at_zero_angles_is_the_render_at_the_mean_pose(trained):
    _, run = trained
    avatar = Avatar.load(run, "cpu", progress=False)
    intr = avatar.dataset.intrinsics_at(SIZE)
    expected = render_image(avatar.field, intr, avatar.mean_pose, torch.zeros(EXPRESSION_DIM), TRAIN.samples_per_ray,
                            grid=avatar.grid)
    view = render_view(run, ViewConfig(yaw_degrees=0.0, pitch_degrees=0.0, expression="neutral", device="cpu"))
    assert view.shape == (SIZE, SIZE, 3)
    assert torch.allclose(view, expected["rgb"].clamp(0, 1))
    assert not torch.allclose(render_view(run, ViewConfig(yaw_degrees=30.0, device="cpu")), view, atol=0.05)


def test_mean_pose_averages_rotations_and_translations():
    base = torch.tensor(FRONTAL_ROTATION)
    turns = torch.tensor([[0.0, 0.3, 0.0], [0.0, -0.3, 0.0], [0.2, 0.0, 0.1], [-0.2, 0.0, -0.1]])
    rotations = base @ axis_angle_to_matrix(turns)
    pose = mean_pose(rotations, torch.tensor([[0.0, 0.0, 4.0], [0.2, 0.0, 5.0]]).repeat(2, 1), torch.ones(4))
    assert torch.allclose(pose.rotation, base, atol=1e-6)
    assert torch.allclose(pose.translation, torch.tensor([0.1, 0.0, 4.5]))


def test_view_sign_convention():
    mean = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, 4.5]), 1.0)
    intr = Intrinsics(50.0, 50.0, 16.0, 16.0, 32, 32)
    nose = torch.tensor([0.0, 0.0, 0.8])
    centre = project(intr, mean.to_camera(nose))
    # Positive yaw shows the head's left side: the nose turns towards the image's left.
    assert project(intr, view_pose(mean, 30.0, 0.0).to_camera(nose))[0] < centre[0] - 1
    # Positive pitch looks from above: the nose moves down in the image.
    assert project(intr, view_pose(mean, 0.0, 10.0).to_camera(nose))[1] > centre[1] + 1
    # The canonical origin stays where it is: the camera orbits it.
    origin = view_pose(mean, 25.0, -10.0).to_camera(torch.zeros(3))
    assert torch.allclose(origin, mean.translation)


def test_orbit_writes_the_requested_frames(trained, tmp_path):
    _, run = trained
    report = render_orbit(run, tmp_path / "orbit.mp4", OrbitConfig(**CPU, expression="3", views=8))
    info = probe_video(tmp_path / "orbit.mp4")
    assert report["frames"] == info.frame_count == 8
    assert (info.width, info.height, info.fps) == (SIZE, SIZE, SYNTH.fps)
    angles = orbit_angles(8, 30.0, 10.0)
    assert angles[0] == (0.0, 0.0)
    assert max(a[0] for a in angles) == pytest.approx(30.0) and min(a[0] for a in angles) == pytest.approx(-30.0)
    assert max(abs(a[1]) for a in angles) <= 10.0


def test_self_reenactment_renders_the_held_out_frames(trained, tmp_path):
    dataset, run = trained
    plain = render_driven(run, dataset, tmp_path / "self.mp4", DriveConfig(**CPU))
    assert plain["frames"] == probe_video(tmp_path / "self.mp4").frame_count == 4  # ceil(0.15 * 24)
    assert (plain["expressions"], plain["head_motion"]) == ("own", True)
    paired = render_driven(run, dataset, tmp_path / "pair.mp4",
                           DriveConfig(side_by_side=True, png_dir=tmp_path / "png", **CPU))
    assert probe_video(tmp_path / "pair.mp4").width == 2 * probe_video(tmp_path / "self.mp4").width == 2 * SIZE
    names, frames = read_pngs(tmp_path / "png")
    assert paired["frames"] == 4 and names == [f"{i:06d}.png" for i in range(20, 24)]
    # Left: the ground truth; right: the frame rendered with its own pose and expression.
    avatar = Avatar.load(run, "cpu", progress=False)
    ds = avatar.dataset
    assert np.array_equal(frames[0, :, :SIZE], ds.images[20, ..., :3].numpy())
    own = render_image(avatar.field, ds.intrinsics_at(SIZE), ds.pose(20), ds.expressions[20], TRAIN.samples_per_ray,
                       grid=avatar.grid)
    assert np.array_equal(frames[0, :, SIZE:], (own["rgb"].clamp(0, 1) * 255).round().byte().numpy())


def test_registered_self_reenactment_lies_on_the_frames_mattes(trained, tmp_path):
    dataset, run = trained
    avatar = Avatar.load(run, "cpu", progress=False)
    ds, intr = avatar.dataset, avatar.intrinsics(None)
    # a pose 1.2 px and 4 % off the avatar's own alpha at a held-out frame's pose is registered back onto it
    pose, expression = ds.pose(21), ds.expressions[21]
    matte = avatar.render_rgba(intr, pose, expression)[..., 3].numpy()
    off = moved_pose(pose, intr, Move(1.04, (0.0, 1.2)))
    found, shift = avatar.registered_pose(intr, off, expression, matte)
    assert shift == pytest.approx(1.2, abs=0.15) and found.scale == pytest.approx(pose.scale, abs=0.01)
    assert np.subtract(origin_pixel(found, intr), origin_pixel(pose, intr)) == pytest.approx((0, 0), abs=0.15)
    # the synthetic head's poses are exact: registered to the frames' own mattes they move under a pixel (this
    # avatar of 150 steps at 24 px draws a soft outline), and the render comes out as rendering at that pose does
    report = render_driven(run, dataset, tmp_path / "reg.mp4", DriveConfig(register=True, png_dir=tmp_path / "png",
                                                                          **CPU))
    assert report["frames"] == 4 and report["registered_median_shift_px"] < 1.0
    _, frames = read_pngs(tmp_path / "png")
    truth = cv2.resize(ds.images[20, ..., 3].numpy(), (intr.width, intr.height), interpolation=cv2.INTER_AREA)
    at, _ = avatar.registered_pose(intr, ds.pose(20), ds.expressions[20], truth.astype(np.float32) / 255.0)
    assert np.array_equal(frames[0], (avatar.render(intr, at, ds.expressions[20]) * 255).round().byte().numpy())
    with pytest.raises(AvatarMavError, match="--register .* needs the avatar's own dataset as the driver"):
        render_driven(run, dataset, tmp_path / "no.mp4", DriveConfig(register=True, head_motion=False, **CPU))
    assert not (tmp_path / "no.mp4").exists()


def test_command_says_how_far_the_registration_moved_the_head(trained, tmp_path, capsys):
    dataset, run = trained
    assert cmd_render(parse(run, "--drive", dataset, "--out", tmp_path / "r.mp4", "--device", "cpu", "--register",
                            "--max-frames", 2)) == 0
    wrote, moved = capsys.readouterr().out.strip().splitlines()
    assert wrote.startswith("wrote 2 frames")
    assert re.fullmatch(r"each pose registered to its frame's matte: the head moved \d\.\d\d px from its tracked "
                        r"place \(median\)", moved)


def test_head_motion_is_relative_to_the_drivers_mean_pose():
    turns = torch.tensor([[0.0, 0.2, 0.0], [0.0, -0.2, 0.0], [0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]])
    rotations = torch.tensor(FRONTAL_ROTATION) @ axis_angle_to_matrix(turns)  # mean: frontal
    translations = torch.tensor([[0.4, 0.0, 9.0], [-0.4, 0.0, 9.0], [0.0, 0.2, 9.2], [0.0, -0.2, 8.8]])
    driver = TrackedDataset(
        Intrinsics(20.0, 20.0, 8.0, 8.0, 16, 16), torch.zeros(4, 16, 16, 4, dtype=torch.uint8), rotations,
        translations, torch.ones(4), torch.zeros(4, 2), torch.tensor(BBOX_MIN), torch.tensor(BBOX_MAX), 0.0,
    )
    tilted = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 0.3])) @ torch.tensor(FRONTAL_ROTATION)
    avatar_mean = HeadPose(tilted, torch.tensor([0.1, 0.0, 4.5]), 1.0)
    poses = driven_poses(avatar_mean, driver, [0, 2])
    for pose, i in zip(poses, [0, 2]):
        # The same rotation relative to the mean, in camera space: the head turns the same way on screen.
        assert torch.allclose(pose.rotation @ tilted.T, rotations[i] @ torch.tensor(FRONTAL_ROTATION).T, atol=1e-6)
    # Offsets from the driver's mean translation (0, 0, 9) scaled by the depth ratio 4.5 / 9.
    assert torch.allclose(poses[0].translation, torch.tensor([0.3, 0.0, 4.5]))
    assert torch.allclose(poses[1].translation, torch.tensor([0.1, 0.1, 4.6]))


def random_face_model(gen: torch.Generator, dim: int) -> FaceModel:
    neutral = torch.randn(478, 3, generator=gen, dtype=torch.float64).numpy()
    return FaceModel(neutral, 0.02 * torch.randn(dim, 478, 3, generator=gen, dtype=torch.float64).numpy())


def test_expression_transfer_recovers_a_rotated_basis():
    gen = torch.Generator().manual_seed(0)
    avatar = random_face_model(gen, 6)
    mix, _ = torch.linalg.qr(torch.randn(6, 6, generator=gen, dtype=torch.float64))  # orthogonal
    mix = mix.numpy()
    # The driver's face is twice as large and its coefficient k moves the face like row k of the mix.
    driver = FaceModel(2.0 * avatar.neutral + 1.0, 2.0 * np.einsum("de,evc->dvc", mix, avatar.basis))
    theta = torch.randn(5, 6, generator=gen, dtype=torch.float64).numpy()
    own = 10.0 * torch.randn(400, 6, generator=gen, dtype=torch.float64).numpy()  # the avatar's own video: broad
    assert np.allclose(transfer_expressions(driver, avatar, theta, own), theta @ mix, atol=2e-2)
    # Far outside the avatar's own range: clipped to it, coefficient by coefficient.
    clipped = transfer_expressions(driver, avatar, 100.0 * theta, own)
    assert (clipped <= own.max(0) + 1e-12).all() and (clipped >= own.min(0) - 1e-12).all()
    assert np.isclose(clipped, own.max(0)).any() and np.isclose(clipped, own.min(0)).any()


def test_expression_transfer_carries_the_openness_over_where_the_bases_differ(monkeypatch):
    gen = torch.Generator().manual_seed(3)
    avatar = random_face_model(gen, 8)
    driver = FaceModel(avatar.neutral.copy(), random_face_model(gen, 8).basis)  # other motions, same face
    theta = torch.randn(40, 8, generator=gen, dtype=torch.float64).numpy()
    own = 3.0 * torch.randn(60, 8, generator=gen, dtype=torch.float64).numpy()
    wanted = expression_signals(driver.shape(theta))  # eyes' and mouth's openness, gaze

    def followed() -> np.ndarray:
        got = expression_signals(avatar.shape(transfer_expressions(driver, avatar, theta, own)))
        return np.array([np.corrcoef(wanted[:, k], got[:, k])[0, 1] for k in range(wanted.shape[1])])

    with_signals = followed()
    # eyes and gaze (a random face's inner lips hardly move with its basis: its mouth is left out here)
    assert (with_signals[[0, 1, 3, 4]] > 0.9).all()
    monkeypatch.setattr(transfer, "SIGNAL_WEIGHT", 0.0)  # the landmark projection alone
    assert with_signals.mean() > followed().mean() + 0.5


def test_expression_transfer_handles_other_dims_and_empty_components():
    gen = torch.Generator().manual_seed(1)
    avatar = random_face_model(gen, 4)
    avatar.basis[3] = 0.0  # a short video leaves components empty
    driver = FaceModel(avatar.neutral, np.concatenate([avatar.basis[:3], avatar.basis[:3] * 0.5]))
    theta = np.array([[1.0, -1.0, 0.5, 0.0, 0.0, 2.0]])
    own = 10.0 * torch.randn(400, 4, generator=gen, dtype=torch.float64).numpy()
    own[:, 3] = 0.5  # never moved: the empty component stays at its value in the video
    assert np.allclose(transfer_expressions(driver, avatar, theta, own), [[1.0, -1.0, 1.5, 0.5]], atol=2e-2)


def test_expression_transfer_keeps_to_combinations_the_avatar_has_seen(monkeypatch):
    gen = torch.Generator().manual_seed(4)
    avatar = random_face_model(gen, 4)
    avatar.basis[1] = avatar.basis[0] + 0.05 * avatar.basis[1]  # two components that move the face alike
    driver = FaceModel(avatar.neutral, avatar.basis[[0]])
    common = torch.randn(300, 1, generator=gen, dtype=torch.float64).numpy()
    # In the avatar's video the two always moved together: (1, 1) is one of its expressions, (2, 0) is not.
    own = np.concatenate([common, common, torch.randn(300, 2, generator=gen, dtype=torch.float64).numpy()], 1)
    theta = np.array([[2.0], [-1.5]])

    def imbalance() -> float:
        got = transfer_expressions(driver, avatar, theta, own)
        return float(np.abs(got[:, 0] - got[:, 1]).max())

    assert imbalance() < 0.2  # the pair moves as in the video, about (1, 1) for the driver's 2
    monkeypatch.setattr(transfer, "TRANSFER_PRIOR", 1e-9)  # least squares alone: (2, 0), never seen together
    assert imbalance() > 1.0


def test_face_models_drive_a_driver_with_other_expression_dims(trained, tmp_path):
    dataset, run = trained
    driver = write_driver(tmp_path / "driver", active=0, expression_dim=6, frames=3)
    gen = torch.Generator().manual_seed(2)
    random_face_model(gen, 6).save(driver / FACE_MODEL_FILE)
    with pytest.raises(AvatarMavError, match="cannot be mapped"):
        render_driven(run, driver, tmp_path / "x.mp4", DriveConfig(**CPU))
    try:
        random_face_model(gen, EXPRESSION_DIM).save(dataset / FACE_MODEL_FILE)
        report = render_driven(run, driver, tmp_path / "fm.mp4", DriveConfig(head_motion=True, **CPU))
    finally:
        (dataset / FACE_MODEL_FILE).unlink()
    assert (report["frames"], report["expressions"], report["head_motion"]) == (3, "face models", True)


def test_bad_arguments_give_clear_errors(trained, tmp_path):
    dataset, run = trained
    out = tmp_path / "out.mp4"
    with pytest.raises(AvatarMavError, match="run folder .* does not exist"):
        render_driven(tmp_path / "no_run", dataset, out, DriveConfig(**CPU))
    with pytest.raises(AvatarMavError, match="does not exist"):
        render_driven(run, tmp_path / "no_data", out, DriveConfig(**CPU))
    with pytest.raises(AvatarMavError, match="at most the avatar dataset's own width, 24 px"):
        render_driven(run, dataset, out, DriveConfig(resolution=48, **CPU))
    with pytest.raises(AvatarMavError, match="frames = 'some': Input should be 'eval' or 'all'"):
        render_driven(run, dataset, out, DriveConfig(frames="some", **CPU))
    with pytest.raises(AvatarMavError, match="must be a .mp4 file"):
        render_orbit(run, tmp_path / "out.gif", OrbitConfig(**CPU))
    with pytest.raises(AvatarMavError, match="neither 'neutral' nor a frame index"):
        render_view(run, ViewConfig(expression="99", device="cpu"))
    with pytest.raises(AvatarMavError, match="yaw_degrees = 400.0: Input should be less than or equal to 180"):
        OrbitConfig(yaw_degrees=400.0)
    assert not out.exists()


def parse(*argv) -> argparse.Namespace:
    """``avatarmav render ARGV``'s arguments."""
    return build_parser().parse_args(["render", *map(str, argv)])


@pytest.mark.parametrize(
    "extra, message",
    [
        ([], "exactly one of --drive DATASET, --arkit FILE.csv, --orbit and --view"),
        (["--arkit", "t.csv", "--frames", "all"], "--frames cannot be used with --arkit"),
        (["--orbit", "--fps", "30"], "--fps cannot be used with --orbit"),
        (["--orbit", "--write-arkit", "t.csv"], "--write-arkit cannot be used with --orbit"),
        (["--view", "--views", "5"], "--views cannot be used with --view"),
        (["--orbit", "--drive", "D"], "exactly one of"),
        (["--orbit", "--frames", "all", "--side-by-side"], "--frames, --side-by-side cannot be used with --orbit"),
        (["--drive", "D", "--yaw", "10", "--views", "5"], "--yaw, --views cannot be used with --drive"),
        (["--orbit", "--expression", "smile"], "--expression 'smile': String should match pattern"),
        (["--view", "--fidelity"], "--fidelity cannot be used with --view"),
    ],
)
def test_command_rejects_option_combinations(extra, message):
    with pytest.raises(AvatarMavError, match=message):
        cmd_render(parse("RUN", "--out", "o.mp4", *extra))


def test_command_renders_an_orbit(trained, tmp_path, capsys):
    _, run = trained
    args = parse(run, "--orbit", "--out", tmp_path / "o.mp4", "--views", 2, "--expression", 5, "--device", "cpu")
    assert cmd_render(args) == 0
    assert probe_video(tmp_path / "o.mp4").frame_count == 2
    assert "wrote 2 frames" in capsys.readouterr().out


def test_command_measures_a_driven_render_on_request(trained, tmp_path, capsys):
    dataset, run = trained
    assert cmd_render(parse(run, "--drive", dataset, "--out", tmp_path / "d.mp4", "--device", "cpu")) == 0
    assert "Eyes: correlation" not in capsys.readouterr().out
    assert cmd_render(parse(run, "--drive", dataset, "--out", tmp_path / "d.mp4", "--device", "cpu",
                            "--fidelity")) == 0
    wrote, fidelity = capsys.readouterr().out.strip().splitlines()
    assert wrote.startswith("wrote 4 frames") and fidelity.startswith("Eyes: correlation ")
    # self reenactment: the landmark error is measured; the synthetic head is a face to mediapipe only at times
    found = re.search(r"; landmark error .* % of the face width; no face found in (\d) of (\d) renders$", fidelity)
    assert found and int(found[1]) <= int(found[2]) <= 4


def test_command_renders_one_free_view(trained, tmp_path):
    _, run = trained
    out = tmp_path / "view.png"
    assert cmd_render(parse(run, "--view", "--yaw", 20, "--out", out, "--device", "cpu")) == 0
    image = np.asarray(Image.open(out))
    expected = render_view(run, ViewConfig(yaw_degrees=20.0, device="cpu"))
    assert image.shape == tuple(expected.shape)
    assert np.abs(image.astype(int) - (expected.numpy() * 255).round().astype(int)).max() <= 1
    with pytest.raises(AvatarMavError, match="must be a .png"):
        cmd_render(parse(run, "--view", "--out", tmp_path / "view.mp4"))


# ---------------------------------------------------------------------------------------------- ARKit


def semantic_take(expressions: np.ndarray, neutral: float, gain: float, fps: float, seed: int) -> ArkitTake:
    """The synthetic head's known semantics as scores (theta_0 the jaw, theta_1 the brows, theta_2 the blink,
    theta_3 the cheeks), with a person's own ``neutral`` and ``gain`` and a little noise elsewhere."""
    rng = np.random.default_rng(seed)
    scores = rng.uniform(0, 0.02, (len(expressions), 52))
    for k, names in enumerate((("jawOpen",), ("browInnerUp",), ("eyeBlinkLeft", "eyeBlinkRight"), ("cheekPuff",))):
        for name in names:
            scores[:, INDEX[name]] = neutral + gain * expressions[:, k]
    return ArkitTake(np.clip(scores, 0, 1).astype(np.float32), np.ones(52, bool), None, fps)


def test_another_synthetic_face_drives_the_avatar_through_arkit(trained, tmp_path):
    dataset, run = trained
    avatar_data = load_dataset(dataset, progress=False)
    driver = write_driver(tmp_path / "driver", active=0)  # only the jaw moves
    driver_data = load_dataset(driver, progress=False)
    write_csv(driver / ARKIT_FILE, semantic_take(driver_data.expressions.numpy(), 0.3, 0.15, 5.0, seed=3))
    assert not (dataset / ARKIT_FILE).exists()  # the finally below removes only what this test writes
    try:
        write_csv(dataset / ARKIT_FILE, semantic_take(avatar_data.expressions.numpy(), 0.45, 0.08, 5.0, seed=4))
        report = render_driven(run, driver, tmp_path / "drive.mp4", DriveConfig(head_motion=False, **CPU))
        with pytest.raises(AvatarMavError, match="driver/face_model.npz is missing"):
            render_driven(run, driver, tmp_path / "x.mp4", DriveConfig(through="face-models", **CPU))
        avatar = Avatar.load(run, "cpu", progress=False)
        theta = driving_sequence(avatar, driver, progress=False).expressions.numpy()
        assert cmd_render(parse(run, "--drive", driver, "--write-arkit", tmp_path / "driver.csv")) == 0  # no video
        assert not (tmp_path / "x.mp4").exists() and len(read_csv(tmp_path / "driver.csv")) == driver_data.num_frames
        by_csv = render_arkit(run, tmp_path / "driver.csv", tmp_path / "csv.mp4", ArkitDriveConfig(**CPU))
        by_csv_theta = arkit_sequence(avatar, read_csv(tmp_path / "driver.csv")).expressions.numpy()
    finally:
        (dataset / ARKIT_FILE).unlink()
    assert report["expressions"] == "arkit" and by_csv["expressions"] == "arkit"
    jaw = driver_data.expressions[:, 0].numpy()
    assert np.corrcoef(theta[:, 0], jaw)[0, 1] > 0.95  # the avatar's jaw follows the driver's
    own_std = avatar_data.expressions.numpy()[avatar_data.train_indices].std(0)
    assert np.all(theta[:, 1:].std(0) < 0.25 * own_std[1:])  # and nothing else moves much
    assert by_csv["frames"] == report["frames"] == driver_data.num_frames
    # the CSV written from the driver's video drives the avatar's expression as the video does (6 decimals)
    np.testing.assert_allclose(by_csv_theta, theta, atol=1e-4)


def test_driving_by_arkit_needs_the_avatars_own_scores(trained, tmp_path):
    _, run = trained
    rng = np.random.default_rng(0)
    write_csv(tmp_path / "take.csv", ArkitTake(rng.uniform(0, 1, (15, 52)).astype(np.float32), np.ones(52, bool),
                                               None, 5.0))
    with pytest.raises(AvatarMavError, match="driver/arkit.csv is missing .* preprocess its video again"):
        render_driven(run, write_driver(tmp_path / "driver", active=0), tmp_path / "x.mp4",
                      DriveConfig(through="arkit", **CPU))
    with pytest.raises(AvatarMavError, match="has no arkit.csv .* preprocess its video again"):
        render_arkit(run, tmp_path / "take.csv", tmp_path / "x.mp4", ArkitDriveConfig(**CPU))
    assert not (tmp_path / "x.mp4").exists()
