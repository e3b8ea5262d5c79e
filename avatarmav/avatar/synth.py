"""A synthetic ground-truth tracked dataset: an analytic "head" whose shape and colour move with theta.

The scene lives in canonical head space (docs/conventions.md). Only the first four expression coefficients
act on it, each on its own part, so tests can check that driving moves the right parts:

- theta_0 opens the jaw: the lower head drops (shape) and the mouth darkens and grows (colour);
- theta_1 raises the eyebrows; theta_2 closes the eyes (blink); theta_3 flushes the cheeks (colour only).

The remaining coefficients are smooth noise with no effect, like the weak coefficients of a real tracker.
Frames are rendered by the project's own renderer (render.py: the analytic head is a field with no motion
stage), from a fixed camera, while the head turns and nods.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import torch
from tqdm import tqdm

from ..core.dataset import DATASET_FOLDER, TrackedDataset, clip_boxes
from ..core.fileio import check_output_folder
from ..core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics, axis_angle_to_matrix, pixel_grid, project
from ..core.resources import require_memory, require_space
from .config import ACTIVE_COEFFICIENTS, SynthConfig
from .render import render_pixels

BBOX_MIN = (-1.2, -1.3, -1.2)
BBOX_MAX = (1.2, 1.3, 1.2)


def _ellipsoid_sdf(p: torch.Tensor, centre, radii) -> torch.Tensor:
    """Approximate signed distance to an ellipsoid (scaled sphere distance), ``(..., 3) -> (...)``."""
    q = (p - torch.tensor(centre)) / torch.tensor(radii)
    return (q.norm(dim=-1) - 1.0) * min(radii)


def _blob(p: torch.Tensor, centre, radii) -> torch.Tensor:
    """Soft indicator in [0, 1] of an ellipsoidal region (used to paint features)."""
    q = (p - torch.tensor(centre)) / torch.tensor(radii)
    return torch.sigmoid((1.0 - q.square().sum(dim=-1)) * 8.0)


def scene_density_colour(points: torch.Tensor, theta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The analytic scene at canonical points for one expression.

    Args:
        points: ``(P, 3)`` canonical points; theta: ``(E,)`` with ``E >= 4``.
    Returns:
        density ``(P,)`` and colour ``(P, 3)``.
    """
    jaw, brow, blink, flush = (torch.tanh(theta[i] / 1.5) for i in range(ACTIVE_COEFFICIENTS))
    jaw_open = 0.5 * (jaw + 1.0)  # in [0, 1]
    # Shape: the jaw region (below the mouth) is displaced downwards; a backward warp of the query points.
    below = torch.sigmoid((-0.35 - points[:, 1]) * 12.0)
    warped = points.clone()
    warped[:, 1] = points[:, 1] + 0.2 * jaw_open * below
    sdf = torch.minimum(
        _ellipsoid_sdf(warped, (0.0, 0.05, 0.0), (0.72, 0.95, 0.8)),
        _ellipsoid_sdf(warped, (0.0, 0.0, 0.78), (0.1, 0.16, 0.14)),  # nose
    )
    density = 40.0 * torch.sigmoid(-sdf / 0.02)

    x, y, z = warped.unbind(-1)
    skin = torch.stack([0.85 + 0.08 * torch.sin(5 * y), 0.62 + 0.1 * torch.sin(4 * x + 2 * z), 0.5 + 0.05 * torch.cos(3 * z)], -1)
    hair = torch.tensor([0.25, 0.16, 0.1]).expand_as(skin)
    colour = torch.lerp(skin, hair, torch.sigmoid((y - 0.55 + 0.3 * z.clamp(max=0)) * 15.0)[:, None])
    dark = torch.tensor([0.08, 0.05, 0.05])
    eye_h = 0.07 * (1.0 - 0.85 * 0.5 * (blink + 1.0)) + 0.01
    for side in (-1.0, 1.0):
        colour = torch.lerp(colour, dark, _blob(warped, (side * 0.28, 0.28, 0.7), (0.11, eye_h, 0.2))[:, None])
        brow_y = 0.47 + 0.1 * brow
        colour = torch.lerp(colour, hair, _blob(warped, (side * 0.28, brow_y, 0.68), (0.16, 0.035, 0.2))[:, None])
        cheek = _blob(warped, (side * 0.42, -0.05, 0.6), (0.18, 0.15, 0.25))[:, None]
        colour = torch.lerp(colour, torch.tensor([0.9, 0.2, 0.25]), cheek * 0.5 * (flush + 1.0) * 0.8)
    mouth = _blob(warped, (0.0, -0.38, 0.68), (0.24, 0.03 + 0.12 * jaw_open, 0.25))[:, None]
    colour = torch.lerp(colour, torch.tensor([0.45, 0.08, 0.1]), mouth)
    return density, colour.clamp(0, 1)


# Canonical boxes (min corner, max corner) around the parts that move with theta: the eyes (lids) and the mouth
# with the jaw's travel; where training draws more rays (TrackedDataset.focus_boxes).
FOCUS_PARTS = (((-0.42, 0.18, 0.5), (-0.14, 0.38, 0.9)), ((0.14, 0.18, 0.5), (0.42, 0.38, 0.9)),
               ((-0.28, -0.62, 0.45), (0.28, -0.3, 0.9)))


def focus_boxes(intr: Intrinsics, rotations: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
    """``(N, 3, 4)`` pixel boxes ``u0, v0, u1, v1`` around the projections of :data:`FOCUS_PARTS` in each frame."""
    corners = torch.tensor([[[lo[0] if i & 1 else hi[0], lo[1] if i & 2 else hi[1], lo[2] if i & 4 else hi[2]]
                             for i in range(8)] for lo, hi in FOCUS_PARTS])  # (3, 8, 3)
    boxes = []
    for rot, trans in zip(rotations, translations):
        pixels = project(intr, HeadPose(rot, trans, 1.0).to_camera(corners.view(-1, 3))).view(3, 8, 2)
        boxes.append(torch.cat([pixels.min(1).values, pixels.max(1).values], -1))
    return torch.from_numpy(clip_boxes(torch.stack(boxes).numpy(), intr.width, intr.height))


def synth_motion(cfg: SynthConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Deterministic smooth motion: ``(N, E)`` expressions, ``(N, 3, 3)`` rotations, ``(N, 3)`` translations."""
    gen = torch.Generator().manual_seed(cfg.seed)
    t = torch.arange(cfg.frames, dtype=torch.float32) / cfg.fps
    freqs = 0.2 + 0.6 * torch.rand(cfg.expression_dim, generator=gen)
    phases = 2 * math.pi * torch.rand(cfg.expression_dim, generator=gen)
    amplitude = torch.full((cfg.expression_dim,), 0.3)
    amplitude[:ACTIVE_COEFFICIENTS] = 1.6
    expressions = amplitude * torch.sin(2 * math.pi * freqs * t[:, None] + phases)
    yaw = math.radians(cfg.max_yaw_degrees) * torch.sin(2 * math.pi * 0.23 * t + 0.3)
    pitch = math.radians(cfg.max_pitch_degrees) * torch.sin(2 * math.pi * 0.31 * t + 1.1)
    roll = 0.05 * torch.sin(2 * math.pi * 0.17 * t)
    head_rot = axis_angle_to_matrix(torch.stack([pitch, yaw, roll], dim=-1))  # in canonical axes
    rotations = torch.tensor(FRONTAL_ROTATION) @ head_rot
    translations = torch.stack(
        [0.05 * torch.sin(2 * math.pi * 0.13 * t), 0.03 * torch.sin(2 * math.pi * 0.19 * t),
         torch.full_like(t, cfg.camera_distance)], dim=-1,
    )
    return expressions, rotations, translations


RENDER_CHUNK = 4096  # rays per pass of the ground-truth renderer
SCENE_BYTES_PER_SAMPLE = 400  # points, density, colour and the blobs' temporaries: twice the 200 measured


class AnalyticHead:
    """The analytic scene as a field for the renderer (``render.Field``): its motion is in its shading (the
    jaw is a backward warp inside :func:`scene_density_colour`), so its ``warp`` stage moves nothing."""

    bbox_min, bbox_max = torch.tensor(BBOX_MIN), torch.tensor(BBOX_MAX)

    def warp(self, points_can: torch.Tensor, expression: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(points_can)

    def shade(self, points_can: torch.Tensor, offsets: torch.Tensor, dirs_can: torch.Tensor, expression: torch.Tensor,
              ray_index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        density, colour = scene_density_colour(points_can + offsets, expression)
        return colour, density


@torch.no_grad()
def render_scene(intr: Intrinsics, pose: HeadPose, theta: torch.Tensor, samples: int) -> torch.Tensor:
    """Ground-truth ``(H, W, 4)`` uint8 RGBA frame of the analytic scene, composited over white (every sample
    evaluated, in chunks of :data:`RENDER_CHUNK` rays: the memory does not grow with the image)."""
    out = render_pixels(AnalyticHead(), intr, pose, theta, pixel_grid(intr.height, intr.width), samples,
                        chunk=RENDER_CHUNK, fast=False)
    rgba = torch.cat([out["rgb"], out["alpha"][:, None]], dim=-1)
    return (rgba.view(intr.height, intr.width, 4) * 255).round().byte()


def synthetic_memory(cfg: SynthConfig) -> int:
    """Bytes :func:`make_synthetic_dataset` needs: the frames, one frame's rays and a chunk's samples."""
    pixels = cfg.size * cfg.size
    return 4 * pixels * cfg.frames + 80 * pixels + RENDER_CHUNK * cfg.samples * SCENE_BYTES_PER_SAMPLE


def _require_memory(cfg: SynthConfig) -> None:
    require_memory(synthetic_memory(cfg), f"a synthetic dataset of {cfg.frames} frames at {cfg.size} px",
                   torch.device("cpu"), "lower --frames or --size")


def make_synthetic_dataset(cfg: SynthConfig, progress: bool = True) -> TrackedDataset:
    _require_memory(cfg)
    focal = 0.5 * cfg.size / math.tan(math.radians(cfg.fov_degrees) / 2)
    intr = Intrinsics(focal, focal, cfg.size / 2, cfg.size / 2, cfg.size, cfg.size)
    expressions, rotations, translations = synth_motion(cfg)
    images = torch.stack(
        [
            render_scene(intr, HeadPose(rotations[i], translations[i], 1.0), expressions[i], cfg.samples)
            for i in tqdm(range(cfg.frames), desc="rendering synthetic frames", unit="frame", disable=not progress)
        ]
    )
    return TrackedDataset(
        intrinsics=intr,
        images=images,
        rotations=rotations,
        translations=translations,
        scales=torch.ones(cfg.frames),
        expressions=expressions,
        bbox_min=torch.tensor(BBOX_MIN),
        bbox_max=torch.tensor(BBOX_MAX),
        eval_fraction=cfg.eval_fraction,
        fps=cfg.fps,
        extra={"source": {"kind": "synthetic", "config": asdict(cfg)}},
        focus_boxes=focus_boxes(intr, rotations, translations),
    )


def write_synthetic_dataset(cfg: SynthConfig, out: Path, overwrite: bool = False, progress: bool = True) -> None:
    check_output_folder(out, DATASET_FOLDER, overwrite)
    _require_memory(cfg)
    # PNGs of a smooth synthetic head: about a byte per pixel; 4 is an upper bound
    require_space(Path(out).parent, 4 * cfg.size * cfg.size * cfg.frames, f"a synthetic dataset of {cfg.frames} frames")
    make_synthetic_dataset(cfg, progress).save(out, overwrite=overwrite)
