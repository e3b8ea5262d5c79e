"""Motion baked for one frame: the offsets of one expression computed once per vertex of an occupancy grid,
then interpolated at the samples (docs/model.md, "Baked motion").

A render evaluates the motion field at every sample the occupancy grid keeps, 20-40 per ray. The field is
smooth (its own grids are coarser than the occupancy grid), so for one expression its offsets can be computed
at the vertices of the occupied cells alone, several times fewer points than a frame's samples, and
interpolated trilinearly in between; samples in other cells are skipped anyway. The result differs from the
exact field by the interpolation error (``tests/test_baking.py``; a render's PSNR against the exact one is in
docs/model.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .grids import in_blocks, normalise_points, sample_blocks, sample_grid

CHUNK = 65536  # vertices through the motion field per pass
# Cells per axis the motion is baked at, at least: a coarser occupancy grid's cells are split to reach it (a
# motion baked at 8^3 vertices is 29 dB from the exact render, at 64^3 55-60 dB)
BAKE_CELLS = 64


def bake_factor(resolution: int) -> int:
    """How many bake cells per axis each cell of an occupancy grid of ``resolution`` cells is split into."""
    return -(-BAKE_CELLS // resolution)


def needed_vertices(occupied: torch.Tensor) -> torch.Tensor:
    """``(R, R, R)`` bool cells -> ``(R+1, R+1, R+1)`` bool vertices, ``(z, y, x)`` order: the corners of the
    occupied cells (a vertex is needed when any of the up to eight cells around it is occupied)."""
    cells = F.pad(occupied.float()[None, None], (1, 1, 1, 1, 1, 1))
    return F.max_pool3d(cells, kernel_size=2, stride=1)[0, 0] > 0


def vertex_points(resolution: int, bbox_min: torch.Tensor, bbox_max: torch.Tensor) -> torch.Tensor:
    """``((R+1)^3, 3)`` canonical ``(x, y, z)`` points of the vertices of an ``R^3`` grid over the box, in
    ``(z, y, x)`` order (the order of a voxel grid's ``(C, Lz, Ly, Lx)`` tensor)."""
    steps = torch.linspace(0.0, 1.0, resolution + 1, device=bbox_min.device)
    z, y, x = torch.meshgrid(steps, steps, steps, indexing="ij")
    return bbox_min + torch.stack([x, y, z], dim=-1).reshape(-1, 3) * (bbox_max - bbox_min)


class BakedMotion:
    """A field (``render.Field``) whose :meth:`warp` interpolates the motion of one ``(E,)`` ``expression``,
    computed by ``field.warp`` at the corners of the ``(R, R, R)`` ``occupied`` cells (each split into
    :func:`bake_factor` ``^3`` cells); :meth:`shade` is the field's. Only valid for that expression, and for samples in occupied cells (elsewhere the offsets fall
    towards zero: the renderer skips those samples before warping)."""

    def __init__(self, field, occupied: torch.Tensor, expression: torch.Tensor):
        self.field, self.expression = field, expression
        self.bbox_min, self.bbox_max = field.bbox_min, field.bbox_max
        factor = bake_factor(occupied.shape[0])
        for dim in range(3):  # each cell split into factor^3 cells
            occupied = occupied.repeat_interleave(factor, dim=dim)
        resolution = occupied.shape[0]
        needed = needed_vertices(occupied).reshape(-1).nonzero().squeeze(-1)
        points = vertex_points(resolution, self.bbox_min, self.bbox_max)[needed]
        offsets = points.new_zeros((resolution + 1) ** 3, 3)
        for index, part in zip(needed.split(CHUNK), points.split(CHUNK)):
            offsets[index] = field.warp(part, expression)
        self.baked_points = len(needed)
        # (3, Lz, Ly, Lx): a voxel grid of offsets, vertices on the box faces (grids.sample_grid)
        self.offsets = offsets.T.reshape(3, resolution + 1, resolution + 1, resolution + 1).contiguous()

    def warp(self, points_can: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        """``(P, 3)`` canonical points in occupied cells -> ``(P, 3)`` interpolated offsets (``expression`` must
        be the baked one)."""
        if expression is not self.expression and not torch.equal(expression, self.expression):
            raise ValueError("this motion was baked for another expression")
        if points_can.shape[0] == 0:
            return torch.zeros_like(points_can)
        blocks = sample_blocks(points_can.device)
        points_norm = in_blocks(normalise_points(points_can, self.bbox_min, self.bbox_max), blocks)
        return sample_grid(self.offsets, points_norm).transpose(1, 2).reshape(-1, 3)[: points_can.shape[0]]

    def shade(self, *args, **kwargs) -> tuple[torch.Tensor, torch.Tensor]:
        return self.field.shade(*args, **kwargs)
