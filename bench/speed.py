"""Empty-space skipping and early termination against the plain version, side by side in one run.

    python bench/speed.py [--dataset DATA] [--budgets 1 2 5 10] [--eval-frames 6] [--json bench/results/speed.json]

On the preprocessed ``mt_wojtek.mp4`` (made here with ``avatarmav preprocess`` when --dataset is not given;
the video comes from ../shared/data/videos), at 256 px:

1. ``budgets``: trains the ``cpu`` preset twice from scratch, plain (no occupancy grid) and fast, and records
   the held-out PSNR (``--eval-frames`` evenly spaced held-out frames, 256 px) when the training clock passes
   each budget in minutes; the clock stops while evaluating.
2. ``iterations``: seconds per iteration of the trained fast model with skipping on and off, at the ``cpu``
   preset (1024 rays) and the paper setting (4096 rays), 64 samples per ray; and the share of samples kept.
3. ``render``: milliseconds per full frame at 256 and 512 px, reference renderer (every sample) against the
   fast one (skipping + early ray termination), on the same trained model.

Prints each figure as it comes and writes everything as JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from avatarmav.render import render_image
from avatarmav.train import PRESETS, RunConfig, Trainer

ROOT = Path(__file__).resolve().parents[1]
VIDEO = ROOT.parent / "shared" / "data" / "videos" / "mt_wojtek.mp4"


def prepare(dataset: Path | None, tmp: Path) -> Path:
    if dataset is not None:
        return dataset
    out = tmp / "wojtek"
    subprocess.run([sys.executable, "-m", "avatarmav.cli", "preprocess", str(VIDEO), str(out),
                    "--no-overlay-video"], check=True)
    return out


def budget_curve(dataset: Path, run: Path, fast: bool, budgets: list[float], eval_frames: int,
                 device: torch.device) -> tuple[list, Trainer]:
    train = replace(PRESETS["cpu"], iterations=10**9, eval_every=10**9, preview_every=10**9,
                    checkpoint_every=10**9, checkpoint_minutes=10**9)
    if not fast:
        train = replace(train, occupancy=None)
    config = replace(RunConfig.from_preset(dataset, "cpu"), train=train)
    trainer = Trainer.create(dataset, run, config, device)
    ev = trainer.dataset.eval_indices
    frames = [ev[i] for i in np.linspace(0, len(ev) - 1, eval_frames).round().astype(int)]
    points, clock = [], 0.0
    for budget in budgets:
        while clock < budget * 60:
            start = time.perf_counter()
            trainer.train_step()
            clock += time.perf_counter() - start
        value = trainer.evaluate(256, frames)
        points.append({"minutes": budget, "step": trainer.step, "psnr": value,
                       "occupied": trainer.model.occupancy.occupied_fraction()})
        print(f"{'fast' if fast else 'plain'}: {budget:g} min, step {trainer.step}, held-out PSNR {value:.2f} dB",
              flush=True)
    return points, trainer


def seconds_per_iteration(trainer: Trainer, rays: int, skip: bool, iters: int) -> float:
    train = trainer.config.train
    trainer.config.train = replace(train, rays_per_batch=rays, occupancy=train.occupancy if skip else None)
    try:
        trainer.train_step()  # warm-up at this size
        start = time.perf_counter()
        for _ in range(iters):
            trainer.train_step()
        return (time.perf_counter() - start) / iters
    finally:
        trainer.config.train = train


def render_ms(trainer: Trainer, width: int, fast: bool, frames: int = 2) -> float:
    model, ds = trainer.model.eval(), trainer.dataset
    f = ds.eval_indices[0]
    args = (model, ds.intrinsics_at(width), ds.pose(f, trainer.device), ds.expressions[f].to(trainer.device),
            trainer.config.train.samples_per_ray)
    render_image(*args, fast=fast)["rgb"].cpu()
    start = time.perf_counter()
    for _ in range(frames):
        render_image(*args, fast=fast)["rgb"].cpu()  # the copy waits for the GPU
    return 1000 * (time.perf_counter() - start) / frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, help="preprocessed mt_wojtek (default: preprocess it here)")
    parser.add_argument("--budgets", type=float, nargs="+", default=[1, 2, 5, 10])
    parser.add_argument("--eval-frames", type=int, default=6)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "speed.json")
    args = parser.parse_args()
    device = torch.device(args.device)
    results: dict = {"threads": torch.get_num_threads(), "device": str(device),
                     "gpu": torch.cuda.get_device_name() if device.type == "cuda" else None}
    with tempfile.TemporaryDirectory() as tmp:
        dataset = prepare(args.dataset, Path(tmp))
        curves = {}
        for fast in (False, True):
            curves["fast" if fast else "plain"], trainer = budget_curve(
                dataset, Path(tmp) / f"run-{fast}", fast, args.budgets, args.eval_frames, device)
        results["budgets"] = curves
        iterations = []
        for rays in (1024, 4096):
            for skip in (False, True):
                s = seconds_per_iteration(trainer, rays, skip, args.iters)
                iterations.append({"rays": rays, "samples": 64, "skip_empty": skip, "seconds_per_iter": s})
                print(f"{rays} rays x 64 samples, skipping {'on ' if skip else 'off'}: {s:.3f} s/iteration",
                      flush=True)
        results["iterations"] = iterations
        results["occupied_fraction"] = trainer.model.occupancy.occupied_fraction()
        results["render"] = []
        for width in (256, 512):
            for fast in (False, True):
                ms = render_ms(trainer, width, fast)
                results["render"].append({"width": width, "fast": fast, "ms_per_frame": ms})
                print(f"render {width} px, {'fast' if fast else 'reference'}: {ms:.0f} ms/frame", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
