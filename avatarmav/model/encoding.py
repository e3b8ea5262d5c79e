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
    return _Encoding.apply(x, n_freqs)


class _Encoding(torch.autograd.Function):
    """One sine and cosine per input, the higher frequencies by the double-angle formulas (a few
    multiplications instead of transcendental functions; the error doubles per octave, ~1e-6 at 4 octaves in
    float32); the backward pass uses the saved encoding instead of evaluating sines and cosines again."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, n_freqs: int) -> torch.Tensor:
        sin, cos = torch.sin(x), torch.cos(x)
        sines, cosines = [sin], [cos]
        for _ in range(n_freqs - 1):
            sin, cos = 2.0 * sin * cos, 1.0 - 2.0 * sin * sin
            sines.append(sin)
            cosines.append(cos)
        encoded = torch.cat([x, *sines, *cosines], dim=-2)
        ctx.save_for_backward(encoded)
        ctx.n_freqs = n_freqs
        return encoded

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        (encoded,) = ctx.saved_tensors
        n_freqs = ctx.n_freqs
        d = encoded.shape[-2] // (1 + 2 * n_freqs)
        per_freq = (*encoded.shape[:-2], n_freqs, d, encoded.shape[-1])
        sin, cos = (encoded[..., d + i * n_freqs * d : d + (i + 1) * n_freqs * d, :].reshape(per_freq) for i in (0, 1))
        grad_sin, grad_cos = (grad[..., d + i * n_freqs * d : d + (i + 1) * n_freqs * d, :].reshape(per_freq)
                              for i in (0, 1))
        freqs = 2.0 ** torch.arange(n_freqs, dtype=encoded.dtype, device=encoded.device)[:, None, None]
        # d sin(2^k x) / dx = 2^k cos(2^k x), d cos(2^k x) / dx = -2^k sin(2^k x)
        return grad[..., :d, :] + ((grad_sin * cos - grad_cos * sin) * freqs).sum(dim=-3), None
