"""Training end to end on the synthetic dataset: it learns, logs, checkpoints and resumes exactly."""

import json
from dataclasses import replace
from functools import partial
from pathlib import Path

import pytest
import torch

from avatarmav.avatar.config import ModelConfig, RunConfig, SynthConfig, TrainConfig
from avatarmav.avatar.optim import CLEAN_MOMENTS_EVERY, zero_vanishing_moments
from avatarmav.avatar.render import render_rays
from avatarmav.avatar.runfolder import CHECKPOINT_FILE, METRICS_FILE, load_avatar
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar import train as train_module
from avatarmav.avatar.train import Trainer
from avatarmav.core.resources import CpuShare

# Stated threshold: 150 iterations of 256 rays on a 32 px synthetic head reach at least 20 dB held-out PSNR
# (measured: about 23 dB; the untrained fog scores about 12 dB).
HELD_OUT_PSNR_THRESHOLD = 20.0

SMALL_TRAIN = TrainConfig(
    iterations=150, rays_per_batch=256, samples_per_ray=32, resolution_schedule=((0, 32),), log_every=10,
    eval_every=75, eval_frames=3, preview_every=75, checkpoint_every=50, lr_milestones=(100, 140),
)


@pytest.fixture(scope="module")
def synth_dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("synth") / "data"
    write_synthetic_dataset(SynthConfig(frames=30, size=32, samples=96), path, progress=False)
    return path


def make_trainer(dataset: Path, run: Path, train: TrainConfig, motion: str = "sum") -> Trainer:
    config = RunConfig(dataset=str(dataset), preset="cpu", model=ModelConfig(motion=motion), train=train)
    return Trainer.create(dataset, run, config, torch.device("cpu"))


def test_presets_give_their_models_and_keep_them_under_the_overrides(tmp_path):
    cpu = RunConfig.from_preset(tmp_path, "cpu", iterations=20, rays_per_batch=None)
    assert (cpu.model.motion, cpu.model.motion_resolution, cpu.train.iterations) == ("sum", 32, 20)
    assert cpu.train.rays_per_batch == 1024 and cpu.train.rare_frames == 1.0 and cpu.model.mlp_precision == "auto"
    assert cpu.train.matte_weight == 0.5 and TrainConfig().matte_weight == 0.0  # the paper's eq. 8 has none
    assert cpu.train.distortion_weight == 0.0 == TrainConfig().distortion_weight  # a cost in fidelity
    concat = RunConfig.from_preset(tmp_path, "cpu", {"motion": "concat", "mlp_precision": "float32"})
    assert (concat.model.motion, concat.model.motion_resolution, concat.model.mlp_precision) == ("concat", 32,
                                                                                              "float32")
    paper = RunConfig.from_preset(tmp_path, "paper")
    assert paper.model == ModelConfig(motion="concat") and paper.train == TrainConfig()


def read_metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / METRICS_FILE).read_text().splitlines()]


def test_training_beats_untrained_model_and_threshold(synth_dataset, tmp_path):
    trainer = make_trainer(synth_dataset, tmp_path / "run", SMALL_TRAIN)
    untrained = trainer.monitor.evaluate(32)
    assert trainer.train(progress=False) == "done"
    trained = trainer.monitor.evaluate(32)
    assert trained > untrained + 6.0
    assert trained > HELD_OUT_PSNR_THRESHOLD

    metrics = read_metrics(tmp_path / "run")
    assert [m["step"] for m in metrics] == sorted({*range(10, 151, 10), 75})  # every 10 steps, and evaluations
    for key in ("time_s", "loss", "psnr", "lr_grid", "lr_mlp", "resolution"):
        assert all(key in m for m in metrics)
    times = [m["time_s"] for m in metrics]
    assert times == sorted(times) and times[0] > 0
    assert [m["step"] for m in metrics if "eval_psnr" in m] == [75, 150]
    # Learning rates are divided by 3 at each milestone (100 and 140 here).
    by_step = {m["step"]: m for m in metrics}
    assert by_step[90]["lr_grid"] == pytest.approx(1e-2)
    assert by_step[110]["lr_grid"] == pytest.approx(1e-2 / 3)
    assert by_step[150]["lr_mlp"] == pytest.approx(1e-3 / 9)
    assert sorted(p.name for p in (tmp_path / "run" / "previews").iterdir()) == [
        "step_000075.png", "step_000150.png"
    ]
    avatar = load_avatar(tmp_path / "run", torch.device("cpu"))
    assert avatar.config.train == SMALL_TRAIN and not avatar.field.training and avatar.step == 150


def test_resume_continues_the_same_run(synth_dataset, tmp_path, monkeypatch):
    # Threads held where they are: a thread count that follows the machine's load sums in another order.
    monkeypatch.setattr(train_module, "CpuShare", partial(CpuShare, busy_seconds=lambda: None))
    short = replace(SMALL_TRAIN, iterations=24, checkpoint_every=1000, eval_every=1000, preview_every=1000)
    straight = make_trainer(synth_dataset, tmp_path / "straight", short, motion="concat")
    straight.train(progress=False)

    first = make_trainer(synth_dataset, tmp_path / "split", replace(short, iterations=10), motion="concat")
    first.train(progress=False)
    resumed = Trainer.resume(tmp_path / "split", torch.device("cpu"), iterations=24)
    assert resumed.step == 10
    assert resumed.optimizer.state_dict()["state"][0]["step"] == first.optimizer.state_dict()["state"][0]["step"]
    resumed.train(progress=False)

    assert resumed.step == straight.step == 24
    for (name, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), name
    assert [m["step"] for m in read_metrics(tmp_path / "split")] == [10, 20, 24]


def test_resume_drops_metrics_written_after_the_checkpoint(synth_dataset, tmp_path):
    trainer = make_trainer(synth_dataset, tmp_path / "run", replace(SMALL_TRAIN, iterations=20))
    trainer.train(progress=False)
    # As after a crash: lines beyond the checkpoint, and a line cut in half.
    last = read_metrics(tmp_path / "run")[-1]
    with open(tmp_path / "run" / METRICS_FILE, "a") as f:
        f.write(json.dumps({**last, "step": 30}) + "\n" + '{"step": 40, "lo')
    resumed = Trainer.resume(tmp_path / "run", torch.device("cpu"))
    assert resumed.step == 20
    assert [m["step"] for m in read_metrics(tmp_path / "run")] == [10, 20]
    assert (tmp_path / "run" / CHECKPOINT_FILE).exists()
    assert not list((tmp_path / "run").glob(".*.tmp"))  # no temporary files left behind


@pytest.mark.parametrize("box_scale", [0.6, 0.05])  # many pixels hit the box; a few (the whole-frame path)
def test_training_rays_are_drawn_uniformly_among_the_pixels_that_see_the_box(synth_dataset, tmp_path, box_scale):
    from avatarmav.avatar.render import frame_rays

    trainer = make_trainer(synth_dataset, tmp_path / "run", SMALL_TRAIN)
    model, ds = trainer.model, trainer.dataset
    centre = (model.bbox_min + model.bbox_max) / 2
    model.bbox_min.copy_(centre + (model.bbox_min - centre) * box_scale)
    model.bbox_max.copy_(centre + (model.bbox_max - centre) * box_scale)
    intr, pose, pixels = ds.intrinsics_at(32), ds.pose(ds.train_indices[0], trainer.device), trainer.pixels(32)
    hit = frame_rays(intr, pose, pixels, model.bbox_min, model.bbox_max)[1]
    assert 0 < hit.sum() < len(hit)
    counts = torch.zeros(len(pixels))
    for _ in range(40):
        counts += torch.bincount(trainer.sampler.rays_crossing_box(intr, pose, pixels, 256)[0], minlength=len(pixels))
    assert counts[~hit].sum() == 0
    expected = 40 * 256 / hit.sum()
    assert (counts[hit] - expected).abs().max() < 6 * expected**0.5  # Poisson spread around uniform


def test_a_frame_whose_rays_miss_the_box_is_a_clear_error(synth_dataset, tmp_path):
    from avatarmav.core.errors import DatasetError

    trainer = make_trainer(synth_dataset, tmp_path / "run", SMALL_TRAIN)
    trainer.model.bbox_min += 100.0  # far behind the camera's view
    trainer.model.bbox_max += 100.0
    with pytest.raises(DatasetError, match="crosses the canonical box"):
        trainer.sampler.sample(32, trainer.config.train)


def denormal_count(tensor: torch.Tensor) -> int:
    return int(((tensor != 0) & (tensor.abs() < torch.finfo(tensor.dtype).tiny)).sum())


def test_adam_moments_never_stay_denormal(synth_dataset, tmp_path):
    trainer = make_trainer(synth_dataset, tmp_path / "run", SMALL_TRAIN)
    trainer.train_step()
    moments = [state["exp_avg"] for state in trainer.optimizer.state.values()]
    for moment in moments:  # as if every vertex's gradient had stopped long ago: decayed into denormals
        moment.fill_(1e-39)
    trainer.step = CLEAN_MOMENTS_EVERY - 2
    trainer.train_step()
    assert sum(denormal_count(m) for m in moments) > 0  # those still without gradients: 0.9 * 1e-39
    trainer.train_step()  # the step that reaches a multiple of CLEAN_MOMENTS_EVERY
    assert sum(denormal_count(m) for m in moments) == 0
    assert all(m.count_nonzero() > 0 for m in moments)  # the moments of vertices with gradients stay


def test_only_vanishing_moments_are_zeroed():
    weight = torch.nn.Parameter(torch.zeros(5))
    optimizer = torch.optim.Adam([weight])
    weight.grad = torch.ones(5)
    optimizer.step()
    values = torch.tensor([1e-39, -1e-31, 1e-30, -1e-5, 0.3])
    optimizer.state[weight]["exp_avg"].copy_(values)
    optimizer.state[weight]["exp_avg_sq"].copy_(values.abs())
    zero_vanishing_moments(optimizer)
    expected = torch.tensor([0.0, 0.0, 1e-30, -1e-5, 0.3])
    assert torch.equal(optimizer.state[weight]["exp_avg"], expected)
    assert torch.equal(optimizer.state[weight]["exp_avg_sq"], expected.abs())


def test_the_held_out_estimate_spreads_over_the_held_out_frames_and_is_close_to_whole_frames(synth_dataset, tmp_path):
    trainer = make_trainer(synth_dataset, tmp_path / "run", replace(SMALL_TRAIN, iterations=60, eval_frames=3,
                                                                     eval_pixels=256))
    trainer.train(progress=False)
    held_out = trainer.dataset.eval_indices
    picks = trainer.monitor.eval_indices()
    assert picks[0] == held_out[0] and picks[-1] == held_out[-1] and len(picks) == 3
    estimate = trainer.monitor.evaluate(32)
    assert estimate == trainer.monitor.evaluate(32)  # the same pixels every time
    whole = replace(trainer.config.train, eval_pixels=None)
    trainer.config = replace(trainer.config, train=whole)
    assert abs(estimate - trainer.monitor.evaluate(32)) < 1.0  # 256 of 1024 pixels per frame


def test_focus_rays_are_drawn_in_the_eyes_and_mouth(synth_dataset, tmp_path):
    trainer = make_trainer(synth_dataset, tmp_path / "run", replace(SMALL_TRAIN, focus_share=0.5))
    n = trainer.dataset.num_frames
    boxes = torch.tensor([[4.0, 10.0, 12.0, 14.0], [20.0, 10.0, 28.0, 14.0], [12.0, 20.0, 20.0, 26.0]])
    trainer.dataset.focus_boxes = boxes.expand(n, 3, 4).clone()  # in native (32 px) pixels
    frame, width = trainer.dataset.train_indices[0], 16  # at half the native width the boxes halve
    intr = trainer.dataset.intrinsics_at(width)
    idx, rays = trainer.sampler.focus_rays(frame, intr, trainer.dataset.pose(frame), 300)
    assert 250 < len(idx) <= 300 and len(rays) == len(idx)  # nearly all of them cross the canonical box
    u, v = idx % width, idx // width
    half = boxes / 2
    inside = torch.zeros(len(idx), dtype=torch.bool)
    for b in half:
        inside |= (u >= b[0].floor()) & (u < b[2]) & (v >= b[1].floor()) & (v < b[3])
    assert inside.all()
    assert {int(i) for i in torch.bucketize(u.float(), torch.tensor([8.0]))} == {0, 1}  # both eyes and more
    rays, target, _ = trainer.sampler.sample(width, trainer.config.train)
    assert len(rays) == len(target) == SMALL_TRAIN.rays_per_batch
    trainer.dataset.focus_boxes = None  # a dataset without landmarks: every ray is drawn uniformly
    assert len(trainer.sampler.focus_rays(frame, intr, trainer.dataset.pose(frame), 300)[0]) == 0
    assert len(trainer.sampler.sample(width, trainer.config.train)[0]) == SMALL_TRAIN.rays_per_batch


@pytest.mark.parametrize("term", ["matte", "distortion"])
def test_the_matte_and_distortion_losses_add_their_weighted_terms(term, synth_dataset, tmp_path):
    losses = {}
    for weight in (0.0, 2.0):  # same seed, same batch: only the term differs
        trainer = make_trainer(synth_dataset, tmp_path / f"run{weight}",
                               replace(SMALL_TRAIN, **{f"{term}_weight": weight}))
        losses[weight] = trainer.train_step()["loss"]
    reference = make_trainer(synth_dataset, tmp_path / "reference", SMALL_TRAIN)
    cfg = reference.config.train
    rays, target, expression = reference.sampler.sample(32, cfg)
    out = render_rays(reference.model, rays, expression, cfg.samples_per_ray, stratified=True,
                      generator=reference.generator)
    if term == "matte":  # the L1 between ray opacity and the matte
        matte = target[:, 3]
        assert 0 < float(matte.mean()) < 1  # the batch holds head and background
        value = float((out.alpha.detach() - matte).abs().mean())
        assert value > 0.05  # the initial fog is not the matte
    else:  # the spread of each ray's weights
        value = float(out.distortion.detach().mean())
        assert value > 0.01  # the initial fog spreads them along the rays
    assert losses[2.0] - losses[0.0] == pytest.approx(2.0 * value, rel=1e-3)


def test_rare_expressions_are_drawn_more_often(synth_dataset, tmp_path):
    trainer = make_trainer(synth_dataset, tmp_path / "run", replace(SMALL_TRAIN, rare_frames=1.0))
    train = trainer.dataset.train_indices
    trainer.dataset.expressions[train[3]] *= 4.0  # one frame with a rare expression, far from the usual ones
    norms = trainer.dataset.expressions[train].square().sum(-1)
    weights = trainer.sampler.frame_weights(trainer.config.train.rare_frames)
    assert torch.allclose(weights, 1 + norms / norms.mean())
    counts = torch.bincount(torch.multinomial(weights, 20_000, replacement=True, generator=trainer.generator),
                            minlength=len(train)).float()
    expected = 20_000 * weights / weights.sum()
    assert ((counts - expected).abs() < 5 * expected.sqrt()).all()
    assert counts[3] > 3 * counts.median()  # drawn several times as often as a usual frame
    assert len(trainer.sampler.sample(32, trainer.config.train)[0]) == SMALL_TRAIN.rays_per_batch


def test_the_finish_gives_half_of_each_last_step_to_the_rarest_frames(synth_dataset, tmp_path):
    cfg = replace(SMALL_TRAIN, rare_frames=1.0, finish_steps=40, finish_share=0.1)
    assert [cfg.finishing(step) for step in (0, 109, 110, 149)] == [False, False, True, True]  # the last 40 of 150
    assert [replace(cfg, iterations=20).finishing(step) for step in (9, 10)] == [False, True]  # at most half
    assert not any(replace(cfg, finish_steps=0).finishing(step) for step in range(150))
    trainer = make_trainer(synth_dataset, tmp_path / "run", cfg)
    train = trainer.dataset.train_indices
    for frame, gain in ((train[3], 4.0), (train[7], 3.0)):  # two rare expressions, far from the usual ones
        trainer.dataset.expressions[frame] *= gain
    norms = trainer.dataset.expressions[train].square().sum(-1)
    rarest = trainer.sampler.rarest(cfg.finish_share)
    assert len(rarest) == round(0.1 * len(train)) and {train[3], train[7]} <= set(rarest)
    assert rarest == sorted(train[i] for i in norms.argsort(descending=True)[:len(rarest)].tolist())

    def frame_of(expression: torch.Tensor) -> int:
        return next(frame for frame in train if torch.equal(expression, trainer.dataset.expressions[frame]))

    steps = [trainer.sampler.step_batches(32, cfg, finishing=True) for _ in range(60)]
    assert all([len(rays) for rays, _, _ in step] == [128, 128] for step in steps)  # half and half
    assert {frame_of(step[0][2]) for step in steps} == set(rarest)  # every one of the rarest, and only them
    assert len({frame_of(step[1][2]) for step in steps}) > len(rarest)  # the other half drawn as before
    assert [len(rays) for rays, _, _ in trainer.sampler.step_batches(32, cfg, finishing=False)] == [256]
    asked = []
    step_batches = trainer.sampler.step_batches
    trainer.sampler.step_batches = lambda width, cfg, finishing: asked.append(finishing) or step_batches(
        width, cfg, finishing)
    trainer.train_step()
    trainer.step = 110
    trainer.train_step()
    assert asked == [False, True]
