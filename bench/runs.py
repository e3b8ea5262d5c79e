"""What the benches that read trained runs share: a run loaded at `avatarmav eval`'s width, and a table printed
row by row with a one-line refusal for a run that cannot be read."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatarmav.avatar.runfolder import load_run  # noqa: E402
from avatarmav.core.errors import AvatarMavError  # noqa: E402


def load_at_eval_width(run: Path):
    """A run's avatar and dataset on the CPU, with the dataset's intrinsics and ``(N, H, W, 4)`` images at the run's
    final training width (`avatarmav eval`'s default)."""
    avatar, dataset = load_run(run, torch.device("cpu"), progress=False)
    width = avatar.config.train.final_width(dataset.resolution)
    return avatar, dataset, dataset.intrinsics_at(width), dataset.images_at(width)


def print_table(name: str, header: str, runs: Iterable[Path], row: Callable[[Path], str]) -> int:
    """Print ``header`` and each run's ``row`` as it comes; 1 with one line on stderr at the first run that cannot be
    read (``name`` says which bench)."""
    print(header)
    try:
        for run in runs:
            print(row(run), flush=True)
    except AvatarMavError as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 1
    return 0
