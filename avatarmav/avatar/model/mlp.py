"""The small MLPs of the field (``F_a``, ``f_d``) on channel-first sample blocks: products in the model's
``mlp_precision`` (:func:`matmul_dtype`), padded to reused sizes, inputs shared by a ray's samples added once per
ray (docs/model.md, "Performance notes")."""

from __future__ import annotations

import functools

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..config import Precision
from .encoding import encoded_dim, positional_encoding, reference_encoding
from .kernels import FAST, Kernels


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
