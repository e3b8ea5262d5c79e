"""Training an avatar on a tracked dataset (paper section 3.2 and 4.1), resumable and crash-safe.

A run folder holds (docs/training.md):
    config.json     the dataset path, ModelConfig and TrainConfig: enough to reproduce the run
    checkpoint.pt   model, optimiser, scheduler and sampler state at the last saved step (atomic writes)
    metrics.jsonl   one JSON line per logged step
    previews/       GT | render PNGs of a held-out frame now and then
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from .dataset import TrackedDataset, load_dataset
from .errors import DatasetError, RunError
from .fileio import atomic_path, write_json
from .geometry import pixel_grid
from .model import AvatarField, ModelConfig
from .model.occupancy import OccupancyConfig, refresh_occupancy
from .render import Rays, frame_rays, render_image, render_rays

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
METRICS_FILE = "metrics.jsonl"


@dataclass
class TrainConfig:
    """Optimisation settings. Defaults are the paper's recipe (section 4.1): the ``paper`` preset."""

    iterations: int = 10_000
    rays_per_batch: int = 4096  # rays of one frame per iteration
    samples_per_ray: int = 64
    ray_chunk: int | None = None  # rays per forward/backward pass; None: 1024 on a CPU, the whole batch on a GPU
    lr_grid: float = 1e-2
    lr_mlp: float = 1e-3
    lr_milestones: tuple[int, ...] = (500, 2000)
    lr_factor: float = 1.0 / 3.0
    offset_weight: float = 0.01  # lambda of eq. 8
    # (first step, image width) pairs: 256 px, then 512 px from step 6000
    resolution_schedule: tuple[tuple[int, int], ...] = ((0, 256), (6000, 512))
    log_every: int = 10
    eval_every: int = 1000  # held-out PSNR on a few eval frames
    eval_frames: int = 3
    preview_every: int = 1000
    checkpoint_every: int = 500
    checkpoint_minutes: float = 2.0  # also checkpoint at least this often
    seed: int = 0
    # empty-space skipping (model/occupancy.py); None: every sample is evaluated (the plain version)
    occupancy: OccupancyConfig | None = field(default_factory=OccupancyConfig)

    def resolution_at(self, step: int, native_width: int) -> int:
        """Training image width at ``step``, never above the dataset's own (upsampled targets add nothing)."""
        scheduled = max((start, width) for start, width in self.resolution_schedule if start <= step)[1]
        return min(scheduled, native_width)


PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    # Two CPU cores: a quarter of the rays, all at 256 px; under 2 minutes of training here (docs/pipeline.md).
    "cpu": TrainConfig(
        iterations=1500, rays_per_batch=1024, samples_per_ray=64, resolution_schedule=((0, 256),),
        log_every=10, eval_every=500, eval_frames=1, preview_every=500, checkpoint_every=250,
    ),
}

# The motion variant each preset uses unless --motion says otherwise. On 2 CPU cores `sum` reached the same
# held-out PSNR per iteration as `concat` at 1.7x fewer seconds per iteration (docs/training.md).
PRESET_MOTION: dict[str, str] = {"paper": "concat", "cpu": "sum"}


@dataclass
class RunConfig:
    """Everything a run was made from; saved as ``config.json`` in the run folder."""

    dataset: str
    preset: str
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_preset(dataset: Path, preset: str, motion: str | None = None, mlp_precision: str | None = None,
                    **overrides) -> "RunConfig":
        """A preset's recipe with the given :class:`TrainConfig` fields replaced (None values are ignored), the
        preset's motion variant unless ``motion`` names one, and ``auto`` MLP precision unless given."""
        train_cfg = replace(PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None})
        model = ModelConfig(motion=motion or PRESET_MOTION[preset], mlp_precision=mlp_precision or "auto")
        return RunConfig(dataset=str(Path(dataset).resolve()), preset=preset, model=model, train=train_cfg)

    @staticmethod
    def from_json(data: dict) -> "RunConfig":
        try:
            train = dict(data["train"])
            train["lr_milestones"] = tuple(train["lr_milestones"])
            train["resolution_schedule"] = tuple(tuple(p) for p in train["resolution_schedule"])
            if train.get("occupancy", {}) is not None:  # absent in runs made before it existed: the default
                train["occupancy"] = OccupancyConfig(**train.get("occupancy", {}))
            return RunConfig(
                dataset=data["dataset"], preset=data["preset"], model=ModelConfig(**data["model"]),
                train=TrainConfig(**train),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RunError(f"{CONFIG_FILE} is not a valid run configuration: {exc}") from None


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RunError("--device cuda was asked for, but no CUDA GPU is available")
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


class Trainer:
    """Trains one run. Use :meth:`create` for a new run folder and :meth:`resume` for an existing one."""

    def __init__(self, run_dir: Path, config: RunConfig, dataset: TrackedDataset, device: torch.device):
        self.run_dir, self.config, self.dataset, self.device = Path(run_dir), config, dataset, device
        cfg = config.train
        if dataset.expression_dim != config.model.expression_dim:
            raise RunError(
                f"the dataset has {dataset.expression_dim} expression coefficients, the model expects "
                f"{config.model.expression_dim}"
            )
        torch.manual_seed(cfg.seed)
        self.model = AvatarField(config.model, dataset.bbox_min, dataset.bbox_max).to(device)
        self.optimizer, self.scheduler = build_optimizer(self.model, cfg)
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.step = 0
        self.train_seconds = 0.0
        self._pixels: dict[int, torch.Tensor] = {}

    # ------------------------------------------------------------------ run folder
    @classmethod
    def create(cls, dataset_path: Path, run_dir: Path, config: RunConfig, device: torch.device) -> "Trainer":
        run_dir = Path(run_dir)
        if (run_dir / CONFIG_FILE).exists():
            raise RunError(f"{run_dir} already holds a run: pass --resume to continue it, or choose another folder")
        dataset = load_dataset(dataset_path)
        trainer = cls(run_dir, config, dataset, device)
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / CONFIG_FILE, config.to_json())
        (run_dir / METRICS_FILE).write_text("")
        return trainer

    @classmethod
    def resume(cls, run_dir: Path, device: torch.device, iterations: int | None = None) -> "Trainer":
        run_dir = Path(run_dir)
        config = load_run_config(run_dir)
        if iterations is not None:
            config = replace(config, train=replace(config.train, iterations=iterations))
            write_json(run_dir / CONFIG_FILE, config.to_json())
        trainer = cls(run_dir, config, load_dataset(Path(config.dataset)), device)
        if (run_dir / CHECKPOINT_FILE).exists():
            trainer.load_checkpoint()
        trainer._truncate_metrics()
        return trainer

    def save_checkpoint(self) -> None:
        state = {
            "step": self.step,
            "train_seconds": self.train_seconds,
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "config": self.config.to_json(),
        }
        with atomic_path(self.run_dir / CHECKPOINT_FILE) as tmp:
            torch.save(state, tmp)

    def load_checkpoint(self) -> None:
        state = load_checkpoint(self.run_dir, self.device)
        load_model_state(self.model, state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.step, self.train_seconds = state["step"], state["train_seconds"]

    def _truncate_metrics(self) -> None:
        """Drop metric lines written after the checkpoint (and a line cut short by a crash)."""
        kept = [r for r in read_metrics(self.run_dir) if isinstance(r.get("step"), int) and r["step"] <= self.step]
        with atomic_path(self.run_dir / METRICS_FILE) as tmp:
            tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))

    def _log(self, record: dict) -> None:
        with open(self.run_dir / METRICS_FILE, "a") as f:
            f.write(json.dumps(record) + "\n")

    # ------------------------------------------------------------------ one iteration
    def _pixel_grid(self, width: int) -> torch.Tensor:
        if width not in self._pixels:
            intr = self.dataset.intrinsics_at(width)
            self._pixels[width] = pixel_grid(intr.height, intr.width, self.device)
        return self._pixels[width]

    def sample_batch(self, width: int):
        """One training frame's rays (only rays that cross the canonical box) and their target colours."""
        cfg, ds = self.config.train, self.dataset
        train = ds.train_indices
        frame = train[int(torch.randint(len(train), (1,), generator=self.generator))]
        intr, pose, pixels = ds.intrinsics_at(width), ds.pose(frame, self.device), self._pixel_grid(width)
        idx, rays = self._rays_crossing_box(intr, pose, pixels, cfg.rays_per_batch)
        image = ds.images_at(width)[frame].view(-1, 4)
        target = image[idx.cpu(), :3].to(self.device).float() / 255.0
        return rays, target, ds.expressions[frame].to(self.device)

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
        chunk = self.config.train.ray_chunk
        return chunk if chunk is not None else (1024 if self.device.type == "cpu" else self.config.train.rays_per_batch)

    def _device_generator(self) -> torch.Generator | None:
        # Stratified jitter uses the CPU sampler's stream on CPU; on a GPU the global CUDA stream is used.
        return self.generator if self.device.type == "cpu" else None

    # ------------------------------------------------------------------ evaluation and previews
    def eval_indices(self) -> list[int]:
        ev = self.dataset.eval_indices or self.dataset.train_indices[-1:]
        picks = np.linspace(0, len(ev) - 1, min(self.config.train.eval_frames, len(ev))).round().astype(int)
        return [ev[i] for i in sorted(set(picks.tolist()))]

    def render_frame(self, frame: int, width: int) -> torch.Tensor:
        """``(H, W, 3)`` render of a dataset frame at ``width``."""
        self.model.eval()
        out = render_image(
            self.model, self.dataset.intrinsics_at(width), self.dataset.pose(frame, self.device),
            self.dataset.expressions[frame].to(self.device), self.config.train.samples_per_ray,
        )
        self.model.train()
        return out["rgb"].cpu()

    def evaluate(self, width: int, frames: list[int] | None = None) -> float:
        """Mean PSNR at ``width`` of ``frames`` (default: a few held-out frames, :meth:`eval_indices`)."""
        values = []
        for frame in frames if frames is not None else self.eval_indices():
            target = self.dataset.images_at(width)[frame, ..., :3].float() / 255.0
            values.append(psnr(float((self.render_frame(frame, width) - target).square().mean())))
        return float(np.mean(values))

    def write_preview(self, width: int) -> Path:
        frame = self.eval_indices()[0]
        target = self.dataset.images_at(width)[frame, ..., :3].float() / 255.0
        side_by_side = torch.cat([target, self.render_frame(frame, width)], dim=1)
        path = self.run_dir / "previews" / f"step_{self.step:06d}.png"
        path.parent.mkdir(exist_ok=True)
        with atomic_path(path) as tmp:
            Image.fromarray((side_by_side.clamp(0, 1) * 255).round().byte().numpy()).save(tmp, format="PNG")
        return path

    # ------------------------------------------------------------------ the loop
    def train(self, max_minutes: float | None = None, progress: bool = True) -> str:
        """Train until the configured iterations or the time budget; returns why it stopped."""
        cfg = self.config.train
        start = time.monotonic()
        last_checkpoint = start
        bar = tqdm(
            total=cfg.iterations, initial=self.step, desc="training", unit="it", mininterval=0.5, disable=not progress
        )
        reason = "done"
        try:
            while self.step < cfg.iterations:
                if max_minutes is not None and time.monotonic() - start >= max_minutes * 60:
                    reason = "budget"
                    break
                t0 = time.perf_counter()
                stats = self.train_step()
                self.train_seconds += time.perf_counter() - t0
                bar.update(1)
                bar.set_postfix(loss=f"{stats['loss']:.4f}", psnr=f"{stats['psnr']:.2f}")
                self._after_step(stats, last_step=self.step == cfg.iterations)
                if (
                    self.step % cfg.checkpoint_every == 0
                    or time.monotonic() - last_checkpoint > cfg.checkpoint_minutes * 60
                ):
                    self.save_checkpoint()
                    last_checkpoint = time.monotonic()
        except KeyboardInterrupt:
            reason = "interrupted"
        finally:
            bar.close()
            self.save_checkpoint()
        return reason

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


def read_metrics(run_dir: Path) -> list[dict]:
    """The records of ``metrics.jsonl``, in order; a line cut short by a crash is skipped."""
    path = Path(run_dir) / METRICS_FILE
    records = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict):
            records.append(record)
    return records


def load_run_config(run_dir: Path) -> RunConfig:
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise RunError(f"{run_dir} is not a run folder ({CONFIG_FILE} is missing)")
    try:
        return RunConfig.from_json(json.loads(path.read_text()))
    except json.JSONDecodeError as exc:
        raise RunError(f"{path} is not valid JSON: {exc}") from None


def load_checkpoint(run_dir: Path, device: torch.device) -> dict:
    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.exists():
        raise RunError(f"{run_dir} has no checkpoint yet ({CHECKPOINT_FILE} is missing)")
    try:
        return torch.load(path, map_location=device, weights_only=False)
    except Exception as exc:  # a damaged file: torch raises several unrelated types
        raise RunError(f"cannot read {path}: {exc}") from None


def load_model_state(model: AvatarField, state: dict) -> None:
    """Load a checkpoint's model state. The occupancy grid's buffers may be missing or of an older layout: a
    grid never written stays inactive, and missing parts keep their conservative defaults (nothing skipped)."""
    known = model.state_dict().keys()
    state = {k: v for k, v in state.items() if not k.startswith("occupancy.") or k in known}
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith("occupancy.")]
    if missing or result.unexpected_keys:
        raise RunError(f"the checkpoint does not fit the model: missing {missing}, unexpected {result.unexpected_keys}")


def load_avatar(run_dir: Path, device: torch.device) -> tuple[RunConfig, AvatarField, int]:
    """The trained field of a run (in eval mode) with its config and checkpoint step, for rendering and evaluation."""
    config = load_run_config(run_dir)
    state = load_checkpoint(run_dir, device)
    model = AvatarField(config.model, state["model"]["bbox_min"], state["model"]["bbox_max"]).to(device)
    load_model_state(model, state["model"])
    return config, model.eval(), int(state["step"])

