"""Memory estimates against measured peaks: what the checks of docs/safety.md assume a setting costs.

For every motion variant and the `cpu` preset's model (and both MLP precisions on a CPU with bfloat16), a training
pass of RAYS rays x SAMPLES samples with nothing skipped (the first steps), and a full-frame render, each measured in
a process of its own as the growth of the peak resident memory (Linux ``VmHWM``, reset through
``/proc/self/clear_refs``) over the state before it (after one warm-up pass, for training). The estimate
(``sample_bytes`` for training, ``render_memory`` for rendering) must be above the measurement: the ratio column says
by how much.

    python bench/memory.py [--rays 1024] [--samples 128] [--json bench/results/memory.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

# every motion variant with the paper's other settings, and the `cpu` preset's model (`sum` without f_d's encoding)
MODELS = ("sum", "concat", "mlp", "direct", "none", "cpu")
RENDER_WIDTH = 128


def _status(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"{key} is not in /proc/self/status (Linux only)")


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")


def measure(mode: str, name: str, precision: str, rays: int, samples: int, dataset: Path) -> dict:
    """One configuration in this (fresh) process: bytes measured and estimated for a training pass (``mode``
    ``train``) or a full-frame render (``render``); ``name``: one of :data:`MODELS`."""
    import torch

    from avatarmav.avatar.model.field import sample_bytes
    from avatarmav.avatar.render import render_image, render_memory
    from avatarmav.avatar.config import PRESETS, ModelConfig, RunConfig, TrainConfig
    from avatarmav.avatar.train import Trainer

    torch.set_num_threads(2)
    model = (replace(PRESETS["cpu"].model, mlp_precision=precision) if name == "cpu"
             else ModelConfig(motion=name, mlp_precision=precision))
    train = TrainConfig(rays_per_batch=rays, samples_per_ray=samples, ray_chunk=rays, occupancy=None,
                        resolution_schedule=((0, 64),))
    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(dataset=str(dataset), preset="cpu", model=model, train=train)
        trainer = Trainer.create(dataset, Path(tmp) / "run", config, torch.device("cpu"))
        if mode == "train":
            trainer.train_step()  # warm: the allocator's pool and the kernels
            estimate = rays * samples * sample_bytes(model)
        else:  # the untrained field: nothing skipped, no ray stops early (the most samples)
            field, intr = trainer.model.eval(), trainer.dataset.intrinsics_at(RENDER_WIDTH)
            estimate = render_memory(field, intr, samples)
        base = _status("VmRSS")
        _reset_peak()
        if mode == "train":
            trainer.train_step()
        else:
            render_image(field, intr, trainer.dataset.pose(0), trainer.dataset.expressions[0], samples)
        measured = _status("VmHWM") - base
    return {"mode": mode, "model": name, "precision": precision, "measured": measured, "estimate": estimate}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rays", type=int, default=1024)
    parser.add_argument("--samples", type=int, default=128)
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--one", nargs=4, metavar=("MODE", "MODEL", "PRECISION", "DATASET"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        mode, name, precision, dataset = args.one
        print(json.dumps(measure(mode, name, precision, args.rays, args.samples, Path(dataset))))
        return

    from avatarmav.avatar.config import SynthConfig
    from avatarmav.avatar.model.mlp import _native_cpu_bfloat16
    from avatarmav.avatar.synth import write_synthetic_dataset

    precisions = ("float32", "bfloat16") if _native_cpu_bfloat16() else ("float32",)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        dataset = Path(tmp) / "data"
        write_synthetic_dataset(SynthConfig(frames=8, size=64, samples=32), dataset, progress=False)
        print(f"{args.rays} rays x {args.samples} samples per training pass; renders of {RENDER_WIDTH} px\n")
        print(f"{'model':8} {'precision':9} {'train MB':>9} {'estimate':>9} {'ratio':>6}   "
              f"{'render MB':>9} {'estimate':>9} {'ratio':>6}")
        for name in MODELS:
            for precision in precisions:
                pair = []
                for mode in ("train", "render"):
                    out = subprocess.run(
                        [sys.executable, __file__, "--rays", str(args.rays), "--samples", str(args.samples),
                         "--one", mode, name, precision, str(dataset)], capture_output=True, text=True, check=True)
                    pair.append(json.loads(out.stdout.strip().splitlines()[-1]))
                rows += pair
                cells = [f"{r['measured'] / 1e6:9.0f} {r['estimate'] / 1e6:9.0f} "
                         f"{r['estimate'] / max(r['measured'], 1):6.2f}" for r in pair]
                print(f"{name:8} {precision:9} {cells[0]}   {cells[1]}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
