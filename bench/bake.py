"""What a baked appearance gains and costs: every held-out frame of trained runs rendered exactly and baked
(docs/model.md, "Baked motion and appearance").

    python bench/bake.py RUN [RUN ...] [--frames N] [--json bench/results/bake.json]

For each run, its held-out frames (``--frames`` evenly spaced ones, default all) at the run's final training
width, with the run's samples and occupancy grid, rendered twice in turn: ``appearance="exact"`` (the default
of every command) and ``appearance="baked"`` (``--appearance baked``), the motion baked in both. Reports the
milliseconds per frame of each (the first frame left out as warm-up), PSNR and SSIM against the ground truth,
the expression fidelity of docs/evaluation.md (mediapipe's face mesh on each render), and the PSNR of the
baked render against the exact one. Prints a row per run and path, and writes all as JSON.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from avatarmav.avatar.render import render_image, to_uint8
from avatarmav.avatar.runfolder import load_run
from avatarmav.core.fileio import write_json
from avatarmav.core.metrics import mse, psnr, spread, ssim
from avatarmav.core.resources import keep_freed_memory
from avatarmav.use.fidelity import fidelity_meter, summarise

ROOT = Path(__file__).resolve().parents[1]
PATHS = ("exact", "baked")


def bench_run(run: Path, frames: int | None) -> dict:
    """The figures of one run, per path."""
    avatar, dataset = load_run(run, torch.device("cpu"), progress=False)
    width = avatar.config.train.final_width(dataset.resolution)
    intr, targets = dataset.intrinsics_at(width), dataset.images_at(width)
    held_out = dataset.eval_indices
    chosen = [held_out[i] for i in spread(len(held_out), frames)] if frames else held_out
    figures = {path: {"ms": [], "psnr": [], "ssim": [], "fidelity": []} for path in PATHS}
    against_exact = []
    with fidelity_meter() as measure:
        for frame in chosen:
            target = targets[frame, ..., :3]
            renders = {}
            for path in PATHS:
                start = time.perf_counter()
                renders[path] = render_image(avatar.field, intr, dataset.pose(frame), dataset.expressions[frame],
                                             avatar.config.train.samples_per_ray, grid=avatar.grid,
                                             appearance=path)["rgb"].clamp(0, 1)
                got = figures[path]
                got["ms"].append((time.perf_counter() - start) * 1000.0)
                got["psnr"].append(psnr(mse(renders[path], target.float() / 255.0)))
                got["ssim"].append(ssim(renders[path], target.float() / 255.0))
                measured = measure(to_uint8(renders[path]), target.numpy())
                if measured is not None:
                    got["fidelity"].append(measured)
            against_exact.append(psnr(mse(renders["baked"], renders["exact"])))
    record = {"run": str(run), "frames": len(chosen), "width": width,
              "baked_vs_exact_psnr": float(np.mean(against_exact))}
    for path, got in figures.items():
        timed = got["ms"][1:] or got["ms"]
        record[path] = {"ms_per_frame": statistics.mean(timed), "psnr": float(np.mean(got["psnr"])),
                        "ssim": float(np.mean(got["ssim"])), **summarise(got["fidelity"])}
    return record


def row(name: str, path: str, figures: dict) -> str:
    def num(key: str) -> str:
        return "n/a" if figures.get(key) is None else f"{figures[key]:.2f}"

    return (f"| {name} | {path} | {figures['ms_per_frame']:.0f} | {figures['psnr']:.2f} | {figures['ssim']:.4f} | "
            f"{num('eye_corr')} / {num('eye_amplitude')} | {num('mouth_corr')} / {num('mouth_amplitude')} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", type=Path, nargs="+", help="trained run folders")
    parser.add_argument("--frames", type=int, help="evenly spaced held-out frames per run (default: all)")
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "bake.json")
    args = parser.parse_args()
    keep_freed_memory()
    torch.set_grad_enabled(False)
    records = []
    print("| run | appearance | ms per frame | PSNR | SSIM | eyes corr / amplitude | mouth corr / amplitude |")
    print("|---|---|---|---|---|---|---|")
    for run in args.runs:
        record = bench_run(run, args.frames)
        records.append(record)
        for path in PATHS:
            print(row(run.name, path, record[path]), flush=True)
        print(f"| {run.name} | baked vs exact | | {record['baked_vs_exact_psnr']:.2f} dB ({record['frames']} frames, "
              f"{record['width']} px) | | | |", flush=True)
        write_json(args.json, records)
    print(f"Written: {args.json}")


if __name__ == "__main__":
    main()
