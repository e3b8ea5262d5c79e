"""The AvatarMAV field: an expression-driven motion field and a canonical appearance field.

    offsets   = motion(x, theta)                     (eq. 3-6 of the paper)
    rgb, sigma = appearance(x + offsets, d, theta)   (eq. 2, 7)

Every motion variant and ablation is a small module with the same interface, chosen by
``ModelConfig.motion``:

- ``concat``: the paper's weighted concatenation of the motion-voxel-grid (MVG) basis, ``f_d`` on the
  K-distance features.
- ``sum``: the authors' code: mean grid + theta-weighted sum of the basis (done once on the grids),
  positional encoding of the features before ``f_d``, offsets scaled by 0.1.
- ``mlp``: ablation "MLP deformation": a 4-layer, 128-unit MLP on gamma(x) and theta.
- ``direct``: ablation "direct motion voxels": the basis stores offsets (3 channels), no ``f_d``.
- ``none``: ablation "without decoupling": no motion; the appearance grid itself is a theta-weighted
  concatenation of a basis of appearance grids (plus one constant grid, so theta = 0 still has features).

The MLPs are mlp.py's, the named fast paths (:class:`~.kernels.Kernels`) kernels.py's, the settings
avatar/config.py's ModelConfig.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig, grid_vertices
from .encoding import encoded_dim
from .grids import (
    in_blocks,
    inside_box,
    multi_distance_sample,
    normalise_points,
    sample_blocks,
    sample_grid,
)
from .kernels import FAST, Kernels
from .mlp import MLP

# Values per sample besides the features and activations: points, offsets, warped points, colour, density,
# distances, weights and their gradients.
SAMPLE_OVERHEAD_VALUES = 32


def sample_bytes(cfg: ModelConfig) -> int:
    """An upper estimate of the memory one ray sample takes in a training step (forward and backward): ten
    bytes per value of its grid features, their encodings and the MLPs' hidden units. Measured peaks on a CPU
    are 1.3 to 2.9 times lower for every motion variant and precision (``bench/memory.py``)."""
    levels, freqs, hidden = cfg.interp_levels, cfg.n_freqs, cfg.mlp_width * cfg.mlp_depth
    motion_freqs = freqs if cfg.motion_freqs is None else cfg.motion_freqs  # the `sum` motion's f_d input
    n_app = cfg.expression_dim + 1 if cfg.motion == "none" else 1
    appearance = encoded_dim(n_app * cfg.appearance_channels * levels, freqs) + hidden + 4
    motion = {
        "concat": cfg.expression_dim * cfg.motion_channels * levels + hidden + 3,
        "sum": encoded_dim(cfg.motion_channels * levels, motion_freqs) + hidden + 3,
        "mlp": encoded_dim(3, freqs) + cfg.deform_mlp_width * cfg.deform_mlp_depth + 3,
        "direct": 3,
        "none": 0,
    }[cfg.motion]
    return 10 * (appearance + motion + SAMPLE_OVERHEAD_VALUES)


def _zero_grid(channels: int, cells: int, levels: int) -> nn.Parameter:
    n = grid_vertices(cells, levels)
    return nn.Parameter(torch.zeros(channels, n, n, n))


class ConcatMotion(nn.Module):
    """Paper eq. 4-6: V_d(theta) = theta_1 V_1 (+) ... (+) theta_N V_N, offsets = f_d(T_K(x, V_d(theta)))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.levels, self.channels = cfg.interp_levels, cfg.motion_channels
        self.basis = _zero_grid(cfg.expression_dim * cfg.motion_channels, cfg.motion_resolution, cfg.interp_levels)
        self.f_d = MLP(self.basis.shape[0] * self.levels, cfg.mlp_width, cfg.mlp_depth, 3, zero_last=True,
                       precision=cfg.mlp_precision)

    def forward(self, points_norm: torch.Tensor, expression: torch.Tensor, kernels: Kernels = FAST) -> torch.Tensor:
        # Interpolation is linear, so weighting the grids once equals weighting every sample's features.
        grid = self.basis * expression.repeat_interleave(self.channels)[:, None, None, None]
        return self.f_d(multi_distance_sample(grid, points_norm, self.levels, kernels.interpolation), kernels=kernels)


class SumMotion(nn.Module):
    """Authors' code: V_d(theta) = V_mean + sum_i theta_i V_i, offsets = 0.1 * f_d(gamma(T_K(x, V_d))), gamma of
    ``motion_freqs`` frequencies (``n_freqs`` when None)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.levels, self.offset_scale = cfg.interp_levels, cfg.sum_offset_scale
        n = grid_vertices(cfg.motion_resolution, cfg.interp_levels)
        self.basis = nn.Parameter(torch.zeros(cfg.expression_dim, cfg.motion_channels, n, n, n))
        self.mean = _zero_grid(cfg.motion_channels, cfg.motion_resolution, cfg.interp_levels)
        freqs = cfg.n_freqs if cfg.motion_freqs is None else cfg.motion_freqs
        self.f_d = MLP(cfg.motion_channels * self.levels, cfg.mlp_width, cfg.mlp_depth, 3, zero_last=True,
                       precision=cfg.mlp_precision, n_freqs=freqs)

    def forward(self, points_norm: torch.Tensor, expression: torch.Tensor, kernels: Kernels = FAST) -> torch.Tensor:
        grid = self.mean + torch.einsum("n,ncxyz->cxyz", expression, self.basis)  # once per frame, on the grids
        feats = multi_distance_sample(grid, points_norm, self.levels, kernels.interpolation)
        return self.offset_scale * self.f_d(feats, kernels=kernels)


class MLPMotion(nn.Module):
    """Ablation "MLP deformation": offsets = MLP(gamma(x), theta), 4 linear layers of 128 units."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.net = MLP(3, cfg.deform_mlp_width, cfg.deform_mlp_depth, 3, cond_dim=cfg.expression_dim,
                       zero_last=True, precision=cfg.mlp_precision, n_freqs=cfg.n_freqs)

    def forward(self, points_norm: torch.Tensor, expression: torch.Tensor, kernels: Kernels = FAST) -> torch.Tensor:
        return self.net(points_norm.transpose(1, 2), cond=expression, kernels=kernels)


class DirectMotion(nn.Module):
    """Ablation "direct motion voxels": offsets = sum_i theta_i V_i(x), with 3-channel offset grids."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        n = grid_vertices(cfg.motion_resolution, cfg.interp_levels)
        self.basis = nn.Parameter(torch.zeros(cfg.expression_dim, 3, n, n, n))

    def forward(self, points_norm: torch.Tensor, expression: torch.Tensor, kernels: Kernels = FAST) -> torch.Tensor:
        return sample_grid(torch.einsum("n,ncxyz->cxyz", expression, self.basis), points_norm, kernels.interpolation)


MOTION_MODULES = {"concat": ConcatMotion, "sum": SumMotion, "mlp": MLPMotion, "direct": DirectMotion}


@dataclass
class FieldOutput:
    """Per-sample outputs: ``rgb`` ``(P, 3)`` in [0, 1], ``density`` ``(P,)`` >= 0 (per canonical unit),
    ``offsets`` ``(P, 3)`` canonical motion offsets (zeros for the ``none`` variant)."""

    rgb: torch.Tensor
    density: torch.Tensor
    offsets: torch.Tensor


class AvatarField(nn.Module):
    """Colour and density of the avatar at canonical points, for one frame's expression, in two stages that a
    renderer calls in turn (render.py; an occupancy grid may skip samples before each):

    - :meth:`warp`: the motion field's offsets ``dx(x, theta)`` at sample points ``x``;
    - :meth:`shade`: colour and density of the canonical appearance at the warped points ``x + dx`` (given as
      ``x`` and ``dx``: the field adds them in its grids' coordinates).

    ``kernels``: how both compute (:class:`Kernels`; :data:`REFERENCE` is the plain version).
    """

    def __init__(self, cfg: ModelConfig, bbox_min: torch.Tensor, bbox_max: torch.Tensor, kernels: Kernels = FAST):
        super().__init__()
        self.cfg, self.kernels = cfg, kernels
        self.register_buffer("bbox_min", torch.as_tensor(bbox_min, dtype=torch.float32).clone())
        self.register_buffer("bbox_max", torch.as_tensor(bbox_max, dtype=torch.float32).clone())
        self.motion = MOTION_MODULES[cfg.motion](cfg) if cfg.motion != "none" else None
        # Without decoupling the appearance is a theta-weighted basis (+ one constant grid) of appearance grids.
        n_app = cfg.expression_dim + 1 if cfg.motion == "none" else 1
        self.appearance = _zero_grid(n_app * cfg.appearance_channels, cfg.appearance_resolution, cfg.interp_levels)
        feat_dim = self.appearance.shape[0] * cfg.interp_levels
        self.f_a = MLP(feat_dim, cfg.mlp_width, cfg.mlp_depth, 4, ray_dim=3, cond_dim=cfg.expression_dim,
                       precision=cfg.mlp_precision, n_freqs=cfg.n_freqs)

    def grid_parameters(self) -> list[nn.Parameter]:
        """Voxel grids (learning rate 1e-2 in the paper); :meth:`mlp_parameters` are the rest (1e-3)."""
        return [p for name, p in self.named_parameters() if _is_grid(name)]

    def mlp_parameters(self) -> list[nn.Parameter]:
        return [p for name, p in self.named_parameters() if not _is_grid(name)]

    def appearance_grid(self, expression: torch.Tensor) -> torch.Tensor:
        if self.motion is not None:
            return self.appearance
        weights = torch.cat([expression.new_ones(1), expression]).repeat_interleave(self.cfg.appearance_channels)
        return self.appearance * weights[:, None, None, None]

    def forward(self, points_can: torch.Tensor, dirs_can: torch.Tensor, expression: torch.Tensor) -> FieldOutput:
        """Both stages at every sample of a bundle of rays: ``(R, S, 3)`` canonical points, ``S`` per ray,
        ``(R, 3)`` unit view directions, ``(E,)`` the frame's theta -> ``P = R * S`` outputs in ray-major order."""
        points = points_can.reshape(-1, 3)
        offsets = self.warp(points, expression)
        rgb, density = self.shade(points, offsets, dirs_can, expression)
        return FieldOutput(rgb=rgb, density=density, offsets=offsets)

    def warp(self, points_can: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        """``(P, 3)`` canonical sample points -> ``(P, 3)`` canonical motion offsets for the ``(E,)``
        expression (zeros for the ``none`` variant)."""
        if self.motion is None or points_can.shape[0] == 0:
            return torch.zeros_like(points_can)
        blocks = sample_blocks(points_can.device, self.kernels.layout)
        points_norm = in_blocks(normalise_points(points_can, self.bbox_min, self.bbox_max), blocks)
        offsets = self.motion(points_norm, expression, self.kernels)  # (B, 3, N)
        return offsets.transpose(1, 2).reshape(-1, 3)[: points_can.shape[0]]

    def shade(self, points_can: torch.Tensor, offsets: torch.Tensor, dirs_can: torch.Tensor, expression: torch.Tensor,
              ray_index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Colour ``(P, 3)`` and density ``(P,)`` at ``(P, 3)`` canonical points moved by ``(P, 3)`` offsets, seen
        along the ``(R, 3)`` directions of their rays: the ray of each sample is ``ray_index`` ``(P,)``, or without
        it the samples are ``P / R`` per ray in ray-major order (their direction enters ``F_a`` once per ray,
        without gathering). Nothing exists outside the canonical box (zero density)."""
        n = points_can.shape[0]
        if n == 0:
            return points_can.new_zeros(0, 3), points_can.new_zeros(0)
        blocks = sample_blocks(points_can.device, self.kernels.layout)
        # Offsets are canonical units; the grids are sampled in normalised box coordinates.
        warped_norm = normalise_points(points_can, self.bbox_min, self.bbox_max) + offsets * (
            2.0 / (self.bbox_max - self.bbox_min))
        if ray_index is None:  # whole rays in each block, with their directions
            n_rays = dirs_can.shape[0]
            points = in_blocks(warped_norm.view(n_rays, -1, 3), blocks).view(blocks, -1, 3)
            raw = self._appearance(points, in_blocks(dirs_can, blocks), None, expression)
        else:
            points = in_blocks(warped_norm, blocks)
            raw = self._appearance(points, dirs_can[None], in_blocks(ray_index, blocks), expression)
        rgb = torch.sigmoid(raw[:, :3]).transpose(1, 2).reshape(-1, 3)[:n]
        density = F.softplus(raw[:, 3] + self.cfg.density_shift) * inside_box(points)
        return rgb, density.reshape(-1)[:n]

    def _appearance(self, warped_norm: torch.Tensor, dirs_blocks: torch.Tensor, index_blocks: torch.Tensor | None,
                    expression: torch.Tensor) -> torch.Tensor:
        """Raw ``(B, 4, N)`` output of F_a at ``(B, N, 3)`` warped normalised points (eq. 7:
        F_a(gamma(v_a), gamma(d), theta); d is per ray and theta per frame, so they enter as biases)."""
        feats = multi_distance_sample(self.appearance_grid(expression), warped_norm, self.cfg.interp_levels,
                                      self.kernels.interpolation)
        return self.f_a(feats, ray_input=dirs_blocks.transpose(1, 2), cond=expression, ray_index=index_blocks,
                        kernels=self.kernels)

    # What an occupancy grid measures (occupancy.py): the two stages without gradients.
    @torch.no_grad()
    def motion_offsets(self, points_can: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        """:meth:`warp` without gradients."""
        return self.warp(points_can, expression)

    @torch.no_grad()
    def appearance_density(self, points_can: torch.Tensor, dirs_can: torch.Tensor,
                           expression: torch.Tensor) -> torch.Tensor:
        """``(P,)`` density of the canonical appearance at ``(P, 3)`` points (no motion applied), each seen
        along its own ``(P, 3)`` direction, for one expression."""
        return self.shade(points_can, torch.zeros_like(points_can), dirs_can, expression)[1]


def _is_grid(name: str) -> bool:
    return name in ("appearance", "motion.basis", "motion.mean")


def state_bytes(cfg: ModelConfig) -> tuple[int, int]:
    """``(parameters, buffer bytes)`` of an :class:`AvatarField` built from ``cfg`` (its occupancy grid aside:
    ``occupancy.grid_bytes``), counted on PyTorch's meta device: nothing is allocated, so a configuration can be
    costed before it is built."""
    with torch.device("meta"):
        field = AvatarField(cfg, torch.zeros(3, device="meta"), torch.ones(3, device="meta"))
    buffers = sum(b.numel() * b.element_size() for b in field.buffers())
    return sum(p.numel() for p in field.parameters()), buffers
