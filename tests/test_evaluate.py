"""Evaluation of a trained run: the metrics against known values, and eval RUN end to end on a tiny run."""

import csv
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.ndimage import gaussian_filter

from avatarmav.app.cli import main
from avatarmav.avatar.config import ModelConfig, RunConfig, SynthConfig, TrainConfig
from avatarmav.avatar.render import render_image, to_uint8
from avatarmav.avatar.runfolder import load_avatar
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar.train import Trainer
from avatarmav.core.dataset import load_dataset
from avatarmav.core.errors import AvatarMavError, RunError
from avatarmav.core.metrics import lpips_metric, lpips_unavailable, mse, psnr, ssim
from avatarmav.use.config import EvalConfig
from avatarmav.use.evaluate import detail_boxes, evaluate_run, hair_box, write_side_by_side
from avatarmav.use.heldout import distances
from avatarmav.use.reenact import Avatar
from avatarmav.use.register import Move, moved_pose, register, score_registered

TINY_TRAIN = TrainConfig(
    iterations=60, rays_per_batch=128, samples_per_ray=16, resolution_schedule=((0, 24),), log_every=1000,
    eval_every=1000, preview_every=1000, checkpoint_every=1000,
)
SUMMARY_KEYS = {"psnr", "ssim", "mse", "lpips", "frames", "resolution", "render_ms_per_frame", "step", "dataset",
                "eye_corr", "eye_amplitude", "blink_recall", "closed_frames", "mouth_corr", "mouth_amplitude",
                "landmark_error_pct", "face_missed", "fidelity_frames", "reference_face_missed", "side_by_side",
                "within_training", "registered", "held_out_frames"}
CPU = {"device": "cpu"}


def train_run(dataset: Path, run: Path, train: TrainConfig) -> None:
    config = RunConfig(dataset=str(dataset), preset="cpu", model=ModelConfig(motion="sum"), train=train)
    Trainer.create(dataset, run, config, torch.device("cpu")).train(progress=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("eval") / "data"
    write_synthetic_dataset(SynthConfig(frames=20, size=24, samples=48), path, progress=False)
    return path


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("eval") / "run"
    train_run(dataset, path, TINY_TRAIN)
    return path


@pytest.fixture(scope="module")
def evaluated(run) -> dict:
    return evaluate_run(run, EvalConfig(**CPU), progress=False)


def read_rows(run: Path) -> list[dict]:
    with open(run / "eval" / "frames.csv", newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------------------------- metrics


def test_identical_images_score_perfectly():
    a = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(0))
    assert mse(a, a) == 0.0
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert psnr(0.0) == 100.0  # capped rather than infinite


def test_constant_offset_of_a_tenth_is_20_db():
    a = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.8
    assert mse(a, a + 0.1) == pytest.approx(0.01, rel=1e-12)
    assert psnr(0.01) == 20.0
    assert psnr(mse(a, a + 0.1)) == pytest.approx(20.0, abs=1e-10)


def test_ssim_uses_a_data_range_of_one():
    # Flat images: the contrast-structure term is 1 and SSIM is the luminance term
    # (2 mu_a mu_b + C1) / (mu_a^2 + mu_b^2 + C1) with C1 = (0.01 * data range)^2.
    a, b = torch.full((16, 16, 3), 0.5), torch.full((16, 16, 3), 0.6)
    c1 = 0.01**2
    assert ssim(a, b) == pytest.approx((2 * 0.5 * 0.6 + c1) / (0.5**2 + 0.6**2 + c1), rel=1e-6)


def reference_ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Wang et al. (2004) written out: local statistics under a Gaussian of sigma 1.5 cut at 11 taps,
    population (co)variances, the 5 px border dropped, the mean over pixels and channels."""
    def blur(x):
        return np.stack([gaussian_filter(x[..., c], 1.5, truncate=3.5) for c in range(3)], axis=-1)

    c1, c2 = 0.01**2, 0.03**2
    mu_a, mu_b = blur(a), blur(b)
    var_a, var_b, cov = blur(a * a) - mu_a**2, blur(b * b) - mu_b**2, blur(a * b) - mu_a * mu_b
    s = (2 * mu_a * mu_b + c1) * (2 * cov + c2) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return float(s[5:-5, 5:-5].mean())


def test_ssim_is_the_standard_gaussian_ssim():
    gen = torch.Generator().manual_seed(2)
    a = torch.rand(20, 24, 3, generator=gen, dtype=torch.float64)
    b = (a + 0.2 * torch.randn(20, 24, 3, generator=gen, dtype=torch.float64)).clamp(0, 1)
    assert ssim(a, b) == pytest.approx(reference_ssim(a.numpy(), b.numpy()), abs=1e-9)


def test_ssim_of_a_noisy_copy_is_below_one_and_symmetric():
    gen = torch.Generator().manual_seed(1)
    a = torch.rand(24, 24, 3, generator=gen)
    b = (a + 0.1 * torch.randn(24, 24, 3, generator=gen)).clamp(0, 1)
    assert 0.0 < ssim(a, b) < 0.99
    assert ssim(a, b) == pytest.approx(ssim(b, a), abs=1e-12)


def test_lpips_is_none_exactly_when_unavailable():
    reason = lpips_unavailable()
    metric = lpips_metric()
    if reason is None:
        a = torch.rand(32, 32, 3)
        assert metric(a, a) == pytest.approx(0.0, abs=1e-6)
    else:
        assert metric is None and ("lpips" in reason or "AlexNet" in reason)


# ---------------------------------------------------------------------------------------------- eval RUN


def test_eval_writes_csv_summary_and_comparison(run, dataset, evaluated):
    eval_frames = load_dataset(dataset, progress=False).eval_indices
    assert eval_frames == [17, 18, 19]
    rows = read_rows(run)
    assert [int(r["frame"]) for r in rows] == eval_frames
    assert list(rows[0]) == ["frame", "mse", "psnr", "ssim", "eye_gt", "eye_render", "mouth_gt", "mouth_render",
                             "landmark_error_pct"]
    # the fidelity columns hold what mediapipe found: a ground truth without a face is not measured, a render
    # without one is a miss (the 24 px synthetic head is hardly a face: some frames are found, most not)
    measured = [r for r in rows if r["eye_gt"]]
    assert evaluated["fidelity_frames"] == len(measured) == 3 - evaluated["reference_face_missed"]
    assert evaluated["face_missed"] == sum(not r["eye_render"] for r in measured)

    expected = SUMMARY_KEYS | ({"lpips_unavailable"} if evaluated["lpips"] is None else set())
    assert set(evaluated) == expected
    assert json.loads((run / "eval" / "summary.json").read_text()) == evaluated
    assert evaluated["frames"] == 3 and evaluated["resolution"] == 24 and evaluated["step"] == 60
    assert evaluated["dataset"] == str(dataset)
    assert evaluated["lpips_unavailable" if evaluated["lpips"] is None else "lpips"]
    assert evaluated["psnr"] == pytest.approx(np.mean([float(r["psnr"]) for r in rows]))
    assert evaluated["ssim"] == pytest.approx(np.mean([float(r["ssim"]) for r in rows]))
    assert evaluated["psnr"] > 15.0 and 0.0 < evaluated["ssim"] <= 1.0 and evaluated["render_ms_per_frame"] > 0
    # the frames within the training frames' expressions and poses, and their PSNR (tests/test_heldout.py)
    inside = distances(load_dataset(dataset, progress=False), eval_frames)[2]
    within, psnrs = evaluated["within_training"], np.array([float(r["psnr"]) for r in rows])
    assert within["frames"] == inside.sum()
    for part, key in ((inside, "psnr"), (~inside, "rest_psnr")):
        assert within[key] == (pytest.approx(psnrs[part].mean()) if part.any() else None)

    # 3 eval frames < registered_frames = 20: all three also scored at their registered poses
    registered = evaluated["registered"]
    assert registered["frames"] == 3 and registered["tracked_psnr"] == pytest.approx(evaluated["psnr"])
    assert registered["median_shift_px"] >= 0 and registered["median_scale_change"] >= 0

    # 3 eval frames < grid_frames = 4: one row each, columns ground truth | render | error map.
    grid = np.array(Image.open(run / "eval" / "comparison.png"))
    assert grid.shape == (3 * 24, 3 * 24, 3)
    ground_truth = load_dataset(dataset, progress=False).images[eval_frames[-1], ..., :3].numpy()
    assert np.array_equal(grid[48:, :24], ground_truth)
    assert not list((run / "eval").glob(".*.tmp"))


def test_rendering_a_runs_own_eval_split_matches_what_eval_scores(run, dataset, evaluated):
    avatar = load_avatar(run, torch.device("cpu"))
    data = load_dataset(dataset, progress=False)
    frame = data.eval_indices[1]
    render = render_image(
        avatar.field, data.intrinsics_at(24), data.pose(frame), data.expressions[frame],
        avatar.config.train.samples_per_ray, grid=avatar.grid,
    )["rgb"]
    target = data.images[frame, ..., :3].float() / 255.0
    row = next(r for r in read_rows(run) if int(r["frame"]) == frame)
    assert psnr(mse(render, target)) == pytest.approx(float(row["psnr"]), abs=1e-4)
    assert ssim(render, target) == pytest.approx(float(row["ssim"]), abs=1e-6)


def test_a_pose_off_by_a_pixel_is_registered_back_onto_the_avatars_own_render(run, dataset):
    # the truth is the avatar's own render at a held-out pose, its alpha the matte: registered from that pose
    # moved 1.5 px and 3 % in scale, the render at the registered pose is the truth again
    avatar, data = load_avatar(run, torch.device("cpu")), load_dataset(dataset, progress=False)
    frame = data.eval_indices[0]
    intr, pose, expression = data.intrinsics_at(24), data.pose(frame), data.expressions[frame]

    def render_at(at):
        return render_image(avatar.field, intr, at, expression, avatar.config.train.samples_per_ray,
                            grid=avatar.grid)

    own = render_at(pose)
    truth = torch.cat([own["rgb"], own["alpha"][..., None]], dim=-1)
    off = moved_pose(pose, intr, Move(0.97, (1.5, 0.0)))
    before = psnr(mse(render_at(off)["rgb"], own["rgb"]))
    scored = score_registered(render_at, off, render_at(off)["alpha"], truth, intr, rounds=2)
    assert scored["shift_px"] == pytest.approx(1.5, abs=0.1)
    assert scored["scale_change"] == pytest.approx(1 / 0.97 - 1, abs=0.003)
    assert before < 20 and scored["psnr"] > 40


def test_the_side_by_side_shows_the_median_frame_at_full_size(run, dataset, evaluated):
    rows = read_rows(run)
    median = sorted(rows, key=lambda r: float(r["psnr"]))[1]  # of 3
    side = evaluated["side_by_side"]
    assert side["frame"] == int(median["frame"]) and side["psnr"] == pytest.approx(float(median["psnr"]))
    data = load_dataset(dataset, progress=False)
    avatar = load_avatar(run, torch.device("cpu"))
    truth = data.images[side["frame"]].numpy()

    def render_at(pose):
        return render_image(avatar.field, data.intrinsics, pose, data.expressions[side["frame"]],
                            avatar.config.train.samples_per_ray, grid=avatar.grid)

    # the render is at the frame's pose registered to its matte, and says how far that moved the head
    tracked = data.pose(side["frame"])
    moved = register(tracked, render_at(tracked)["alpha"], truth[..., 3] / 255.0, data.intrinsics, None)
    assert side["registered_shift_px"] == pytest.approx(moved.shift_px)
    render = render_at(moved.pose)["rgb"]
    image = np.array(Image.open(run / "eval" / "side_by_side.png"))
    assert side["resolution"] == 24 and image.shape[1] == 48
    assert np.array_equal(image[:24, :24], truth[..., :3])
    assert np.abs(image[:24, 24:].astype(int) - to_uint8(render).astype(int)).max() <= 1
    boxes = detail_boxes(truth[..., 3] / 255.0, data.focus_boxes[side["frame"]].numpy())
    assert list(side["zoom"]) == list(boxes) == ["eyes", "mouth", "hair"]
    heights = [(v1 - v0) * side["zoom"][name] for name, (u0, v0, u1, v1) in boxes.items()]
    assert image.shape[0] == 24 + sum(2 + h for h in heights)


def head_matte(size: int = 64) -> np.ndarray:
    """A disc of radius 12 centred at (u, v) = (40, 24) on shoulders: rows 44 and below, all columns."""
    v, u = np.mgrid[:size, :size]
    return (((u - 40) ** 2 + (v - 24) ** 2 <= 144) | (v >= 44)).astype(float)


def test_the_hair_crop_is_the_crown_and_its_outline():
    # the matte is 64 px wide (the shoulders): the crop is 32 x 16 px around the crown's middle (u = 40), from
    # 0.05 x 64 = 3.2 px above its top (v = 12), rounded outwards
    assert hair_box(head_matte()) == (24, 8, 56, 25)
    assert hair_box(np.zeros((16, 16))) is None


def test_detail_boxes_join_the_eyes_and_clip_to_the_frame():
    focus = np.array([[10, 20, 20, 26], [30, 19, 41, 25], [18, 40, 36, 60]], np.float32)
    boxes = detail_boxes(head_matte(), focus)
    assert boxes["eyes"] == (10, 19, 41, 26) and boxes["mouth"] == (18, 40, 36, 60)
    assert list(detail_boxes(head_matte(), None)) == ["hair"]
    off_frame = np.array([[60, 0, 90, 5], [70, 0, 99, 5], [-20, -9, 1, 0]], np.float32)
    assert list(detail_boxes(np.zeros((64, 64)), off_frame)) == ["eyes"]  # (60, 0, 64, 5); the mouth is 1 px


def test_write_side_by_side_magnifies_crops_pixel_for_pixel(tmp_path):
    gen = np.random.default_rng(0)
    target, render = (gen.integers(0, 256, (40, 60, 3), dtype=np.uint8) for _ in range(2))
    boxes = {"eyes": (5, 6, 25, 11), "hair": (0, 0, 8, 4)}
    zooms = write_side_by_side(tmp_path / "s.png", target, render, boxes)
    assert zooms == {"eyes": 3, "hair": 4}  # 60 // 20; 60 // 8 = 7, at most 4
    image = np.array(Image.open(tmp_path / "s.png"))
    assert image.shape == (40 + 2 + 15 + 2 + 16, 120, 3)
    assert np.array_equal(image[:40], np.concatenate([target, render], 1))
    assert (image[40:42] == 128).all()
    eyes = image[42:57]
    assert np.array_equal(eyes[:, 0:60], target[6:11, 5:25].repeat(3, 0).repeat(3, 1))
    assert np.array_equal(eyes[:, 60:120], render[6:11, 5:25].repeat(3, 0).repeat(3, 1))
    hair = image[59:]
    assert np.array_equal(hair[:, 14:46], target[0:4, 0:8].repeat(4, 0).repeat(4, 1))  # in the middle of its half
    assert (hair[:, :14] == 255).all() and (hair[:, 46:60] == 255).all()


def test_eval_scores_at_most_max_frames_spread_over_the_held_out_ones(run, evaluated, tmp_path, capsys):
    copy = shutil.copytree(run, tmp_path / "run")
    assert main(["eval", str(copy), "--device", "cpu", "--max-frames", "2", "--no-fidelity"]) == 0
    assert "on 2 of 3 held-out frames (spread over them) at 24 px" in capsys.readouterr().out
    summary = json.loads((copy / "eval" / "summary.json").read_text())
    assert (summary["frames"], summary["held_out_frames"]) == (2, 3) and evaluated["held_out_frames"] == 3
    assert [int(r["frame"]) for r in read_rows(copy)] == [17, 19]  # the first and the last
    scores = {int(r["frame"]): r["psnr"] for r in read_rows(run)}
    assert [r["psnr"] for r in read_rows(copy)] == [scores[17], scores[19]]


def test_eval_at_another_resolution_and_sample_count(run, evaluated, tmp_path):
    copy = shutil.copytree(run, tmp_path / "run")  # leaves the shared run's evaluation alone
    summary = evaluate_run(copy, EvalConfig(resolution=16, samples=8, grid_frames=2, **CPU), progress=False)
    assert summary["resolution"] == 16 and summary["psnr"] != evaluated["psnr"]
    assert len(read_rows(copy)) == 3
    assert np.array(Image.open(copy / "eval" / "comparison.png")).shape == (2 * 16, 3 * 16, 3)


@pytest.mark.parametrize("change_at, final", [(2, 24), (3, 16)])
def test_eval_and_render_default_to_the_width_of_the_last_step(dataset, tmp_path, change_at, final):
    # 3 steps (0, 1, 2): a schedule that changes at step 2 trains its last step at 24 px; one that changes at
    # step 3 never reaches it. eval scores and render draws at that one width (avatar/config.py's TrainConfig.final_width).
    train = replace(TINY_TRAIN, iterations=3, resolution_schedule=((0, 16), (change_at, 24)))
    assert train.final_width(24) == final
    train_run(dataset, tmp_path / "run", train)
    summary = evaluate_run(tmp_path / "run", EvalConfig(fidelity=False, **CPU), progress=False)
    assert summary["resolution"] == final
    assert Avatar.load(tmp_path / "run", "cpu", progress=False).intrinsics(None).width == final


def test_cmd_eval_prints_a_line_of_metrics_and_one_of_fidelity(run, evaluated, tmp_path, capsys):
    copy = shutil.copytree(run, tmp_path / "run")
    assert main(["eval", str(copy), "--device", "cpu"]) == 0
    metrics, within, registered, fidelity = capsys.readouterr().out.strip().splitlines()
    for fragment in ("PSNR", "SSIM", "MSE", "LPIPS", "3 held-out frames", "24 px", "ms/frame", str(copy / "eval")):
        assert fragment in metrics
    assert within.startswith(f"{evaluated['within_training']['frames']} of 3 held-out frames show expressions and "
                             "head poses like the training frames': ")
    assert ("unavailable (" in metrics) == (evaluated["lpips"] is None)
    assert registered.startswith(f"At poses fitted to the frames' silhouettes: {evaluated['registered']['psnr']:.2f} "
                                 f"dB against {evaluated['psnr']:.2f} at the tracked poses, on 3 held-out frames")
    assert registered.endswith(": what the tracked poses cost")
    for fragment in ("Eyes: correlation", "blinks caught", "mouth: correlation", "landmark error", "no face found"):
        assert fragment in fidelity
    assert main(["eval", str(copy), "--device", "cpu", "--no-fidelity", "--registered-frames", "0"]) == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 2
    summary = json.loads((copy / "eval" / "summary.json").read_text())
    assert "eye_corr" not in summary and all(not r["eye_gt"] for r in read_rows(copy))
    assert "registered" not in summary and "registered_shift_px" not in summary["side_by_side"]


# ---------------------------------------------------------------------------------------------- errors


def test_missing_run_folder(tmp_path):
    with pytest.raises(RunError, match="run folder .*missing_run does not exist"):
        evaluate_run(tmp_path / "missing_run", EvalConfig(**CPU))


def test_run_without_checkpoint(dataset, tmp_path):
    config = RunConfig(dataset=str(dataset), preset="cpu", train=TINY_TRAIN)
    Trainer.create(dataset, tmp_path / "run", config, torch.device("cpu"))
    with pytest.raises(RunError, match="has no checkpoint"):
        evaluate_run(tmp_path / "run", EvalConfig(**CPU))


@pytest.mark.parametrize(
    "resolution, error",
    [(32, "cannot evaluate at 32 px: the dataset is 24 px"), (0, "resolution = 0: .*greater than or equal to 1"),
     (8, "cannot evaluate at 8 px: SSIM needs .*11 px")],
)
def test_impossible_resolutions(run, resolution, error):
    with pytest.raises(AvatarMavError, match=error):
        evaluate_run(run, EvalConfig(resolution=resolution, **CPU))


def test_dataset_deleted_after_training(dataset, tmp_path):
    copy = tmp_path / "data"
    shutil.copytree(dataset, copy)
    train_run(copy, tmp_path / "run", replace(TINY_TRAIN, iterations=2))
    shutil.rmtree(copy)
    with pytest.raises(RunError, match=r"the run's dataset .*data is missing \(moved or deleted\?\)"):
        evaluate_run(tmp_path / "run", EvalConfig(**CPU))


def test_the_summary_is_written_by_its_schema_and_a_writer_slip_is_caught():
    from avatarmav.core.validation import conforming
    from avatarmav.use.evalfiles import EvalSummary

    summary = {"psnr": 27.0, "ssim": 0.9, "mse": 0.002, "lpips": None, "lpips_unavailable": "no weights",
               "frames": 3, "resolution": 24, "render_ms_per_frame": 5.0, "step": 60, "dataset": "data",
               "side_by_side": {"frame": 1, "psnr": 27.0, "resolution": 48, "zoom": {"eyes": 2}}}
    assert conforming(EvalSummary, summary) is summary
    with pytest.raises(TypeError, match=r"has no field \['sharpness'\]"):
        conforming(EvalSummary, {**summary, "sharpness": 1.0})  # a field the schema does not know
    with pytest.raises(TypeError, match="frames"):
        conforming(EvalSummary, {**summary, "frames": 3.0})  # not of the schema's type (strict: no 3.0 for 3)
    with pytest.raises(TypeError, match="step is missing"):
        conforming(EvalSummary, {k: v for k, v in summary.items() if k != "step"})
    with pytest.raises(TypeError, match="eye_corr"):
        conforming(EvalSummary, {**summary, "eye_corr": "high"})  # the fidelity's fields, from its own schema
