"""``avatarmav eval RUN``: score a trained run on its dataset's held-out frames (paper section 4.2).

The metrics are the paper's (MSE, PSNR, SSIM and LPIPS) and the expression fidelity of fidelity.py (eyes, mouth,
landmarks). Results go to ``RUN/eval/``:
    frames.csv       frame, mse, psnr, ssim and the fidelity measures of every held-out frame
    summary.json     their means and sequence measures, LPIPS (or why it is unavailable), resolution, render time,
                     checkpoint step, and the PSNR of some frames at poses registered to their mattes by the
                     avatar's silhouette (register.py) beside their tracked poses' (evalfiles.EvalSummary, the
                     schema its readers check it by too)
    comparison.png   ground truth | render | error map of a few held-out frames
    side_by_side.png the held-out frame of median PSNR at the dataset's full size, ground truth | render (at
                     its pose registered to its matte), and below them the eyes, the mouth and the top of the
                     hair of both, magnified pixel for pixel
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

from ..avatar.config import RunConfig
from ..avatar.render import render_image, require_render_memory, to_uint8
from ..avatar.runfolder import (
    COMPARISON_FILE,
    EVAL_DIR,
    FRAMES_FILE,
    SIDE_BY_SIDE_FILE,
    SUMMARY_FILE,
    TrainedAvatar,
    load_run,
)
from ..core.dataset import MOUTH_FOCUS, TrackedDataset, clip_boxes
from ..core.errors import AvatarMavError, RunError
from ..core.geometry import HeadPose
from ..core.fileio import atomic_path, require_writable, write_json
from ..core.metrics import SSIM_WINDOW, lpips_metric, lpips_unavailable, mse, psnr, spread, ssim
from ..core.resources import resolve_device, sharing_cpu
from ..core.validation import conforming
from .config import EvalConfig
from .evalfiles import FRAME_FIELDS, EvalSummary
from .fidelity import fidelity_meter, summarise
from .heldout import within_training
from .register import register, score_registered

ERROR_MAP_FULL_SCALE = 0.25  # mean absolute RGB error shown at full brightness
MAX_ZOOM = 4  # the side-by-side's crops are magnified to the image's width, at most this many times
# The side-by-side's hair crop, as shares of the head's width: the crown's width and height, and how far above
# the matte's top it starts (so that the outline against the background is in it).
HAIR_WIDTH, HAIR_HEIGHT, HAIR_ABOVE = 0.5, 0.25, 0.05
SEPARATOR = 128  # grey of the lines between the side-by-side's rows (the images are over white)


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


def hair_box(alpha: np.ndarray) -> tuple[int, int, int, int] | None:
    """The top of the head in a ``(H, W)`` matte in [0, 1]: a box ``u0, v0, u1, v1`` (pixels) around the crown's
    outline and the hair within it; None for an empty matte."""
    rows, cols = np.nonzero(alpha > 0.5)
    if not len(rows):
        return None
    top, head = rows.min(), cols.max() - cols.min() + 1
    centre = cols[rows < top + HAIR_HEIGHT * head].mean()  # the crown's middle, not the shoulders'
    u0, v0 = centre - HAIR_WIDTH * head / 2, top - HAIR_ABOVE * head
    return pixel_box((u0, v0, u0 + HAIR_WIDTH * head, v0 + HAIR_HEIGHT * head), alpha.shape)


def pixel_box(box, shape: tuple[int, ...]) -> tuple[int, int, int, int] | None:
    """A float box ``u0, v0, u1, v1`` clipped to an image of ``shape`` ``(H, W, ...)`` and rounded outwards; None
    when less than 2 px remain on a side."""
    clipped = clip_boxes(np.floor(box[:2]).tolist() + np.ceil(box[2:]).tolist(), shape[1], shape[0])
    u0, v0, u1, v1 = (int(x) for x in clipped)
    return (u0, v0, u1, v1) if u1 - u0 >= 2 and v1 - v0 >= 2 else None


def detail_boxes(alpha: np.ndarray, focus: np.ndarray | None) -> dict[str, tuple[int, int, int, int]]:
    """The side-by-side's crops of one frame: ``eyes`` (both eyes' focus boxes, glasses' rims with them), ``mouth``
    and ``hair`` (:func:`hair_box`), as pixel boxes ``u0, v0, u1, v1``. ``alpha``: ``(H, W)`` matte in [0, 1];
    ``focus``: ``(3, 4)`` the frame's :attr:`TrackedDataset.focus_boxes` (right eye, left eye, mouth) or None. A
    part the frame lacks is left out."""
    boxes = {}
    if focus is not None:
        eyes = focus[:MOUTH_FOCUS]
        eyes = (eyes[:, 0].min(), eyes[:, 1].min(), eyes[:, 2].max(), eyes[:, 3].max())
        boxes.update(eyes=pixel_box(eyes, alpha.shape), mouth=pixel_box(focus[MOUTH_FOCUS], alpha.shape))
    boxes["hair"] = hair_box(alpha)
    return {name: box for name, box in boxes.items() if box is not None}


def magnified(image: np.ndarray, box: tuple[int, int, int, int], zoom: int) -> np.ndarray:
    """The ``(H, W, C)`` image's pixel box ``u0, v0, u1, v1`` magnified ``zoom`` times, nearest pixel (a pixel stays
    a pixel)."""
    u0, v0, u1, v1 = box
    return image[v0:v1, u0:u1].repeat(zoom, axis=0).repeat(zoom, axis=1)


def write_side_by_side(path: Path, target: np.ndarray, render: np.ndarray,
                       boxes: dict[str, tuple[int, int, int, int]]) -> dict[str, int]:
    """``(H, W, 3)`` uint8 ground truth | render at full size, then one row per box: both crops magnified
    (nearest pixel, so that a pixel stays a pixel) to at most the image's width, rows apart by grey lines.
    Returns each crop's magnification."""
    height, width = target.shape[:2]
    line = np.full((2, 2 * width, 3), SEPARATOR, np.uint8)
    rows, zooms = [np.concatenate([target, render], axis=1)], {}
    for name, box in boxes.items():
        zooms[name] = zoom = int(np.clip(width // (box[2] - box[0]), 1, MAX_ZOOM))
        crops = [magnified(image, box, zoom) for image in (target, render)]
        row = np.full((crops[0].shape[0], 2 * width, 3), 255, np.uint8)
        for half, crop in enumerate(crops):  # each crop in the middle of its image's half
            start = half * width + (width - crop.shape[1]) // 2
            row[:, start:start + crop.shape[1]] = crop
        rows += [line, row]
    with atomic_path(path) as tmp:
        Image.fromarray(np.concatenate(rows, axis=0)).save(tmp, format="PNG")
    return zooms


def write_frames_csv(path: Path, rows: list[dict]) -> None:
    """One row per frame; a measure a frame lacks (no face found, fidelity not measured) is left empty."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=FRAME_FIELDS, restval="")
            writer.writeheader()
            writer.writerows(rows)


def _side_by_side(avatar: TrainedAvatar, dataset: TrackedDataset, rows: list[dict], samples: int, chunk: int,
                  device: torch.device, path: Path, registered: bool) -> dict:
    """Write :func:`write_side_by_side` of the held-out frame of median PSNR, rendered at the dataset's native
    size, at its pose registered to its matte when ``registered`` (so that the crops compare the detail, not the
    tracker's fraction of a pixel); returns what the report says of it: ``frame``, its ``psnr`` (at the eval's
    width and its tracked pose), ``resolution``, ``zoom`` per crop and, registered, ``registered_shift_px``."""
    typical = sorted(rows, key=lambda row: row["psnr"])[len(rows) // 2]
    frame = typical["frame"]
    expression, pose, truth = dataset.expressions[frame].to(device), dataset.pose(frame, device), dataset.images[frame]

    def render_at(at: HeadPose) -> dict[str, torch.Tensor]:
        return render_image(avatar.field, dataset.intrinsics, at, expression, samples, chunk, grid=avatar.grid)

    moved = None
    if registered:
        moved = register(pose, render_at(pose)["alpha"], truth[..., 3].numpy() / 255.0, dataset.intrinsics,
                         lambda at: render_at(at)["alpha"])
        pose = moved.pose
    render = render_at(pose)["rgb"].cpu()
    truth = truth.numpy()
    focus = None if dataset.focus_boxes is None else dataset.focus_boxes[frame].numpy()
    zooms = write_side_by_side(path, truth[..., :3], to_uint8(render), detail_boxes(truth[..., 3] / 255.0, focus))
    shown = {"frame": frame, "psnr": typical["psnr"], "resolution": dataset.resolution, "zoom": zooms}
    return shown if moved is None else {**shown, "registered_shift_px": moved.shift_px}


def _registered_summary(frames: list[dict]) -> dict:
    """``summary.json``'s ``registered`` (evalfiles.Registered) of frames scored by register.score_registered,
    each with its ``tracked_psnr``."""
    return {"frames": len(frames), "tracked_psnr": float(np.mean([f["tracked_psnr"] for f in frames])),
            "psnr": float(np.mean([f["psnr"] for f in frames])), "ssim": float(np.mean([f["ssim"] for f in frames])),
            "median_shift_px": float(np.median([f["shift_px"] for f in frames])),
            "median_scale_change": float(np.median([abs(f["scale_change"]) for f in frames]))}


def evaluate_run(run_dir: Path, cfg: EvalConfig | None = None, progress: bool = True) -> dict:
    """Render every held-out frame of a run's dataset, score it, write ``RUN/eval/``; returns the summary."""
    cfg = cfg or EvalConfig()
    run_dir = Path(run_dir)
    device = resolve_device(cfg.device)
    avatar, dataset = load_run(run_dir, device, progress)
    config, model = avatar.config, avatar.field
    width = _eval_width(cfg, config, dataset)
    held_out = dataset.eval_indices
    if not held_out:
        raise RunError(f"the dataset has no held-out frames (its eval_fraction is {dataset.eval_fraction})")
    frames = held_out if cfg.max_frames is None else [held_out[i] for i in spread(len(held_out), cfg.max_frames)]
    samples = cfg.samples or config.train.samples_per_ray
    intr = dataset.intrinsics_at(width)
    require_render_memory(model, dataset.intrinsics, samples, cfg.chunk)  # the side-by-side's full size
    require_writable(run_dir / EVAL_DIR)
    targets = dataset.images_at(width)
    lpips_fn = lpips_metric(device)
    shown = {frames[i] for i in spread(len(frames), cfg.grid_frames)}

    registering = {frames[i] for i in spread(len(frames), cfg.registered_frames)}

    rows, lpips_values, render_ms, pairs, fidelity, registered = [], [], [], [], [], []
    # load_avatar returns the model in eval mode and render_image runs under no_grad
    with fidelity_meter() if cfg.fidelity else nullcontext() as measure:
        for frame in sharing_cpu(tqdm(frames, desc="evaluating", unit="frame", disable=not progress)):
            t0 = time.perf_counter()
            pose, expression = dataset.pose(frame, device), dataset.expressions[frame].to(device)

            def render_at(at: HeadPose) -> dict[str, torch.Tensor]:
                return render_image(model, intr, at, expression, samples, cfg.chunk, grid=avatar.grid)

            out = render_at(pose)
            render = out["rgb"].cpu()  # the copy to the CPU waits for the GPU, so the time is the whole render's
            render_ms.append((time.perf_counter() - t0) * 1000.0)
            target = targets[frame, ..., :3].float() / 255.0
            error = mse(render, target)
            rows.append({"frame": frame, "mse": error, "psnr": psnr(error), "ssim": ssim(render, target)})
            if frame in registering:
                registered.append({"tracked_psnr": rows[-1]["psnr"], **score_registered(
                    render_at, pose, out["alpha"], targets[frame].float() / 255.0, intr)})
            measured = None if measure is None else measure(to_uint8(render), targets[frame, ..., :3].numpy())
            if measured is not None:
                fidelity.append(measured)
                rows[-1].update({k: v for k, v in measured.as_row().items() if v is not None})
            if lpips_fn is not None:
                lpips_values.append(lpips_fn(render, target))
            if frame in shown:
                pairs.append((target, render))

    side_by_side = _side_by_side(avatar, dataset, rows, samples, cfg.chunk, device,
                                 run_dir / EVAL_DIR / SIDE_BY_SIDE_FILE, cfg.registered_frames > 0)
    timed = render_ms[1:] if len(render_ms) > 1 else render_ms  # the first render warms up caches and kernels
    summary = {
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ssim": float(np.mean([r["ssim"] for r in rows])),
        "mse": float(np.mean([r["mse"] for r in rows])),
        "lpips": float(np.mean(lpips_values)) if lpips_fn is not None else None,
        "frames": len(rows),
        "held_out_frames": len(held_out),
        "resolution": width,
        "render_ms_per_frame": float(np.mean(timed)),
        "step": avatar.step,
        "dataset": config.dataset,
        "side_by_side": side_by_side,
        "within_training": within_training(dataset, [r["frame"] for r in rows], [r["psnr"] for r in rows]),
    }
    if registered:
        summary["registered"] = _registered_summary(registered)
    if lpips_fn is None:
        summary["lpips_unavailable"] = lpips_unavailable()
    if cfg.fidelity:
        summary.update(summarise(fidelity), reference_face_missed=len(rows) - len(fidelity))
    out = run_dir / EVAL_DIR
    write_frames_csv(out / FRAMES_FILE, rows)
    write_comparison(out / COMPARISON_FILE, pairs)
    write_json(out / SUMMARY_FILE, conforming(EvalSummary, summary))
    return summary
