"""``avatarmav eval RUN``: score a trained run on its dataset's held-out frames (paper section 4.2).

The metrics are the paper's (MSE, PSNR, SSIM and LPIPS) and the expression fidelity of fidelity.py (eyes, mouth,
landmarks). Results go to ``RUN/eval/``:
    frames.csv       frame, mse, psnr, ssim and the fidelity measures of every held-out frame
    summary.json     their means and sequence measures, LPIPS (or why it is unavailable), resolution, render time,
                     checkpoint step
    comparison.png   ground truth | render | error map of a few held-out frames
"""

from __future__ import annotations

import csv
import time
from contextlib import nullcontext
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from ..avatar.render import CHUNK, render_image, require_render_memory, to_uint8
from ..avatar.runconfig import RunConfig
from ..avatar.runfolder import COMPARISON_FILE, EVAL_DIR, FRAMES_FILE, SUMMARY_FILE, load_run
from ..core.dataset import TrackedDataset
from ..core.errors import AvatarMavError, RunError
from ..core.fileio import atomic_path, require_writable, write_json
from ..core.metrics import SSIM_WINDOW, lpips_metric, lpips_unavailable, mse, psnr, spread, ssim
from ..core.resources import AUTO_DEVICE, resolve_device, sharing_cpu
from ..core.validation import PositiveInt, config
from .fidelity import FIELDS as FIDELITY_FIELDS
from .fidelity import fidelity_meter, summarise

ERROR_MAP_FULL_SCALE = 0.25  # mean absolute RGB error shown at full brightness


@config
class EvalConfig:
    """Settings of ``avatarmav eval``; ``None`` means "as the run was trained"."""

    resolution: PositiveInt | None = None  # image width in pixels; None: the run's final training width
    samples: PositiveInt | None = None  # samples per ray; None: the run's
    device: str = AUTO_DEVICE  # cpu, cuda, cuda:N or auto (a GPU when present)
    grid_frames: PositiveInt = 4  # rows of comparison.png
    chunk: PositiveInt = CHUNK  # rays per rendering pass
    # the expression fidelity measures: eyes, mouth and landmarks by mediapipe's face mesh on each render and
    # its ground truth (fidelity.py)
    fidelity: bool = True


# ---------------------------------------------------------------------------------------------- loading


def _eval_width(cfg: EvalConfig, config: RunConfig, dataset: TrackedDataset) -> int:
    """The evaluation image width: asked for, or the run's final training resolution."""
    native = dataset.resolution
    width = cfg.resolution or config.train.final_width(native)  # None: the default
    if width > native:
        raise RunError(f"cannot evaluate at {width} px: the dataset is {native} px")
    if min(width, dataset.intrinsics_at(width).height) < SSIM_WINDOW:
        raise AvatarMavError(f"cannot evaluate at {width} px: SSIM needs images of at least {SSIM_WINDOW} px a side")
    return width


# ---------------------------------------------------------------------------------------------- evaluation


def error_map(render: torch.Tensor, target: torch.Tensor) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB colour-mapped mean absolute error; ``ERROR_MAP_FULL_SCALE`` is full brightness."""
    error = (render - target).abs().mean(dim=-1) / ERROR_MAP_FULL_SCALE
    grey = (error.clamp(0, 1) * 255).round().byte().numpy()
    return cv2.cvtColor(cv2.applyColorMap(grey, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def write_comparison(path: Path, pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    """One row per ``(target, render)`` pair of ``(H, W, 3)`` images: ground truth | render | error map."""
    rows = []
    for target, render in pairs:
        images = [to_uint8(x) for x in (target, render)]
        rows.append(np.concatenate([*images, error_map(render, target)], axis=1))
    with atomic_path(path) as tmp:
        Image.fromarray(np.concatenate(rows, axis=0)).save(tmp, format="PNG")


FRAME_FIELDS = ("frame", "mse", "psnr", "ssim", *FIDELITY_FIELDS)


def write_frames_csv(path: Path, rows: list[dict]) -> None:
    """One row per frame; a measure a frame lacks (no face found, fidelity not measured) is left empty."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=FRAME_FIELDS, restval="")
            writer.writeheader()
            writer.writerows(rows)


def evaluate_run(run_dir: Path, cfg: EvalConfig | None = None, progress: bool = True) -> dict:
    """Render every held-out frame of a run's dataset, score it, write ``RUN/eval/``; returns the summary."""
    cfg = cfg or EvalConfig()
    run_dir = Path(run_dir)
    device = resolve_device(cfg.device)
    avatar, dataset = load_run(run_dir, device, progress)
    config, model = avatar.config, avatar.field
    width = _eval_width(cfg, config, dataset)
    frames = dataset.eval_indices
    if not frames:
        raise RunError(f"the dataset has no held-out frames (its eval_fraction is {dataset.eval_fraction})")
    samples = cfg.samples or config.train.samples_per_ray
    intr = dataset.intrinsics_at(width)
    require_render_memory(model, intr, samples, cfg.chunk)
    require_writable(run_dir / EVAL_DIR)
    targets = dataset.images_at(width)
    lpips_fn = lpips_metric(device)
    shown = {frames[i] for i in spread(len(frames), cfg.grid_frames)}

    rows, lpips_values, render_ms, pairs, fidelity = [], [], [], [], []
    # load_avatar returns the model in eval mode and render_image runs under no_grad
    with fidelity_meter() if cfg.fidelity else nullcontext() as measure:
        for frame in sharing_cpu(tqdm(frames, desc="evaluating", unit="frame", disable=not progress)):
            t0 = time.perf_counter()
            render = render_image(
                model, intr, dataset.pose(frame, device), dataset.expressions[frame].to(device), samples, cfg.chunk,
                grid=avatar.grid,
            )["rgb"].cpu()  # the copy to the CPU waits for the GPU, so the time is the whole render's
            render_ms.append((time.perf_counter() - t0) * 1000.0)
            target = targets[frame, ..., :3].float() / 255.0
            error = mse(render, target)
            rows.append({"frame": frame, "mse": error, "psnr": psnr(error), "ssim": ssim(render, target)})
            measured = None if measure is None else measure(to_uint8(render), targets[frame, ..., :3].numpy())
            if measured is not None:
                fidelity.append(measured)
                rows[-1].update({k: v for k, v in measured.as_row().items() if v is not None})
            if lpips_fn is not None:
                lpips_values.append(lpips_fn(render, target))
            if frame in shown:
                pairs.append((target, render))

    timed = render_ms[1:] if len(render_ms) > 1 else render_ms  # the first render warms up caches and kernels
    summary = {
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ssim": float(np.mean([r["ssim"] for r in rows])),
        "mse": float(np.mean([r["mse"] for r in rows])),
        "lpips": float(np.mean(lpips_values)) if lpips_fn is not None else None,
        "frames": len(rows),
        "resolution": width,
        "render_ms_per_frame": float(np.mean(timed)),
        "step": avatar.step,
        "dataset": config.dataset,
    }
    if lpips_fn is None:
        summary["lpips_unavailable"] = lpips_unavailable()
    if cfg.fidelity:
        summary.update(summarise(fidelity), reference_face_missed=len(rows) - len(fidelity))
    out = run_dir / EVAL_DIR
    write_frames_csv(out / FRAMES_FILE, rows)
    write_comparison(out / COMPARISON_FILE, pairs)
    write_json(out / SUMMARY_FILE, summary)
    return summary
