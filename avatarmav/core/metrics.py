"""The image metrics (MSE, PSNR, SSIM, LPIPS) and the choice of frames they are shown on: one definition for
training's held-out estimate and for ``avatarmav eval`` (docs/evaluation.md)."""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from skimage.metrics import structural_similarity

SSIM_WINDOW = 11  # the 11-tap Gaussian window of sigma 1.5 (Wang et al. 2004): images need at least 11 px a side

LpipsFn = Callable[[torch.Tensor, torch.Tensor], float]


def spread(count: int, picks: int) -> list[int]:
    """Up to ``picks`` positions in ``range(count)``, evenly spaced, first and last included."""
    return sorted(set(np.linspace(0, count - 1, min(picks, count)).round().astype(int).tolist()))


def mse(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean squared error of two images ``(H, W, 3)`` (or pixel sets ``(P, 3)``) in [0, 1], over pixels and
    channels, in float64: training's held-out estimate and eval measure alike."""
    return float((a.double() - b.double()).square().mean())


def psnr(mse_value: float) -> float:
    """PSNR in dB of images in [0, 1] (peak 1): ``-10 log10(mse)``; identical images score 100 dB."""
    return -10.0 * math.log10(max(mse_value, 1e-10))


def ssim(a: torch.Tensor, b: torch.Tensor) -> float:
    """Structural similarity of two ``(H, W, 3)`` images in [0, 1], at least 11 px a side.

    The standard setting of Wang et al. (2004): an 11-tap Gaussian window of sigma 1.5, population
    covariances, K1 = 0.01, K2 = 0.03; channels are scored separately and averaged.
    """
    return float(
        structural_similarity(
            a.detach().cpu().double().numpy(), b.detach().cpu().double().numpy(), channel_axis=-1,
            data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
        )
    )


def lpips_unavailable() -> str | None:
    """Why LPIPS cannot be computed here without a download, or ``None`` when it can."""
    try:
        importlib.import_module("lpips")
        models = importlib.import_module("torchvision.models")
    except Exception as exc:  # missing, or broken against this torch: either way not usable
        return f"lpips and torchvision are needed, but cannot be imported: {exc}"
    # LPIPS ships its linear layers but takes AlexNet from torchvision, which would download it if missing.
    name = Path(models.AlexNet_Weights.IMAGENET1K_V1.url).name
    weights = Path(torch.hub.get_dir()) / "checkpoints" / name
    if not weights.exists():
        return f"the AlexNet weights are not in the torch hub cache ({weights}) and avatarmav never downloads"
    return None


def lpips_metric(device: torch.device | str = "cpu") -> LpipsFn | None:
    """LPIPS (AlexNet) of two ``(H, W, 3)`` images in [0, 1], or ``None`` when unavailable (see above)."""
    if lpips_unavailable() is not None:
        return None
    import lpips

    net = lpips.LPIPS(net="alex", verbose=False).to(device).eval()

    def metric(a: torch.Tensor, b: torch.Tensor) -> float:
        def to_net(x: torch.Tensor) -> torch.Tensor:  # (H, W, 3) in [0, 1] -> (1, 3, H, W) in [-1, 1]
            return x.permute(2, 0, 1)[None].float().to(device) * 2.0 - 1.0

        with torch.no_grad():
            return float(net(to_net(a), to_net(b)))

    return metric
