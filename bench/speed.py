"""The fast renderer and trainer against the plain reference, on every shared clip, in one run (issues 6, 21).

    python bench/speed.py [--clips mt_wojtek lp_d10 ...] [--dataset DATA ...] [--work DIR] [--budgets 1 2 5 10]
                          [--widths 256 512] [--device cpu] [--json bench/results/speed.json]

*plain* is the reference kept in the package (``model.REFERENCE`` kernels, in blocks per CPU thread as the
core issue's version had them; no occupancy grid, every sample rendered, the MLPs in float32); *fast* is the
package's defaults. Each runs in its own worker process, a pair per clip. Both workers make the same
measurements on each clip's preprocessed video, at 256 px: ``--dataset`` names preprocessed datasets;
otherwise ``--clips`` (default: every video in ../shared/data/videos) are preprocessed with ``avatarmav
preprocess`` into ``--work`` (default: a temporary folder; a dataset already there is reused). The training
budgets run one version after the other; the timings of 2. and 3. alternate between the versions round by
round (the other worker waits meanwhile), so that the machine's drift over minutes falls on both:

1. ``budgets``: the ``--preset`` recipe (``cpu``) trained from scratch; the held-out PSNR (``--eval-frames``
   evenly spaced held-out frames) when the training clock passes each budget in minutes (the clock stops while
   evaluating).
2. ``iterations``: seconds per iteration at the ``cpu`` preset (``sum`` motion, 1024 rays) and at the paper
   setting (``concat`` motion, 4096 rays), 64 samples per ray, each on a trained model: the model of 1. for
   its preset, the other one trained ``--warmup`` iterations (so that *fast* has an occupancy grid). The
   median of 3 rounds of ``--iters`` iterations (16: each round holds one occupancy refresh, as in training),
   after one to warm up.
3. ``render``: milliseconds per full frame at ``--widths`` (256 and 512 px) on the model of 1. (median of 2
   rounds of 2).

*fast* also reports its numbers with empty-space skipping off (``skip_empty: false``: its own kernels on every
sample) and, at each budget, what its occupancy grid keeps: the shares of a batch's samples evaluated by the
motion field and by the appearance, and the shares of the canonical box that are occupied and that hold
appearance. Each clip's record also has its box and frame count. Prints each figure as it comes, a table per
clip at the end, and writes the JSON anew after each figure (atomically: a run stopped by a time limit keeps
what it measured).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from avatarmav.avatar.config import PRESETS, ModelConfig, OccupancyConfig, RunConfig, TrainConfig
from avatarmav.avatar.model.kernels import FAST, REFERENCE
from avatarmav.avatar.render import render_image, sample_along_rays
from avatarmav.avatar.train import Trainer
from avatarmav.core.fileio import write_json
from avatarmav.core.metrics import mse, psnr
from avatarmav.core.resources import keep_freed_memory

ROOT = Path(__file__).resolve().parents[1]
VIDEOS = ROOT.parent / "shared" / "data" / "videos"
NEVER = 10**8  # steps: more than any budget reaches (the most TrainConfig takes)
# The plain reference: the reference kernels, in blocks per CPU thread as the core issue's version had them.
PLAIN = replace(REFERENCE, layout="auto")
# each preset's motion variant (avatarmav.avatar.config.PRESETS, the model), with 16^3 motion grids in both versions
MOTION = {"cpu": "sum", "paper": "concat"}


def prepare(args: argparse.Namespace, work: Path) -> dict[str, Path]:
    """The datasets to measure, by clip name: ``--dataset`` as given, else each of ``--clips`` preprocessed
    into ``work`` (reused when it is there)."""
    if args.dataset:
        return {path.name: path.resolve() for path in args.dataset}
    known = sorted(path.stem for path in VIDEOS.glob("*.mp4"))
    names = args.clips or known
    if not names or set(names) - set(known):
        sys.exit(f"bench/speed.py: no clip {', '.join(sorted(set(names) - set(known))) or ''} in {VIDEOS} "
                 f"(there: {', '.join(known) or 'none'}); pass --dataset for preprocessed ones")
    datasets = {}
    for name in names:
        out = work / name
        if not (out / "dataset.json").exists():
            subprocess.run([sys.executable, "-m", "avatarmav", "preprocess", str(VIDEOS / f"{name}.mp4"), str(out),
                            "--no-overlay-video"], check=True)
        datasets[name] = out.resolve()
    return datasets


# ---------------------------------------------------------------- worker: one variant of the package
def make_trainer(dataset: Path, run: Path, preset: str, motion: str, device: torch.device, variant: str) -> Trainer:
    plain = variant == "plain"
    train = replace(PRESETS[preset].train, iterations=NEVER, eval_every=NEVER, preview_every=NEVER,
                    checkpoint_every=NEVER, checkpoint_minutes=1e6, resolution_schedule=((0, 256),),
                    occupancy=None if plain else OccupancyConfig(),
                    matte_weight=0.0 if plain else PRESETS[preset].train.matte_weight)
    model = ModelConfig(motion=motion, mlp_precision="float32" if plain else "auto")
    config = RunConfig(dataset=str(dataset), preset=preset, model=model, train=train)
    trainer = Trainer.create(dataset, run, config, device)
    trainer.model.kernels = PLAIN if plain else FAST
    return trainer


def heldout_psnr(trainer: Trainer, frames: list[int], width: int = 256) -> float:
    targets = trainer.dataset.images_at(width)
    return float(np.mean([psnr(mse(trainer.monitor.render_frame(frame, width), targets[frame, ..., :3].float() / 255))
                          for frame in frames]))


def with_skipping(trainer: Trainer, on: bool) -> TrainConfig | None:
    """The train config with empty-space skipping on or off (None: the plain variant has none)."""
    if trainer.model.kernels == PLAIN:
        return None if on else trainer.config.train
    return replace(trainer.config.train, occupancy=OccupancyConfig() if on else None)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def seconds_per_iteration(trainer, rays: int, train_cfg, iters: int) -> float:
    """One timing round: seconds per iteration over ``iters`` training iterations at ``rays`` (a round of 16
    holds one occupancy refresh, as training does)."""
    saved = trainer.config.train
    trainer.config.train = replace(train_cfg, rays_per_batch=rays, iterations=NEVER)
    try:
        sync(trainer.device)
        start = time.perf_counter()
        for _ in range(iters):
            trainer.train_step()
        sync(trainer.device)
        return (time.perf_counter() - start) / iters
    finally:
        trainer.config.train = saved


def render_ms(trainer: Trainer, width: int, fast: bool, frames: int = 2) -> float:
    model, ds = trainer.model.eval(), trainer.dataset
    f = ds.eval_indices[0]
    args = (model, ds.intrinsics_at(width), ds.pose(f, trainer.device), ds.expressions[f].to(trainer.device),
            trainer.config.train.samples_per_ray)
    kwargs = {"fast": fast, "grid": trainer.grid}
    render_image(*args, **kwargs)["rgb"].cpu()
    start = time.perf_counter()
    for _ in range(frames):
        render_image(*args, **kwargs)["rgb"].cpu()  # the copy waits for the GPU
    model.train()
    return 1000 * (time.perf_counter() - start) / frames


def sample_shares(trainer: Trainer) -> dict | None:
    """Shares of a training batch's samples evaluated by the motion field and by the appearance (in cells that
    are occupied and seen by training rays), of those in occupied cells (what a render considers), and of the
    canonical box occupied and holding appearance (fast only)."""
    model, grid = trainer.model, trainer.grid
    if not grid.active:
        return None
    with torch.no_grad():
        rays, _, expression = trainer.sampler.sample(256, trainer.config.train)
        t, _ = sample_along_rays(rays.near, rays.far, trainer.config.train.samples_per_ray, stratified=True)
        points = (rays.origins[:, None] + t[..., None] * rays.dirs[:, None]).reshape(-1, 3)
        kept = grid.query(points, seen_only=True)
        warped = points[kept] + model.motion_offsets(points[kept], expression)
        shaded = grid.query_appearance(warped)
    return {"motion": float(kept.float().mean()), "appearance": float(shaded.sum()) / points.shape[0],
            "occupied": float(grid.query(points).float().mean()), "box_occupied": grid.occupied_fraction(),
            "box_appearance": float(grid.appearance.float().mean())}


SETTINGS = (("cpu", 1024), ("paper", 4096))  # (preset, rays) of the iteration timings


def train_models(args: argparse.Namespace, name: str, device: torch.device, say) -> tuple[dict, dict]:
    """The budget runs of ``args.preset`` (held-out PSNR at each budget) and the other preset's model trained
    ``args.warmup`` iterations (so that *fast* has an occupancy grid): the figures and the trainers by preset."""
    tmp = Path(args.tmp)
    dataset = args.dataset[0]
    trainer = make_trainer(dataset, tmp / f"{name}-{args.preset}", args.preset, MOTION[args.preset], device, name)
    ev = trainer.dataset.eval_indices
    frames = [ev[i] for i in np.linspace(0, len(ev) - 1, args.eval_frames).round().astype(int)]
    budgets, clock = [], 0.0
    for budget in args.budgets:
        while clock < budget * 60:
            sync(device)
            start = time.perf_counter()
            trainer.train_step()
            sync(device)
            clock += time.perf_counter() - start
        value, shares = heldout_psnr(trainer, frames), sample_shares(trainer)
        budgets.append({"minutes": budget, "step": trainer.step, "psnr": value, "sample_shares": shares})
        say(f"{budget:g} min of training, step {trainer.step}, held-out PSNR {value:.2f} dB"
            + (f", samples kept: motion {shares['motion']:.0%}, appearance {shares['appearance']:.0%}" if shares
               else ""))
    models = {args.preset: trainer}
    for preset in sorted(set(MOTION) - {args.preset}):
        models[preset] = make_trainer(dataset, tmp / f"{name}-{preset}", preset, MOTION[preset], device, name)
        models[preset].config.train = replace(models[preset].config.train, rays_per_batch=1024)
        for _ in range(args.warmup):
            models[preset].train_step()
    # the budget preset's model has not trained since its last budget: its shares are that budget's
    shares = {preset: budgets[-1]["sample_shares"] if preset == args.preset else sample_shares(models[preset])
              for preset, _ in SETTINGS}
    ds, box = trainer.dataset, (trainer.model.bbox_max - trainer.model.bbox_min).tolist()
    clip = {"frames": ds.num_frames, "box_size": [round(v, 3) for v in box]}
    return {"budgets": budgets, "sample_shares": shares, "clip": clip}, models


def serve(args: argparse.Namespace) -> None:
    """A worker, one variant (``plain`` or ``fast``): answers the parent's requests, one JSON line each way
    (``train`` first, then timing rounds), so that the parent can alternate the two versions round by round
    while the other one waits. Progress goes to stderr."""
    name, device = args.worker, torch.device(args.device)
    say = lambda text: print(f"{name}: {text}", file=sys.stderr, flush=True)  # noqa: E731
    models: dict = {}
    for line in sys.stdin:
        request = json.loads(line)
        if request["do"] == "ready":
            answer = True
        elif request["do"] == "train":
            figures, models = train_models(args, name, device, say)
            answer = figures
        elif request["do"] == "iterations":
            trainer = models[request["preset"]]
            cfg = with_skipping(trainer, request["skip_empty"])
            answer = None if cfg is None else seconds_per_iteration(trainer, request["rays"], cfg, args.iters)
        elif request["do"] == "render":  # the plain variant renders every sample only
            plain = models[args.preset].model.kernels == PLAIN
            answer = None if plain and request["fast"] else render_ms(models[args.preset], request["width"],
                                                                        request["fast"])
        else:
            break
        print(json.dumps(answer), flush=True)


# ---------------------------------------------------------------- parent: one worker per variant
class Worker:
    """A :func:`serve` process of variant ``name``."""

    def __init__(self, name: str, args: argparse.Namespace, dataset: Path, tmp: Path):
        tmp.mkdir(parents=True, exist_ok=True)
        command = [sys.executable, str(Path(__file__).resolve()), "--worker", name, "--tmp", str(tmp),
                   "--dataset", str(dataset), "--device", args.device, "--eval-frames", str(args.eval_frames),
                   "--iters", str(args.iters), "--warmup", str(args.warmup), "--preset", args.preset,
                   "--budgets", *map(str, args.budgets)]
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.name = name
        self.process = subprocess.Popen(command, env=env, cwd=tmp, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        text=True)
        self.ask(do="ready")  # started up (imports done) before the other worker measures anything

    def ask(self, **request):
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the {self.name} worker stopped (exit code {self.process.wait()})")
        return json.loads(line)

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def interleaved(workers: list[Worker], rounds: int, warmup: bool, **request) -> dict[str, float | None]:
    """The median over ``rounds`` rounds (after one to warm up, with ``warmup``) of each worker's answer to
    ``request``, the workers taking turns within every round: the machine's drift over minutes falls on both
    alike."""
    answers: dict[str, list] = {w.name: [] for w in workers}
    for round_ in range(rounds + int(warmup)):
        for w in workers:
            answer = w.ask(**request)
            if (round_ or not warmup) and answer is not None:
                answers[w.name].append(answer)
    return {name: statistics.median(values) if values else None for name, values in answers.items()}


def measure(workers: list[Worker], widths: list[int], results: dict, save) -> None:
    """Budgets one version after the other, then iteration and render timings interleaved; into ``results``,
    calling ``save()`` after each figure (a run stopped by a time limit keeps what it measured)."""
    for w in workers:
        figures = w.ask(do="train")
        results.update(figures.pop("clip"))  # the clip's frames and box, as the worker's dataset has them
        results[w.name] = {"variant": w.name, **figures, "iterations": [], "render": []}
        save()
    for preset, rays in SETTINGS:
        for on in (True, False):
            medians = interleaved(workers, 3, True, do="iterations", preset=preset, rays=rays, skip_empty=on)
            for name, s in medians.items():
                if s is None:
                    continue
                results[name]["iterations"].append({"setting": preset, "rays": rays, "samples": 64,
                                                    "skip_empty": on, "seconds_per_iter": s})
                print(f"{name}: {preset} setting ({rays} rays x 64 samples), skipping {'on' if on else 'off'}: "
                      f"{s:.3f} s/iter", flush=True)
            save()
    for width in widths:
        for fast in (True, False):
            medians = interleaved(workers, 2, False, do="render", width=width, fast=fast)  # warms itself up
            for name, ms in medians.items():
                if ms is not None:
                    results[name]["render"].append({"width": width, "fast": fast, "ms_per_frame": ms})
                    print(f"{name}: render {width} px, {'fast' if fast else 'every sample'}: {ms:.0f} ms", flush=True)
            save()


def table(name: str, clip: dict) -> str:
    """One clip's figures, *fast* against *plain*, as the lines of a text table."""
    plain, fast = clip.get("plain", {}), clip.get("fast", {})
    lines = [f"{name} ({clip['frames']} frames, box {' x '.join(f'{v:.2f}' for v in clip['box_size'])})"]

    def ratio(a, b):
        return f"{a / b:.1f}x" if a and b else "-"

    no_budget = {"step": 0, "psnr": float("nan")}  # with --no-plain
    for index, f in enumerate(fast.get("budgets", [])):
        p, kept = (plain.get("budgets") or [no_budget] * (index + 1))[index], f.get("sample_shares") or {}
        lines.append(f"  {f['minutes']:g} min: steps {p['step']} / {f['step']} ({ratio(f['step'], p['step'])}), "
                     f"held-out {p['psnr']:.2f} / {f['psnr']:.2f} dB, kept motion {kept.get('motion', 0):.0%} "
                     f"appearance {kept.get('appearance', 0):.0%} (occupied {kept.get('occupied', 0):.0%}), "
                     f"box occupied {kept.get('box_occupied', 0):.0%}")
    timed = {(i["setting"], i["skip_empty"]): i["seconds_per_iter"] for i in fast.get("iterations", [])}
    reference = {i["setting"]: i["seconds_per_iter"] for i in plain.get("iterations", [])}
    for setting in dict.fromkeys(setting for setting, _ in timed):
        on, off, ref = timed.get((setting, True)), timed.get((setting, False)), reference.get(setting)
        lines.append(f"  {setting} setting s/iter: plain {ref or 0:.3f}, fast {on or 0:.3f} ({ratio(ref, on)}), "
                     f"skipping off {off or 0:.3f}")
    reference = {r["width"]: r["ms_per_frame"] for r in plain.get("render", [])}
    for r in fast.get("render", []):
        if r["fast"]:
            ref = reference.get(r["width"])
            lines.append(f"  {r['width']} px frame: plain {ref or 0:.0f} ms, fast {r['ms_per_frame']:.0f} ms "
                         f"({ratio(ref, r['ms_per_frame'])})")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    inputs = parser.add_mutually_exclusive_group()
    inputs.add_argument("--clips", nargs="+", help="video names in ../shared/data/videos (default: all)")
    inputs.add_argument("--dataset", type=Path, nargs="+", help="preprocessed datasets instead of --clips")
    parser.add_argument("--work", type=Path, help="where the clips are preprocessed and kept (default: a temporary "
                        "folder)")
    parser.add_argument("--budgets", type=float, nargs="+", default=[1, 2, 5, 10], help="minutes of training")
    parser.add_argument("--widths", type=int, nargs="*", default=[256, 512], help="widths of the render timings")
    parser.add_argument("--eval-frames", type=int, default=6)
    parser.add_argument("--iters", type=int, default=16, help="iterations per timing round (16: one grid refresh)")
    parser.add_argument("--warmup", type=int, default=320,
                        help="iterations (1024 rays) of the other preset's model before timing it")
    parser.add_argument("--preset", choices=sorted(MOTION), default="cpu", help="recipe of the budget runs (cpu)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default: cpu)")
    parser.add_argument("--no-plain", action="store_true", help="measure the fast variant only")
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "speed.json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--tmp", help=argparse.SUPPRESS)
    args = parser.parse_args()
    keep_freed_memory()  # as the commands do
    if args.worker:
        serve(args)
        return
    results: dict = {"threads": torch.get_num_threads(), "device": args.device,
                     "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None, "clips": {}}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    save = lambda: write_json(args.json, results)  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        datasets = prepare(args, args.work or tmp / "datasets")
        for name, dataset in datasets.items():
            print(f"== {name}", flush=True)
            clip = results["clips"][name] = {}
            variants = ("fast",) if args.no_plain else ("plain", "fast")
            workers = [Worker(variant, args, dataset, tmp / name) for variant in variants]
            try:
                measure(workers, args.widths, clip, save)
            finally:
                for w in workers:
                    w.close()
        for name, clip in results["clips"].items():
            print(table(name, clip))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
