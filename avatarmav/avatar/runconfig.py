"""What a run is made from (saved as the run folder's ``config.json``, runfolder.py): the dataset, the model's
and the optimisation's settings (:class:`TrainConfig`, defaults the paper's recipe) and the presets.

Training (train.py) reads it; so do eval, render and the report, through runfolder.py, without training's code.
"""

from __future__ import annotations

from dataclasses import asdict, field, replace
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from ..core.errors import RunError
from ..core.validation import Fraction, NonNegativeFloat, NonNegativeInt, PositiveInt, Seed, config, parse_json
from .model import ModelConfig
from .model.occupancy import OccupancyConfig

LearningRate = Annotated[float, Field(gt=0, le=10)]
TrainWidth = Annotated[int, Field(ge=1, le=8192)]


@config
class TrainConfig:
    """Optimisation settings. Defaults are the paper's recipe (section 4.1): the ``paper`` preset."""

    iterations: Annotated[int, Field(ge=1, le=10**8)] = 10_000  # total iterations
    rays_per_batch: PositiveInt = 4096  # rays of one frame per iteration
    samples_per_ray: PositiveInt = 64  # samples per ray
    ray_chunk: PositiveInt | None = None  # rays per forward/backward pass; None: 1024 on a CPU, the batch on a GPU
    lr_grid: LearningRate = 1e-2
    lr_mlp: LearningRate = 1e-3
    lr_milestones: tuple[NonNegativeInt, ...] = (500, 2000)
    lr_factor: Annotated[float, Field(gt=0, le=10)] = 1.0 / 3.0
    offset_weight: Annotated[float, Field(ge=0, le=1e6)] = 0.01  # lambda of eq. 8
    # weight of the L1 loss between a ray's opacity and the matte (not in the paper): clears the fog around the
    # head, so that empty-space skipping keeps fewer samples (docs/training.md, "Speed on every clip"); 0: eq. 8 alone
    matte_weight: Annotated[float, Field(ge=0, le=1e6)] = 0.0
    # weight of mip-NeRF 360's distortion loss (not in the paper): the head's density gathers into a surface, so
    # that training and renders evaluate fewer samples, at a cost in fidelity (docs/training.md, "Surfaces
    # instead of a translucent head"); 0: none
    distortion_weight: Annotated[float, Field(ge=0, le=1e6)] = 0.0
    # (first step, image width) pairs: 256 px, then 512 px from step 6000
    resolution_schedule: tuple[tuple[NonNegativeInt, TrainWidth], ...] = ((0, 256), (6000, 512))
    log_every: PositiveInt = 10
    eval_every: PositiveInt = 1000  # held-out PSNR, estimated (train.HeldOutMonitor)
    eval_frames: PositiveInt = 8  # held-out frames it is estimated on, spread over all of them
    eval_pixels: PositiveInt | None = 4096  # pixels of each, drawn once; None: whole frames
    # of each batch's rays drawn in the dataset's focus boxes, the eyes and the mouth (train.RaySampler)
    focus_share: Fraction = 0.25
    # frames drawn with weight 1 + rare_frames * |theta|^2 / mean |theta|^2 (train.RaySampler): the rare
    # expressions (a blink, a wide-open mouth) more often; 0: every training frame equally often
    rare_frames: NonNegativeFloat = 0.0
    preview_every: PositiveInt = 1000
    checkpoint_every: PositiveInt = 500  # iterations between checkpoints (also every checkpoint_minutes and on stop)
    checkpoint_minutes: Annotated[float, Field(gt=0, le=1e6)] = 2.0  # also checkpoint at least this often
    seed: Seed = 0  # random seed
    # empty-space skipping (model/occupancy.py); None: every sample is evaluated (the plain version)
    occupancy: OccupancyConfig | None = field(default_factory=OccupancyConfig)

    def __post_init__(self) -> None:
        if not any(start == 0 for start, _ in self.resolution_schedule):
            raise ValueError("resolution_schedule must give the width of step 0")

    def resolution_at(self, step: int, native_width: int) -> int:
        """Training image width at ``step``, never above the dataset's own (upsampled targets add nothing)."""
        scheduled = max((start, width) for start, width in self.resolution_schedule if start <= step)[1]
        return min(scheduled, native_width)

    def final_width(self, native_width: int) -> int:
        """The width of the last step (``iterations - 1``): what eval scores and render draws by default."""
        return self.resolution_at(self.iterations - 1, native_width)

    def widths(self, native_width: int) -> list[int]:
        """Every image width the run trains at."""
        return sorted({self.resolution_at(start, native_width) for start, _ in self.resolution_schedule})


PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    # Two CPU cores: a quarter of the rays, all at 256 px; under 2 minutes of training here (docs/pipeline.md).
    # Rare expressions drawn more often: the eyes and the mouth follow better (docs/training.md). The matte loss
    # clears fog, so that fewer samples are evaluated (docs/training.md, "Speed on every clip").
    "cpu": TrainConfig(
        iterations=1500, rays_per_batch=1024, samples_per_ray=64, resolution_schedule=((0, 256),),
        log_every=10, eval_every=500, preview_every=500, checkpoint_every=250, rare_frames=1.0, matte_weight=0.5,
    ),
}
Preset = Literal[tuple(PRESETS)]
DEFAULT_PRESET = "paper"  # of `avatarmav train` (`avatarmav run` picks by the device: app/pipeline.py)

# The model each preset uses (--motion may name another variant). `paper`: the paper's. `cpu`: the authors'
# code's `sum` motion with its 32^3 motion grids: on 2 CPU cores `sum` reached the same held-out PSNR per
# iteration as `concat` at 1.7x fewer seconds per iteration, and with 32^3 grids instead of 16^3 the eyes
# follow the person's (docs/training.md, "Expression fidelity").
PRESET_MODELS: dict[str, ModelConfig] = {
    "paper": ModelConfig(motion="concat"),
    "cpu": ModelConfig(motion="sum", motion_resolution=32),
}


@config
class RunConfig:
    """Everything a run was made from; saved as ``config.json`` in the run folder."""

    dataset: Annotated[str, Field(min_length=1)]
    # paper: the paper's recipe, 10k iterations of 4096 rays; cpu: 1500 iterations of 1024 rays at 256 px for a
    # laptop CPU
    preset: Preset
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # Set when the run folder is made (train.Trainer.create): they bind the run's checkpoints to this run and the
    # run to the dataset it was made from. None in runs made before they existed.
    run_id: str | None = None
    dataset_fingerprint: str | None = None  # dataset.fingerprint of its dataset.json

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_preset(dataset: Path, preset: str, motion: str | None = None, mlp_precision: str | None = None,
                    **overrides) -> "RunConfig":
        """A preset's recipe with the given :class:`TrainConfig` fields replaced (None values are ignored), the
        preset's model with ``motion`` and ``mlp_precision`` replaced where given."""
        train_cfg = replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
        given = {"motion": motion, "mlp_precision": mlp_precision}
        model = replace(PRESET_MODELS[preset], **{k: v for k, v in given.items() if v is not None})
        return RunConfig(dataset=str(Path(dataset).resolve()), preset=preset, model=model, train=train_cfg)

    @staticmethod
    def from_json(text: str | bytes, what: str) -> "RunConfig":
        """Parse and check a saved config (``what`` names it in errors, RunError)."""
        return parse_json(RunConfig, text, what, RunError)
