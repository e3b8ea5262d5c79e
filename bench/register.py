"""What the held-out frames' tracked poses cost (issue 36): held-out PSNR with the tracked poses, and with each
pose registered to the frame's matte by the avatar's own silhouette.

    python bench/register.py RUN [RUN ...] [--motion translation|scale] [--rounds 2] [--every 1]

The tracker fits a frame's pose to its face landmarks; the head's outline (hair, ears, chin) is not among them,
and on frames the avatar never trained on the outline lands a pixel or so off (bench/silhouette.py). For each
held-out frame (every ``--every``-th) this renders the avatar's alpha at the tracked pose, finds the 2D motion
that maps it onto the frame's matte (OpenCV's ECC: a shift, or a shift and a scale), turns it into the pose
correction that moves the image so (a shift parallel to the image plane at the head's depth, a scale about the
head's origin; camera conventions in docs/conventions.md), repeats ``--rounds`` times, and renders the colours at
the corrected pose. Only the matte is fitted, never the colours: what it gains is what better held-out poses
would. Prints a Markdown row per run.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))  # its neighbour runs.py, however this script is started

from avatarmav.avatar.render import render_image  # noqa: E402
from avatarmav.core.geometry import HeadPose, Intrinsics, project  # noqa: E402
from avatarmav.core.metrics import mse, psnr  # noqa: E402
from runs import load_at_eval_width, print_table  # noqa: E402

ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-5)
ECC_BLUR = 5  # pixels of ECC's Gaussian pre-filter: it sees the outline's neighbourhood
MAX_MOVE = 0.1  # a larger scale change or shift (of the image's width) in one round keeps the pose so far

HEADER = ("| run | held-out frames | motion | PSNR: tracked / registered | frames better | median shift, px | "
          "median scale change |\n|---|---|---|---|---|---|---|")


@dataclass(frozen=True)
class Move:
    """An image move about a centre ``c``: ``p' - c = scale * (p - c) + shift`` (pixels, x right, y down)."""

    scale: float
    shift: tuple[float, float]


def silhouette_move(alpha: np.ndarray, matte: np.ndarray, centre: tuple[float, float], motion: str) -> Move | None:
    """The move that brings a render's ``(H, W)`` alpha onto a frame's ``(H, W)`` matte (float32 in [0, 1]),
    about ``centre``; None where the ECC does not converge."""
    warp = np.eye(2, 3, dtype=np.float32)
    kind = cv2.MOTION_TRANSLATION if motion == "translation" else cv2.MOTION_AFFINE
    try:  # ECC's warp W maps the matte's pixels to the render's (render(W p) ~ matte(p)): the render moves by W^-1
        _, warp = cv2.findTransformECC(matte, alpha, warp, kind, ECC_CRITERIA, None, ECC_BLUR)
    except cv2.error:
        return None
    inverse = cv2.invertAffineTransform(warp).astype(np.float64)
    m, b = inverse[:, :2], inverse[:, 2]
    scale = math.sqrt(abs(np.linalg.det(m)))  # the affine's rotation and shear are left out
    c = np.asarray(centre)
    shift = m @ c + b - c
    return Move(scale, (float(shift[0]), float(shift[1])))


def origin_pixel(pose: HeadPose, intr: Intrinsics) -> tuple[float, float]:
    """Where the head's origin (the pose's translation) projects, pixels."""
    return tuple(project(intr, pose.translation).tolist())


def moved_pose(pose: HeadPose, intr: Intrinsics, move: Move) -> HeadPose:
    """The pose whose image is ``pose``'s moved by ``move`` about the projection of the head's origin: exact
    for the origin, and for the rest of a head small against its distance from the camera."""
    depth = float(pose.translation[2])
    shift = pose.translation.new_tensor([move.shift[0] * depth / intr.fx, move.shift[1] * depth / intr.fy, 0.0])
    return HeadPose(pose.rotation, pose.translation + shift, pose.scale * move.scale)


def register(render: Callable[[HeadPose], dict], intr: Intrinsics, pose: HeadPose, matte: np.ndarray, motion: str,
             rounds: int) -> tuple[HeadPose, float, float, dict]:
    """``pose`` registered to ``matte``; ``render(pose)`` gives render_image's ``rgb`` and ``alpha``. Returns the
    registered pose, its total shift (pixels) and scale change, and the render at ``pose`` (the first round's)."""
    start, first = pose, None
    for _ in range(rounds):
        out = render(pose)
        first = out if first is None else first
        move = silhouette_move(np.ascontiguousarray(out["alpha"].numpy(), dtype=np.float32), matte,
                               origin_pixel(pose, intr), motion)
        if move is None or max(abs(move.scale - 1), math.hypot(*move.shift) / intr.width) > MAX_MOVE:
            break
        pose = moved_pose(pose, intr, move)
    a, b = origin_pixel(start, intr), origin_pixel(pose, intr)
    return pose, math.hypot(b[0] - a[0], b[1] - a[1]), pose.scale / start.scale - 1, first


def row(run: Path, motion: str, rounds: int, every: int) -> str:
    """The Markdown row of one run: every ``every``-th held-out frame at its tracked and its registered pose."""
    avatar, dataset, intr, images = load_at_eval_width(run)
    samples = avatar.config.train.samples_per_ray
    tracked, registered, shifts, scales = [], [], [], []
    for frame in dataset.eval_indices[::every]:
        expression, truth = dataset.expressions[frame], images[frame].float() / 255.0

        def render(pose: HeadPose) -> dict:
            return render_image(avatar.field, intr, pose, expression, samples, grid=avatar.grid)

        pose, shift, scale, at_tracked = register(render, intr, dataset.pose(frame),
                                                  np.ascontiguousarray(truth[..., 3].numpy()), motion, rounds)
        tracked.append(psnr(mse(at_tracked["rgb"], truth[..., :3])))
        registered.append(psnr(mse(render(pose)["rgb"], truth[..., :3])))
        shifts.append(shift)
        scales.append(abs(scale))
    better = int(np.sum(np.array(registered) > np.array(tracked)))
    return (f"| {run} | {len(tracked)} | {motion} | {np.mean(tracked):.2f} / {np.mean(registered):.2f} | {better} | "
            f"{np.median(shifts):.2f} | {np.median(scales):.4f} |")


def positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of at least 1")
    return int(text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="trained run folders")
    parser.add_argument("--motion", choices=("translation", "scale"), default="scale",
                        help="what the registration may change: the shift, or the shift and the scale")
    parser.add_argument("--rounds", type=positive, default=2, help="renders of the alpha per frame")
    parser.add_argument("--every", type=positive, default=1, help="every n-th held-out frame")
    args = parser.parse_args()
    return print_table("bench/register.py", HEADER, args.runs, lambda run: row(run, args.motion, args.rounds, args.every))


if __name__ == "__main__":
    sys.exit(main())
