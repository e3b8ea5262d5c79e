"""Seconds per training iteration for the motion variants, at the paper setting and at the ``cpu`` preset.

    python bench/train_speed.py [--variants concat sum] [--iters 5] [--json bench/results/train_speed.json]

Times whole training iterations (ray sampling, forward, backward, optimiser step) on a synthetic dataset at
256 px, after warm-up iterations; on CPU and, when present, on CUDA. Prints a table and writes a JSON list of
records ``{variant, preset, rays, samples, device, seconds_per_iter, iters, threads}``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from avatarmav.avatar.config import PRESETS, ModelConfig, RunConfig, SynthConfig
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar.train import Trainer
from avatarmav.core.resources import keep_freed_memory


def time_iterations(dataset: Path, run: Path, variant: str, preset: str, device: torch.device, iters: int) -> float:
    train = replace(PRESETS[preset].train, resolution_schedule=((0, 256),))
    config = RunConfig(dataset=str(dataset), preset=preset, model=ModelConfig(motion=variant), train=train)
    trainer = Trainer.create(dataset, run, config, device)
    for _ in range(2):  # warm-up: allocator, caches, lazy initialisation
        trainer.train_step()
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    sync()
    start = time.perf_counter()
    for _ in range(iters):
        trainer.train_step()
    sync()
    return (time.perf_counter() - start) / iters


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["concat", "sum"])
    parser.add_argument("--presets", nargs="+", default=["paper", "cpu"], choices=sorted(PRESETS))
    parser.add_argument("--iters", type=int, default=5, help="timed iterations per configuration (default: 5)")
    parser.add_argument("--json", type=Path, default=Path("bench/results/train_speed.json"))
    args = parser.parse_args()
    keep_freed_memory()  # as the commands do

    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        dataset = Path(tmp) / "data"
        write_synthetic_dataset(SynthConfig(frames=6, size=256, samples=64), dataset, progress=False)
        for device in devices:
            for preset in args.presets:
                for variant in args.variants:
                    run = Path(tmp) / f"run-{device.type}-{preset}-{variant}"
                    seconds = time_iterations(dataset, run, variant, preset, device, args.iters)
                    records.append({
                        "variant": variant, "preset": preset, "rays": PRESETS[preset].train.rays_per_batch,
                        "samples": PRESETS[preset].train.samples_per_ray, "device": device.type,
                        "seconds_per_iter": round(seconds, 4), "iters": args.iters, "threads": torch.get_num_threads(),
                    })
                    r = records[-1]
                    print(f"{r['device']:>5} {r['preset']:>6} {r['variant']:>7} {r['rays']:>5} x {r['samples']:<3} "
                          f"{r['seconds_per_iter']:.4f} s/iter", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=2) + "\n")
    print(f"\n{'device':>6} {'preset':>6} {'variant':>7} {'rays x samples':>15} {'s/iter':>8}")
    for r in records:
        print(f"{r['device']:>6} {r['preset']:>6} {r['variant']:>7} {r['rays']:>7} x {r['samples']:<5} "
              f"{r['seconds_per_iter']:>8.4f}")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
