"""The avatar follows the expressions it is driven with: on the synthetic head, whose theta_2 closes the eyes, a
briefly trained avatar closes its eyes on held-out frames about as far as the ground truth does."""

from __future__ import annotations

import numpy as np
import torch

from avatarmav.avatar.config import ModelConfig, RunConfig, SynthConfig, TrainConfig
from avatarmav.avatar.render import render_image
from avatarmav.avatar.synth import render_scene, write_synthetic_dataset
from avatarmav.avatar.train import Trainer

SIZE = 48
BLINK = 2  # the scene's coefficient that closes the eyes (synth.py)
SYNTH = SynthConfig(frames=60, size=SIZE, samples=64, fps=5.0, seed=1, expression_dim=4)  # 9 held-out frames
# A quarter of the rays in the eyes and the mouth (the default focus_share, synth.FOCUS_PARTS): with every ray
# drawn uniformly the same training reached 0.2 to 0.5 of the ground truth's amplitude (docs/training.md,
# "Where the rays go").
TRAIN = TrainConfig(iterations=600, rays_per_batch=256, samples_per_ray=32, resolution_schedule=((0, SIZE),),
                    log_every=100, eval_every=1000, preview_every=1000, checkpoint_every=1000)
MODEL = ModelConfig(motion="sum", expression_dim=4, appearance_resolution=32)


def grey(rgb: torch.Tensor) -> torch.Tensor:
    return rgb[..., :3].float().mean(-1)


def test_the_eyes_close_on_held_out_frames_as_far_as_the_ground_truth(tmp_path):
    write_synthetic_dataset(SYNTH, tmp_path / "data", progress=False)
    config = RunConfig(dataset=str(tmp_path / "data"), preset="cpu", model=MODEL, train=TRAIN)
    trainer = Trainer.create(tmp_path / "data", tmp_path / "run", config, torch.device("cpu"))
    trainer.train(progress=False)
    ds, model = trainer.dataset, trainer.model.eval()
    intr = ds.intrinsics
    truth, rendered, thetas = [], [], []
    for frame in ds.eval_indices:
        pose, theta = ds.pose(frame), ds.expressions[frame]
        # The eyes in this frame: where the scene changes between open and closed eyes, the rest as it is.
        open_, closed = theta.clone(), theta.clone()
        open_[BLINK], closed[BLINK] = -3.0, 3.0
        change = grey(render_scene(intr, pose, open_, SYNTH.samples)) - grey(render_scene(intr, pose, closed,
                                                                                     SYNTH.samples))
        eyes = change.abs() > 0.3 * change.abs().max()
        truth.append(float(grey(ds.images[frame])[eyes].mean()) / 255.0)
        image = render_image(model, intr, pose, theta, TRAIN.samples_per_ray, grid=trainer.grid)["rgb"]
        rendered.append(float(image.mean(-1)[eyes].mean()))
        thetas.append(float(theta[BLINK]))
    truth, rendered = np.array(truth), np.array(rendered)
    assert np.ptp(thetas) > 1.0  # the held-out frames do blink
    assert np.corrcoef(rendered, truth)[0, 1] > 0.8
    assert np.ptp(rendered) >= 0.7 * np.ptp(truth), (np.ptp(rendered), np.ptp(truth))
