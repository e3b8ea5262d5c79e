"""What a training costs before it starts (docs/safety.md): its memory per pass of rays and its disk, checked
against the machine by train.py before anything is allocated or written; the rays per pass on a CPU."""

from __future__ import annotations


import torch

from ..core.dataset import TrackedDataset
from .config import RunConfig, TrainConfig
from .model.field import sample_bytes, state_bytes
from .model.occupancy import CHUNK as REFRESH_CHUNK
from .model.occupancy import grid_bytes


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
