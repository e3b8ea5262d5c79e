"""Training an avatar on a tracked dataset (paper section 3.2 and 4.1), resumable and crash-safe.

A run folder (its layout: runfolder.py, docs/training.md) holds:
    config.json     the dataset path and fingerprint, ModelConfig and TrainConfig: enough to reproduce the run
    checkpoint.pt   model, optimiser, scheduler and sampler state at the last saved step (atomic writes), and
                    the config it belongs to
    metrics.jsonl   one JSON line per logged step
    previews/       GT | render PNGs of a held-out frame now and then

Everything read back from a run folder is checked first (docs/safety.md): the config's types and ranges, the
checkpoint tensors-only and bound to the config (the same settings, run id and dataset fingerprint), every
metrics line, and the dataset against the fingerprint the run was made with.
"""

from __future__ import annotations

import json
import math
import time
import uuid
from dataclasses import asdict, field, replace
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
from PIL import Image
from pydantic import Field, with_config
from tqdm import tqdm
from typing_extensions import NotRequired, TypedDict

from .dataset import TrackedDataset, load_dataset
from .errors import ConfigError, DatasetError, RunError
from .fileio import (
    atomic_path, check_output_folder, first_line, load_tensors, mark_folder, read_file, write_json,
)
from .geometry import pixel_grid
from .model import AvatarField, ModelConfig
from .model.field import sample_bytes, state_bytes
from .model.occupancy import CHUNK as REFRESH_CHUNK
from .model.occupancy import OccupancyConfig, refresh_occupancy
from .render import Rays, frame_rays, render_pixels, render_rays, to_uint8
from .resources import require_memory, require_space
from .runfolder import CHECKPOINT_FILE, CONFIG_FILE, METRICS_FILE, PREVIEWS_DIR, RUN_FOLDER
from .validation import (
    STRICT, Fraction, NonNegativeFloat, NonNegativeInt, PositiveInt, Seed, config, differences, parse_json,
)

LearningRate = Annotated[float, Field(gt=0, le=10)]
TrainWidth = Annotated[int, Field(ge=1, le=8192)]


@config
class TrainConfig:
    """Optimisation settings. Defaults are the paper's recipe (section 4.1): the ``paper`` preset."""

    iterations: Annotated[int, Field(ge=1, le=10**8)] = 10_000
    rays_per_batch: PositiveInt = 4096  # rays of one frame per iteration
    samples_per_ray: PositiveInt = 64
    ray_chunk: PositiveInt | None = None  # rays per forward/backward pass; None: 1024 on a CPU, the batch on a GPU
    lr_grid: LearningRate = 1e-2
    lr_mlp: LearningRate = 1e-3
    lr_milestones: tuple[NonNegativeInt, ...] = (500, 2000)
    lr_factor: Annotated[float, Field(gt=0, le=10)] = 1.0 / 3.0
    offset_weight: Annotated[float, Field(ge=0, le=1e6)] = 0.01  # lambda of eq. 8
    # (first step, image width) pairs: 256 px, then 512 px from step 6000
    resolution_schedule: tuple[tuple[NonNegativeInt, TrainWidth], ...] = ((0, 256), (6000, 512))
    log_every: PositiveInt = 10
    eval_every: PositiveInt = 1000  # held-out PSNR, estimated (Trainer.evaluate)
    eval_frames: PositiveInt = 8  # held-out frames it is estimated on, spread over all of them
    eval_pixels: PositiveInt | None = 4096  # pixels of each, drawn once; None: whole frames
    # of each batch's rays drawn in the dataset's focus boxes, the eyes and the mouth (Trainer._focus_rays)
    focus_share: Fraction = 0.25
    # frames drawn with weight 1 + rare_frames * |theta|^2 / mean |theta|^2 (Trainer._frame_weights): the rare
    # expressions (a blink, a wide-open mouth) more often; 0: every training frame equally often
    rare_frames: NonNegativeFloat = 0.0
    preview_every: PositiveInt = 1000
    checkpoint_every: PositiveInt = 500
    checkpoint_minutes: Annotated[float, Field(gt=0, le=1e6)] = 2.0  # also checkpoint at least this often
    seed: Seed = 0
    # empty-space skipping (model/occupancy.py); None: every sample is evaluated (the plain version)
    occupancy: OccupancyConfig | None = field(default_factory=OccupancyConfig)

    def __post_init__(self) -> None:
        if not any(start == 0 for start, _ in self.resolution_schedule):
            raise ValueError("resolution_schedule must give the width of step 0")

    def resolution_at(self, step: int, native_width: int) -> int:
        """Training image width at ``step``, never above the dataset's own (upsampled targets add nothing)."""
        scheduled = max((start, width) for start, width in self.resolution_schedule if start <= step)[1]
        return min(scheduled, native_width)

    def widths(self, native_width: int) -> list[int]:
        """Every image width the run trains at."""
        return sorted({self.resolution_at(start, native_width) for start, _ in self.resolution_schedule})


PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    # Two CPU cores: a quarter of the rays, all at 256 px; under 2 minutes of training here (docs/pipeline.md).
    # Rare expressions drawn more often: the eyes and the mouth follow better (docs/training.md).
    "cpu": TrainConfig(
        iterations=1500, rays_per_batch=1024, samples_per_ray=64, resolution_schedule=((0, 256),),
        log_every=10, eval_every=500, preview_every=500, checkpoint_every=250, rare_frames=1.0,
    ),
}
Preset = Literal[tuple(PRESETS)]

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
    preset: Preset
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    # Set when the run folder is made (Trainer.create): they bind the run's checkpoints to this run and the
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
    def from_json(text: str | bytes, what: str = CONFIG_FILE) -> "RunConfig":
        """Parse and check a saved config (``what`` names it in errors, RunError)."""
        return parse_json(RunConfig, text, what, RunError)


DEVICES = "cpu, cuda, cuda:N or auto"


def resolve_device(name: str) -> torch.device:
    """``auto`` (a GPU when present), ``cpu``, ``cuda`` or ``cuda:N``; ConfigError for anything else."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    kind, _, index = name.partition(":")
    if kind not in ("cpu", "cuda") or (index and not (kind == "cuda" and index.isdigit())):
        raise ConfigError(f"--device must be {DEVICES}, got {name!r}")
    if kind == "cuda" and not torch.cuda.is_available():
        raise RunError("--device cuda was asked for, but no CUDA GPU is available")
    if index and int(index) >= torch.cuda.device_count():
        raise RunError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA GPU(s), numbered from 0")
    return torch.device(name)


def build_optimizer(model: AvatarField, cfg: TrainConfig):
    # The fused kernel: one pass per parameter tensor (docs/model.md, "Performance notes"); CPUs and GPUs only.
    fused = model.bbox_min.device.type in ("cpu", "cuda") or None
    optimizer = torch.optim.Adam(
        [{"params": model.grid_parameters(), "lr": cfg.lr_grid}, {"params": model.mlp_parameters(), "lr": cfg.lr_mlp}],
        fused=fused,
    )
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, list(cfg.lr_milestones), gamma=cfg.lr_factor)
    return optimizer, scheduler


def psnr(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-10))


# Adam moments smaller than this are zeroed every CLEAN_MOMENTS_EVERY steps (see zero_vanishing_moments).
VANISHING_MOMENT = 1e-30
CLEAN_MOMENTS_EVERY = 64


def zero_vanishing_moments(optimizer: torch.optim.Optimizer) -> None:
    """Set Adam's moments below :data:`VANISHING_MOMENT` in magnitude to zero.

    The first moments of grid vertices that no longer get gradients decay by beta_1 = 0.9 per step into
    denormal floats (below 1.2e-38), which x86 CPUs compute many times slower: after 3000 cpu-preset steps 29 %
    of the optimizer's moments were denormal (docs/model.md, "Performance notes"). A moment of 1e-30 or more
    takes 180 steps to get there, so zeroing the smaller ones every 64 steps keeps them out. It changes no
    update that matters: a parameter moves by lr * m / (sqrt(v) + 1e-8), under lr * 1e-21 for such m, and a
    v below 1e-30 is under the 1e-8 in the denominator.
    """
    for state in optimizer.state.values():
        for moment in (state["exp_avg"], state["exp_avg_sq"]):
            moment.masked_fill_(moment.abs() < VANISHING_MOMENT, 0.0)


# ---------------------------------------------------------------------------------------------- costs

CPU_RAY_CHUNK = 1024
RAY_BYTES = 96  # a drawn pixel's ray: index, origin, direction, near, far, hit flag, target colour
DRAW_FACTOR = 8  # the most pixels drawn per ray wanted (Trainer._rays_crossing_box)
# A batch draws its rays from one frame, with replacement: more than this many per pixel only repeat pixels (the
# paper's 4096 rays are 1/16 of a 256 px frame's pixels).
MAX_RAYS_PER_PIXEL = 16
# Upper bounds on the files of a run: the checkpoint holds each parameter and Adam's two moments (float32),
# written beside the last one before it replaces it; a preview is at most a raw RGB image; a metrics line.
CHECKPOINT_BYTES_PER_PARAMETER = 2 * 3 * 4
METRICS_LINE_BYTES = 300


def ray_chunk(cfg: TrainConfig, device: torch.device) -> int:
    """Rays per forward/backward pass: ``cfg.ray_chunk``, else 1024 on a CPU and the whole batch on a GPU."""
    if cfg.ray_chunk is not None:
        return cfg.ray_chunk
    return CPU_RAY_CHUNK if device.type == "cpu" else cfg.rays_per_batch


def training_memory(config: RunConfig, dataset: TrackedDataset, device: torch.device) -> tuple[int, int]:
    """Bytes training needs besides the loaded dataset: ``(on the device, in RAM)``. On the device: a pass of
    ray samples (:func:`~avatarmav.model.field.sample_bytes`, with nothing skipped, as in the first steps) or
    an occupancy refresh, the parameters with their gradients and Adam's moments, the grid buffers and a
    batch's rays; in RAM: the dataset's frames resized to the training widths."""
    cfg = config.train
    per_sample = sample_bytes(config.model)
    samples = min(ray_chunk(cfg, device), cfg.rays_per_batch) * cfg.samples_per_ray * per_sample
    refresh = REFRESH_CHUNK * per_sample if cfg.occupancy is not None else 0
    parameters, buffers = state_bytes(config.model)
    on_device = max(samples, refresh) + 16 * parameters + buffers + DRAW_FACTOR * cfg.rays_per_batch * RAY_BYTES
    native = dataset.resolution
    resized = sum(dataset.num_frames * dataset.intrinsics_at(w).height * w * 4 for w in cfg.widths(native)
                  if w != native)
    return on_device, resized


def training_disk(config: RunConfig, dataset: TrackedDataset) -> int:
    """Bytes the run folder grows to (upper bound): checkpoints, previews, metrics."""
    cfg = config.train
    width = max(cfg.widths(dataset.resolution))
    previews = (cfg.iterations // cfg.preview_every + 1) * 2 * width * dataset.intrinsics_at(width).height * 3
    metrics = (cfg.iterations // cfg.log_every + 1) * METRICS_LINE_BYTES
    return CHECKPOINT_BYTES_PER_PARAMETER * state_bytes(config.model)[0] + previews + metrics


class TrainingDiverged(RunError):
    """The loss became NaN or infinite: training cannot go on from here."""


# ---------------------------------------------------------------------------------------------- the trainer


class Trainer:
    """Trains one run. Use :meth:`create` for a new run folder and :meth:`resume` for an existing one."""

    def __init__(self, run_dir: Path, config: RunConfig, dataset: TrackedDataset, device: torch.device):
        self.run_dir, self.config, self.dataset, self.device = Path(run_dir), config, dataset, device
        cfg = config.train
        check_expression_dim(dataset, config)
        self._check_costs()
        torch.manual_seed(cfg.seed)
        self.model = AvatarField(config.model, dataset.bbox_min, dataset.bbox_max).to(device)
        self.optimizer, self.scheduler = build_optimizer(self.model, cfg)
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.step = 0
        self.train_seconds = 0.0
        self.saved_step: int | None = None  # the step of the checkpoint on disk
        self._pending: dict | None = None  # a finished step whose metrics line is not written yet
        self._last_logged = 0  # the step of the last metrics line
        self._pixels: dict[int, torch.Tensor] = {}
        self._weights: torch.Tensor | None = None  # of the training frames, when rare_frames > 0

    def _check_costs(self) -> None:
        """Refuse settings this machine cannot hold, before anything is allocated (docs/safety.md)."""
        cfg, ds = self.config.train, self.dataset
        width = max(cfg.widths(ds.resolution))
        pixels = width * ds.intrinsics_at(width).height
        if cfg.rays_per_batch > MAX_RAYS_PER_PIXEL * pixels:
            raise RunError(
                f"{cfg.rays_per_batch} rays per iteration is {cfg.rays_per_batch // pixels} times the {pixels} pixels "
                f"of a {width} px training frame: a batch draws its rays from one frame, so beyond "
                f"{MAX_RAYS_PER_PIXEL * pixels} ({MAX_RAYS_PER_PIXEL} per pixel) they only repeat pixels"
            )
        on_device, in_ram = training_memory(self.config, ds, self.device)
        what = (f"training with {min(ray_chunk(cfg, self.device), cfg.rays_per_batch)} rays x "
                f"{cfg.samples_per_ray} samples per pass")
        hint = "lower --samples or --rays"
        if self.device.type == "cpu":
            require_memory(on_device + in_ram, what, self.device, hint)
        else:
            require_memory(on_device, what, self.device, hint)
            require_memory(in_ram, "the training frames", torch.device("cpu"))

    # ------------------------------------------------------------------ run folder
    @classmethod
    def create(cls, dataset_path: Path, run_dir: Path, config: RunConfig, device: torch.device) -> "Trainer":
        """A new run in ``run_dir``, which must not exist yet or be empty."""
        run_dir = Path(run_dir)
        if (run_dir / CONFIG_FILE).exists():
            raise RunError(f"{run_dir} already holds a run: pass --resume to continue it, or choose another folder")
        check_output_folder(run_dir, RUN_FOLDER, overwrite=None)
        dataset = load_dataset(dataset_path)
        config = replace(config, run_id=uuid.uuid4().hex, dataset_fingerprint=dataset.fingerprint)
        trainer = cls(run_dir, config, dataset, device)
        require_space(run_dir, training_disk(config, dataset), "the run folder")
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / CONFIG_FILE, config.to_json())  # first: a folder with it is a run, to resume
        (run_dir / METRICS_FILE).write_text("")
        mark_folder(run_dir, RUN_FOLDER)
        return trainer

    @classmethod
    def resume(cls, run_dir: Path, device: torch.device, iterations: int | None = None) -> "Trainer":
        """Continue the run in ``run_dir`` from its checkpoint, up to ``iterations`` (default: the config's).

        Everything is checked before anything in the run folder changes: a refused resume leaves it as it was.
        """
        run_dir = Path(run_dir)
        config = load_run_config(run_dir)
        state = load_checkpoint(run_dir, device, config) if (run_dir / CHECKPOINT_FILE).exists() else None
        metrics = read_metrics(run_dir)
        dataset = load_run_dataset(run_dir, config)
        if iterations is not None:
            done = state["step"] if state is not None else 0
            if iterations <= done:
                raise RunError(f"--iterations {iterations} is not more than the {done} steps {run_dir} has done: "
                               "give a larger number to train longer")
            config = replace(config, train=replace(config.train, iterations=iterations))
        trainer = cls(run_dir, config, dataset, device)
        if state is not None:
            trainer.load_state(state)
        trainer._truncate_metrics(metrics)
        if iterations is not None:
            write_json(run_dir / CONFIG_FILE, config.to_json())
        return trainer

    def save_checkpoint(self) -> bool:
        """Write the training state atomically. A model whose parameters are no longer finite is not saved:
        the last good checkpoint stays. Returns whether it was written."""
        if not all(torch.isfinite(p).all() for p in self.model.parameters()):
            return False
        state = {
            "step": self.step,
            "train_seconds": self.train_seconds,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "config": self.config.to_json(),
            "pending_log": self._pending,
        }
        with atomic_path(self.run_dir / CHECKPOINT_FILE) as tmp:
            torch.save(state, tmp)
        self.saved_step = self.step
        return True

    def load_state(self, state: dict) -> None:
        """Restore a checkpoint's state (checked by :func:`load_checkpoint`) into this trainer."""
        try:
            load_model_state(self.model, state["model"])
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise RunError(f"{self.run_dir / CHECKPOINT_FILE} does not fit this run's model and optimiser: "
                           f"{first_line(exc)}") from None
        self._check_optimizer_state()
        self.step, self.train_seconds = state["step"], float(state["train_seconds"])
        self.saved_step, self._pending = self.step, state.get("pending_log")

    def _check_optimizer_state(self) -> None:
        path = self.run_dir / CHECKPOINT_FILE
        for group in self.optimizer.param_groups:
            if not (isinstance(group["lr"], float) and math.isfinite(group["lr"]) and group["lr"] > 0):
                raise RunError(f"{path} holds a learning rate of {group['lr']!r}")
        for param, st in self.optimizer.state.items():
            moments = [st.get("exp_avg"), st.get("exp_avg_sq")]
            if not all(isinstance(m, torch.Tensor) and m.shape == param.shape and torch.isfinite(m).all()
                       for m in moments):
                raise RunError(f"{path} holds optimiser moments that do not fit the model's parameters")

    def _truncate_metrics(self, records: list[dict]) -> None:
        """Keep the metric lines up to the checkpoint's step (later ones, and a line cut short, are a crash's)."""
        kept = [r for r in records if r["step"] <= self.step]
        with atomic_path(self.run_dir / METRICS_FILE) as tmp:
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
        self._last_logged = kept[-1]["step"] if kept else 0

    def _log(self, record: dict) -> None:
        with open(self.run_dir / METRICS_FILE, "a") as f:
            f.write(json.dumps(record) + "\n")
        self._last_logged = record["step"]

    # ------------------------------------------------------------------ one iteration
    def _pixel_grid(self, width: int) -> torch.Tensor:
        if width not in self._pixels:
            intr = self.dataset.intrinsics_at(width)
            self._pixels[width] = pixel_grid(intr.height, intr.width, self.device)
        return self._pixels[width]

    def sample_batch(self, width: int):
        """One training frame's rays (only rays that cross the canonical box) and their target colours: a share
        ``focus_share`` drawn in the frame's eyes and mouth (:meth:`_focus_rays`), the rest uniformly."""
        cfg, ds = self.config.train, self.dataset
        train = ds.train_indices
        if cfg.rare_frames > 0:
            frame = train[int(torch.multinomial(self._frame_weights(), 1, generator=self.generator))]
        else:
            frame = train[int(torch.randint(len(train), (1,), generator=self.generator))]
        intr, pose, pixels = ds.intrinsics_at(width), ds.pose(frame, self.device), self._pixel_grid(width)
        focus_idx, focus_rays = self._focus_rays(frame, intr, pose, round(cfg.focus_share * cfg.rays_per_batch))
        idx, rays = self._rays_crossing_box(intr, pose, pixels, cfg.rays_per_batch - len(focus_idx))
        if len(focus_idx):
            idx, rays = torch.cat([idx, focus_idx]), rays + focus_rays
        image = ds.images_at(width)[frame].view(-1, 4)
        target = image[idx.cpu(), :3].to(self.device).float() / 255.0
        return rays, target, ds.expressions[frame].to(self.device)

    def _frame_weights(self) -> torch.Tensor:
        """``(T,)`` sampling weights of the training frames: ``1 + rare_frames * |theta|^2 / mean |theta|^2``.

        Coefficients are centred on the video's mean face, so a frame's squared norm says how far its
        expression is from the usual one: a blink (eye coefficients near -4) is 4 % of a clip's frames and
        otherwise gets 4 % of the steps.
        """
        if self._weights is None:
            norms = self.dataset.expressions[self.dataset.train_indices].square().sum(-1)
            self._weights = 1.0 + self.config.train.rare_frames * norms / norms.mean().clamp_min(1e-12)
        return self._weights

    def _focus_rays(self, frame: int, intr, pose, count: int) -> tuple[torch.Tensor, Rays | None]:
        """Up to ``count`` pixel indices drawn uniformly in one of the frame's focus boxes (eyes, mouth; chosen
        uniformly), and their rays; those that miss the canonical box are dropped. None without boxes.

        A blink or a lip's edge is a few hundred pixels of a frame: drawn uniformly, a batch holds a handful of
        them, and the loss hardly sees an eye close (docs/training.md, "Where the rays go").
        """
        boxes = self.dataset.focus_boxes
        if boxes is None or count == 0:
            return torch.zeros(0, dtype=torch.long, device=self.device), None
        width = intr.width
        box = (boxes[frame] * (width / self.dataset.resolution))[
            torch.randint(len(boxes[frame]), (count,), generator=self.generator)]
        u = box[:, 0] + torch.rand(count, generator=self.generator) * (box[:, 2] - box[:, 0])
        v = box[:, 1] + torch.rand(count, generator=self.generator) * (box[:, 3] - box[:, 1])
        cols, rows = u.floor().clamp(0, intr.width - 1).long(), v.floor().clamp(0, intr.height - 1).long()
        draw = (rows * intr.width + cols).to(self.device)
        rays, hit = frame_rays(intr, pose, self._pixel_grid(width)[draw], self.model.bbox_min, self.model.bbox_max)
        kept = hit.nonzero().squeeze(-1)
        return draw[kept], rays[kept]

    def _rays_crossing_box(self, intr, pose, pixels: torch.Tensor, count: int) -> tuple[torch.Tensor, Rays]:
        """``(count,)`` indices into ``(P, 2)`` pixels, drawn uniformly (with replacement) among those whose
        ray crosses the canonical box, and their rays.

        Pixels are drawn over the whole image and those that miss dropped, which is uniform over the hits as
        well: a few thousand rays are cast instead of the whole frame (a portrait's box covers most of it).
        A draw of 2, 4, then 8x ``count`` pixels is kept once it holds ``count`` hits; a frame where fewer
        rays hit is cast whole.
        """
        bbox_min, bbox_max = self.model.bbox_min, self.model.bbox_max
        for factor in (2, 4, 8):
            draw = torch.randint(len(pixels), (factor * count,), generator=self.generator).to(self.device)
            rays, hit = frame_rays(intr, pose, pixels[draw], bbox_min, bbox_max)
            kept = hit.nonzero().squeeze(-1)[:count]
            if len(kept) == count:
                return draw[kept], rays[kept]
        rays, hit = frame_rays(intr, pose, pixels, bbox_min, bbox_max)
        hit_idx = hit.nonzero().squeeze(-1)
        if hit_idx.numel() == 0:
            raise DatasetError(f"no pixel's ray of a training frame of {self.config.dataset} crosses the canonical "
                               "box: its tracked head pose does not face the camera; preprocess the video again")
        idx = hit_idx[torch.randint(hit_idx.numel(), (count,), generator=self.generator).to(self.device)]
        return idx, rays[idx]

    def train_step(self) -> dict:
        cfg = self.config.train
        width = cfg.resolution_at(self.step, self.dataset.resolution)
        rays, target, expression = self.sample_batch(width)
        n_rays = len(rays)
        chunk = self.ray_chunk()
        self.optimizer.zero_grad(set_to_none=True)
        loss_sum, squared_error = 0.0, 0.0
        # The batch is processed in chunks whose gradients add up to the whole batch's: the same update,
        # with small temporaries that stay in the CPU caches and the allocator's pool.
        for start in range(0, n_rays, chunk):
            part = slice(start, start + chunk)
            out = render_rays(
                self.model, rays[part], expression, cfg.samples_per_ray, stratified=True,
                generator=self._device_generator(), skip_empty=cfg.occupancy is not None,
            )
            # eq. 8: L1 over colour channels + lambda * sum over samples of ||delta x||, averaged over rays
            residual = out.rgb - target[part]
            loss = (residual.abs().sum(dim=-1).sum() + cfg.offset_weight * out.offset_norms.sum()) / n_rays
            loss.backward()
            loss_sum += loss.item()
            squared_error += residual.detach().square().sum().item()
        if not math.isfinite(loss_sum):  # no update from it: the model stays as it was after the last step
            raise TrainingDiverged(f"the loss became {loss_sum} at step {self.step + 1}")
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        if self.step % CLEAN_MOMENTS_EVERY == 0:
            zero_vanishing_moments(self.optimizer)
        occ = cfg.occupancy
        if occ is not None and self.step >= occ.warmup and self.step % occ.update_every == 0:
            self.update_occupancy()
        return {"loss": loss_sum, "psnr": psnr(squared_error / (3 * n_rays)), "resolution": width}

    def update_occupancy(self) -> None:
        """Refresh the occupancy grid from the field and a few random training expressions."""
        occ, train = self.config.train.occupancy, self.dataset.train_indices
        picks = torch.randint(len(train), (occ.expressions,), generator=self.generator).tolist()
        thetas = self.dataset.expressions[[train[i] for i in picks]].to(self.device)
        refresh_occupancy(self.model, thetas, occ, self.generator)

    def ray_chunk(self) -> int:
        return ray_chunk(self.config.train, self.device)

    def _device_generator(self) -> torch.Generator | None:
        # Stratified jitter uses the CPU sampler's stream on CPU; on a GPU the global CUDA stream is used.
        return self.generator if self.device.type == "cpu" else None

    # ------------------------------------------------------------------ evaluation and previews
    def eval_indices(self) -> list[int]:
        """``eval_frames`` held-out frames evenly spaced over all of them (first and last included): the held-out
        frames right after the training part look like it, so the first alone overestimates."""
        ev = self.dataset.eval_indices or self.dataset.train_indices[-1:]
        picks = np.linspace(0, len(ev) - 1, min(self.config.train.eval_frames, len(ev))).round().astype(int)
        return [ev[i] for i in sorted(set(picks.tolist()))]

    def render_frame(self, frame: int, width: int) -> torch.Tensor:
        """``(H, W, 3)`` render of a dataset frame at ``width``."""
        return self._render(frame, width, self._pixel_grid(width)).view(-1, width, 3)

    def _render(self, frame: int, width: int, pixels_uv: torch.Tensor) -> torch.Tensor:
        """``(P, 3)`` colours of a dataset frame at ``(P, 2)`` pixel positions of a ``width`` image, on the CPU."""
        self.model.eval()
        out = render_pixels(
            self.model, self.dataset.intrinsics_at(width), self.dataset.pose(frame, self.device),
            self.dataset.expressions[frame].to(self.device), pixels_uv, self.config.train.samples_per_ray,
        )
        self.model.train()
        return out["rgb"].cpu()

    def evaluate(self, width: int, frames: list[int] | None = None) -> float:
        """Mean PSNR at ``width`` of ``frames`` (default: :meth:`eval_indices`), an estimate of ``avatarmav
        eval``'s: each frame's error is measured on ``eval_pixels`` pixels drawn uniformly once per frame and
        width (the same ones at every evaluation, so the curve is not noise), or on all of them."""
        cfg, values = self.config.train, []
        for frame in frames if frames is not None else self.eval_indices():
            target = self.dataset.images_at(width)[frame, ..., :3].reshape(-1, 3).float() / 255.0
            pixels = torch.arange(len(target))
            if cfg.eval_pixels is not None and cfg.eval_pixels < len(target):
                draw = torch.Generator().manual_seed(cfg.seed * 1_000_003 + frame * 8191 + width)
                pixels = torch.randperm(len(target), generator=draw)[: cfg.eval_pixels]
            render = self._render(frame, width, self._pixel_grid(width)[pixels.to(self.device)])
            values.append(psnr(float((render - target[pixels]).square().mean())))
        return float(np.mean(values))

    def write_preview(self, width: int) -> Path:
        frame = self.eval_indices()[0]
        target = self.dataset.images_at(width)[frame, ..., :3].float() / 255.0
        side_by_side = torch.cat([target, self.render_frame(frame, width)], dim=1)
        path = self.run_dir / PREVIEWS_DIR / f"step_{self.step:06d}.png"
        path.parent.mkdir(exist_ok=True)
        with atomic_path(path) as tmp:
            Image.fromarray(to_uint8(side_by_side)).save(tmp, format="PNG")
        return path

    # ------------------------------------------------------------------ the loop
    def train(self, max_minutes: float | None = None, progress: bool = True) -> str:
        """Train until the configured iterations or the time budget; returns why it stopped (``"done"``,
        ``"budget"`` or ``"interrupted"``). A loss that becomes NaN or infinite stops it with a RunError, the
        last good state saved."""
        cfg = self.config.train
        start = time.monotonic()
        last_checkpoint = start
        bar = tqdm(
            total=cfg.iterations, initial=self.step, desc="training", unit="it", mininterval=0.5, disable=not progress
        )
        reason, failure = "done", None
        try:
            if self._pending is not None:  # a step stopped while it was being logged: log it now
                self._finish_step(self._pending)
            while self.step < cfg.iterations:
                if max_minutes is not None and time.monotonic() - start >= max_minutes * 60:
                    reason = "budget"
                    break
                t0 = time.perf_counter()
                stats = self.train_step()
                self.train_seconds += time.perf_counter() - t0
                self._pending = stats
                bar.update(1)
                bar.set_postfix(loss=f"{stats['loss']:.4f}", psnr=f"{stats['psnr']:.2f}")
                self._finish_step(stats)
                if (
                    self.step % cfg.checkpoint_every == 0
                    or time.monotonic() - last_checkpoint > cfg.checkpoint_minutes * 60
                ):
                    self.save_checkpoint()
                    last_checkpoint = time.monotonic()
        except KeyboardInterrupt:
            reason = "interrupted"
        except TrainingDiverged as exc:
            failure = exc
        finally:
            bar.close()
            self.save_checkpoint()
        if failure is not None:
            kept = (f"{CHECKPOINT_FILE} holds step {self.saved_step}, which eval and render use"
                    if self.saved_step is not None else "no checkpoint was written")
            raise RunError(f"{failure}: training stopped ({kept}); lower the learning rates or check the dataset")
        return reason

    def _finish_step(self, stats: dict) -> None:
        """Log the step just taken (evaluation and preview included); a step logged before is not logged again."""
        if self._last_logged < self.step:
            self._after_step(stats, last_step=self.step == self.config.train.iterations)
        self._pending = None

    def _after_step(self, stats: dict, last_step: bool) -> None:
        cfg = self.config.train
        if not (self.step % cfg.log_every == 0 or self.step % cfg.eval_every == 0 or last_step):
            return
        lrs = [group["lr"] for group in self.optimizer.param_groups]
        record = {
            "step": self.step, "time_s": round(self.train_seconds, 3), "loss": stats["loss"],
            "psnr": stats["psnr"], "lr_grid": lrs[0], "lr_mlp": lrs[1], "resolution": stats["resolution"],
        }
        if self.step % cfg.eval_every == 0 or last_step:
            record["eval_psnr"] = self.evaluate(stats["resolution"])
        if self.step % cfg.preview_every == 0 or last_step:
            self.write_preview(stats["resolution"])
        self._log(record)


# ---------------------------------------------------------------------------------------------- reading a run


@with_config(STRICT)
class MetricsRecord(TypedDict):
    """One line of ``metrics.jsonl`` (docs/training.md)."""

    step: PositiveInt
    time_s: NonNegativeFloat
    loss: float
    psnr: float
    lr_grid: NonNegativeFloat
    lr_mlp: NonNegativeFloat
    resolution: PositiveInt
    eval_psnr: NotRequired[float]


def read_metrics(run_dir: Path) -> list[dict]:
    """The records of ``metrics.jsonl`` in order, each checked; none when the file is absent.

    Only a last line without its newline (cut short by a crash while it was written) is skipped; any other
    line that is not a record, or a step that does not follow the one before, is a RunError.
    """
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    *lines, _cut_short = read_file(path, RunError).split(b"\n")
    records = []
    for number, line in enumerate(lines, 1):
        record = parse_json(MetricsRecord, line, f"{path} line {number}", RunError)
        if records and record["step"] <= records[-1]["step"]:
            raise RunError(f"{path} line {number}: step {record['step']} does not follow step {records[-1]['step']}")
        records.append(dict(record))
    return records


def load_run_config(run_dir: Path) -> RunConfig:
    """The checked ``config.json`` of a run folder; RunError when there is none or it is not valid."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise RunError(f"run folder {run_dir} does not exist")
    if not run_dir.is_dir():
        raise RunError(f"{run_dir} is a file, not a run folder")
    path = run_dir / CONFIG_FILE
    if not path.exists():
        raise RunError(f"{run_dir} is not a run folder ({CONFIG_FILE} is missing)")
    return RunConfig.from_json(read_file(path, RunError, max_bytes=1 << 20), str(path))


# What a checkpoint must hold, and of which type (float: any JSON number).
CHECKPOINT_FIELDS = {"step": int, "train_seconds": float, "model": dict, "optimizer": dict, "scheduler": dict,
                     "generator": torch.Tensor, "torch_rng": torch.Tensor, "config": dict}


def _check_checkpoint(state, path: Path) -> None:
    """The checkpoint's structure: its fields and their types, a plausible step, finite model tensors."""
    if not isinstance(state, dict):
        raise RunError(f"{path} is not an avatarmav checkpoint (it holds a {type(state).__name__})")
    for key, kind in CHECKPOINT_FIELDS.items():
        value = state.get(key)
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not (number if kind is float else isinstance(value, kind) and not isinstance(value, bool)):
            raise RunError(f"{path} is not an avatarmav checkpoint: '{key}' is missing or not a {kind.__name__}")
    if state["step"] < 0 or not 0 <= state["train_seconds"] < math.inf:
        raise RunError(f"{path} holds step {state['step']} after {state['train_seconds']} s")
    for name in ("bbox_min", "bbox_max"):
        if not (isinstance(state["model"].get(name), torch.Tensor) and state["model"][name].shape == (3,)):
            raise RunError(f"{path}: the model's {name} is missing or not 3 numbers")
    for name, tensor in state["model"].items():
        if not isinstance(tensor, torch.Tensor) or (tensor.is_floating_point() and not torch.isfinite(tensor).all()):
            raise RunError(f"{path}: the model's {name} is not a tensor of finite numbers")
    pending = state.get("pending_log")
    if pending is not None and not (isinstance(pending, dict) and {"loss", "psnr", "resolution"} <= set(pending)):
        raise RunError(f"{path}: 'pending_log' is not a step's statistics")


def _settings(config: RunConfig) -> dict:
    """What binds a checkpoint to its run: the config without the iterations (``--resume`` may change them)."""
    data = config.to_json()
    data["train"].pop("iterations")
    return data


def _saved_config(saved: dict, what: str) -> RunConfig:
    try:
        text = json.dumps(saved)
    except (TypeError, ValueError):
        raise RunError(f"{what} is not a run configuration") from None
    return RunConfig.from_json(text, what)


def load_checkpoint(run_dir: Path, device: torch.device, config: RunConfig) -> dict:
    """The run's checkpoint, read tensors-only (nothing in it can run code), checked, and bound to ``config``:
    saved with the same settings, run id and dataset fingerprint (the iterations aside), within its steps."""
    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.exists():
        raise RunError(f"{run_dir} has no checkpoint yet ({CHECKPOINT_FILE} is missing)")
    state = load_tensors(path, device, RunError)
    _check_checkpoint(state, path)
    changed = differences(_settings(_saved_config(state["config"], f"the config inside {path}")), _settings(config))
    if changed:
        raise RunError(f"{path} belongs to another run: it was saved with other settings than {CONFIG_FILE} "
                       f"({', '.join(changed[:4])}); a checkpoint cannot be moved between runs")
    if state["step"] > config.train.iterations:
        raise RunError(f"{path} is at step {state['step']}, beyond the run's {config.train.iterations} iterations")
    return state


def load_model_state(model: AvatarField, state: dict) -> None:
    """Load a checkpoint's model state. The occupancy grid's buffers may be missing or of an older layout: a
    grid never written stays inactive, and missing parts keep their conservative defaults (nothing skipped)."""
    known = model.state_dict().keys()
    state = {k: v for k, v in state.items() if not k.startswith("occupancy.") or k in known}
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # shapes that do not fit: PyTorch names them on the lines after the first
        detail = next((line.strip() for line in str(exc).splitlines() if "mismatch" in line), first_line(exc))
        raise RunError(f"the checkpoint does not fit the model: {detail[:200]}") from None
    missing = [k for k in result.missing_keys if not k.startswith("occupancy.")]
    if missing or result.unexpected_keys:
        raise RunError(f"the checkpoint does not fit the model: missing {missing}, unexpected {result.unexpected_keys}")


def load_run_dataset(run_dir: Path, config: RunConfig, progress: bool = True) -> TrackedDataset:
    """The dataset a run was made from, checked against the run: its fingerprint and expression size."""
    path = Path(config.dataset)
    if not path.exists():
        raise RunError(f"the run's dataset {path} is missing (moved or deleted?): {Path(run_dir) / CONFIG_FILE} "
                       "names it")
    try:
        dataset = load_dataset(path, progress=progress)
    except DatasetError as exc:
        raise RunError(f"cannot load the dataset of run {run_dir}: {exc}") from None
    if config.dataset_fingerprint is not None and dataset.fingerprint != config.dataset_fingerprint:
        raise RunError(f"the dataset {path} has changed since run {run_dir} was made on it (its {path.name}/"
                       "dataset.json differs): train a new run on it")
    check_expression_dim(dataset, config)
    return dataset


def check_expression_dim(dataset: TrackedDataset, config: RunConfig) -> None:
    if dataset.expression_dim != config.model.expression_dim:
        raise RunError(f"the dataset has {dataset.expression_dim} expression coefficients, the model expects "
                       f"{config.model.expression_dim}")


def load_avatar(run_dir: Path, device: torch.device) -> tuple[RunConfig, AvatarField, int]:
    """The trained field of a run (in eval mode) with its config and checkpoint step (everything checked)."""
    config = load_run_config(run_dir)
    state = load_checkpoint(run_dir, device, config)
    read_metrics(run_dir)  # a damaged run folder is refused as a whole
    model = AvatarField(config.model, state["model"]["bbox_min"], state["model"]["bbox_max"]).to(device)
    load_model_state(model, state["model"])
    return config, model.eval(), int(state["step"])


def load_run(run_dir: Path, device: torch.device, progress: bool = True
             ) -> tuple[RunConfig, AvatarField, int, TrackedDataset]:
    """:func:`load_avatar` and the run's dataset (:func:`load_run_dataset`): what eval and render use."""
    config, model, step = load_avatar(run_dir, device)
    return config, model, step, load_run_dataset(run_dir, config, progress)
