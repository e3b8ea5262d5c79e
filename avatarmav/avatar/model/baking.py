"""A frame baked: its motion, and its appearance seen from its camera, computed once per vertex of an occupancy
grid's cells, then interpolated at the samples (docs/model.md, "Baked motion and appearance").

A render evaluates the motion field at every sample the occupancy grid keeps, 20-40 per ray, and the
appearance MLP at every warped sample that lands in the appearance. For one expression (and one view: the
appearance barely changes across a camera's field of view) both are functions of a canonical point alone, so
they can be computed at the vertices of the cells that matter (several times fewer points than a frame's
samples) and interpolated trilinearly in between; samples in other cells are skipped anyway. The motion is
smooth (its own grids are coarser than the occupancy grid); the appearance is as fine as its grid, so its
bake errs more. Both errors are measured (``tests/test_baking.py``, ``tests/test_occupancy.py``; a render's
PSNR against the exact one is in docs/model.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .grids import in_blocks, normalise_points, sample_blocks, sample_grid
from .occupancy import cell_index

CHUNK = 65536  # vertices through the field per pass
# Bake cells whose corners differ by more than this in opacity (over one cell length) or in colour times opacity
# are shaded exactly, not interpolated: across an edge (lips, teeth, eyelids, the silhouette) trilinear
# interpolation blurs what the face mesh of the fidelity measures and a viewer look at (docs/model.md)
EXACT_SPREAD = 0.1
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


def bake(cells: torch.Tensor, bbox_min: torch.Tensor, bbox_max: torch.Tensor, channels: int,
         values_at) -> tuple[torch.Tensor, int]:
    """A function computed at the corners of the ``(R, R, R)`` bool ``cells`` over the box, each cell split into
    :func:`bake_factor` ``^3`` cells: ``values_at`` maps ``(P, 3)`` canonical points to ``(P, channels)``.
    Returns the ``(C, L, L, L)`` voxel grid of those values (``L`` = split cells + 1, vertices on the box faces
    as :func:`~.grids.sample_grid` reads them; zero at the vertices not computed) and how many were computed."""
    factor = bake_factor(cells.shape[0])
    for dim in range(3):  # each cell split into factor^3 cells
        cells = cells.repeat_interleave(factor, dim=dim)
    resolution = cells.shape[0]
    needed = needed_vertices(cells).reshape(-1).nonzero().squeeze(-1)
    points = vertex_points(resolution, bbox_min, bbox_max)[needed]
    values = points.new_zeros((resolution + 1) ** 3, channels)
    for index, part in zip(needed.split(CHUNK), points.split(CHUNK)):
        values[index] = values_at(part)
    return values.T.reshape(-1, resolution + 1, resolution + 1, resolution + 1).contiguous(), len(needed)


class Baked:
    """What a baked field shares: the field it wraps (its box), and the one ``(E,)`` expression it is valid for."""

    def __init__(self, field, expression: torch.Tensor):
        self.field, self.expression = field, expression
        self.bbox_min, self.bbox_max = field.bbox_min, field.bbox_max

    def check_expression(self, expression: torch.Tensor) -> None:
        if expression is not self.expression and not torch.equal(expression, self.expression):
            raise ValueError(f"this {type(self).__name__} was baked for another expression")

    def lookup(self, grid: torch.Tensor, points_can: torch.Tensor) -> torch.Tensor:
        """``(C, L, L, L)`` baked values at ``(P, 3)`` canonical points -> ``(P, C)``."""
        blocks = sample_blocks(points_can.device)
        points_norm = in_blocks(normalise_points(points_can, self.bbox_min, self.bbox_max), blocks)
        return sample_grid(grid, points_norm).transpose(1, 2).reshape(-1, grid.shape[0])[: points_can.shape[0]]


class BakedMotion(Baked):
    """A field (``render.Field``) whose :meth:`warp` interpolates the motion of one ``(E,)`` ``expression``,
    computed by ``field.warp`` at the corners of the ``(R, R, R)`` ``occupied`` cells (:func:`bake`);
    :meth:`shade` is the field's. Only valid for that expression, and for samples in occupied cells (elsewhere
    the offsets fall towards zero: the renderer skips those samples before warping)."""

    def __init__(self, field, occupied: torch.Tensor, expression: torch.Tensor):
        super().__init__(field, expression)
        # (3, Lz, Ly, Lx): a voxel grid of offsets
        self.offsets, self.baked_points = bake(occupied, self.bbox_min, self.bbox_max, 3,
                                               lambda points: field.warp(points, expression))

    def warp(self, points_can: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        """``(P, 3)`` canonical points in occupied cells -> ``(P, 3)`` interpolated offsets (``expression`` must
        be the baked one)."""
        self.check_expression(expression)
        if points_can.shape[0] == 0:
            return torch.zeros_like(points_can)
        return self.lookup(self.offsets, points_can)

    def shade(self, *args, **kwargs) -> tuple[torch.Tensor, torch.Tensor]:
        return self.field.shade(*args, **kwargs)


class BakedAppearance(Baked):
    """A field (``render.Field``) whose :meth:`shade` interpolates the colour and density of one ``(E,)``
    ``expression`` seen along one ``(3,)`` canonical ``direction``, computed by ``field.shade`` (unmoved) at
    the corners of the ``(R, R, R)`` ``appearance`` cells (:func:`bake`), except in the bake cells that hold
    an edge (:func:`edge_cells`), where it is the field's own; :meth:`warp` is the field's. For the rays of one
    view: their directions differ from ``direction`` by the camera's field of view, which the appearance
    barely depends on (docs/model.md, "Baked motion and appearance"). Only valid for warped points in
    appearance cells (the renderer shades no others)."""

    def __init__(self, field, appearance: torch.Tensor, expression: torch.Tensor, direction: torch.Tensor):
        super().__init__(field, expression)

        def colour_density(points: torch.Tensor) -> torch.Tensor:
            along = torch.zeros(len(points), dtype=torch.long, device=points.device)
            rgb, density = field.shade(points, torch.zeros_like(points), direction[None], expression, along)
            return torch.cat([rgb, density[:, None]], dim=1)

        # (4, Lz, Ly, Lx): colour and density, interpolated after their activations (so within their ranges)
        self.values, self.baked_points = bake(appearance, self.bbox_min, self.bbox_max, 4, colour_density)
        self.resolution = self.values.shape[-1] - 1
        self.edges = edge_cells(self.values, float((self.bbox_max - self.bbox_min).min()) / self.resolution)

    def warp(self, points_can: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        return self.field.warp(points_can, expression)

    def shade(self, points_can: torch.Tensor, offsets: torch.Tensor, dirs_can: torch.Tensor, expression: torch.Tensor,
              ray_index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Colour ``(P, 3)`` and density ``(P,)`` at ``(P, 3)`` canonical points moved by ``(P, 3)`` offsets, in
        appearance cells (``dirs_can`` and ``ray_index`` are not looked at: the baked direction stands for
        every ray; ``expression`` must be the baked one)."""
        self.check_expression(expression)
        n = points_can.shape[0]
        if n == 0:
            return points_can.new_zeros(0, 3), points_can.new_zeros(0)
        warped = points_can + offsets
        values = self.lookup(self.values, warped)
        at_edges = self.edges.reshape(-1)[cell_index(warped, self.bbox_min, self.bbox_max, self.resolution)[0]]
        exact = at_edges.nonzero().squeeze(-1)
        if exact.numel():
            if ray_index is None:  # samples in ray-major order, n / R per ray
                ray_index = torch.arange(n, device=points_can.device) // (n // dirs_can.shape[0])
            rgb, density = self.field.shade(points_can[exact], offsets[exact], dirs_can, expression, ray_index[exact])
            values[exact] = torch.cat([rgb, density[:, None]], dim=1)
        return values[:, :3], values[:, 3]


def edge_cells(values: torch.Tensor, cell_length: float) -> torch.Tensor:
    """``(4, L, L, L)`` baked colour and density -> ``(L-1, L-1, L-1)`` bool: the cells whose corners differ
    by more than :data:`EXACT_SPREAD` in opacity over ``cell_length`` or in a colour channel times opacity."""
    opacity = 1.0 - torch.exp(-values[3:] * cell_length)
    seen = torch.cat([values[:3] * opacity, opacity])[None]
    spread = F.max_pool3d(seen, kernel_size=2, stride=1) + F.max_pool3d(-seen, kernel_size=2, stride=1)
    return spread[0].amax(dim=0) > EXACT_SPREAD
