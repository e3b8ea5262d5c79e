"""Empty-space skipping: an occupancy grid over the canonical box that stays correct under the motion field.

Rays are sampled at canonical points ``x``; the field looks the appearance up at ``x + dx(x, theta)``. So the
grid is kept in two steps (docs/model.md, "Empty-space skipping"):

1. ``density``: a decaying running maximum of the appearance density at the cell centres of the *appearance*
   space (jittered inside the cells, with random view directions and random training expressions for the
   appearance MLP's inputs), as Instant-NGP keeps its grid. ``appearance``: the cells with density, grown by
   one cell (a cell is measured at one point; the density around it is continuous);
2. ``offset``: per cell of the *sampling* space, a decaying running maximum of ``|dx(x, theta)|`` for training
   expressions, over the points ``x`` of the cell and its neighbours that the motion carries into
   ``appearance`` (elsewhere the motion field does not matter).

A cell of the sampling space is occupied when an ``appearance`` cell lies within the cell's own ``offset``
(in cells, rounded up): if ``x + dx`` is in an appearance cell, ``x`` is within ``|dx|`` of it. So the grid
reaches as far as the face moves where it moves, and stays tight around still parts. Samples in other cells
have (up to the threshold) no density for any expression seen in training, and are skipped before anything
is evaluated. The samples kept are then warped, and those whose warped point lands outside ``appearance`` are
skipped too, before the appearance grid and MLP. Both skips happen in the renderer (``render.py``).

Training skips more: the occupied cells that no training ray has *seen* (``seen``). Training observes the
transmittance of its rays at every sample (:meth:`OccupancyGrid.observe`; at a skipped sample too, where it
counts the skipped ones as empty), and ``visible`` keeps its running maximum per cell, decaying by
``cfg.seen_decay`` per update. A cell is seen while that maximum is at least ``cfg.min_transmittance``:
behind an opaque surface, from every training view, a sample adds less than that to its ray's colour, and its
density only matters to samples further behind. (A cell that holds a surface is seen: its samples in front of
the surface have the transmittance of the rays arriving there.) If a surface in front clears, the
rays' transmittance there rises, and the cell is seen again at the next update. Renders keep these cells: a
new view may look at them (their early ray termination skips what is behind a surface anyway).

The grid is the field's sibling, as nerfacc's estimators are: it knows nothing of the field but two functions
it is given (the appearance density and the motion offsets), and it owns its update schedule
(:meth:`OccupancyGrid.update_every_n_steps`), which training calls after every step.
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import OccupancyConfig

CHUNK = 65536  # points per pass when the grid is refreshed


def cell_points(resolution: int, bbox_min: torch.Tensor, bbox_max: torch.Tensor,
                jitter: torch.Generator | None = None, cells: torch.Tensor | None = None) -> torch.Tensor:
    """``(R^3, 3)`` canonical ``(x, y, z)`` points, one per cell of an ``R^3`` grid over the box, in ``(z, y, x)``
    order; at the cell centres, or with a (CPU) generator uniformly placed inside their cells. ``cells``: the
    ``(P,)`` flat indices (in that order) of the cells to place points in, ``(P, 3)`` points (default: all)."""
    if cells is None:
        cells = torch.arange(resolution**3, device=bbox_min.device)
    x, y, z = cells % resolution, cells // resolution % resolution, cells // resolution**2
    corner = torch.stack([x, y, z], dim=-1).float()  # in cells
    if jitter is None:
        offset = torch.full_like(corner, 0.5)
    else:
        offset = torch.rand(corner.shape, generator=jitter).to(corner.device)
    return bbox_min + (corner + offset) * (bbox_max - bbox_min) / resolution


class OccupancyGrid(nn.Module):
    """``occupied`` ``(R, R, R)`` bool over the canonical box, index order ``(z, y, x)`` like the voxel grids.

    Inactive (every sample kept) until its first :meth:`update`.
    """

    def __init__(self, resolution: int, bbox_min: torch.Tensor, bbox_max: torch.Tensor):
        super().__init__()
        self.resolution = resolution
        cells = (resolution, resolution, resolution)
        self.register_buffer("bbox_min", torch.as_tensor(bbox_min, dtype=torch.float32).clone())
        self.register_buffer("bbox_max", torch.as_tensor(bbox_max, dtype=torch.float32).clone())
        self.register_buffer("density", torch.zeros(cells))
        self.register_buffer("offset", torch.zeros(cells))
        self.register_buffer("appearance", torch.ones(cells, dtype=torch.bool))
        self.register_buffer("occupied", torch.ones(cells, dtype=torch.bool))
        self.register_buffer("visible", torch.ones(cells))  # running maximum of training rays' transmittance
        self.register_buffer("seen", torch.ones(cells, dtype=torch.bool))  # occupied and seen by training rays
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))
        # `updates > 0`, mirrored on the host: render paths ask per chunk, and a GPU read would sync each time.
        self.active = False
        self.register_load_state_dict_post_hook(lambda module, _: setattr(module, "active", bool(module.updates > 0)))

    @property
    def cell_size(self) -> torch.Tensor:
        """``(3,)`` cell edge lengths ``(x, y, z)`` in canonical units."""
        return (self.bbox_max - self.bbox_min) / self.resolution

    def cell_centres(self, jitter: torch.Generator | None = None, cells: torch.Tensor | None = None) -> torch.Tensor:
        """See :func:`cell_points` (this grid's cells)."""
        return cell_points(self.resolution, self.bbox_min, self.bbox_max, jitter, cells)

    def cells_to_measure(self, cfg: OccupancyConfig) -> torch.Tensor:
        """``(R^3,)`` bool in :meth:`cell_centres` order: the cells whose density the next update measures
        (see :class:`OccupancyConfig`). A cell left out keeps its decayed density: below the threshold if it
        was, above it until its next turn if it and its neighbours were that far above."""
        updates = int(self.updates)
        if updates < cfg.full_updates:
            return torch.ones(self.resolution**3, dtype=torch.bool, device=self.density.device)
        cells = torch.arange(self.resolution**3, device=self.density.device)
        in_turn = cells % cfg.explore_every == updates % cfg.explore_every
        # Cells dense until their turn whatever they measure, with all their neighbours so too: they and their
        # neighbours stay in `appearance` meanwhile, however they would measure.
        lasting = self._dense(self.density * cfg.decay**cfg.explore_every, cfg)
        deep = ~_grow(~lasting)
        return in_turn | (self.appearance & ~deep).reshape(-1)

    def _dense(self, density: torch.Tensor, cfg: OccupancyConfig) -> torch.Tensor:
        """Densities giving ``cfg.min_opacity`` or more over one cell length."""
        return 1.0 - torch.exp(-density * float(self.cell_size.min())) >= cfg.min_opacity

    def query(self, points_can: torch.Tensor, seen_only: bool = False) -> torch.Tensor:
        """``(..., 3)`` canonical sample points -> ``(...)`` bool: inside the box and in an occupied cell
        (``seen_only``: one that training rays have seen, see the module docstring)."""
        return self._lookup(self.seen if seen_only else self.occupied, points_can)

    def query_appearance(self, warped_can: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` warped canonical points -> ``(...)`` bool: inside the box and in an ``appearance`` cell
        (the motion has been applied: no reach needed)."""
        return self._lookup(self.appearance, warped_can)

    def _lookup(self, cells: torch.Tensor, points_can: torch.Tensor) -> torch.Tensor:
        flat, inside = self._cell_index(points_can)
        return cells.reshape(-1)[flat] & inside

    def _cell_index(self, points_can: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(..., 3)`` canonical points -> ``(...)`` flat cell indices (clamped into the grid) and whether each
        point is inside the box."""
        cell = ((points_can - self.bbox_min) / self.cell_size).floor().long()
        inside = ((cell >= 0) & (cell < self.resolution)).all(dim=-1)
        cell = cell.clamp(0, self.resolution - 1)
        r = self.resolution
        return (cell[..., 2] * r + cell[..., 1]) * r + cell[..., 0], inside

    @torch.no_grad()
    def observe(self, points_can: torch.Tensor, transmittance: torch.Tensor) -> None:
        """Fold the transmittance ``(...)`` that training rays had at ``(..., 3)`` canonical sample points into
        ``visible`` (a running maximum per cell; ``seen`` follows at the next update)."""
        flat, inside = self._cell_index(points_can)
        self.visible.view(-1).scatter_reduce_(0, flat[inside], transmittance[inside].float(), "amax")

    @torch.no_grad()
    def fold_density(self, density: torch.Tensor, cfg: OccupancyConfig) -> None:
        """Fold ``(R^3,)`` appearance densities at :meth:`cell_centres` into the running maximum and rebuild
        ``appearance``: the cells whose density gives ``cfg.min_opacity`` or more over one cell length, grown
        by one cell."""
        decay = cfg.decay if self.active else 0.0
        self.density.copy_(torch.maximum(self.density * decay, density.view_as(self.density)))
        self.appearance.copy_(_grow(self._dense(self.density, cfg)))

    @torch.no_grad()
    def fold_offset(self, offset: torch.Tensor, cfg: OccupancyConfig) -> None:
        """Fold ``(R, R, R)`` offset lengths per cell into the running maximum and rebuild ``occupied``: each
        cell is occupied when ``appearance`` holds a cell within its offset (in cells of the shortest edge,
        rounded up)."""
        decay = cfg.decay if self.active else 0.0
        self.offset.copy_(torch.maximum(self.offset * decay, offset.view_as(self.offset)))
        reach = torch.ceil(self.offset / float(self.cell_size.min())).long()
        occupied, grown = self.appearance.clone(), self.appearance
        # The appearance grown by `cells`, kept where the reach is that far (no further than across the grid).
        for cells in range(1, min(int(reach.max()), self.resolution) + 1):
            grown = _grow(grown)
            occupied |= grown & (reach >= cells)
        self.occupied.copy_(occupied)
        self.seen.copy_(occupied & (self.visible >= cfg.min_transmittance))
        # The prior (every cell seen) decays like an observation: the cut starts once 14 updates have observed
        self.visible.mul_(cfg.seen_decay)
        self.updates += 1
        self.active = True

    def update(self, density: torch.Tensor, offset: torch.Tensor, cfg: OccupancyConfig) -> None:
        """:meth:`fold_density` then :meth:`fold_offset`."""
        self.fold_density(density, cfg)
        self.fold_offset(offset, cfg)

    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())

    def update_every_n_steps(self, step: int, density_fn: DensityFn, offset_fn: OffsetFn,
                             expressions: torch.Tensor, cfg: OccupancyConfig, generator: torch.Generator) -> bool:
        """The grid's schedule, called after training step ``step``: from ``cfg.warmup`` on, every
        ``cfg.update_every`` steps, :meth:`refresh` for ``cfg.expressions`` expressions drawn from the ``(F, E)``
        training ``expressions``. Returns whether it refreshed."""
        if step < cfg.warmup or step % cfg.update_every:
            return False
        picks = torch.randint(len(expressions), (cfg.expressions,), generator=generator)
        self.refresh(density_fn, offset_fn, expressions[picks].to(self.density.device), cfg, generator)
        return True

    @torch.no_grad()
    def refresh(self, density_fn: DensityFn, offset_fn: OffsetFn, expressions: torch.Tensor, cfg: OccupancyConfig,
                generator: torch.Generator) -> None:
        """Update the grid for ``(F, E)`` training expressions (see the module docstring).

        The appearance density is measured at jittered centres of :meth:`cells_to_measure` with random view
        directions, the chunks of cells taking the expressions in turn; offsets at a jittered point per cell
        of a ``cfg.offset_resolution`` grid, for every expression.
        """
        measured = self.cells_to_measure(cfg).nonzero().squeeze(-1)
        centres = self.cell_centres(jitter=generator, cells=measured)
        dirs = F.normalize(torch.randn(centres.shape, generator=generator), dim=-1).to(centres.device)
        chunk = min(CHUNK, -(-len(centres) // len(expressions)))  # at least one chunk per expression
        density = centres.new_zeros(self.resolution**3).index_copy(0, measured, torch.cat([
            density_fn(points, view, expressions[k % len(expressions)])
            for k, (points, view) in enumerate(zip(centres.split(chunk), dirs.split(chunk)))
        ]))
        self.fold_density(density, cfg)
        probes = cell_points(cfg.offset_resolution, self.bbox_min, self.bbox_max, jitter=generator)
        largest = probes.new_zeros(probes.shape[0])
        for theta in expressions:
            for points, best in zip(probes.split(CHUNK), largest.split(CHUNK)):
                offsets = offset_fn(points, theta)
                lands = self.query_appearance(points + offsets)
                torch.maximum(best, offsets.norm(dim=-1).masked_fill(~lands, 0.0), out=best)
        r = cfg.offset_resolution
        self.fold_offset(_local_maximum(largest.view(r, r, r), self.resolution), cfg)


# The field's functions a grid measures (AvatarField.appearance_density and .motion_offsets):
# (P, 3) canonical points, (P, 3) view directions, (E,) expression -> (P,) density;
# (P, 3) canonical points, (E,) expression -> (P, 3) canonical offsets.
DensityFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
OffsetFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def grid_bytes(resolution: int) -> int:
    """Bytes of an :class:`OccupancyGrid`'s buffers at ``resolution`` cells per axis."""
    with torch.device("meta"):  # nothing allocated
        grid = OccupancyGrid(resolution, torch.zeros(3), torch.ones(3))
    return sum(b.numel() * b.element_size() for b in grid.buffers())


def _grow(values: torch.Tensor) -> torch.Tensor:
    """``(r, r, r)`` values -> the maximum over each cell and its 26 neighbours (bool cells: grown by one).

    A 3x3x3 maximum is three 1-D maxima, one per axis, taken in place on shifted views: ~30x faster on a CPU
    than ``max_pool3d``, whose five calls were a sixth of a refresh."""
    out = values
    for dim in range(3):
        n = values.shape[dim]
        before, out = out, out.clone()
        lower, upper = out.narrow(dim, 1, n - 1), out.narrow(dim, 0, n - 1)
        torch.maximum(lower, before.narrow(dim, 0, n - 1), out=lower)
        torch.maximum(upper, before.narrow(dim, 1, n - 1), out=upper)
    return out


def _local_maximum(values: torch.Tensor, size: int) -> torch.Tensor:
    """``(r, r, r)`` values -> ``(size, size, size)``: the maximum over each cell's neighbours, resampled to
    ``size`` cells per axis (nearest)."""
    local = _grow(values)[None, None]
    return F.interpolate(local, size=(size, size, size), mode="nearest")[0, 0]
