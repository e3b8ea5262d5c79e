"""Helpers of the tests of the viewer page in a real browser (test_viewer.py, test_live.py): exports of small
fields with random weights, the page's image and the Python renderer's for the same view."""

from __future__ import annotations

import base64
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from avatarmav.avatar.config import ModelConfig, OccupancyConfig
from avatarmav.avatar.model import AvatarField, OccupancyGrid
from avatarmav.avatar.model.mlp import MLP
from avatarmav.avatar.render import render_image
from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics
from avatarmav.use.export import build_export, load_export, write_export
from avatarmav.use.poses import view_pose

SIZE = 24
MODEL = ModelConfig(motion="sum", expression_dim=4, appearance_resolution=8, motion_resolution=4,
                    occupancy_resolution=8, mlp_width=16, mlp_precision="float32")
MEAN_POSE = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, 4.0]), 1.0)


def export_random_field(out: Path, motion: str, expressions: torch.Tensor, expression_dim: int = 4,
                        motion_freqs: int | None = None, **extras) -> Path:
    """An export of a field of ``motion`` (and ``motion_freqs``) with random grids and weights (structure
    everywhere: a wrong axis shows), its occupancy grid refreshed for ``(N, E)`` expressions, seen frontally from
    4 units at SIZE px; ``extras``: build_export's drive and target."""
    torch.manual_seed(0)
    box_min, box_max = torch.tensor([-1.0, -1.1, -0.9]), torch.tensor([1.0, 1.2, 1.0])
    model = replace(MODEL, motion=motion, expression_dim=expression_dim, motion_freqs=motion_freqs)
    field = AvatarField(model, box_min, box_max)
    with torch.no_grad():
        for name, p in field.named_parameters():
            p.normal_(0.0, 1.0 if name in ("appearance", "motion.basis", "motion.mean") else 0.4)
    grid = OccupancyGrid(MODEL.occupancy_resolution, field.bbox_min, field.bbox_max)
    grid.refresh(field.appearance_density, field.motion_offsets, expressions, OccupancyConfig(),
                 torch.Generator().manual_seed(1))
    intr = Intrinsics(50.0, 50.0, SIZE / 2, SIZE / 2, SIZE, SIZE)
    write_export(out, *build_export(field, grid, intr, MEAN_POSE, samples_per_ray=32, fps=25.0, grid_bits=16,
                                    **extras))
    return out


def page_image(report: dict) -> torch.Tensor:
    """The ``(H, W, 3)`` float image a page reported, after checking it reported no error."""
    assert not report["errors"], report["errors"]
    rgba = np.frombuffer(base64.b64decode(report["rgba"]), np.uint8).reshape(report["height"], report["width"], 4)
    return torch.from_numpy(rgba[..., :3].astype(np.float32) / 255.0)


def python_image(folder: Path, yaw: float, pitch: float, theta, pose: HeadPose | None = None) -> torch.Tensor:
    """What the Python renderer draws of the export in ``folder`` (read back), float32 as the page, at ``pose``
    (default: the mean pose) turned by yaw and pitch (view_pose)."""
    avatar = load_export(folder)
    for module in avatar.field.modules():  # the page computes in float32
        if isinstance(module, MLP):
            module.precision = "float32"
    m = avatar.manifest
    if pose is None:
        pose = HeadPose(torch.tensor(m.mean_pose.rotation), torch.tensor(m.mean_pose.translation), m.mean_pose.scale)
    cam = m.camera
    intr = Intrinsics(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    return render_image(avatar.field, intr, view_pose(pose, yaw, pitch), torch.as_tensor(theta, dtype=torch.float32),
                        m.samples_per_ray, grid=avatar.grid)["rgb"]
