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
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal, get_args

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import ModelConfig, Precision, grid_vertices
from .encoding import encoded_dim, positional_encoding, reference_encoding
from .grids import (
    INTERPOLATIONS,
    LAYOUTS,
    Interpolation,
    Layout,
    in_blocks,
    inside_box,
    multi_distance_sample,
    normalise_points,
    sample_blocks,
    sample_grid,
)



MlpKernel = Literal["fast", "reference"]


@dataclass(frozen=True)
class Kernels:
    """The field's named fast paths: how it computes, not what (docs/model.md, "Performance notes"). Every
    choice gives the same function to rounding; :data:`REFERENCE` is the plain version, kept in the package for
    the tests and as the speed baseline (``bench/speed.py``). Not saved with a run: any checkpoint renders with
    any kernels.

    ``layout``: ``auto`` puts the samples in one block per CPU thread (PyTorch's CPU ``grid_sample``
    parallelises over blocks only), ``flat`` in one block. ``interpolation``: :data:`~.grids.INTERPOLATIONS`.
    ``mlp``: ``fast`` runs the products in the model's ``mlp_precision``, padded to reused sizes, encodes by the
    double-angle formulas into the products' input and gathers a sample's ray part by index as table rows;
    ``reference`` is the same function in float32 with PyTorch's plain operations and autograd.
    """

    layout: Layout = "auto"
    interpolation: Interpolation = "auto"
    mlp: MlpKernel = "fast"

    def __post_init__(self) -> None:
        for name, value, allowed in (("layout", self.layout, LAYOUTS), ("interpolation", self.interpolation,
                                     INTERPOLATIONS), ("mlp", self.mlp, get_args(MlpKernel))):
            if value not in allowed:
                raise ValueError(f"unknown {name} {value!r}; choose one of {', '.join(allowed)}")


FAST = Kernels()
REFERENCE = Kernels(layout="flat", interpolation="reference", mlp="reference")




# Values per sample besides the features and activations: points, offsets, warped points, colour, density,
# distances, weights and their gradients.
SAMPLE_OVERHEAD_VALUES = 32


def sample_bytes(cfg: ModelConfig) -> int:
    """An upper estimate of the memory one ray sample takes in a training step (forward and backward): ten
    bytes per value of its grid features, their encodings and the MLPs' hidden units. Measured peaks on a CPU
    are 1.3 to 3.3 times lower for every motion variant and precision (``bench/memory.py``)."""
    levels, freqs, hidden = cfg.interp_levels, cfg.n_freqs, cfg.mlp_width * cfg.mlp_depth
    n_app = cfg.expression_dim + 1 if cfg.motion == "none" else 1
    appearance = encoded_dim(n_app * cfg.appearance_channels * levels, freqs) + hidden + 4
    motion = {
        "concat": cfg.expression_dim * cfg.motion_channels * levels + hidden + 3,
        "sum": encoded_dim(cfg.motion_channels * levels, freqs) + hidden + 3,
        "mlp": encoded_dim(3, freqs) + cfg.deform_mlp_width * cfg.deform_mlp_depth + 3,
        "direct": 3,
        "none": 0,
    }[cfg.motion]
    return 10 * (appearance + motion + SAMPLE_OVERHEAD_VALUES)


def matmul_dtype(precision: Precision, device: torch.device) -> torch.dtype:
    """The dtype of an MLP's products on ``device``. ``auto``: bfloat16 on a CPU with bfloat16 arithmetic
    (AVX512-BF16 or AMX: products 4-7x faster than in float32 on 2 cores), float32 elsewhere (emulated
    bfloat16 is slower; on a GPU unmeasured, docs/model.md "Performance notes"). Products accumulate in float32
    either way; inputs, weights and hidden activations are rounded to 8 significant bits."""
    if precision == "auto":
        return torch.bfloat16 if device.type == "cpu" and _native_cpu_bfloat16() else torch.float32
    return torch.bfloat16 if precision == "bfloat16" else torch.float32


@functools.cache
def _native_cpu_bfloat16() -> bool:
    # Private helpers of torch.cpu (torch 2.13); a torch without them gets float32.
    return any(getattr(torch.cpu, name, lambda: False)() for name in ("_is_avx512_bf16_supported",
                                                                        "_is_amx_tile_supported"))


class MLP(nn.Module):
    """A small MLP on channel-first sample blocks: ``(B, D_in, N) -> (B, D_out, N)``, ``depth`` hidden ReLU
    layers of ``width`` units, its inputs ``x`` and ``ray_input`` positionally encoded with ``n_freqs``
    frequencies first (:func:`positional_encoding`, written straight into the products' dtype).

    Inputs shared by many samples are not copied out to every sample. The first layer's input is
    ``[gamma(x) | gamma(ray_input) | cond]``: ``ray_input`` ``(B, D_ray, R)`` is shared by the ``N / R``
    consecutive samples of each ray (a view direction), ``cond`` ``(D_cond,)`` by all samples (a frame's
    expression); their part of the first layer is computed once per ray or once per call and added as a bias.
    ``zero_last`` starts the output at exactly zero (offsets: the avatar starts undeformed) while the hidden
    layers still get gradients once the output layer moves. ``precision``: see :func:`matmul_dtype`.
    ``kernels.mlp == "reference"`` computes the same plainly (:meth:`reference`).
    """

    def __init__(
        self, in_dim: int, width: int, depth: int, out_dim: int, ray_dim: int = 0, cond_dim: int = 0,
        zero_last: bool = False, precision: Precision = "float32", n_freqs: int = 0,
    ):
        super().__init__()
        self.precision, self.n_freqs = precision, n_freqs
        self.in_dim, self.ray_dim = encoded_dim(in_dim, n_freqs), encoded_dim(ray_dim, n_freqs)
        dims = [self.in_dim + self.ray_dim + cond_dim] + [width] * depth + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        if zero_last:
            nn.init.zeros_(self.layers[-1].weight)
            nn.init.zeros_(self.layers[-1].bias)

    def forward(
        self, x: torch.Tensor, ray_input: torch.Tensor | None = None, cond: torch.Tensor | None = None,
        ray_index: torch.Tensor | None = None, kernels: Kernels = FAST,
    ) -> torch.Tensor:
        """``x`` ``(B, D_in, N)``. ``ray_input``: ``(B, D_ray, R)`` with the ``N / R`` samples of each ray
        consecutive, or, with ``ray_index`` ``(B, N)`` (the ray of each sample), ``(1, D_ray, R)`` for all rays.
        The products run in :func:`matmul_dtype` of ``precision``; the output has ``x``'s dtype."""
        if kernels.mlp == "reference":
            return self.reference(x, ray_input, cond, ray_index)
        dtype = matmul_dtype(self.precision, x.device)
        weights = [layer.weight.to(dtype) for layer in self.layers]
        biases = [layer.bias.to(dtype) for layer in self.layers]
        d, r = self.in_dim, self.ray_dim
        first, bias = weights[0], biases[0]
        out_dtype, n_samples = x.dtype, x.shape[-1]
        length = n_samples
        if dtype != out_dtype and (ray_input is None or ray_index is not None):
            # oneDNN compiles a bfloat16 kernel per matrix shape, and the number of samples after skipping
            # changes every step: padded to one of 16 sizes per octave (<= 6 % more), the kernels are reused.
            # (Rays of consecutive samples come in chunks of a fixed size: not padded.)
            length = _bucket(n_samples)
            ray_index = None if ray_index is None else F.pad(ray_index, (0, length - n_samples))
        x = positional_encoding(x, self.n_freqs, dtype, length)
        if cond is not None:
            bias = bias + first[:, d + r :] @ cond.to(dtype)
        if ray_input is None:
            h = torch.baddbmm(bias[:, None], _batched(first[:, :d], x), x)
        else:
            ray_input = positional_encoding(ray_input, self.n_freqs, dtype)
            blocks, n = x.shape[0], x.shape[2]
            if ray_index is not None and not torch.is_grad_enabled():
                # Without gradients, columns of a (width, R) table gathered straight into each block's rows: no
                # transposed copy of the (B, width, N) result (a fifth of a render's time on a CPU).
                per_ray = torch.addmm(bias[:, None], first[:, d : d + r], ray_input[0])
                per_sample = per_ray.new_empty(blocks, per_ray.shape[0], n)
                for block, index in zip(per_sample, ray_index):
                    torch.index_select(per_ray, 1, index, out=block)
            elif ray_index is not None:
                # Rows of a (R, width) table: index_select's backward is a row-wise index_add, several times
                # faster on a CPU than the scatter of gathering columns.
                per_ray = torch.addmm(bias, ray_input[0].T, first[:, d : d + r].T)
                per_sample = per_ray.index_select(0, ray_index.reshape(-1)).view(blocks, n, -1).transpose(1, 2)
            else:
                per_ray = torch.baddbmm(bias[:, None], _batched(first[:, d : d + r], ray_input), ray_input)
                per_sample = per_ray[..., None].expand(-1, -1, -1, n // per_ray.shape[2]).reshape(blocks, -1, n)
            # The samples' product added onto their rays' part (every layout rounds the same way)
            h = torch.baddbmm(per_sample, _batched(first[:, :d], x), x)
        for weight, bias in zip(weights[1:], biases[1:]):
            h = torch.baddbmm(bias[:, None], _batched(weight, h), torch.relu_(h))
        return h[..., :n_samples].to(out_dtype)

    def reference(self, x: torch.Tensor, ray_input: torch.Tensor | None = None, cond: torch.Tensor | None = None,
                  ray_index: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`forward` written plainly, in float32 with PyTorch's own autograd (the core issue's MLP): the
        first layer's product split by its inputs, the part of a ray's (or the frame's) shared input computed
        once and added to each of its samples."""
        first, d, r = self.layers[0], self.in_dim, self.ray_dim
        blocks, _, n = x.shape
        h = torch.matmul(first.weight[:, :d], reference_encoding(x.float(), self.n_freqs)) + first.bias[:, None]
        if cond is not None:
            h = h + (first.weight[:, d + r :] @ cond.float())[:, None]
        if ray_input is not None:
            per_ray = torch.matmul(first.weight[:, d : d + r], reference_encoding(ray_input.float(), self.n_freqs))
            if ray_index is not None:
                h = h + per_ray[0][:, ray_index.reshape(-1)].view(-1, blocks, n).transpose(0, 1)
            else:
                h = h + per_ray.repeat_interleave(n // per_ray.shape[2], dim=2)
        for layer in self.layers[1:]:
            h = torch.matmul(layer.weight, torch.relu(h)) + layer.bias[:, None]
        return h.to(x.dtype)


def _bucket(n: int) -> int:
    """``n`` rounded up to a multiple of a sixteenth of the power of two below it."""
    step = 1 << max(0, n.bit_length() - 5)
    return -(-n // step) * step


def _batched(weight: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """A weight matrix as a batch of ``x.shape[0]`` equal matrices (an expanded view) for ``bmm``."""
    return weight.expand(x.shape[0], -1, -1)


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
    """Authors' code: V_d(theta) = V_mean + sum_i theta_i V_i, offsets = 0.1 * f_d(gamma(T_K(x, V_d)))."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.levels, self.offset_scale = cfg.interp_levels, cfg.sum_offset_scale
        n = grid_vertices(cfg.motion_resolution, cfg.interp_levels)
        self.basis = nn.Parameter(torch.zeros(cfg.expression_dim, cfg.motion_channels, n, n, n))
        self.mean = _zero_grid(cfg.motion_channels, cfg.motion_resolution, cfg.interp_levels)
        self.f_d = MLP(cfg.motion_channels * self.levels, cfg.mlp_width, cfg.mlp_depth, 3, zero_last=True,
                       precision=cfg.mlp_precision, n_freqs=cfg.n_freqs)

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
