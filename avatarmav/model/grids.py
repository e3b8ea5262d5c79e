"""Dense voxel grids over the canonical box, and TiNeuVox's multi-distance interpolation.

A grid tensor has shape ``(C, Lz, Ly, Lx)`` (vertices, not cells). Points are given in normalised box
coordinates ``(x, y, z)`` in ``[-1, 1]``: -1 is ``bbox_min``, +1 is ``bbox_max`` (docs/conventions.md).

Samples are processed in blocks: points ``(B, N, 3)``, features ``(B, C, N)`` (channel-first, the layout
``grid_sample`` returns, so no transposes are needed). On a CPU, ``B`` is the number of threads, because
PyTorch's CPU kernels parallelise ``grid_sample`` over the batch only; on a GPU ``B`` is 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def normalise_points(points_can: torch.Tensor, bbox_min: torch.Tensor, bbox_max: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` canonical points -> normalised box coordinates (``[-1, 1]`` inside the box)."""
    return 2.0 * (points_can - bbox_min) / (bbox_max - bbox_min) - 1.0


def sample_grid(grid: torch.Tensor, points_norm: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of a grid at points; zero outside the box.

    Args:
        grid: ``(C, Lz, Ly, Lx)``; points_norm: ``(B, N, 3)`` normalised ``(x, y, z)``.
    Returns:
        ``(B, C, N)`` features.
    """
    blocks, n = points_norm.shape[:2]
    out = F.grid_sample(
        grid[None].expand(blocks, -1, -1, -1, -1),  # every block sees the same grid: a view, no copy
        points_norm.view(blocks, 1, 1, n, 3),
        mode="bilinear",
        align_corners=True,
    )
    return out.view(blocks, grid.shape[0], n)


def multi_distance_sample(grid: torch.Tensor, points_norm: torch.Tensor, levels: int) -> torch.Tensor:
    """K-distance interpolation: sample the grid and its 2x, 4x, ... vertex-subsampled versions, concatenated.

    Subsampling keeps every ``2^k``-th vertex, so a grid of ``m * 2^(K-1) + 1`` vertices per axis keeps its
    corners on the box corners at every level.

    Args:
        grid: ``(C, Lz, Ly, Lx)``; points_norm: ``(B, N, 3)``.
    Returns:
        ``(B, C * levels, N)``, level-major (all channels of stride 1, then of stride 2, ...).
    """
    feats = [sample_grid(grid[:, :: 2**k, :: 2**k, :: 2**k], points_norm) for k in range(levels)]
    return torch.cat(feats, dim=1)


def grid_vertices(cells: int, levels: int) -> int:
    """Vertices per axis for a grid of ``cells`` cells that subsamples cleanly over ``levels`` levels."""
    step = 2 ** (levels - 1)
    if cells % step:
        raise ValueError(f"a grid of {cells} cells cannot be subsampled {levels} times (needs a multiple of {step})")
    return cells + 1


def sample_blocks(n_items: int, device: torch.device, pad: bool = False) -> int:
    """How many blocks to split ``n_items`` rays or samples into (see the module docstring). Without ``pad``
    the items must divide evenly (else one block); with it the caller pads them to a multiple."""
    if device.type != "cpu":
        return 1
    threads = torch.get_num_threads()
    return threads if pad or n_items % threads == 0 else 1
