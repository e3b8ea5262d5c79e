"""The avatar stage's settings, without torch (the command line derives its flags from them and checks a value in
an instant, app/cli.py): the model (:class:`ModelConfig`, its empty-space skipping :class:`OccupancyConfig`), the
optimisation (:class:`TrainConfig`, defaults the paper's recipe), the presets, what a run is made from
(:class:`RunConfig`, saved as the run folder's ``config.json``, runfolder.py) and the synthetic dataset
(:class:`SynthConfig`).

Training (train.py) reads them; so do eval, render and the report, through runfolder.py, without training's code.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import Field

from ..core.datasetformat import DEFAULT_EVAL_FRACTION, DEFAULT_EXPRESSION_DIM, MAX_EXPRESSION_DIM
from ..core.errors import RunError
from ..core.validation import (NO_FLAG, FieldOfView, Flag, Fraction, ImageSide, NonNegativeFloat, NonNegativeInt,
                               PositiveInt, Probability, Seed, config, parse_json)

MotionKind = Literal["concat", "sum", "mlp", "direct", "none"]
MOTION_KINDS: tuple[str, ...] = get_args(MotionKind)
Precision = Literal["auto", "float32", "bfloat16"]
PRECISIONS: tuple[str, ...] = get_args(Precision)
Width = Annotated[int, Field(ge=1, le=4096)]  # channels or MLP units
Depth = Annotated[int, Field(ge=0, le=16)]  # hidden layers
GridCells = Annotated[int, Field(ge=1, le=512)]  # cells per axis of a voxel grid
LearningRate = Annotated[float, Field(gt=0, le=10)]
TrainWidth = Annotated[int, Field(ge=1, le=8192)]
Degrees = Annotated[float, Field(ge=0, le=60)]
RENDER_CHUNK = 8192  # rays per pass of a full-image render (render.py)


def grid_vertices(cells: int, levels: int) -> int:
    """Vertices per axis for a grid of ``cells`` cells that subsamples cleanly over ``levels`` levels."""
    step = 2 ** (levels - 1)
    if cells % step:
        raise ValueError(f"a grid of {cells} cells cannot be subsampled {levels} times (needs a multiple of {step})")
    return cells + 1


@config
class ModelConfig:
    """Model hyper-parameters; defaults are the paper's (section 4.1). Resolutions count cells per axis."""

    # concat (the paper), sum (the authors' code), or an ablation: mlp, direct, none (no decoupling)
    motion: MotionKind = "concat"
    # expression coefficients per frame, as many as the dataset has
    expression_dim: Annotated[int, Field(ge=1, le=MAX_EXPRESSION_DIM)] = DEFAULT_EXPRESSION_DIM
    appearance_channels: Width = 4  # feature channels of the appearance grid
    appearance_resolution: GridCells = 64  # cells per axis of the appearance grid
    motion_channels: Width = 2  # feature channels of each motion voxel grid
    motion_resolution: GridCells = 16  # cells per axis of each motion voxel grid
    interp_levels: Annotated[int, Field(ge=1, le=8)] = 3  # K of K-distance interpolation
    n_freqs: Annotated[int, Field(ge=0, le=16)] = 4  # positional encoding frequencies (features, view directions)
    # positional encoding frequencies of the `sum` motion's f_d input, the motion features; None: n_freqs, as the
    # authors' code (the `cpu` preset: 0, docs/model.md)
    motion_freqs: Annotated[int | None, Field(ge=0, le=16)] = None
    mlp_width: Width = 64  # units of the hidden layers of F_a and f_d
    mlp_depth: Depth = 1  # hidden layers: the paper's "2-layer" MLPs are two linear layers (as the authors' code)
    deform_mlp_width: Width = 128  # the "mlp" ablation's deformation network: "4-layer", 128 units
    deform_mlp_depth: Depth = 3  # its hidden layers
    sum_offset_scale: Annotated[float, Field(gt=0, le=100)] = 0.1  # "sum" scales f_d's output (the authors' code)
    density_shift: Annotated[float, Field(ge=-100, le=100)] = -1.0  # sigma = softplus(raw + shift): thin fog at start
    # cells per axis of the empty-space-skipping grid (occupancy.py): the model's, as it shapes the grid saved with
    # it (checkpoint, export); when and how training keeps the grid is TrainConfig.occupancy's
    occupancy_resolution: GridCells = 64
    # the MLPs' matrix products: auto (bfloat16 on a CPU with bfloat16 instructions, AVX512-BF16 or AMX, float32
    # elsewhere), float32 or bfloat16 (docs/model.md, "Performance notes")
    mlp_precision: Annotated[Precision, Flag("--precision")] = "auto"

    def __post_init__(self) -> None:
        for cells in (self.appearance_resolution, self.motion_resolution):
            grid_vertices(cells, self.interp_levels)  # a ValueError when the levels do not divide the grid


@config
class OccupancyConfig:
    """When and how the grid is kept during training (its resolution is the model's).

    ``min_opacity``: a cell whose density gives less opacity than this over one cell length is empty
    (Instant-NGP's threshold; the thin fog left there no longer renders, and training proceeds without it).
    """

    min_opacity: Probability = 0.01  # a cell of less opacity over its own length is empty
    decay: Annotated[float, Field(gt=0, le=1)] = 0.95  # of the running maxima, per update
    update_every: PositiveInt = 16  # training steps between updates
    warmup: NonNegativeInt = 128  # steps before the first update (the field starts as fog; the head has formed by then)
    expressions: PositiveInt = 4  # training expressions per update (for the offsets and the appearance MLP's input)
    offset_resolution: Annotated[int, Field(ge=1, le=256)] = 32  # cells per axis where offsets are measured
    # After `full_updates` updates each cell is measured in turn, every `explore_every`-th update, and at every
    # update the `appearance` cells that could leave it before their turn: all but those inside the dense
    # region (with every neighbour dense) far enough above the threshold to stay dense until their turn.
    # Empty cells only need looking at now and then for density that appears there (found within
    # `explore_every` updates).
    full_updates: NonNegativeInt = 8
    explore_every: PositiveInt = 4  # after full_updates, each cell is measured every this many updates
    # Training skips occupied cells where every training ray's transmittance was below `min_transmittance` (a
    # decaying running maximum, `seen_decay` per update: a cell seen at transmittance 1 stays seen for 14 updates)
    min_transmittance: Probability = 1e-4
    seen_decay: Annotated[float, Field(ge=0, lt=1)] = 0.5  # of that running maximum, per update


@config
class TrainConfig:
    """Optimisation settings. Defaults are the paper's recipe (section 4.1): the ``paper`` preset."""

    iterations: Annotated[int, Field(ge=1, le=10**8)] = 10_000  # total iterations
    rays_per_batch: Annotated[PositiveInt, Flag("--rays")] = 4096  # rays of one frame per iteration
    samples_per_ray: Annotated[PositiveInt, Flag("--samples")] = 64  # samples per ray
    ray_chunk: PositiveInt | None = None  # rays per forward/backward pass; None: 1024 on a CPU, the batch on a GPU
    lr_grid: LearningRate = 1e-2  # Adam's learning rate of the voxel grids
    lr_mlp: LearningRate = 1e-3  # Adam's learning rate of the MLPs
    lr_milestones: tuple[NonNegativeInt, ...] = (500, 2000)
    lr_factor: Annotated[float, Field(gt=0, le=10)] = 1.0 / 3.0  # both rates are multiplied by this at each milestone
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
    log_every: PositiveInt = 10  # iterations between lines of metrics.jsonl
    eval_every: PositiveInt = 1000  # held-out PSNR, estimated (monitor.HeldOutMonitor)
    eval_frames: PositiveInt = 8  # held-out frames it is estimated on, spread over all of them
    eval_pixels: PositiveInt | None = 4096  # pixels of each, drawn once; None: whole frames
    # of each batch's rays drawn in the dataset's focus boxes, the eyes and the mouth (sampler.RaySampler)
    focus_share: Fraction = 0.25
    # frames drawn with weight 1 + rare_frames * |theta|^2 / mean |theta|^2 (sampler.RaySampler): the rare
    # expressions (a blink, a wide-open mouth) more often; 0: every training frame equally often
    rare_frames: NonNegativeFloat = 0.0
    # the last finish_steps iterations (at most half of them) give half of each step's rays to one of the rarest
    # training frames and half to a frame drawn as before (sampler.RaySampler): the eyes close at the blinks and
    # the mouth opens wider (docs/training.md, "A closed eye"); 0: no finish
    finish_steps: NonNegativeInt = 0
    finish_share: Fraction = 0.03  # of the training frames, those of largest |theta|^2, the finish's rarest
    preview_every: PositiveInt = 1000  # iterations between preview images (previews/)
    checkpoint_every: PositiveInt = 500  # iterations between checkpoints (also every checkpoint_minutes and on stop)
    checkpoint_minutes: Annotated[float, Field(gt=0, le=1e6)] = 2.0  # also checkpoint at least this often
    seed: Seed = 0  # random seed
    # empty-space skipping (model/occupancy.py); None: every sample is evaluated (the plain version)
    occupancy: OccupancyConfig | None = field(default_factory=OccupancyConfig)

    def __post_init__(self) -> None:
        if not any(start == 0 for start, _ in self.resolution_schedule):
            raise ValueError("resolution_schedule must give the width of step 0")

    def finishing(self, step: int) -> bool:
        """Whether ``step`` (0-based) is one of the finish's, the last ``finish_steps`` (at most half the run)."""
        return step >= self.iterations - min(self.finish_steps, self.iterations // 2)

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


@dataclass(frozen=True)
class Recipe:
    """A preset: the model and the optimisation it trains with."""

    model: ModelConfig
    train: TrainConfig


PRESETS: dict[str, Recipe] = {
    "paper": Recipe(ModelConfig(motion="concat"), TrainConfig()),
    # Two CPU cores: a quarter of the rays, all at 256 px; 3000 steps, 3 to 5 minutes of training here: twice the
    # 1500 of before gave +0.07 to +0.69 dB on every clip and seed, 6000 little more (docs/training.md, "The
    # iteration budget"). The last 200 on the rarest frames: at 3000 steps this finish moves held-out PSNR by -0.14 to
    # +0.15 dB and a driven blink closes the avatar's eyes (docs/training.md, "A closed eye").
    # Rare expressions drawn more often: the eyes and the mouth follow better (docs/training.md). The matte loss
    # clears fog, so that fewer samples are evaluated (docs/training.md, "Speed on every clip"). The authors'
    # code's `sum` motion with its 32^3 motion grids: on 2 CPU cores `sum` reached the same held-out PSNR per
    # iteration as `concat` at 1.7x fewer seconds per iteration, and with 32^3 grids instead of 16^3 the eyes
    # follow the person's (docs/training.md, "Expression fidelity"); f_d sees the motion features without their
    # positional encoding: held-out PSNR -0.14 to +0.60 dB on seven clips (+0.16 on average), and the held-out eyes
    # close at 15 of 16 closed frames, 7 before (docs/training.md, "Where the held-out PSNR goes").
    "cpu": Recipe(ModelConfig(motion="sum", motion_resolution=32, motion_freqs=0), TrainConfig(
        iterations=3000, rays_per_batch=1024, samples_per_ray=64, resolution_schedule=((0, 256),),
        log_every=10, eval_every=500, preview_every=500, checkpoint_every=250, rare_frames=1.0, matte_weight=0.5,
        finish_steps=200,
    )),
}
Preset = Literal[tuple(PRESETS)]
DEFAULT_PRESET = "paper"  # of `avatarmav train` (`avatarmav run` picks by the device: app/pipeline.py)


@config
class RunConfig:
    """Everything a run was made from; saved as ``config.json`` in the run folder."""

    dataset: Annotated[str, Field(min_length=1), NO_FLAG]
    # paper: the paper's recipe, 10k iterations of 4096 rays; cpu: 3000 iterations of 1024 rays at 256 px for a
    # laptop CPU
    preset: Preset
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # Set when the run folder is made (train.Trainer.create): they bind the run's checkpoints to this run and the
    # run to the dataset it was made from. None in runs made before they existed.
    run_id: Annotated[str | None, NO_FLAG] = None
    dataset_fingerprint: Annotated[str | None, NO_FLAG] = None  # dataset.fingerprint of its dataset.json

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_preset(dataset: Path, preset: str, model: dict | None = None, **overrides) -> "RunConfig":
        """A preset's recipe with the given :class:`TrainConfig` fields replaced and its :class:`ModelConfig` with
        the fields of ``model``; None values are ignored."""
        train_cfg = replace(PRESETS[preset].train, **{k: v for k, v in overrides.items() if v is not None})
        model = replace(PRESETS[preset].model, **{k: v for k, v in (model or {}).items() if v is not None})
        return RunConfig(dataset=str(Path(dataset).resolve()), preset=preset, model=model, train=train_cfg)

    @staticmethod
    def from_json(text: str | bytes, what: str) -> "RunConfig":
        """Parse and check a saved config (``what`` names it in errors, RunError)."""
        return parse_json(RunConfig, text, what, RunError)


ACTIVE_COEFFICIENTS = 4  # theta_0..theta_3 act on the scene, the rest do not


@config
class SynthConfig:
    """Settings of ``avatarmav synth``."""

    frames: Annotated[int, Field(ge=1, le=100_000)] = 100  # number of frames
    size: ImageSide = 128  # square image side, pixels
    # expression coefficients per frame
    expression_dim: Annotated[int, Field(ge=ACTIVE_COEFFICIENTS, le=MAX_EXPRESSION_DIM)] = DEFAULT_EXPRESSION_DIM
    fov_degrees: FieldOfView = 30.0  # horizontal field of view of the camera, degrees
    # outside the box (its corners are 2.2 units from the origin), close enough to fill the frame
    camera_distance: Annotated[float, Field(ge=2.5, le=100)] = 4.5
    max_yaw_degrees: Degrees = 20.0  # the head turns this far to each side
    max_pitch_degrees: Degrees = 10.0  # and nods this far
    samples: Annotated[int, Field(ge=1, le=4096)] = 128  # ray-marching samples per ray for the ground truth
    fps: Annotated[float, Field(gt=0, le=1000)] = 25.0  # frame rate written in the dataset
    seed: Seed = 0  # motion seed
    eval_fraction: Fraction = DEFAULT_EVAL_FRACTION  # share of frames at the end held out for evaluation
