"""Volume rendering of a field: rays, samples in the canonical box, alpha compositing over white.

Rays are cast from the camera (docs/conventions.md), mapped into canonical head space with the frame's head
pose and clipped to the canonical box; the field is only evaluated between a ray's entry and exit.

The renderer takes any :class:`Field`, two stages it calls in turn, and an optional occupancy grid, as
nerfacc's samplers take a radiance field's functions and an estimator: the avatar (``model.AvatarField``) and
the synthetic dataset's analytic head (``synth.py``) are rendered by the same code. With a grid, both skipping
steps happen here (``model/occupancy.py``): samples in unoccupied cells are not warped, warped samples landing
in empty appearance are not shaded.

Fast paths are named options, each with its reference: ``fast=False`` evaluates every sample front to back
(:func:`render_rays`), ``fast=True`` adds early ray termination (:func:`render_rays_early_stop`) and, for a whole
frame, ``motion="baked"``: the frame's motion computed at the grid's occupied vertices and interpolated
(``model/baking.py``; ``motion="exact"`` is its reference). The field's own are its ``kernels``
(``model.Kernels``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, get_args

import numpy as np
import torch

from ..core.geometry import HeadPose, Intrinsics, camera_rays, pixel_grid, ray_box_intersect
from ..core.resources import require_memory
from .config import RENDER_CHUNK
from .model import AvatarField
from .model.baking import BakedMotion, bake_factor
from .model.field import sample_bytes
from .model.occupancy import OccupancyGrid

SEGMENT = 16  # samples per ray evaluated together by the early-stopping renderer
MIN_TRANSMITTANCE = 1e-3  # below it, after a segment, a ray is dropped (early ray termination)
# Per pixel of a full-image render: its ray (origin view, direction, near, far, hit), colour, alpha, depth
PIXEL_BYTES = 64
# Per sample of a chunk's rays: its distance and interval, their copies in occupied-first order and in a
# segment, and for that order its point, cell flag and rank
DISTANCE_BYTES = 56
MotionPath = Literal["auto", "exact", "baked"]
MOTION_PATHS: tuple[str, ...] = get_args(MotionPath)
# `auto` bakes a frame's motion when its rays have this many samples per occupied bake cell: baking warps about
# one point per such cell, and a frame's samples in occupied cells are a fraction of all its samples.
BAKE_FROM = 4


class Field(Protocol):
    """What the renderer needs of a field (``model.AvatarField`` is one): its canonical box and two stages.

    ``warp(points_can (P, 3), expression (E,)) -> (P, 3)`` canonical offsets ``dx``;
    ``shade(points_can (P, 3), offsets (P, 3), dirs_can (R, 3), expression (E,), ray_index (P,) | None) ->
    (rgb (P, 3), density (P,))`` at the warped points ``x + dx`` (without ``ray_index``: ``P / R`` samples per
    ray, in order). ``x`` and ``dx`` come apart, so that a field adds them in its own coordinates.
    """

    bbox_min: torch.Tensor
    bbox_max: torch.Tensor

    def warp(self, points_can: torch.Tensor, expression: torch.Tensor) -> torch.Tensor: ...

    def shade(self, points_can: torch.Tensor, offsets: torch.Tensor, dirs_can: torch.Tensor, expression: torch.Tensor,
              ray_index: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass
class Rays:
    """Rays in canonical space, clipped to the box: ``origins`` ``(R, 3)``, unit ``dirs`` ``(R, 3)``,
    ``near``/``far`` ``(R,)`` canonical distances, ``scale`` (canonical -> camera distance factor)."""

    origins: torch.Tensor
    dirs: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor
    scale: float

    def __getitem__(self, idx) -> "Rays":
        return Rays(self.origins[idx], self.dirs[idx], self.near[idx], self.far[idx], self.scale)

    def __len__(self) -> int:
        return self.dirs.shape[0]

    def __add__(self, other: "Rays") -> "Rays":
        """The rays of both, in order (rays of one frame: the same ``scale``)."""
        return Rays(torch.cat([self.origins, other.origins]), torch.cat([self.dirs, other.dirs]),
                    torch.cat([self.near, other.near]), torch.cat([self.far, other.far]), self.scale)


@dataclass
class RenderOutput:
    """Per-ray results: ``rgb`` ``(R, 3)`` over white, ``alpha`` ``(R,)`` opacity, ``depth`` ``(R,)``
    alpha-normalised expected camera distance (0 where nothing was hit), ``offset_norms`` ``(R,)`` sum over the
    ray's samples of ``||delta x||_2`` (the paper's regulariser, eq. 8), ``distortion`` ``(R,)`` the spread of
    the ray's weights (:func:`distortion`).

    From :func:`render_rays` only (None from the early-stopping renderer), without gradients: the ``(R, S, 3)``
    canonical ``sample_points`` and their ``(R, S)`` ``sample_transmittance`` (what an occupancy grid observes,
    ``OccupancyGrid.observe``)."""

    rgb: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor
    offset_norms: torch.Tensor
    distortion: torch.Tensor
    sample_points: torch.Tensor | None = None
    sample_transmittance: torch.Tensor | None = None


def frame_rays(
    intr: Intrinsics, pose: HeadPose, pixels_uv: torch.Tensor, bbox_min: torch.Tensor, bbox_max: torch.Tensor
) -> tuple[Rays, torch.Tensor]:
    """Rays through ``(R, 2)`` pixel positions, in canonical space and clipped to the box.

    Returns the rays and an ``(R,)`` bool mask of those that cross the box.
    """
    dirs_cam = camera_rays(intr, pixels_uv)
    origin_can, dirs_can = pose.rays_to_canonical(dirs_cam)
    origins = origin_can.expand_as(dirs_can)
    near, far, hit = ray_box_intersect(origins, dirs_can, bbox_min, bbox_max)
    return Rays(origins, dirs_can, near, far, pose.scale), hit


def sample_along_rays(
    near: torch.Tensor, far: torch.Tensor, n_samples: int, stratified: bool, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n_samples`` distances per ray in equal bins between near and far.

    Stratified sampling jitters each sample uniformly inside its bin; otherwise samples sit at bin centres.
    Returns ``t`` ``(R, S)`` and ``deltas`` ``(R, S)``, the bin widths used as integration intervals.
    """
    bins = (far - near)[:, None] / n_samples
    index = torch.arange(n_samples, device=near.device, dtype=near.dtype)
    if stratified:
        jitter = torch.rand(near.shape[0], n_samples, device=near.device, generator=generator)
    else:
        jitter = torch.full((near.shape[0], n_samples), 0.5, device=near.device)
    t = near[:, None] + (index + jitter) * bins
    return t, bins.expand_as(t)


def composite(
    rgb: torch.Tensor, density: torch.Tensor, deltas: torch.Tensor, background: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Emission-absorption compositing (NeRF's quadrature).

    alpha_i = 1 - exp(-sigma_i delta_i), T_i = exp(-sum_{j<i} sigma_j delta_j), w_i = T_i alpha_i,
    C = sum_i w_i c_i + (1 - sum_i w_i) * background.

    Args:
        rgb: ``(R, S, 3)``; density: ``(R, S)``; deltas: ``(R, S)``.
    Returns:
        ``rgb`` ``(R, 3)``, ``alpha`` ``(R,)`` = sum of weights, ``weights`` ``(R, S)``.
    """
    optical = density * deltas
    transmittance = torch.exp(-(torch.cumsum(optical, dim=-1) - optical))  # exclusive cumulative sum
    weights = transmittance * (1.0 - torch.exp(-optical))
    alpha = weights.sum(dim=-1)
    color = (weights[..., None] * rgb).sum(dim=-2) + (1.0 - alpha[..., None]) * background
    return color, alpha, weights


def distortion(weights: torch.Tensor, t: torch.Tensor, near: torch.Tensor, far: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's distortion loss of each ray (its eq. 15, in linear time): with ``s`` the distance along the
    ray normalised to [0, 1] from the box's entry to its exit and ``S`` equal bins,
    ``sum_ij w_i w_j |s_i - s_j| + 1/3 sum_i w_i^2 / S``. Small when the weight sits in a short stretch (a
    surface), large when it is spread along the ray (fog or a translucent head).

    Args:
        weights: ``(R, S)`` compositing weights; t: ``(R, S)`` ascending sample distances; near, far: ``(R,)``.
    Returns:
        ``(R,)``.
    """
    s = (t - near[:, None]) / (far - near).clamp_min(1e-9)[:, None]
    ws = weights * s
    # sum_ij w_i w_j |s_i - s_j| = 2 sum_i w_i (s_i W_{<i} - (ws)_{<i}), the samples in ascending order
    between = 2.0 * (ws * (torch.cumsum(weights, -1) - weights) - weights * (torch.cumsum(ws, -1) - ws)).sum(-1)
    return between + weights.square().sum(-1) / (3.0 * weights.shape[-1])


def _query_samples(
    field: Field, points: torch.Tensor, dirs: torch.Tensor, expression: torch.Tensor, grid: OccupancyGrid | None,
    seen_only: bool = False, kept: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The field at ``(R, S, 3)`` samples of rays with ``(R, 3)`` directions: ``rgb`` ``(R, S, 3)``,
    ``density`` ``(R, S)`` and offset lengths ``(R, S)``.

    With an active ``grid``, only the samples in its occupied cells (``seen_only``: occupied and seen by
    training rays) are warped, and only those whose warped point lands in its appearance are shaded; the others
    get zero density (and colour, offsets), which composites exactly like an empty sample. ``kept``: the
    ``(R, S)`` samples in occupied cells when the caller has looked them up already.
    """
    n_rays, n_samples = points.shape[:2]
    flat = points.reshape(-1, 3)
    if grid is None or not grid.active:
        offsets = field.warp(flat, expression)
        rgb, density = field.shade(flat, offsets, dirs, expression)
        return (rgb.view(n_rays, n_samples, 3), density.view(n_rays, n_samples),
                offsets.norm(dim=-1).view(n_rays, n_samples))
    kept = grid.query(flat, seen_only) if kept is None else kept.reshape(-1)
    warped = kept.nonzero().squeeze(-1)  # skip 1: the sampling space
    points_kept = flat[warped]
    offsets = field.warp(points_kept, expression)
    lands = grid.query_appearance(points_kept + offsets.detach()).nonzero().squeeze(-1)  # skip 2: appearance
    shaded = warped[lands]
    rgb, density = field.shade(points_kept[lands], offsets[lands], dirs, expression, ray_index=shaded // n_samples)

    def dense(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        full = values.new_zeros(n_rays * n_samples, *values.shape[1:]).index_copy(0, index, values)
        return full.view(n_rays, n_samples, *values.shape[1:])

    return dense(rgb, shaded), dense(density, shaded), dense(offsets.norm(dim=-1), warped)


def render_rays(
    field: Field,
    rays: Rays,
    expression: torch.Tensor,
    n_samples: int,
    stratified: bool = False,
    generator: torch.Generator | None = None,
    grid: OccupancyGrid | None = None,
    seen_only: bool = False,
) -> RenderOutput:
    """Render rays that cross the canonical box, for one frame's ``(E,)`` expression (differentiable): every
    sample evaluated, or with ``grid`` those the grid keeps (:func:`_query_samples`; ``seen_only``: training,
    which skips the cells no training ray has seen)."""
    t, deltas = sample_along_rays(rays.near, rays.far, n_samples, stratified, generator)
    points = rays.origins[:, None, :] + t[..., None] * rays.dirs[:, None, :]  # (R, S, 3)
    rgb_s, density, offset_lengths = _query_samples(field, points, rays.dirs, expression, grid, seen_only)
    rgb, alpha, weights = composite(rgb_s, density, deltas)
    depth = (weights * t).sum(dim=-1) * rays.scale / alpha.clamp_min(1e-6)
    before = weights.detach()
    transmittance = 1.0 - (torch.cumsum(before, dim=-1) - before)  # T_i = 1 - sum_{j<i} w_j
    return RenderOutput(rgb=rgb, alpha=alpha, depth=torch.where(alpha > 1e-6, depth, 0.0),
                        offset_norms=offset_lengths.sum(dim=-1), distortion=distortion(weights, t, rays.near, rays.far),
                        sample_points=points.detach(), sample_transmittance=transmittance)


@torch.no_grad()
def render_rays_early_stop(
    field: Field, rays: Rays, expression: torch.Tensor, n_samples: int, min_transmittance: float = MIN_TRANSMITTANCE,
    segment: int = SEGMENT, grid: OccupancyGrid | None = None,
) -> RenderOutput:
    """:func:`render_rays` (bin-centre samples, no gradients) front to back in segments of ``segment``
    samples, dropping a ray once its transmittance is below ``min_transmittance`` (early ray termination).

    With an active ``grid``, a ray's samples in occupied cells come first, in order along the ray (the others
    are skipped, and composite as nothing), so that a segment holds the next ``segment`` samples that count, and
    a ray is done once it has none left.

    The result differs from :func:`render_rays` by at most ``min_transmittance`` per channel: what a dropped
    ray would still have gathered is taken as background. ``offset_norms`` and ``distortion`` are not computed
    (zeros).
    """
    t, deltas = sample_along_rays(rays.near, rays.far, n_samples, stratified=False)
    n_rays = len(rays)
    remaining = torch.full((n_rays,), n_samples, device=t.device)  # samples left to evaluate per ray
    skipping = grid is not None and grid.active
    if skipping:
        occupied = grid.query(rays.origins[:, None, :] + t[..., None] * rays.dirs[:, None, :])
        order = torch.argsort((~occupied).to(torch.uint8), dim=1, stable=True)
        t, deltas, remaining = t.gather(1, order), deltas.gather(1, order), occupied.sum(dim=1)
    colour = t.new_zeros(n_rays, 3)
    depth = t.new_zeros(n_rays)
    transmittance = t.new_ones(n_rays)
    alive = (remaining > 0).nonzero().squeeze(-1)
    for start in range(0, n_samples, segment):
        if alive.numel() == 0:
            break
        part = slice(start, start + segment)
        ts, ds, sub = t[alive, part], deltas[alive, part], rays[alive]
        points = sub.origins[:, None, :] + ts[..., None] * sub.dirs[:, None, :]
        # occupied-first order: a ray's slots below its count of occupied samples are the occupied ones
        slots = torch.arange(start, start + ts.shape[1], device=t.device)
        kept = slots < remaining[alive, None] if skipping else None
        rgb_s, density, _ = _query_samples(field, points, sub.dirs, expression, grid, kept=kept)
        seg_rgb, seg_alpha, seg_weights = composite(rgb_s, density, ds, background=0.0)
        before = transmittance[alive]
        colour[alive] += before[:, None] * seg_rgb
        depth[alive] += before * (seg_weights * ts).sum(dim=-1)
        transmittance[alive] = before * (1.0 - seg_alpha)
        alive = alive[(transmittance[alive] > min_transmittance) & (remaining[alive] > start + segment)]
    alpha = 1.0 - transmittance
    depth = depth * rays.scale / alpha.clamp_min(1e-6)
    return RenderOutput(rgb=colour + transmittance[:, None], alpha=alpha,
                        depth=torch.where(alpha > 1e-6, depth, 0.0), offset_norms=torch.zeros_like(alpha),
                        distortion=torch.zeros_like(alpha))


@torch.no_grad()
def render_pixels(
    field: Field,
    intr: Intrinsics,
    pose: HeadPose,
    expression: torch.Tensor,
    pixels_uv: torch.Tensor,
    n_samples: int = 64,
    chunk: int = RENDER_CHUNK,
    fast: bool = True,
    grid: OccupancyGrid | None = None,
    motion: MotionPath = "auto",
) -> dict[str, torch.Tensor]:
    """Render the pixels at ``(P, 2)`` continuous positions ``pixels_uv`` in chunks of rays (bounded memory).

    ``fast``: early ray termination (:func:`render_rays_early_stop`) and empty-space skipping with ``grid``;
    without it, every sample is evaluated (:func:`render_rays`, the reference; ``grid`` and ``motion`` unused).
    ``motion`` (fast, with an active grid): ``baked`` computes the motion once at the vertices of the grid's
    occupied cells and interpolates it (:class:`~.model.baking.BakedMotion`), ``exact`` evaluates it at every
    sample, ``auto`` bakes when there are ``BAKE_FROM`` samples or more per occupied cell of the bake.
    Returns ``rgb`` ``(P, 3)``, ``alpha`` ``(P,)`` and ``depth`` ``(P,)`` on the field's device; pixels whose
    ray misses the canonical box are white with zero alpha and depth.
    """
    if motion not in MOTION_PATHS:
        raise ValueError(f"unknown motion path {motion!r}; choose one of {', '.join(MOTION_PATHS)}")
    device = field.bbox_min.device
    rays, hit = frame_rays(intr, pose, pixels_uv.to(device), field.bbox_min, field.bbox_max)
    hit_idx = hit.nonzero().squeeze(-1)
    if fast and _bakes(motion, grid, hit_idx.numel() * n_samples):
        field = BakedMotion(field, grid.occupied, expression)
    count = pixels_uv.shape[0]
    rgb = torch.ones(count, 3, device=device)
    alpha = torch.zeros(count, device=device)
    depth = torch.zeros(count, device=device)
    for start in range(0, hit_idx.numel(), chunk):
        idx = hit_idx[start : start + chunk]
        if fast:
            out = render_rays_early_stop(field, rays[idx], expression, n_samples, grid=grid)
        else:
            out = render_rays(field, rays[idx], expression, n_samples)
        rgb[idx], alpha[idx], depth[idx] = out.rgb, out.alpha, out.depth
    return {"rgb": rgb, "alpha": alpha, "depth": depth}


def _bakes(motion: MotionPath, grid: OccupancyGrid | None, samples: int) -> bool:
    """Whether a fast render of ``samples`` samples bakes its motion (see :func:`render_pixels`)."""
    if grid is None or not grid.active:
        if motion == "baked":
            raise ValueError("baked motion needs an occupancy grid that has been updated (its occupied cells)")
        return False
    if motion != "auto":
        return motion == "baked"
    return samples >= BAKE_FROM * int(grid.occupied.sum()) * bake_factor(grid.resolution) ** 3


def render_image(
    field: Field,
    intr: Intrinsics,
    pose: HeadPose,
    expression: torch.Tensor,
    n_samples: int = 64,
    chunk: int = RENDER_CHUNK,
    fast: bool = True,
    grid: OccupancyGrid | None = None,
    motion: MotionPath = "auto",
) -> dict[str, torch.Tensor]:
    """Render a full ``intr.height x intr.width`` image (:func:`render_pixels` of every pixel): ``rgb``
    ``(H, W, 3)``, ``alpha`` ``(H, W)`` and ``depth`` ``(H, W)``."""
    h, w = intr.height, intr.width
    out = render_pixels(field, intr, pose, expression, pixel_grid(h, w, field.bbox_min.device), n_samples, chunk,
                        fast, grid, motion)
    return {"rgb": out["rgb"].view(h, w, 3), "alpha": out["alpha"].view(h, w), "depth": out["depth"].view(h, w)}


def to_uint8(image: torch.Tensor) -> np.ndarray:
    """A ``(..., 3)`` float image in [0, 1] (on any device) -> a uint8 array."""
    return (image.detach().clamp(0, 1) * 255).round().byte().cpu().numpy()


def render_memory(field: AvatarField, intr: Intrinsics, n_samples: int, chunk: int = RENDER_CHUNK) -> int:
    """Bytes :func:`render_image` needs for one image: its pixels' rays and results, and a chunk's sample
    distances with a segment of samples through the field (:func:`~avatarmav.avatar.model.field.sample_bytes`)."""
    pixels = intr.width * intr.height
    rays = min(chunk, pixels)
    per_ray = n_samples * DISTANCE_BYTES + min(SEGMENT, n_samples) * sample_bytes(field.cfg)
    return pixels * PIXEL_BYTES + rays * per_ray


def require_render_memory(field: AvatarField, intr: Intrinsics, n_samples: int, chunk: int = RENDER_CHUNK) -> None:
    """Refuse a render whose :func:`render_memory` does not fit the field's device."""
    require_memory(render_memory(field, intr, n_samples, chunk),
                   f"rendering {intr.width}x{intr.height} px with {n_samples} samples per ray",
                   field.bbox_min.device, "lower --samples or --resolution")
