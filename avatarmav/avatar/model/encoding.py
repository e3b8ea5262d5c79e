"""Positional encoding (NeRF's gamma)."""

from __future__ import annotations

import torch


def encoded_dim(in_dim: int, n_freqs: int) -> int:
    """Width of :func:`positional_encoding`'s output: the input plus a sine and a cosine per frequency."""
    return in_dim * (1 + 2 * n_freqs)


def positional_encoding(x: torch.Tensor, n_freqs: int, dtype: torch.dtype | None = None,
                        length: int | None = None) -> torch.Tensor:
    """gamma(x) = (x, sin(2^k x) for k < F, cos(2^k x) for k < F), channel-first.

    Args:
        x: ``(..., D, N)``: ``D`` channels of ``N`` samples.
        dtype: of the output (default ``x``'s): the encoding is computed in ``x``'s dtype and rounded once, as
            it is written (an MLP's bfloat16 input without a float32 copy of it).
        length: samples of the output (default ``N``): those from ``N`` on are zero (an MLP's padded input).
    Returns:
        ``(..., D * (1 + 2 * n_freqs), length)``: channels ``[0, D)`` are ``x``, then the sines
        (frequency-major: ``sin(2^k x_d)`` at channel ``D + k * D + d``), then the cosines in the same order.
        ``x`` itself when there is nothing to encode, convert or pad.
    """
    dtype, length = dtype or x.dtype, length or x.shape[-1]
    if length < x.shape[-1]:
        raise ValueError(f"the encoding's length ({length}) is shorter than its input's ({x.shape[-1]} samples)")
    if n_freqs == 0 and dtype == x.dtype and length == x.shape[-1]:
        return x
    return _Encoding.apply(x, n_freqs, dtype, length)


class _Encoding(torch.autograd.Function):
    """One sine and cosine per input, the higher frequencies by the double-angle formulas (a few
    multiplications instead of transcendental functions; the error doubles per octave, ~1e-6 at 4 octaves in
    float32), written straight into the output (computed in place when it has the input's dtype, else rounded
    once into it), padded to its length; the backward pass uses the saved sines and cosines instead of
    evaluating them again."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, n_freqs: int, dtype: torch.dtype, length: int) -> torch.Tensor:
        d, n = x.shape[-2:]
        encoded = x.new_empty(*x.shape[:-2], encoded_dim(d, n_freqs), length, dtype=dtype)
        written = encoded.narrow(-1, 0, n)
        written.narrow(-2, 0, d).copy_(x)
        encoded.narrow(-1, n, length - n).zero_()
        in_place = dtype == x.dtype  # computed straight into the output; else in x's dtype, then rounded once
        sines, cosines = (_sines_and_cosines(written, d, n_freqs) if in_place
                          else (x.new_empty(*x.shape[:-2], n_freqs * d, n) for _ in range(2)))
        if n_freqs:
            torch.sin(x, out=sines.narrow(-2, 0, d))
            torch.cos(x, out=cosines.narrow(-2, 0, d))
        for k in range(1, n_freqs):
            sin, cos = sines.narrow(-2, (k - 1) * d, d), cosines.narrow(-2, (k - 1) * d, d)
            torch.mul(sin, cos, out=sines.narrow(-2, k * d, d)).mul_(2.0)  # sin 2a = 2 sin a cos a
            torch.mul(sin, sin, out=cosines.narrow(-2, k * d, d)).mul_(-2.0).add_(1.0)  # cos 2a = 1 - 2 sin^2 a
        if not in_place:
            for part, values in zip(_sines_and_cosines(written, d, n_freqs), (sines, cosines)):
                part.copy_(values)
        # the output itself when the sines and cosines are in it (a view of it would not survive autograd's checks)
        ctx.save_for_backward(*((encoded,) if in_place else (sines, cosines)))
        ctx.shape, ctx.n_freqs, ctx.in_place = x.shape, n_freqs, in_place
        return encoded

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None, None]:
        n_freqs, (d, n) = ctx.n_freqs, ctx.shape[-2:]
        saved = ctx.saved_tensors
        sines, cosines = _sines_and_cosines(saved[0].narrow(-1, 0, n), d, n_freqs) if ctx.in_place else saved
        grad = grad.narrow(-1, 0, n)
        grad_x = grad.narrow(-2, 0, d).to(sines.dtype, copy=True)
        # d sin(2^k x) / dx = 2^k cos(2^k x), d cos(2^k x) / dx = -2^k sin(2^k x): accumulated slice by slice
        # in place (2x faster than products and a sum over the frequencies, and no temporaries)
        for k in range(n_freqs):
            grad_x.addcmul_(grad.narrow(-2, d + k * d, d), cosines.narrow(-2, k * d, d), value=2.0**k)
            grad_x.addcmul_(grad.narrow(-2, d + (n_freqs + k) * d, d), sines.narrow(-2, k * d, d), value=-(2.0**k))
        return grad_x, None, None, None


def _sines_and_cosines(encoded: torch.Tensor, d: int, n_freqs: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(..., F * D, N)`` sine and cosine channels of an encoding ``(..., D * (1 + 2F), N)``, as views."""
    return encoded.narrow(-2, d, n_freqs * d), encoded.narrow(-2, d + n_freqs * d, n_freqs * d)


def reference_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """:func:`positional_encoding` written plainly (``sin`` and ``cos`` of every octave, concatenated; autograd
    does the backward): the reference the fast encoding is tested against."""
    octaves = [x * 2.0**k for k in range(n_freqs)]
    return torch.cat([x, *map(torch.sin, octaves), *map(torch.cos, octaves)], dim=-2)
