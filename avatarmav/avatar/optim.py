"""The optimiser of a training (paper section 4.1: Adam, two learning rates, step decays) and its hygiene: Adam's
vanishing moments zeroed now and then, so that x86 CPUs do not slow down on denormal numbers (docs/model.md)."""

from __future__ import annotations


import torch

from .config import TrainConfig
from .model import AvatarField


def build_optimizer(model: AvatarField, cfg: TrainConfig):
    # The fused kernel: one pass per parameter tensor (docs/model.md, "Performance notes"); CPUs and GPUs only.
    fused = model.bbox_min.device.type in ("cpu", "cuda") or None
    optimizer = torch.optim.Adam(
        [{"params": model.grid_parameters(), "lr": cfg.lr_grid}, {"params": model.mlp_parameters(), "lr": cfg.lr_mlp}],
        fused=fused,
    )
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, list(cfg.lr_milestones), gamma=cfg.lr_factor)
    return optimizer, scheduler


# Adam moments smaller than this are zeroed every CLEAN_MOMENTS_EVERY steps (see zero_vanishing_moments).
VANISHING_MOMENT = 1e-30
CLEAN_MOMENTS_EVERY = 64


def zero_vanishing_moments(optimizer: torch.optim.Optimizer) -> None:
    """Set Adam's moments below :data:`VANISHING_MOMENT` in magnitude to zero.

    The first moments of grid vertices that no longer get gradients decay by beta_1 = 0.9 per step into
    denormal floats (below 1.2e-38), which x86 CPUs compute many times slower: after 3000 cpu-preset steps 29 %
    of the optimizer's moments were denormal (docs/model.md, "Performance notes"). A moment of 1e-30 or more
    takes 180 steps to get there, so zeroing the smaller ones every 64 steps keeps them out. It changes no
    update that matters: a parameter moves by lr * m / (sqrt(v) + 1e-8), under lr * 1e-21 for such m, and a
    v below 1e-30 is under the 1e-8 in the denominator.
    """
    for state in optimizer.state.values():
        for moment in (state["exp_avg"], state["exp_avg_sq"]):
            moment.masked_fill_(moment.abs() < VANISHING_MOMENT, 0.0)
