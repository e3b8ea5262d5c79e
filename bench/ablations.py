"""The paper's table 2: the full method and its ablations, trained for the same time budgets on one dataset.

    python bench/ablations.py [DATASET] [--budgets 0.5 5] [--preset cpu] [--eval-frames 8]
                              [--variants concat sum mlp direct none] [--json bench/results/ablations.json]

Without DATASET a synthetic dataset is generated. Each variant trains from scratch with the same preset; after
each budget (minutes of wall-clock training, periodic evaluation switched off) it is scored on ``--eval-frames``
held-out frames spread over the eval split (MSE, PSNR, SSIM at the training resolution). Prints a markdown
table like the paper's and writes the records as JSON.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from avatarmav.avatar.config import MOTION_KINDS, PRESETS, ModelConfig, RunConfig, SynthConfig
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar.train import Trainer
from avatarmav.core.metrics import mse, psnr, ssim
from avatarmav.core.resources import keep_freed_memory, resolve_device

NAMES = {"concat": "full (concat)", "sum": "full (sum)", "mlp": "MLP deformation", "direct": "direct motion voxels",
         "none": "without decoupling"}


def score(trainer: Trainer, frames: int) -> dict:
    width = trainer.config.train.resolution_at(trainer.step, trainer.dataset.resolution)
    held_out = trainer.dataset.eval_indices
    picks = sorted({held_out[i] for i in np.linspace(0, len(held_out) - 1, frames).round().astype(int)})
    values = []
    for frame in picks:
        target = trainer.dataset.images_at(width)[frame, ..., :3].float() / 255.0
        render = trainer.monitor.render_frame(frame, width)
        values.append((mse(render, target), ssim(render, target)))
    errors, similarities = np.array(values).T
    return {"mse": float(errors.mean()), "psnr": float(np.mean([psnr(e) for e in errors])),
            "ssim": float(similarities.mean()), "step": trainer.step, "train_seconds": round(trainer.train_seconds, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", nargs="?", type=Path)
    parser.add_argument("--budgets", nargs="+", type=float, default=[0.5, 5.0], help="minutes (default: 0.5 5)")
    parser.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    parser.add_argument("--variants", nargs="+", default=list(MOTION_KINDS), choices=MOTION_KINDS)
    parser.add_argument("--eval-frames", type=int, default=8)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--json", type=Path, default=Path("bench/results/ablations.json"))
    args = parser.parse_args()
    keep_freed_memory()  # as the commands do
    device = resolve_device(args.device)
    budgets = sorted(args.budgets)
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            dataset = Path(tmp) / "synth"
            write_synthetic_dataset(SynthConfig(), dataset, progress=False)
        # Long runs; no periodic evaluation, so every variant spends its budget on training.
        train = replace(PRESETS[args.preset].train, iterations=10**9, eval_every=10**9, preview_every=10**9,
                        log_every=100)
        records = []
        for variant in args.variants:
            config = RunConfig(dataset=str(dataset), preset=args.preset, model=ModelConfig(motion=variant), train=train)
            trainer = Trainer.create(dataset, Path(tmp) / f"run-{variant}", config, device)
            done = 0.0
            for budget in budgets:
                trainer.train(max_minutes=budget - done, progress=False)
                done = budget
                records.append({"variant": variant, "budget_minutes": budget, **score(trainer, args.eval_frames)})
                r = records[-1]
                print(f"{NAMES[variant]:>22} after {budget:g} min: step {r['step']}, PSNR {r['psnr']:.2f} dB, "
                      f"SSIM {r['ssim']:.4f}, MSE {r['mse']:.5f}", flush=True)
    header = "| method | " + " | ".join(f"{m} ({b:g} min)" for b in budgets for m in ("MSE", "PSNR", "SSIM")) + " |"
    print("\n" + header + "\n|" + "---|" * (1 + 3 * len(budgets)))
    for variant in args.variants:
        cells = [f"{r['mse']:.4f} | {r['psnr']:.2f} | {r['ssim']:.3f}" for r in records if r["variant"] == variant]
        print(f"| {NAMES[variant]} | " + " | ".join(cells) + " |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
