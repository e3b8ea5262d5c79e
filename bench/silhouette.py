"""Where the silhouette's error comes from (issue 36): the ring along the head's outline, on training and on
held-out frames, by part, and what a 2D alignment of the render to the truth leaves of it.

    python bench/silhouette.py RUN [RUN ...] [--frames 8] [--band 7]

For ``--frames`` training and held-out frames of each run (evenly spread), renders the frame at the eval's width
with its own pose and expression and measures, against the dataset's frame:
- the mean absolute RGB error on the ring (a ``--band`` px band around the truth's matte edge), split into its top
  third (hair), middle third (cheeks, ears) and bottom third (chin, the neck cut), and inside the head;
- the ring's error once the render is aligned to the truth by the affine warp that best maps the render's alpha
  onto the truth's matte (OpenCV's ECC): what is left is the outline's shape and blur, what goes is a pose-like
  misregistration;
- the edge's width (pixels whose alpha is between 0.1 and 0.9, per pixel of the edge's length) of the truth's
  matte and of the render.
Prints a Markdown row per run and split.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatarmav.avatar.render import render_image  # noqa: E402
from avatarmav.core.metrics import spread  # noqa: E402
from runs import load_at_eval_width  # noqa: E402  (bench/)

HEADER = ("| run | frames | ring: top / middle / bottom | ring | ring, aligned | inside | edge width: truth / render |\n"
          "|---|---|---|---|---|---|---|")


def measure(rgb: np.ndarray, alpha: np.ndarray, truth_rgb: np.ndarray, truth_alpha: np.ndarray, band: int) -> list:
    """One frame's figures; images ``(H, W, 3)`` and mattes ``(H, W)`` float32 in [0, 1]."""
    head = truth_alpha > 0.5
    ring = cv2.morphologyEx(head.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((band, band), np.uint8)) > 0
    rows = np.nonzero(head)[0]
    third = (rows.max() - rows.min()) / 3
    v = np.arange(head.shape[0])[:, None]
    parts = [ring & (v < rows.min() + third), ring & (v >= rows.min() + third) & (v < rows.min() + 2 * third),
             ring & (v >= rows.min() + 2 * third)]
    error = np.abs(rgb - truth_rgb).mean(-1)
    warp = np.eye(2, 3, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
    try:
        _, warp = cv2.findTransformECC(truth_alpha, alpha, warp, cv2.MOTION_AFFINE, criteria, None, 5)
    except cv2.error:  # no convergence: the render as it is
        pass
    aligned = cv2.warpAffine(rgb, warp, rgb.shape[1::-1], flags=cv2.INTER_LINEAR + cv2.WARP_INVERSE_MAP,
                             borderValue=(1.0, 1.0, 1.0))
    length = ring.sum() / band
    width = [((a > 0.1) & (a < 0.9)).sum() / length for a in (truth_alpha, alpha)]
    return [*(error[p].mean() for p in parts), error[ring].mean(), np.abs(aligned - truth_rgb).mean(-1)[ring].mean(),
            error[head & ~ring].mean(), *width]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="trained run folders")
    parser.add_argument("--frames", type=int, default=8, help="training and held-out frames of each run")
    parser.add_argument("--band", type=int, default=7, help="the ring's width in pixels")
    args = parser.parse_args()
    print(HEADER)
    for run in args.runs:
        avatar, dataset, intr, images = load_at_eval_width(run)
        for split, frames in (("training", dataset.train_indices), ("held-out", dataset.eval_indices)):
            figures = []
            for i in spread(len(frames), args.frames):
                frame = frames[i]
                out = render_image(avatar.field, intr, dataset.pose(frame), dataset.expressions[frame],
                                   avatar.config.train.samples_per_ray, grid=avatar.grid)
                truth = images[frame].numpy().astype(np.float32) / 255.0
                figures.append(measure(out["rgb"].numpy(), out["alpha"].numpy(), truth[..., :3], truth[..., 3],
                                       args.band))
            f = np.mean(figures, axis=0)
            print(f"| {run} | {split} | {f[0]:.3f} / {f[1]:.3f} / {f[2]:.3f} | {f[3]:.3f} | {f[4]:.3f} | {f[5]:.3f} "
                  f"| {f[6]:.2f} / {f[7]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
