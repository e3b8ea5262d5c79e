"""Empty-space skipping: an occupancy grid over the canonical box that stays correct under the motion field.

Rays are sampled at canonical points ``x``; the field looks the appearance up at ``x + dx(x, theta)``. So the
grid is kept in two steps (docs/model.md, "Empty-space skipping"):

1. ``density``: a decaying running maximum of the appearance density at the cell centres of the *appearance*
   space (jittered inside the cells, with random view directions and random training expressions for the
   appearance MLP's inputs), as Instant-NGP keeps its grid;
2. ``max_offset``: a decaying running maximum of ``|dx(x, theta)|`` for training expressions, over the points
   ``x`` that the motion carries into occupied appearance cells (elsewhere the motion field does not matter).

A cell of the *sampling* space is occupied when an occupied appearance cell lies within ``max_offset`` of it
(the appearance occupancy dilated by that many cells, plus one for the discretisation): if ``x + dx`` is in
an occupied cell, then ``x`` is within ``|dx| <= max_offset`` of it. Samples in other cells have (up to the
threshold) no density for any expression seen in training, and are skipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn as nn
import torch.nn.functional as F

if TYPE_CHECKING:
    from .field import AvatarField

CHUNK = 65536  # points per pass when the grid is refreshed


@dataclass
class OccupancyConfig:
    """When and how the grid is kept during training (its resolution is the model's).

    ``min_opacity``: a cell whose density gives less opacity than this over one cell length is empty
    (Instant-NGP's threshold; the thin fog left there no longer renders, and training proceeds without it).
    """

    min_opacity: float = 0.01
    decay: float = 0.95  # of the running maxima, per update
    update_every: int = 16  # training steps between updates
    warmup: int = 256  # steps before the first update (the field is still fog)
    expressions: int = 4  # training expressions per update (for the offsets and the appearance MLP's input)
    offset_resolution: int = 32  # cells per axis where offsets are measured


def cell_points(resolution: int, bbox_min: torch.Tensor, bbox_max: torch.Tensor,
                jitter: torch.Generator | None = None) -> torch.Tensor:
    """``(R^3, 3)`` canonical ``(x, y, z)`` points, one per cell of an ``R^3`` grid over the box, in ``(z, y, x)``
    order; at the cell centres, or with a (CPU) generator uniformly placed inside their cells."""
    idx = torch.arange(resolution, device=bbox_min.device, dtype=torch.float32)
    z, y, x = torch.meshgrid(idx, idx, idx, indexing="ij")
    cells = torch.stack([x, y, z], dim=-1).reshape(-1, 3)
    if jitter is None:
        offset = torch.full_like(cells, 0.5)
    else:
        offset = torch.rand(cells.shape, generator=jitter).to(cells.device)
    return bbox_min + (cells + offset) * (bbox_max - bbox_min) / resolution


class OccupancyGrid(nn.Module):
    """``occupied`` ``(R, R, R)`` bool over the canonical box, index order ``(z, y, x)`` like the voxel grids.

    Inactive (every sample kept) until its first :meth:`update`.
    """

    def __init__(self, resolution: int, bbox_min: torch.Tensor, bbox_max: torch.Tensor):
        super().__init__()
        self.resolution = resolution
        self.register_buffer("bbox_min", torch.as_tensor(bbox_min, dtype=torch.float32).clone())
        self.register_buffer("bbox_max", torch.as_tensor(bbox_max, dtype=torch.float32).clone())
        self.register_buffer("density", torch.zeros(resolution, resolution, resolution))
        self.register_buffer("max_offset", torch.zeros(()))
        self.register_buffer("occupied", torch.ones(resolution, resolution, resolution, dtype=torch.bool))
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        # `updates > 0`, mirrored on the host: render paths ask per chunk, and a GPU read would sync each time.
        self.active = False
        self.register_load_state_dict_post_hook(lambda module, _: setattr(module, "active", bool(module.updates > 0)))

    @property
    def cell_size(self) -> torch.Tensor:
        """``(3,)`` cell edge lengths ``(x, y, z)`` in canonical units."""
        return (self.bbox_max - self.bbox_min) / self.resolution

    def cell_centres(self, jitter: torch.Generator | None = None) -> torch.Tensor:
        """See :func:`cell_points` (this grid's cells)."""
        return cell_points(self.resolution, self.bbox_min, self.bbox_max, jitter)

    def query(self, points_can: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` canonical points -> ``(...)`` bool: inside the box and in an occupied cell."""
        return self._lookup(self.occupied, points_can)

    def _lookup(self, cells: torch.Tensor, points_can: torch.Tensor) -> torch.Tensor:
        cell = ((points_can - self.bbox_min) / self.cell_size).floor().long()
        inside = ((cell >= 0) & (cell < self.resolution)).all(dim=-1)
        cell = cell.clamp(0, self.resolution - 1)
        r = self.resolution
        flat = (cell[..., 2] * r + cell[..., 1]) * r + cell[..., 0]
        return cells.reshape(-1)[flat] & inside

    @torch.no_grad()
    def fold_density(self, density: torch.Tensor, cfg: OccupancyConfig) -> None:
        """Fold ``(R^3,)`` appearance densities at :meth:`cell_centres` into the running maximum."""
        decay = cfg.decay if self.active else 0.0
        self.density.copy_(torch.maximum(self.density * decay, density.view_as(self.density)))

    def appearance_occupied(self, cfg: OccupancyConfig) -> torch.Tensor:
        """``(R, R, R)`` bool: cells of the appearance space whose density gives ``cfg.min_opacity`` or more
        over one cell length."""
        return 1.0 - torch.exp(-self.density * float(self.cell_size.min())) >= cfg.min_opacity

    def lands_in(self, appearance_occupied: torch.Tensor, warped_can: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` warped canonical points -> ``(...)`` bool: in a cell of ``appearance_occupied``
        (:meth:`appearance_occupied`)."""
        return self._lookup(appearance_occupied, warped_can)

    @torch.no_grad()
    def fold_offset(self, max_offset: float, cfg: OccupancyConfig) -> None:
        """Fold in the largest offset measured and rebuild ``occupied``: the appearance occupancy dilated by
        the running maximum offset (in cells, rounded up) plus one cell."""
        decay = cfg.decay if self.active else 0.0
        self.max_offset.copy_(torch.maximum(self.max_offset * decay, torch.as_tensor(max_offset)))
        reach = [math.ceil(float(self.max_offset) / float(c)) + 1 for c in self.cell_size.flip(0)]  # (z, y, x)
        dilated = F.max_pool3d(self.appearance_occupied(cfg).float()[None, None],
                               kernel_size=[2 * k + 1 for k in reach], stride=1, padding=reach)
        self.occupied.copy_(dilated[0, 0] > 0)
        self.updates += 1
        self.active = True

    def update(self, density: torch.Tensor, max_offset: float, cfg: OccupancyConfig) -> None:
        """:meth:`fold_density` then :meth:`fold_offset`."""
        self.fold_density(density, cfg)
        self.fold_offset(max_offset, cfg)

    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())


@torch.no_grad()
def refresh_occupancy(field: "AvatarField", expressions: torch.Tensor, cfg: OccupancyConfig,
                      generator: torch.Generator) -> None:
    """Update ``field.occupancy`` for ``(F, E)`` training expressions (see the module docstring).

    The appearance density is measured at jittered cell centres with random view directions, the chunks of
    cells taking the expressions in turn; offsets on a ``cfg.offset_resolution`` grid for every expression.
    """
    grid = field.occupancy
    centres = grid.cell_centres(jitter=generator)
    dirs = F.normalize(torch.randn(centres.shape, generator=generator), dim=-1).to(centres.device)
    density = torch.cat([
        field.appearance_density(points, view, expressions[k % len(expressions)])
        for k, (points, view) in enumerate(zip(centres.split(CHUNK), dirs.split(CHUNK)))
    ])
    grid.fold_density(density, cfg)
    # Only offsets that carry a point into occupied appearance matter: elsewhere the motion field is free.
    probes = cell_points(cfg.offset_resolution, field.bbox_min, field.bbox_max, jitter=generator)
    appearance = grid.appearance_occupied(cfg)
    largest = []
    for theta in expressions:
        for points in probes.split(CHUNK):
            offsets = field.motion_offsets(points, theta)
            lands = grid.lands_in(appearance, points + offsets)
            largest.append(offsets.norm(dim=-1).masked_fill(~lands, 0.0).max())
    grid.fold_offset(float(torch.stack(largest).max()), cfg)
