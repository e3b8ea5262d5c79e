"""A head pose registered to a frame's matte by the avatar's own silhouette: what the tracked poses cost.

The tracker fits each frame's pose to its face landmarks; the head's outline (hair, ears, chin) is not among them.
On training frames the motion grids learn each frame's outline through its coefficients; on frames the avatar
never saw it lands a fraction of a pixel off, and the hair's edge against the background is much of a held-out
frame's error (docs/training.md, "What the held-out poses cost"). :func:`register` finds the 2D move that brings
the avatar's alpha at a pose onto the frame's matte (OpenCV's ECC on the two silhouettes: a shift, or a shift and
a scale) and turns it into the pose that moves the image so (a shift parallel to the image plane at the head's
depth, a scale about the head's origin; camera conventions in docs/conventions.md). Only the matte is fitted,
never the colours, so a registered pose is one a tracker could find from the frame and the avatar alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from ..core.geometry import HeadPose, Intrinsics, project
from ..core.metrics import mse, psnr, ssim

Motion = Literal["translation", "scale"]  # what a registration may change: the shift, or the shift and the scale

ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-5)
ECC_BLUR = 5  # pixels of ECC's Gaussian pre-filter: it sees the outline's neighbourhood
MAX_MOVE = 0.1  # a larger scale change or shift (of the image's width) in one round keeps the pose so far


@dataclass(frozen=True)
class Move:
    """An image move about a centre ``c``: ``p' - c = scale * (p - c) + shift`` (pixels, x right, y down)."""

    scale: float
    shift: tuple[float, float]


@dataclass(frozen=True)
class Registration:
    """A registered pose and how far it moved the image: ``shift_px`` (of the head's origin, pixels) and
    ``scale_change`` (the pose's scale over the tracked one's, minus 1)."""

    pose: HeadPose
    shift_px: float
    scale_change: float


def silhouette_move(alpha: np.ndarray, matte: np.ndarray, centre: tuple[float, float],
                    motion: Motion = "scale") -> Move | None:
    """The move that brings a render's ``(H, W)`` alpha onto a frame's ``(H, W)`` matte (float32 in [0, 1]),
    about ``centre`` (pixels); None where the ECC does not converge."""
    warp = np.eye(2, 3, dtype=np.float32)
    kind = cv2.MOTION_TRANSLATION if motion == "translation" else cv2.MOTION_AFFINE
    try:  # ECC's warp W maps the matte's pixels to the render's (render(W p) ~ matte(p)): the render moves by W^-1
        _, warp = cv2.findTransformECC(matte, alpha, warp, kind, ECC_CRITERIA, None, ECC_BLUR)
    except cv2.error:
        return None
    inverse = cv2.invertAffineTransform(warp).astype(np.float64)
    m, b = inverse[:, :2], inverse[:, 2]
    scale = math.sqrt(abs(np.linalg.det(m)))  # the affine's rotation and shear are left out: read as a roll, worse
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


def _silhouette(image) -> np.ndarray:
    """A ``(H, W)`` tensor or array in [0, 1] as ECC takes it."""
    image = image.detach().cpu().numpy() if hasattr(image, "detach") else image
    return np.ascontiguousarray(image, dtype=np.float32)


def register(pose: HeadPose, alpha, matte, intr: Intrinsics, render_alpha: Callable[[HeadPose], object],
             rounds: int = 1, motion: Motion = "scale") -> Registration:
    """``pose`` registered to a frame's ``(H, W)`` ``matte`` in [0, 1], starting from the avatar's ``(H, W)``
    ``alpha`` rendered at ``pose`` (tensors or arrays, at ``intr``'s size). Each further round renders the alpha
    again with ``render_alpha(pose)``; one round is enough on the shared clips (a second moves under 0.01 px). A
    move ECC cannot find, or one larger than :data:`MAX_MOVE`, keeps the pose found so far."""
    start, matte = pose, _silhouette(matte)
    for round_ in range(rounds):
        if round_:
            alpha = render_alpha(pose)
        move = silhouette_move(_silhouette(alpha), matte, origin_pixel(pose, intr), motion)
        if move is None or max(abs(move.scale - 1), math.hypot(*move.shift) / intr.width) > MAX_MOVE:
            break
        pose = moved_pose(pose, intr, move)
    a, b = origin_pixel(start, intr), origin_pixel(pose, intr)
    return Registration(pose, math.hypot(b[0] - a[0], b[1] - a[1]), pose.scale / start.scale - 1)


def score_registered(render_at: Callable[[HeadPose], dict], pose: HeadPose, alpha, truth, intr: Intrinsics,
                     rounds: int = 1, motion: Motion = "scale") -> dict:
    """A frame scored at ``pose`` registered to its matte (:func:`register`, from the ``(H, W)`` ``alpha`` at
    ``pose``): ``psnr`` and ``ssim`` against ``truth`` (``(H, W, 4)`` RGBA in [0, 1], on the CPU), ``shift_px`` and
    ``scale_change``. ``render_at(pose)`` gives render_image's ``rgb`` and ``alpha``."""
    moved = register(pose, alpha, truth[..., 3], intr, lambda at: render_at(at)["alpha"], rounds, motion)
    render = render_at(moved.pose)["rgb"].cpu()
    return {"psnr": psnr(mse(render, truth[..., :3])), "ssim": ssim(render, truth[..., :3]),
            "shift_px": moved.shift_px, "scale_change": moved.scale_change}
