"""Where a training step's rays come from (:class:`RaySampler`, used by train.py): a frame drawn (the rare
expressions more often; at the finish a second one among the rarest), its pixels drawn (a share in the eyes' and
the mouth's focus boxes), the rays that cross the canonical box."""

from __future__ import annotations

import torch

from ..core.dataset import TrackedDataset
from ..core.errors import DatasetError
from ..core.geometry import pixel_grid
from .config import TrainConfig
from .render import Rays, frame_rays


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
    or its rare expressions more often (during the finish, half the rays from one of the rarest frames), a share
    ``focus_share`` of the rays in the frame's eyes and mouth and the rest uniform among the pixels whose ray
    crosses the canonical box. It draws from the run's one random stream,
    ``generator`` (saved in the checkpoint), so a resumed run draws what the uninterrupted one would."""

    def __init__(self, dataset: TrackedDataset, bbox_min: torch.Tensor, bbox_max: torch.Tensor, pixels: PixelGrids,
                 generator: torch.Generator, source: str):
        self.dataset, self.bbox_min, self.bbox_max, self.source = dataset, bbox_min, bbox_max, source
        self.pixels, self.generator, self.device = pixels, generator, bbox_min.device
        self._weights: torch.Tensor | None = None  # of the training frames, when rare_frames > 0
        self._rarest: tuple[float, list[int]] | None = None  # the finish's share and frames

    def step_batches(self, width: int, cfg: TrainConfig, finishing: bool) -> list[tuple[Rays, torch.Tensor,
                                                                                   torch.Tensor]]:
        """A step's rays, a :meth:`sample` per frame: one frame's ``rays_per_batch``; during the finish
        (``finishing``) half of them from one of the rarest frames (:meth:`rarest`) and half from a frame drawn as
        before, which keeps the rest of the face where it was while the rare expression is learnt."""
        if not finishing:
            return [self.sample(width, cfg)]
        rare = max(1, cfg.rays_per_batch // 2)
        batches = [self.sample(width, cfg, count=rare, rarest=True)]
        if cfg.rays_per_batch > rare:
            batches.append(self.sample(width, cfg, count=cfg.rays_per_batch - rare))
        return batches

    def sample(self, width: int, cfg: TrainConfig, count: int | None = None,
               rarest: bool = False) -> tuple[Rays, torch.Tensor, torch.Tensor]:
        """One training frame's ``count`` rays (default ``rays_per_batch``; only rays that cross the canonical
        box), their ``(R, 4)`` targets (colour over white and the matte's alpha, in [0, 1]) and the frame's
        ``(E,)`` expression, at ``width``; ``rarest``: the frame is one of :meth:`rarest`'s. ``cfg`` is read at
        each call: a benchmark changes the rays per batch between steps."""
        ds, train = self.dataset, self.dataset.train_indices
        count = cfg.rays_per_batch if count is None else count
        if rarest:
            frames = self.rarest(cfg.finish_share)
            frame = frames[int(torch.randint(len(frames), (1,), generator=self.generator))]
        elif cfg.rare_frames > 0:
            frame = train[int(torch.multinomial(self.frame_weights(cfg.rare_frames), 1, generator=self.generator))]
        else:
            frame = train[int(torch.randint(len(train), (1,), generator=self.generator))]
        intr, pose, pixels = ds.intrinsics_at(width), ds.pose(frame, self.device), self.pixels(width)
        focus_idx, focus_rays = self.focus_rays(frame, intr, pose, round(cfg.focus_share * count))
        idx, rays = self.rays_crossing_box(intr, pose, pixels, count - len(focus_idx))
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

    def rarest(self, share: float) -> list[int]:
        """The ``share`` of the training frames (at least one) whose expressions are farthest from the video's mean
        face (largest ``|theta|^2``), in video order.

        A blink is a few frames among hundreds: drawn among all of them, even more often (``rare_frames``), what it
        taught is undone by the steps that follow, and the avatar's eyes stay half open on the very frames it
        trained on. Trained on last, these frames close them (docs/training.md, "A closed eye").
        """
        if self._rarest is None or self._rarest[0] != share:
            train = self.dataset.train_indices
            norms = self.dataset.expressions[train].square().sum(-1)
            count = max(1, round(share * len(train)))
            self._rarest = share, sorted(train[int(i)] for i in torch.topk(norms, count).indices)
        return self._rarest[1]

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
