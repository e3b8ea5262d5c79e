"""The held-out estimate a training logs (``eval_psnr`` in metrics.jsonl) and its previews: a few held-out frames'
pixels drawn once, rendered every ``eval_every`` steps (docs/training.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..core.dataset import TrackedDataset
from ..core.fileio import atomic_path
from ..core.metrics import mse, psnr, spread
from .config import TrainConfig
from .model import AvatarField
from .model.occupancy import OccupancyGrid
from .render import render_pixels, to_uint8
from .sampler import PixelGrids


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
