"""The mouth's interior on the frames an avatar trained on and on held-out ones (issue 36): is what its widest
openings lack (the teeth, the tongue) a fit it never made, or one that does not carry over to new frames?

    python bench/mouth.py RUN [RUN ...] [--frames 6] [--crops OUT.png]

For each run, the training frames whose mouths open widest (the dataset's detected landmarks' inner-lip gap over
the mouth's width, docs/evaluation.md), the same number of its most closed training frames, and the widest held-out
ones, each rendered at its tracked pose with its own coefficients at `avatarmav eval`'s width. Per group: the mean
absolute RGB error inside the inner lips' outline (the interior, 0-1 per channel) and in the mouth's focus box, and
the interior's brightness in the truth and the render (the mean of its brightest quarter of pixels: teeth are
the brightest thing in an open mouth). Prints a Markdown row per run and group; ``--crops`` writes the mouth crops
of the three widest training and held-out frames, truth beside render, for a person to look at.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))  # its neighbours, however this script is started

from avatarmav.avatar.render import render_image, to_uint8  # noqa: E402
from avatarmav.core.dataset import MOUTH_FOCUS  # noqa: E402
from avatarmav.core.datasetformat import LANDMARKS_FILE  # noqa: E402
from avatarmav.core.errors import AvatarMavError  # noqa: E402
from avatarmav.core.facemesh import LOWER_INNER_LIP, UPPER_INNER_LIP, mouth_openness  # noqa: E402
from avatarmav.core.fileio import atomic_path  # noqa: E402
from avatarmav.use.evaluate import magnified, pixel_box  # noqa: E402
from cross import detected_landmarks  # noqa: E402
from register import positive  # noqa: E402
from runs import load_at_eval_width, print_table  # noqa: E402

HEADER = ("| run | frames | openness | interior error | mouth box error | interior brightness: truth / render |\n"
          "|---|---|---|---|---|---|")
INNER_LIPS = UPPER_INNER_LIP + tuple(reversed(LOWER_INNER_LIP[1:-1]))  # the outline, corner to corner and back
BRIGHTEST = 0.25  # the share of the interior's pixels whose brightness is its brightness
CROP_ZOOM = 3  # a crop's magnification in --crops
CROPS = 3  # the widest frames of each "widest" group that --crops shows


def interior_mask(landmarks_px: np.ndarray, size: int) -> np.ndarray:
    """``(size, size)`` bool: the pixels inside the inner lips' outline of ``(478, 2+)`` landmarks in its pixels."""
    mask = np.zeros((size, size), np.uint8)
    cv2.fillPoly(mask, [np.round(landmarks_px[list(INNER_LIPS), :2]).astype(np.int32)], 1)
    return mask.astype(bool)


def brightness(rgb: np.ndarray, mask: np.ndarray) -> float:
    """The mean of the brightest quarter of ``mask``'s pixels of ``(H, W, 3)`` ``rgb`` (its grey level)."""
    grey = rgb[mask].mean(-1)
    return float(np.sort(grey)[-max(1, int(len(grey) * BRIGHTEST)):].mean()) if len(grey) else float("nan")


def groups(openness: np.ndarray, train: list[int], held_out: list[int], n: int) -> dict[str, list[int]]:
    """The frames of each row: the ``n`` widest and the ``n`` most closed training frames, the ``n`` widest
    held-out ones."""
    by_train = sorted(train, key=lambda f: openness[f])
    return {"training, widest": by_train[-n:], "training, most closed": by_train[:n],
            "held-out, widest": sorted(held_out, key=lambda f: openness[f])[-n:]}


def write_crops(path: Path, crops: list[np.ndarray]) -> None:
    """The crops one under the other on white, written atomically as a PNG."""
    width = max(c.shape[1] for c in crops)
    sheet = np.concatenate([np.pad(c, ((0, 4), (0, width - c.shape[1]), (0, 0)), constant_values=255)
                            for c in crops], 0)
    with atomic_path(path) as tmp:
        Image.fromarray(sheet).save(tmp, format="PNG")


def measure(avatar, dataset, intr, images: torch.Tensor, landmarks: np.ndarray, frame: int) -> dict:
    """One frame rendered at its tracked pose with its own coefficients: its interior's error and brightness, its
    mouth box's error, and the box's crops (truth beside render)."""
    width = images.shape[2]
    to_eval = width / dataset.resolution  # native pixels (landmarks, focus boxes) to the eval width's
    render = render_image(avatar.field, intr, dataset.pose(frame), dataset.expressions[frame],
                          avatar.config.train.samples_per_ray, grid=avatar.grid)["rgb"]
    truth_u8, render_u8 = images[frame, ..., :3].numpy(), to_uint8(render)
    truth, rgb = truth_u8 / 255.0, render.clamp(0, 1).numpy()
    error = np.abs(rgb - truth).mean(-1)
    mask = interior_mask(landmarks[frame] * to_eval, width)
    # the side-by-side's box and nearest-pixel magnification (use/evaluate.py), the crops one beside the other
    u0, v0, u1, v1 = box = pixel_box(dataset.focus_boxes[frame, MOUTH_FOCUS].numpy() * to_eval, truth.shape)
    return {"interior": error[mask].mean() if mask.any() else np.nan, "box": error[v0:v1, u0:u1].mean(),
            "truth": brightness(truth, mask), "render": brightness(rgb, mask),
            "crop": np.concatenate([magnified(image, box, CROP_ZOOM) for image in (truth_u8, render_u8)], 1)}


def rows(run: Path, n: int, crops: list[np.ndarray]) -> str:
    """The Markdown rows of one run; the widest training and held-out frames' crops appended to ``crops``."""
    avatar, dataset, intr, images = load_at_eval_width(run)
    dataset_dir = Path(avatar.config.dataset)
    if not (dataset_dir / LANDMARKS_FILE).is_file() or dataset.focus_boxes is None:
        raise AvatarMavError(f"{run}'s dataset has no landmarks or focus boxes (a synthetic one?): nothing to crop")
    landmarks = detected_landmarks(dataset_dir)
    openness = mouth_openness(landmarks)
    lines = []
    for name, frames in groups(openness, dataset.train_indices, dataset.eval_indices, n).items():
        measured = [measure(avatar, dataset, intr, images, landmarks, frame) for frame in frames]
        if "widest" in name:
            crops += [m["crop"] for m in measured[-CROPS:]]
        mean = {key: np.nanmean([m[key] for m in measured]) for key in ("interior", "box", "truth", "render")}
        lines.append(f"| {run} | {name} ({len(frames)}) | {np.mean(openness[frames]):.3f} | {mean['interior']:.3f} | "
                     f"{mean['box']:.3f} | {mean['truth']:.3f} / {mean['render']:.3f} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="trained run folders whose datasets have landmarks")
    parser.add_argument("--frames", type=positive, default=6, help="frames per group")
    parser.add_argument("--crops", type=Path, help="write the widest frames' mouth crops here (PNG)")
    args = parser.parse_args()
    crops: list[np.ndarray] = []
    code = print_table("bench/mouth.py", HEADER, args.runs, lambda run: rows(run, args.frames, crops))
    if args.crops is not None and crops:
        write_crops(args.crops, crops)
    return code


if __name__ == "__main__":
    sys.exit(main())
