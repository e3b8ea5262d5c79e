"""Training an avatar on a tracked dataset (paper section 3.2 and 4.1), resumable and crash-safe.

What it trains from is a :class:`~avatarmav.avatar.config.RunConfig`; what it writes (config, checkpoints, metrics,
previews) goes into a run folder through runfolder.py, which also reads it back, checked, for a resume. The loop's
parts are modules of their own: the rays (sampler.py), the held-out estimate (monitor.py), the optimiser
(optim.py) and what a training costs (costs.py).
"""

from __future__ import annotations

import math
import time
import uuid
from dataclasses import replace
from pathlib import Path

import torch
from tqdm import tqdm

from ..core.dataset import TrackedDataset, load_dataset
from ..core.errors import RunError
from ..core.fileio import check_output_folder, one_line
from ..core.metrics import psnr
from ..core.resources import CpuShare, require_memory, require_space
from .config import RunConfig
from .costs import MAX_RAYS_PER_PIXEL, ray_chunk, training_disk, training_memory
from .model import AvatarField
from .model.occupancy import OccupancyGrid
from .monitor import HeldOutMonitor
from .optim import CLEAN_MOMENTS_EVERY, build_optimizer, zero_vanishing_moments
from .render import render_rays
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
from .sampler import PixelGrids, RaySampler


class TrainingDiverged(RunError):
    """The loss became NaN or infinite: training cannot go on from here."""


# ---------------------------------------------------------------------------------------------- the parts
# What a step needs besides the optimisation (as gsplat's strategies: small objects the loop uses): where the rays
# come from (sampler.py), the held-out estimate and previews (monitor.py), when to checkpoint (here).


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
    def create(cls, dataset_path: Path, run_dir: Path, config: RunConfig, device: torch.device,
               dataset_expression_dim: bool = False) -> "Trainer":
        """A new run in ``run_dir``, which must not exist yet or be empty; ``dataset_expression_dim``: the model takes
        the dataset's expression_dim (where the user gave none) instead of refusing one that differs."""
        run_dir = Path(run_dir)
        if (run_dir / CONFIG_FILE).exists():
            raise RunError(f"{run_dir} already holds a run: pass --resume to continue it, or choose another folder")
        check_output_folder(run_dir, RUN_FOLDER, overwrite=None)
        dataset = load_dataset(dataset_path)
        config = replace(config, run_id=uuid.uuid4().hex, dataset_fingerprint=dataset.fingerprint)
        if dataset_expression_dim:
            config = replace(config, model=replace(config.model, expression_dim=dataset.expression_dim))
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
        batches = self.sampler.step_batches(width, cfg, cfg.finishing(self.step))  # a (rays, target, theta) per frame
        n_rays = sum(len(rays) for rays, _, _ in batches)
        chunk = self.ray_chunk()
        self.optimizer.zero_grad(set_to_none=True)
        loss_sum, squared_error = 0.0, 0.0
        # The batch is processed in chunks whose gradients add up to the whole batch's: the same update,
        # with small temporaries that stay in the CPU caches and the allocator's pool.
        skipping = cfg.occupancy is not None
        for rays, target, expression in batches:
            for start in range(0, len(rays), chunk):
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
