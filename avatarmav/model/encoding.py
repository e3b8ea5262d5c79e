"""Positional encoding (NeRF's gamma)."""

from __future__ import annotations

import torch


def encoded_dim(in_dim: int, n_freqs: int) -> int:
    """Width of :func:`positional_encoding`'s output: the input plus a sine and a cosine per frequency."""
    return in_dim * (1 + 2 * n_freqs)


def positional_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """gamma(x) = (x, sin(2^k x) for k < F, cos(2^k x) for k < F), channel-first.

    Args:
        x: ``(..., D, N)``: ``D`` channels of ``N`` samples.
    Returns:
        ``(..., D * (1 + 2 * n_freqs), N)``: channels ``[0, D)`` are ``x``, then the sines (frequency-major:
        ``sin(2^k x_d)`` at channel ``D + k * D + d``), then the cosines in the same order.
    """
    if n_freqs == 0:
        return x
    freqs = 2.0 ** torch.arange(n_freqs, dtype=x.dtype, device=x.device)
    scaled = (freqs[:, None, None] * x[..., None, :, :]).flatten(-3, -2)  # (..., F * D, N)
    return torch.cat([x, torch.sin(scaled), torch.cos(scaled)], dim=-2)
