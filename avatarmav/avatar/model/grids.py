"""Dense voxel grids over the canonical box, and TiNeuVox's multi-distance interpolation.

A grid tensor has shape ``(C, Lz, Ly, Lx)`` (vertices, not cells). Points are given in normalised box
coordinates ``(x, y, z)`` in ``[-1, 1]``: -1 is ``bbox_min``, +1 is ``bbox_max`` (docs/conventions.md).

Samples are processed in blocks: points ``(B, N, 3)``, features ``(B, C, N)`` (channel-first, the layout
``grid_sample`` returns, so no transposes are needed). With the ``auto`` layout, on a CPU, ``B`` is the number
of threads, because PyTorch's CPU kernels parallelise ``grid_sample`` over the batch only; on a GPU ``B`` is 1
(:func:`sample_blocks`).

The interpolation has named implementations (:data:`INTERPOLATIONS`), all the same function to float32
rounding: ``reference`` (PyTorch's 3D ``grid_sample`` per level, the plain version the others are tested
against), ``slab`` (2D samples of stacked z-slices) and ``sparse`` (products with sparse interpolation
matrices; points that need no gradient). ``auto`` picks the fastest for the device and the grid.
"""

from __future__ import annotations

import warnings
from typing import Literal, get_args

import torch
import torch.nn.functional as F


def normalise_points(points_can: torch.Tensor, bbox_min: torch.Tensor, bbox_max: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` canonical points -> normalised box coordinates (``[-1, 1]`` inside the box)."""
    return 2.0 * (points_can - bbox_min) / (bbox_max - bbox_min) - 1.0


def inside_box(points_norm: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` normalised points -> ``(...)`` bool: inside the box (faces included)."""
    return points_norm.abs().amax(dim=-1) <= 1.0  # 1.5x faster than all() over a dimension of 3 on a CPU


Interpolation = Literal["auto", "reference", "slab", "sparse"]
INTERPOLATIONS: tuple[str, ...] = get_args(Interpolation)
Layout = Literal["auto", "flat"]
LAYOUTS: tuple[str, ...] = get_args(Layout)


def sample_grid(grid: torch.Tensor, points_norm: torch.Tensor, method: Interpolation = "auto") -> torch.Tensor:
    """Trilinear interpolation of a grid at points (the vertices on the box faces at -1 and +1); zero outside
    the box.

    Args:
        grid: ``(C, Lz, Ly, Lx)``; points_norm: ``(B, N, 3)`` normalised ``(x, y, z)``.
    Returns:
        ``(B, C, N)`` features.
    """
    return multi_distance_sample(grid, points_norm, 1, method)


def multi_distance_sample(grid: torch.Tensor, points_norm: torch.Tensor, levels: int,
                          method: Interpolation = "auto") -> torch.Tensor:
    """K-distance interpolation: sample the grid and its 2x, 4x, ... vertex-subsampled versions, concatenated.

    Subsampling keeps every ``2^k``-th vertex, so a grid of ``m * 2^(K-1) + 1`` vertices per axis keeps its
    corners on the box corners at every level. Each level is interpolated trilinearly, zero outside the box.

    Args:
        grid: ``(C, Lz, Ly, Lx)`` with ``Lz >= 2``; points_norm: ``(B, N, 3)``; method: see the module
            docstring (``sparse`` gives no gradient to the points).
    Returns:
        ``(B, C * levels, N)``, level-major (all channels of stride 1, then of stride 2, ...).
    """
    if method == "auto":
        sparse = grid.shape[0] >= SPARSE_FROM and grid.device.type == "cpu" and not points_norm.requires_grad
        method = "sparse" if sparse else "slab"
    if method == "reference":
        return torch.cat([_grid_sample_3d(_level(grid, k), points_norm) for k in range(levels)], dim=1)
    if method == "sparse":
        return _SparseMultiDistanceSample.apply(grid, points_norm, levels)
    if method == "slab":
        return _MultiDistanceSample.apply(grid, points_norm, levels)
    raise ValueError(f"unknown interpolation {method!r}; choose one of {', '.join(INTERPOLATIONS)}")


# Channels from which `auto` sends a CPU lookup whose points need no gradient (the motion grids: rays' sample
# points) through sparse interpolation matrices (the `concat` motion basis: 64 channels).
SPARSE_FROM = 16


def _grid_sample_3d(grid: torch.Tensor, points_norm: torch.Tensor) -> torch.Tensor:
    """The reference trilinear lookup: ``(C, D, H, W)`` grid, ``(B, N, 3)`` points -> ``(B, C, N)``, zero
    outside the box (``grid_sample``'s zero padding alone would blend the faces' values out to a cell beyond)."""
    blocks, n = points_norm.shape[:2]
    out = F.grid_sample(grid[None].expand(blocks, -1, -1, -1, -1), points_norm.view(blocks, 1, 1, n, 3),
                        align_corners=True)
    return out.view(blocks, grid.shape[0], n) * inside_box(points_norm)[:, None]


class _MultiDistanceSample(torch.autograd.Function):
    """Trilinear interpolation as two bilinear ones and a blend along z, every level in one autograd node.

    A level's ``(C, D, H, W)`` grid is read as a ``(C, D * H, W)`` image of its z-slices stacked (for the
    full grid a view, no copy). A point's bilinear sample in slice ``z0 = floor(z)`` is the 2D sample at row
    ``z0 * H + y``, in slice ``z0 + 1`` at ``H`` rows further on; the two are blended by ``z - z0``. The
    coordinates are clamped into the box (so no sample reaches into the next slice) and the features are
    zeroed outside it.

    Why: PyTorch's CPU ``grid_sample`` is vectorised in 2D but not in 3D, and this is 1.5x faster forward and
    backward (2 CPU cores; docs/model.md, "Performance notes"). Row positions among up to ``D * H`` rows carry
    float32 rounding of up to ~5e-4 of a cell at 65^3 vertices, a two-thousandth of the stratified jitter. As
    one node, the backward adds each level's gradient straight into one gradient of the whole grid (autograd
    would zero a whole-grid gradient per strided level view and add them up).
    """

    @staticmethod
    def forward(ctx, grid: torch.Tensor, points_norm: torch.Tensor, levels: int) -> torch.Tensor:
        blocks, n = points_norm.shape[:2]
        channels = grid.shape[0]
        shapes = [tuple(_level(grid, k).shape) for k in range(levels)]
        # Each level as a (C, D * H, W) image of its stacked z-slices: a view of the full grid, small copies of
        # the coarser levels (kept for the backward).
        images = [_level(grid, k).reshape(c, d * h, w) for k, (c, d, h, w) in enumerate(shapes)]
        coords, blend, inside = _slab_coordinates(shapes, points_norm)
        pairs = torch.stack([  # (K, B, C, 2, N): each level's samples in slices z0 and z0 + 1
            F.grid_sample(image[None].expand(blocks, -1, -1, -1), coords[k], align_corners=True)
            .view(blocks, channels, 2, n)
            for k, image in enumerate(images)
        ])
        low, step = pairs[:, :, :, 0], pairs[:, :, :, 1] - pairs[:, :, :, 0]
        out = grid.new_empty(blocks, levels, channels, n)
        torch.mul(torch.addcmul(low, blend, step), inside, out=out.permute(1, 0, 2, 3))
        ctx.save_for_backward(coords, blend, inside, step, *images)
        ctx.shapes = shapes
        return out.view(blocks, levels * channels, n)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        coords, blend, inside, step, *images = ctx.saved_tensors
        need_grid, need_points = ctx.needs_input_grad[:2]
        shapes, levels = ctx.shapes, len(ctx.shapes)
        blocks, n = grad_out.shape[0], grad_out.shape[2]
        grad = grad_out.reshape(blocks, levels, shapes[0][0], n).transpose(0, 1) * inside  # (K, B, C, N)
        grad_high = grad * blend
        grad_pairs = torch.stack([grad - grad_high, grad_high], dim=3)  # (K, B, C, 2, N)
        grad_grid = None
        grad_coords = []
        for k, (c, d, h, w) in enumerate(shapes):
            grad_image, grad_coord = torch.ops.aten.grid_sampler_2d_backward(
                grad_pairs[k].view(blocks, c, 1, 2 * n), images[k][None].expand(blocks, -1, -1, -1),
                coords[k], 0, 0, True, [need_grid, need_points],  # bilinear, zeros padding, align_corners
            )
            if need_grid:
                grad_grid = _add_level_gradient(grad_grid, k, _sum_blocks(grad_image).view(c, d, h, w))
            grad_coords.append(grad_coord)
        if not need_points:
            return grad_grid, None, None
        grad_coords = torch.stack(grad_coords).view(levels, blocks, 2, n, 2)  # (K, B, slice, N, (u, v))
        rows_per_y, slices_per_z = _slab_scales(shapes, grad_out)
        grad_points = torch.stack([
            grad_coords[..., 0].sum(dim=(0, 2)),
            (grad_coords[..., 1].sum(dim=2) * rows_per_y).sum(dim=0),
            ((grad * step).sum(dim=2) * slices_per_z).sum(dim=0),
        ], dim=-1)
        return grad_grid, grad_points, None


class _SparseMultiDistanceSample(torch.autograd.Function):
    """:class:`_MultiDistanceSample` for grids of many channels and points that need no gradient, on a CPU: each
    level's lookup is a product with a sparse CSR ``(B * N, vertices)`` matrix of trilinear weights (8 per
    row). A point's weights are computed once for all channels and whole rows of channels are added, where
    ``grid_sample`` goes channel by channel. The backward is the product with the transpose: the 8 corners of
    every point sorted by vertex, each vertex a weighted sum of its points' gradient rows (an embedding bag).
    For the 64-channel ``concat`` basis: 3.2-3.6x faster forward and backward than ``grid_sample``
    (docs/model.md, "Performance notes")."""

    @staticmethod
    def forward(ctx, grid: torch.Tensor, points_norm: torch.Tensor, levels: int) -> torch.Tensor:
        blocks, n = points_norm.shape[:2]
        channels = grid.shape[0]
        flat = points_norm.reshape(-1, 3)
        inside, clamped = inside_box(flat), flat.clamp(-1.0, 1.0)
        out = grid.new_empty(blocks, levels, channels, n)
        ctx.corners, ctx.shapes = [], []
        for k in range(levels):
            level = _level(grid, k)
            vertices, weights = _trilinear_corners(clamped, inside, level.shape[1:])
            table = level.permute(1, 2, 3, 0).reshape(-1, channels)  # (vertices, C)
            rows = torch.arange(0, vertices.numel() + 1, 8, device=flat.device)
            with warnings.catch_warnings():  # "CSR support is in beta": PyTorch's note, nothing for our users
                warnings.simplefilter("ignore")
                matrix = torch.sparse_csr_tensor(rows, vertices.view(-1), weights.view(-1), (len(flat), len(table)),
                                                 check_invariants=False)  # valid by construction
            out[:, k] = torch.sparse.mm(matrix, table).view(blocks, n, channels).transpose(1, 2)
            ctx.corners.append((vertices, weights))
            ctx.shapes.append(tuple(level.shape))
        return out.view(blocks, levels * channels, n)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, None, None]:
        if not ctx.needs_input_grad[0]:
            return None, None, None
        blocks, _, n = grad_out.shape
        levels = len(ctx.shapes)
        grad = grad_out.reshape(blocks, levels, -1, n)
        grad_grid = None
        for k, ((vertices, weights), (c, d, h, w)) in enumerate(zip(ctx.corners, ctx.shapes)):
            grad_rows = grad[:, k].transpose(1, 2).reshape(-1, c)  # (P, C): each point's gradient
            sorted_vertices, order = torch.sort(vertices.view(-1), stable=True)
            starts = torch.zeros(d * h * w, dtype=torch.long, device=grad_out.device)
            starts[1:] = torch.bincount(sorted_vertices, minlength=d * h * w)[:-1].cumsum(0)
            grad_table = F.embedding_bag(order // 8, grad_rows, starts, mode="sum",
                                         per_sample_weights=weights.view(-1)[order])  # (vertices, C)
            grad_grid = _add_level_gradient(grad_grid, k, grad_table.view(d, h, w, c).permute(3, 0, 1, 2))
        return grad_grid, None, None


def _sum_blocks(values: torch.Tensor) -> torch.Tensor:
    """``(B, ...)`` -> ``(...)``: the sum over the blocks, added into the first block's values in place
    (``sum(dim=0)`` would zero a new tensor first: a whole-grid fill per level)."""
    total = values[0]
    for block in values[1:]:
        total.add_(block)
    return total


def _add_level_gradient(grad_grid: torch.Tensor | None, k: int, grad_level: torch.Tensor) -> torch.Tensor:
    """A grid's gradient with that of its level ``k`` (a ``(C, D, H, W)`` view of the level's vertices) added,
    levels in order: level 0 has the whole grid's shape and starts it (no zeroed gradient to add it into), the
    coarser levels are added into its strided views (:func:`_level`)."""
    if k == 0:
        return grad_level.contiguous()
    _level(grad_grid, k).add_(grad_level)
    return grad_grid


def _trilinear_corners(points_norm: torch.Tensor, inside: torch.Tensor,
                       shape: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(P, 3)`` points in the box on the vertices of a ``(D, H, W)`` grid -> the flat indices ``(P, 8)`` of
    their cells' corners, in increasing order, and the corners' trilinear weights ``(P, 8)`` (zero for the
    points outside the box, ``inside`` false)."""
    depth, height, width = shape
    last = points_norm.new_tensor([width - 1, height - 1, depth - 1])
    position = (points_norm + 1.0) * (0.5 * last)
    base = torch.minimum(position.floor(), last - 1)
    fx, fy, fz = (position - base).unbind(dim=-1)
    bx, by, bz = base.long().unbind(dim=-1)
    weights = [wz * wy * wx for wz in (1 - fz, fz) for wy in (1 - fy, fy) for wx in (1 - fx, fx)]
    weights = torch.stack(weights, dim=-1) * inside[:, None]
    offsets = torch.tensor([(dz * height + dy) * width + dx for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)],
                           device=points_norm.device)
    return ((bz * height + by) * width + bx)[:, None] + offsets, weights


def _slab_scales(shapes: list[tuple[int, ...]], like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per level ``(K, 1, 1)``: d(row coordinate in [-1, 1])/dy and d(slice index)/dz."""
    rows_per_y = [0.5 * (h - 1) * 2.0 / (d * h - 1) for _, d, h, _ in shapes]
    slices_per_z = [0.5 * (d - 1) for _, d, _, _ in shapes]
    return (like.new_tensor(rows_per_y).view(-1, 1, 1), like.new_tensor(slices_per_z).view(-1, 1, 1))


def _slab_coordinates(shapes: list[tuple[int, ...]], points_norm: torch.Tensor):
    """For ``K`` levels of ``(C, D, H, W)`` vertices read as ``(C, D * H, W)`` images and ``(B, N, 3)`` points:
    the 2D sampling coordinates ``(K, B, 1, 2N, 2)`` in slices ``z0`` then ``z0 + 1``, the ``(K, B, 1, N)``
    blend weight of the second and the ``(B, 1, N)`` mask of the points inside the box."""
    inside = inside_box(points_norm)[:, None]
    x, y, z = points_norm.clamp(-1.0, 1.0).unbind(dim=-1)  # (B, N)
    depth, height = (points_norm.new_tensor([shape[i] for shape in shapes]).view(-1, 1, 1) for i in (1, 2))
    _, slices_per_z = _slab_scales(shapes, points_norm)
    z_index = (z + 1.0) * slices_per_z  # (K, B, N)
    z0 = torch.minimum(z_index.floor(), depth - 2)
    rows = z0 * height + (y + 1.0) * (0.5 * (height - 1))
    to_norm = 2.0 / (depth * height - 1)
    v = torch.stack([rows * to_norm - 1.0, (rows + height) * to_norm - 1.0], dim=2)  # (K, B, 2, N)
    coords = torch.stack([x[:, None].expand_as(v), v], dim=-1)  # (K, B, 2, N, 2)
    levels, blocks, _, n, _ = coords.shape
    return coords.view(levels, blocks, 1, 2 * n, 2), (z_index - z0)[:, :, None], inside


def _level(grid: torch.Tensor, k: int) -> torch.Tensor:
    """Level ``k`` of a ``(C, Lz, Ly, Lx)`` grid: every ``2^k``-th vertex, a strided view."""
    step = 2**k
    return grid[:, ::step, ::step, ::step]


def in_blocks(values: torch.Tensor, blocks: int) -> torch.Tensor:
    """``(n, ...)`` -> ``(blocks, ceil(n / blocks), ...)``, the last row repeated to fill the last block."""
    pad = (-values.shape[0]) % blocks
    padded = values if pad == 0 else torch.cat([values, values[-1:].expand(pad, *values.shape[1:])])
    return padded.view(blocks, -1, *values.shape[1:])


def sample_blocks(device: torch.device, layout: Layout = "auto") -> int:
    """How many blocks to split rays or samples into (see the module docstring); the caller pads them to a
    multiple. ``flat``: one block (the reference)."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    return torch.get_num_threads() if layout == "auto" and device.type == "cpu" else 1
