"""Training an avatar on a tracked dataset (paper section 3.2 and 4.1), resumable and crash-safe.

What it trains from is a :class:`~avatarmav.avatar.config.RunConfig`; what it writes (config, checkpoints, metrics,
previews) goes into a run folder through runfolder.py, which also reads it back, checked, for a resume.
"""

from __future__ import annotations

import math
import time
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from ..core.dataset import TrackedDataset, load_dataset
from ..core.errors import DatasetError, RunError
from ..core.fileio import atomic_path, check_output_folder, one_line
from ..core.geometry import pixel_grid
from ..core.metrics import mse, psnr, spread
from ..core.resources import CpuShare, require_memory, require_space
from .config import RunConfig, TrainConfig
from .model import AvatarField
from .model.field import sample_bytes, state_bytes
from .model.occupancy import CHUNK as REFRESH_CHUNK
from .model.occupancy import OccupancyGrid, grid_bytes
from .render import Rays, frame_rays, render_pixels, render_rays, to_uint8
from .runfolder import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    PREVIEWS_DIR,
    RUN_FOLDER,
    append_metrics,
    check_expression_dim,
    create_run_folder,
    load_checkpoint,
    load_model_state,
    load_run_config,
    load_run_dataset,
    read_metrics,
    rewrite_metrics,
    save_checkpoint,
    write_run_config,
)


def build_optimizer(model: AvatarField, cfg: TrainConfig):
    # The fused kernel: one pass per parameter tensor (docs/model.md, "Performance notes"); CPUs and GPUs only.
    fused = model.bbox_min.device.type in ("cpu", "cuda") or None
    optimizer = torch.optim.Adam(
        [{"params": model.grid_parameters(), "lr": cfg.lr_grid}, {"params": model.mlp_parameters(), "lr": cfg.lr_mlp}],
        fused=fused,
    )
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, list(cfg.lr_milestones), gamma=cfg.lr_factor)
    return optimizer, scheduler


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
    ray samples (:func:`~avatarmav.avatar.model.field.sample_bytes`, with nothing skipped, as in the first steps) or
    an occupancy refresh, the parameters with their gradients and Adam's moments, the grid buffers and a
    batch's rays; in RAM: the dataset's frames resized to the training widths."""
    cfg = config.train
    per_sample = sample_bytes(config.model)
    samples = min(ray_chunk(cfg, device), cfg.rays_per_batch) * cfg.samples_per_ray * per_sample
    refresh = REFRESH_CHUNK * per_sample if cfg.occupancy is not None else 0
    parameters, buffers = state_bytes(config.model)
    buffers += grid_bytes(config.model.occupancy_resolution)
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


# ---------------------------------------------------------------------------------------------- the parts
# What a step needs besides the optimisation (as gsplat's strategies: small objects the loop uses): where the rays
# come from, the held-out estimate and previews, when to checkpoint.


class PixelGrids:
    """``(H * W, 2)`` pixel-centre coordinates of the dataset's frames at each width, made once per width."""

    def __init__(self, dataset: TrackedDataset, device: torch.device):
        self.dataset, self.device, self._grids = dataset, device, {}

    def __call__(self, width: int) -> torch.Tensor:
        if width not in self._grids:
            intr = self.dataset.intrinsics_at(width)
            self._grids[width] = pixel_grid(intr.height, intr.width, self.device)
        return self._grids[width]


class RaySampler:
    """Where a step's rays come from (docs/training.md, "Where the rays go"): one training frame, drawn uniformly
    or its rare expressions more often, a share ``focus_share`` of the rays in the frame's eyes and mouth and the
    rest uniform among the pixels whose ray crosses the canonical box. It draws from the run's one random stream,
    ``generator`` (saved in the checkpoint), so a resumed run draws what the uninterrupted one would."""

    def __init__(self, dataset: TrackedDataset, bbox_min: torch.Tensor, bbox_max: torch.Tensor, pixels: PixelGrids,
                 generator: torch.Generator, source: str):
        self.dataset, self.bbox_min, self.bbox_max, self.source = dataset, bbox_min, bbox_max, source
        self.pixels, self.generator, self.device = pixels, generator, bbox_min.device
        self._weights: torch.Tensor | None = None  # of the training frames, when rare_frames > 0

    def sample(self, width: int, cfg: TrainConfig) -> tuple[Rays, torch.Tensor, torch.Tensor]:
        """One training frame's ``rays_per_batch`` rays (only rays that cross the canonical box), their ``(R, 4)``
        targets (colour over white and the matte's alpha, in [0, 1]) and the frame's ``(E,)`` expression, at
        ``width``. ``cfg`` is read at each call: a benchmark changes the rays per batch between steps."""
        ds, train = self.dataset, self.dataset.train_indices
        if cfg.rare_frames > 0:
            frame = train[int(torch.multinomial(self.frame_weights(cfg.rare_frames), 1, generator=self.generator))]
        else:
            frame = train[int(torch.randint(len(train), (1,), generator=self.generator))]
        intr, pose, pixels = ds.intrinsics_at(width), ds.pose(frame, self.device), self.pixels(width)
        focus_idx, focus_rays = self.focus_rays(frame, intr, pose, round(cfg.focus_share * cfg.rays_per_batch))
        idx, rays = self.rays_crossing_box(intr, pose, pixels, cfg.rays_per_batch - len(focus_idx))
        if len(focus_idx):
            idx, rays = torch.cat([idx, focus_idx]), rays + focus_rays
        image = ds.images_at(width)[frame].view(-1, 4)
        target = image[idx.cpu()].to(self.device).float() / 255.0
        return rays, target, ds.expressions[frame].to(self.device)

    def frame_weights(self, rare_frames: float) -> torch.Tensor:
        """``(T,)`` sampling weights of the training frames: ``1 + rare_frames * |theta|^2 / mean |theta|^2``.

        Coefficients are centred on the video's mean face, so a frame's squared norm says how far its
        expression is from the usual one: a blink (eye coefficients near -4) is 4 % of a clip's frames and
        otherwise gets 4 % of the steps.
        """
        if self._weights is None:
            norms = self.dataset.expressions[self.dataset.train_indices].square().sum(-1)
            self._weights = 1.0 + rare_frames * norms / norms.mean().clamp_min(1e-12)
        return self._weights

    def focus_rays(self, frame: int, intr, pose, count: int) -> tuple[torch.Tensor, Rays | None]:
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
        rays, hit = frame_rays(intr, pose, self.pixels(width)[draw], self.bbox_min, self.bbox_max)
        kept = hit.nonzero().squeeze(-1)
        return draw[kept], rays[kept]

    def rays_crossing_box(self, intr, pose, pixels: torch.Tensor, count: int) -> tuple[torch.Tensor, Rays]:
        """``(count,)`` indices into ``(P, 2)`` pixels, drawn uniformly (with replacement) among those whose
        ray crosses the canonical box, and their rays.

        Pixels are drawn over the whole image and those that miss dropped, which is uniform over the hits as
        well: a few thousand rays are cast instead of the whole frame (a portrait's box covers most of it).
        A draw of 2, 4, then 8x ``count`` pixels is kept once it holds ``count`` hits; a frame where fewer
        rays hit is cast whole.
        """
        bbox_min, bbox_max = self.bbox_min, self.bbox_max
        for factor in (2, 4, 8):
            draw = torch.randint(len(pixels), (factor * count,), generator=self.generator).to(self.device)
            rays, hit = frame_rays(intr, pose, pixels[draw], bbox_min, bbox_max)
            kept = hit.nonzero().squeeze(-1)[:count]
            if len(kept) == count:
                return draw[kept], rays[kept]
        rays, hit = frame_rays(intr, pose, pixels, bbox_min, bbox_max)
        hit_idx = hit.nonzero().squeeze(-1)
        if hit_idx.numel() == 0:
            raise DatasetError(f"no pixel's ray of a training frame of {self.source} crosses the canonical "
                               "box: its tracked head pose does not face the camera; preprocess the video again")
        idx = hit_idx[torch.randint(hit_idx.numel(), (count,), generator=self.generator).to(self.device)]
        return idx, rays[idx]


class HeldOutMonitor:
    """Training's view of the held-out frames: the PSNR estimate logged as ``eval_psnr`` and the previews, with
    eval's metrics and spread of frames (metrics.py)."""

    def __init__(self, dataset: TrackedDataset, model: AvatarField, grid: OccupancyGrid, cfg: TrainConfig,
                 pixels: PixelGrids):
        self.dataset, self.model, self.grid, self.cfg, self.pixels = dataset, model, grid, cfg, pixels
        self.device = model.bbox_min.device

    def eval_indices(self) -> list[int]:
        """``eval_frames`` held-out frames evenly spaced over all of them (first and last included): the held-out
        frames right after the training part look like it, so the first alone overestimates."""
        ev = self.dataset.eval_indices or self.dataset.train_indices[-1:]
        return [ev[i] for i in spread(len(ev), self.cfg.eval_frames)]

    def render_frame(self, frame: int, width: int) -> torch.Tensor:
        """``(H, W, 3)`` render of a dataset frame at ``width``."""
        return self._render(frame, width, self.pixels(width)).view(-1, width, 3)

    def _render(self, frame: int, width: int, pixels_uv: torch.Tensor) -> torch.Tensor:
        """``(P, 3)`` colours of a dataset frame at ``(P, 2)`` pixel positions of a ``width`` image, on the CPU."""
        self.model.eval()
        out = render_pixels(
            self.model, self.dataset.intrinsics_at(width), self.dataset.pose(frame, self.device),
            self.dataset.expressions[frame].to(self.device), pixels_uv, self.cfg.samples_per_ray, grid=self.grid,
        )
        self.model.train()
        return out["rgb"].cpu()

    def evaluate(self, width: int, frames: list[int] | None = None) -> float:
        """Mean PSNR at ``width`` of ``frames`` (default: :meth:`eval_indices`), an estimate of ``avatarmav
        eval``'s: each frame's error is measured on ``eval_pixels`` pixels drawn uniformly once per frame and
        width (the same ones at every evaluation, so the curve is not noise), or on all of them."""
        cfg, values = self.cfg, []
        for frame in frames if frames is not None else self.eval_indices():
            target = self.dataset.images_at(width)[frame, ..., :3].reshape(-1, 3).float() / 255.0
            pixels = torch.arange(len(target))
            if cfg.eval_pixels is not None and cfg.eval_pixels < len(target):
                draw = torch.Generator().manual_seed(cfg.seed * 1_000_003 + frame * 8191 + width)
                pixels = torch.randperm(len(target), generator=draw)[: cfg.eval_pixels]
            render = self._render(frame, width, self.pixels(width)[pixels.to(self.device)])
            values.append(psnr(mse(render, target[pixels])))
        return float(np.mean(values))

    def write_preview(self, path: Path, width: int) -> Path:
        """Ground truth | render of the first evaluation frame at ``width``, as a PNG at ``path``."""
        frame = self.eval_indices()[0]
        target = self.dataset.images_at(width)[frame, ..., :3].float() / 255.0
        side_by_side = torch.cat([target, self.render_frame(frame, width)], dim=1)
        path.parent.mkdir(exist_ok=True)
        with atomic_path(path) as tmp:
            Image.fromarray(to_uint8(side_by_side)).save(tmp, format="PNG")
        return path


class CheckpointPolicy:
    """When the loop checkpoints: every ``every`` steps, and at least every ``minutes`` (and at every stop)."""

    def __init__(self, every: int, minutes: float):
        self.every, self.minutes, self._last = every, minutes, time.monotonic()

    def due(self, step: int) -> bool:
        return step % self.every == 0 or time.monotonic() - self._last > self.minutes * 60

    def written(self) -> None:
        self._last = time.monotonic()


# ---------------------------------------------------------------------------------------------- the trainer


class Trainer:
    """Trains one run: the loop (:meth:`train`) and the step (:meth:`train_step`), with the parts above for the
    rays (``sampler``), the held-out estimate and previews (``monitor``) and the checkpoints' timing, and the
    field's occupancy grid (``grid``, which keeps its own schedule). Use :meth:`create` for a new run folder and
    :meth:`resume` for an existing one."""

    def __init__(self, run_dir: Path, config: RunConfig, dataset: TrackedDataset, device: torch.device):
        self.run_dir, self.config, self.dataset, self.device = Path(run_dir), config, dataset, device
        cfg = config.train
        check_expression_dim(dataset, config)
        self._check_costs()
        torch.manual_seed(cfg.seed)
        self.model = AvatarField(config.model, dataset.bbox_min, dataset.bbox_max).to(device)
        self.grid = OccupancyGrid(config.model.occupancy_resolution, dataset.bbox_min, dataset.bbox_max).to(device)
        self.train_expressions = dataset.expressions[dataset.train_indices]  # (F, E): what the grid refreshes for
        self.optimizer, self.scheduler = build_optimizer(self.model, cfg)
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.step = 0
        self.train_seconds = 0.0
        self.saved_step: int | None = None  # the step of the checkpoint on disk
        self._pending: dict | None = None  # a finished step whose metrics line is not written yet
        self._last_logged = 0  # the step of the last metrics line
        self.pixels = PixelGrids(dataset, device)
        self.sampler = RaySampler(dataset, self.model.bbox_min, self.model.bbox_max, self.pixels, self.generator,
                                  config.dataset)
        self.monitor = HeldOutMonitor(dataset, self.model, self.grid, cfg, self.pixels)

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
        create_run_folder(run_dir, config)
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
            write_run_config(run_dir, config)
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
            "occupancy": self.grid.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "config": self.config.to_json(),
            "pending_log": self._pending,
        }
        save_checkpoint(self.run_dir, state)
        self.saved_step = self.step
        return True

    def load_state(self, state: dict) -> None:
        """Restore a checkpoint's state (checked by :func:`load_checkpoint`) into this trainer."""
        try:
            load_model_state(self.model, self.grid, state)
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            self.generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as exc:
            raise RunError(f"{self.run_dir / CHECKPOINT_FILE} does not fit this run's model and optimiser: "
                           f"{one_line(exc)}") from None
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
        rewrite_metrics(self.run_dir, kept)
        self._last_logged = kept[-1]["step"] if kept else 0

    def _log(self, record: dict) -> None:
        append_metrics(self.run_dir, record)
        self._last_logged = record["step"]

    # ------------------------------------------------------------------ one iteration
    def train_step(self) -> dict:
        cfg = self.config.train
        width = cfg.resolution_at(self.step, self.dataset.resolution)
        rays, target, expression = self.sampler.sample(width, cfg)
        n_rays = len(rays)
        chunk = self.ray_chunk()
        self.optimizer.zero_grad(set_to_none=True)
        loss_sum, squared_error = 0.0, 0.0
        # The batch is processed in chunks whose gradients add up to the whole batch's: the same update,
        # with small temporaries that stay in the CPU caches and the allocator's pool.
        skipping = cfg.occupancy is not None
        for start in range(0, n_rays, chunk):
            part = slice(start, start + chunk)
            out = render_rays(
                self.model, rays[part], expression, cfg.samples_per_ray, stratified=True,
                generator=self._device_generator(), grid=self.grid if skipping else None, seen_only=skipping,
            )
            if skipping:
                self.grid.observe(out.sample_points, out.sample_transmittance)
            # eq. 8 (L1 over colour channels + lambda * sum over samples of ||delta x||), the matte and the
            # distortion terms, averaged over rays
            residual = out.rgb - target[part, :3]
            loss = residual.abs().sum(dim=-1).sum() + cfg.offset_weight * out.offset_norms.sum()
            if cfg.matte_weight:
                loss = loss + cfg.matte_weight * (out.alpha - target[part, 3]).abs().sum()
            if cfg.distortion_weight:
                loss = loss + cfg.distortion_weight * out.distortion.sum()
            loss = loss / n_rays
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
        if cfg.occupancy is not None:
            self.grid.update_every_n_steps(self.step, self.model.appearance_density, self.model.motion_offsets,
                                           self.train_expressions, cfg.occupancy, self.generator)
        return {"loss": loss_sum, "psnr": psnr(squared_error / (3 * n_rays)), "resolution": width}

    def ray_chunk(self) -> int:
        return ray_chunk(self.config.train, self.device)

    def _device_generator(self) -> torch.Generator | None:
        # Stratified jitter uses the CPU sampler's stream on CPU; on a GPU the global CUDA stream is used.
        return self.generator if self.device.type == "cpu" else None

    # ------------------------------------------------------------------ the loop
    def train(self, max_minutes: float | None = None, progress: bool = True) -> str:
        """Train until the configured iterations or the time budget; returns why it stopped (``"done"``,
        ``"budget"`` or ``"interrupted"``). A loss that becomes NaN or infinite stops it with a RunError, the
        last good state saved."""
        cfg = self.config.train
        start = time.monotonic()
        checkpoints = CheckpointPolicy(cfg.checkpoint_every, cfg.checkpoint_minutes)
        threads = CpuShare() if self.device.type == "cpu" else None  # as many threads as free cores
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
                if threads is not None:
                    threads.poll()
                self._pending = stats
                bar.update(1)
                bar.set_postfix(loss=f"{stats['loss']:.4f}", psnr=f"{stats['psnr']:.2f}")
                self._finish_step(stats)
                if checkpoints.due(self.step):
                    self.save_checkpoint()
                    checkpoints.written()
        except KeyboardInterrupt:
            reason = "interrupted"
        except TrainingDiverged as exc:
            failure = exc
        finally:
            bar.close()
            if threads is not None:
                threads.restore()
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
            record["eval_psnr"] = self.monitor.evaluate(stats["resolution"])
        if self.step % cfg.preview_every == 0 or last_step:
            self.monitor.write_preview(self.run_dir / PREVIEWS_DIR / f"step_{self.step:06d}.png", stats["resolution"])
        self._log(record)
