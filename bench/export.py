"""What exporting an avatar for the web costs: size, seconds, and the PSNR that quantising its grids loses.

    python bench/export.py RUN [--frames 6] [--json bench/results/export.json]

For 8 and 16 bits per grid value: ``avatarmav export``'s size and seconds, then ``--frames`` held-out frames
evenly spread, rendered at the run's final width from the export read back (what a page draws, given the
same renderer) against the run's own renders (PSNR between the two: what the quantisation costs) and against
the ground truth (the held-out PSNR of each).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from avatarmav.avatar.render import render_image
from avatarmav.avatar.runfolder import load_run
from avatarmav.core.fileio import write_json
from avatarmav.core.metrics import mse, psnr, spread
from avatarmav.use.config import ExportConfig
from avatarmav.use.export import export_avatar, load_export


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a trained run folder")
    parser.add_argument("--frames", type=int, default=6, help="held-out frames rendered (default: 6)")
    parser.add_argument("--json", type=Path, default=Path(__file__).parent / "results" / "export.json")
    args = parser.parse_args()
    cpu = torch.device("cpu")
    trained, dataset = load_run(args.run, cpu, progress=False)
    width = trained.config.train.final_width(dataset.resolution)
    intr, samples = dataset.intrinsics_at(width), trained.config.train.samples_per_ray
    frames = [dataset.eval_indices[i] for i in spread(len(dataset.eval_indices), args.frames)]
    targets = dataset.images_at(width)

    def draw(field, grid, frame):
        return render_image(field, intr, dataset.pose(frame), dataset.expressions[frame], samples, grid=grid)["rgb"]

    own = {f: draw(trained.field, trained.grid, f) for f in frames}
    truth = {f: targets[f, ..., :3].float() / 255.0 for f in frames}
    rows = []
    for bits in (8, 16):
        with tempfile.TemporaryDirectory() as tmp:
            report = export_avatar(args.run, Path(tmp) / "web", ExportConfig(grid_bits=bits, device="cpu"),
                                   progress=False)
            exported = load_export(Path(tmp) / "web")
        drawn = {f: draw(exported.field, exported.grid, f) for f in frames}
        row = {"bits": bits, "megabytes": report["bytes"] / 1e6, "seconds": report["seconds"],
               "psnr_vs_float": float(np.mean([psnr(mse(drawn[f], own[f])) for f in frames])),
               "heldout_psnr": float(np.mean([psnr(mse(drawn[f], truth[f])) for f in frames])),
               "heldout_psnr_float": float(np.mean([psnr(mse(own[f], truth[f])) for f in frames])),
               "frames": len(frames), "width": width}
        rows.append(row)
        print(f"{bits:2d} bits: {row['megabytes']:.1f} MB in {row['seconds']:.1f} s; against the float avatar "
              f"{row['psnr_vs_float']:.1f} dB; held-out {row['heldout_psnr']:.3f} dB (float: "
              f"{row['heldout_psnr_float']:.3f}) on {len(frames)} frames at {width} px", flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, rows)


if __name__ == "__main__":
    main()
