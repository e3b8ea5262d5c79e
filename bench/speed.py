"""Issue 6's figures: the fast renderer and trainer against the plain version of the core issue, in one run.

    python bench/speed.py [--dataset DATA] [--budgets 1 2 5 10] [--device cpu] [--json bench/results/speed.json]

*plain* is the package as it was before any of the speed work (``--baseline``, a git revision: its
``avatarmav/`` is extracted with ``git archive`` and imported in a worker process); *fast* is this checkout.
Both workers run the same measurements, one after the other, on the preprocessed ``mt_wojtek.mp4`` (made here
with ``avatarmav preprocess`` when ``--dataset`` is not given; the video comes from ../shared/data/videos), at
256 px:

1. ``budgets``: the ``--preset`` recipe (``cpu``) trained from scratch; the held-out PSNR (``--eval-frames``
   evenly spaced held-out frames) when the training clock passes each budget in minutes (the clock stops while
   evaluating).
2. ``iterations``: seconds per iteration at the ``cpu`` preset (``sum`` motion, 1024 rays) and at the paper
   setting (``concat`` motion, 4096 rays), 64 samples per ray, each on a trained model: the model of 1. for
   its preset, the other one trained ``--warmup`` iterations (so that *fast* has an occupancy grid). The
   median of 3 rounds of ``--iters`` iterations (16: each round holds one occupancy refresh, as in training).
3. ``render``: milliseconds per full frame at 256 and 512 px on the model of 1.

*fast* also reports its numbers with empty-space skipping off (``skip_empty: false``: its own per-sample code
on every sample) and the share of samples evaluated. Prints each figure as it comes and writes all as JSON.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
VIDEO = ROOT.parent / "shared" / "data" / "videos" / "mt_wojtek.mp4"
BASELINE = "734dc69"  # the last commit before issue 6: the core issue's renderer and trainer
NEVER = 10**9
MOTION = {"cpu": "sum", "paper": "concat"}  # each preset's motion variant (avatarmav.train.PRESET_MOTION)


def prepare(dataset: Path | None, tmp: Path) -> Path:
    if dataset is not None:
        return dataset
    out = tmp / "wojtek"
    subprocess.run([sys.executable, "-m", "avatarmav.cli", "preprocess", str(VIDEO), str(out),
                    "--no-overlay-video"], check=True)
    return out


# ---------------------------------------------------------------- worker: runs on either version of the package
# Only what both versions have: Trainer.create / train_step / render_frame, PRESETS, RunConfig, render_image.

def make_trainer(dataset: Path, run: Path, preset: str, motion: str, device: torch.device):
    from avatarmav.model import ModelConfig
    from avatarmav.train import PRESETS, RunConfig, Trainer

    train = replace(PRESETS[preset], iterations=NEVER, eval_every=NEVER, preview_every=NEVER,
                    checkpoint_every=NEVER, checkpoint_minutes=NEVER, resolution_schedule=((0, 256),))
    config = RunConfig(dataset=str(dataset), preset=preset, model=ModelConfig(motion=motion), train=train)
    return Trainer.create(dataset, run, config, device)


def heldout_psnr(trainer, frames: list[int], width: int = 256) -> float:
    values = []
    for frame in frames:
        target = trainer.dataset.images_at(width)[frame, ..., :3].float() / 255.0
        mse = float((trainer.render_frame(frame, width) - target).square().mean())
        values.append(-10.0 * np.log10(max(mse, 1e-10)))
    return float(np.mean(values))


def with_skipping(trainer, on: bool):
    """The train config with empty-space skipping on or off (None: this version has none)."""
    train = trainer.config.train
    if "occupancy" not in {f.name for f in fields(train)}:
        return None if on else train
    from avatarmav.model.occupancy import OccupancyConfig

    return replace(train, occupancy=OccupancyConfig() if on else None)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def seconds_per_iteration(trainer, rays: int, train_cfg, iters: int, rounds: int = 3) -> float:
    """Median over ``rounds`` rounds (after one to warm up) of ``iters`` training iterations at ``rays``; a
    round of 16 holds one occupancy refresh, as training does."""
    saved = trainer.config.train
    trainer.config.train = replace(train_cfg, rays_per_batch=rays, iterations=NEVER)
    try:
        times = []
        for round_ in range(rounds + 1):
            sync(trainer.device)
            start = time.perf_counter()
            for _ in range(iters):
                trainer.train_step()
            sync(trainer.device)
            if round_:
                times.append((time.perf_counter() - start) / iters)
        return statistics.median(times)
    finally:
        trainer.config.train = saved


def render_ms(trainer, width: int, fast: bool | None, frames: int = 2) -> float:
    from avatarmav.render import render_image

    model, ds = trainer.model.eval(), trainer.dataset
    f = ds.eval_indices[0]
    args = (model, ds.intrinsics_at(width), ds.pose(f, trainer.device), ds.expressions[f].to(trainer.device),
            trainer.config.train.samples_per_ray)
    kwargs = {} if fast is None else {"fast": fast}
    render_image(*args, **kwargs)["rgb"].cpu()
    start = time.perf_counter()
    for _ in range(frames):
        render_image(*args, **kwargs)["rgb"].cpu()  # the copy waits for the GPU
    model.train()
    return 1000 * (time.perf_counter() - start) / frames


def sample_shares(trainer) -> dict | None:
    """Shares of a training batch's samples evaluated by the motion field and by the appearance (fast only)."""
    model = trainer.model
    if not getattr(getattr(model, "occupancy", None), "active", False):
        return None
    from avatarmav.render import sample_along_rays

    with torch.no_grad():
        rays, _, expression = trainer.sample_batch(256)
        t, _ = sample_along_rays(rays.near, rays.far, trainer.config.train.samples_per_ray, stratified=True)
        points = (rays.origins[:, None] + t[..., None] * rays.dirs[:, None]).reshape(-1, 3)
        kept = model.occupancy.query(points)
        warped = points[kept] + model.motion_offsets(points[kept], expression)
        shaded = model.occupancy.query_appearance(warped)
    return {"motion": float(kept.float().mean()), "appearance": float(shaded.sum()) / points.shape[0]}


def worker(args: argparse.Namespace) -> dict:
    name, device, tmp = args.worker, torch.device(args.device), Path(args.tmp)
    out: dict = {"variant": name, "package": str(Path(__import__("avatarmav").__file__).parent)}
    say = lambda text: print(f"{name}: {text}", flush=True)  # noqa: E731

    trainer = make_trainer(args.dataset, tmp / f"{name}-{args.preset}", args.preset, MOTION[args.preset], device)
    ev = trainer.dataset.eval_indices
    frames = [ev[i] for i in np.linspace(0, len(ev) - 1, args.eval_frames).round().astype(int)]
    out["budgets"], clock = [], 0.0
    for budget in args.budgets:
        while clock < budget * 60:
            sync(device)
            start = time.perf_counter()
            trainer.train_step()
            sync(device)
            clock += time.perf_counter() - start
        value = heldout_psnr(trainer, frames)
        out["budgets"].append({"minutes": budget, "step": trainer.step, "psnr": value})
        say(f"{budget:g} min of training, step {trainer.step}, held-out PSNR {value:.2f} dB")

    models = {args.preset: trainer}
    for preset in sorted(set(MOTION) - {args.preset}):  # trained briefly, so that *fast* has an occupancy grid
        models[preset] = make_trainer(args.dataset, tmp / f"{name}-{preset}", preset, MOTION[preset], device)
        models[preset].config.train = replace(models[preset].config.train, rays_per_batch=1024)
        for _ in range(args.warmup):
            models[preset].train_step()
    settings = [("cpu", models["cpu"], 1024), ("paper", models["paper"], 4096)]
    out["iterations"] = []
    for preset, t, rays in settings:
        for on in (True, False):
            cfg = with_skipping(t, on)
            if cfg is None:
                continue
            s = seconds_per_iteration(t, rays, cfg, args.iters)
            out["iterations"].append({"setting": preset, "rays": rays, "samples": 64, "skip_empty": on,
                                      "seconds_per_iter": s})
            say(f"{preset} setting ({rays} rays x 64 samples), skipping {'on' if on else 'off'}: {s:.3f} s/iter")
    out["sample_shares"] = {preset: sample_shares(t) for preset, t, _ in settings}

    from avatarmav.render import render_image

    fast_kw = "fast" in inspect.signature(render_image).parameters  # the plain version has no fast renderer
    out["render"] = []
    for width in (256, 512):
        for fast in ((True, False) if fast_kw else (None,)):
            ms = render_ms(trainer, width, fast)
            out["render"].append({"width": width, "fast": bool(fast), "ms_per_frame": ms})
            say(f"render {width} px{'' if fast is None else ', fast' if fast else ', every sample'}: {ms:.0f} ms")
    return out


# ---------------------------------------------------------------- parent: one worker per version
def run_worker(name: str, package_root: Path, args: argparse.Namespace, dataset: Path, tmp: Path) -> dict:
    result = tmp / f"{name}.json"
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", name, "--tmp", str(tmp),
               "--dataset", str(dataset), "--json", str(result), "--device", args.device,
               "--eval-frames", str(args.eval_frames), "--iters", str(args.iters),
               "--warmup", str(args.warmup), "--preset", args.preset,
               "--budgets", *map(str, args.budgets)]
    env = dict(os.environ, PYTHONPATH=str(package_root))
    subprocess.run(command, check=True, env=env, cwd=tmp)
    return json.loads(result.read_text())


def extract_baseline(revision: str, tmp: Path) -> Path:
    target = tmp / "baseline"
    target.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", revision, "avatarmav"], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(target)], input=archive, check=True)
    return target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, help="preprocessed mt_wojtek (default: preprocess it here)")
    parser.add_argument("--budgets", type=float, nargs="+", default=[1, 2, 5, 10], help="minutes of training")
    parser.add_argument("--eval-frames", type=int, default=6)
    parser.add_argument("--iters", type=int, default=16, help="iterations per timing round (16: one grid refresh)")
    parser.add_argument("--warmup", type=int, default=320,
                        help="iterations (1024 rays) of the other preset's model before timing it")
    parser.add_argument("--preset", choices=sorted(MOTION), default="cpu", help="recipe of the budget runs (cpu)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    parser.add_argument("--baseline", default=BASELINE,
                        help=f"git revision of the plain version ({BASELINE}), or 'none' to measure this checkout only")
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "speed.json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--tmp", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        args.json.write_text(json.dumps(worker(args)))
        return
    results: dict = {"threads": torch.get_num_threads(), "device": args.device, "baseline": args.baseline,
                     "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        dataset = prepare(args.dataset, tmp).resolve()
        if args.baseline != "none":
            results["plain"] = run_worker("plain", extract_baseline(args.baseline, tmp), args, dataset, tmp)
        results["fast"] = run_worker("fast", ROOT, args, dataset, tmp)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
