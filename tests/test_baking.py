"""Baked motion (model/baking.py): the offsets of one expression at the occupied cells' vertices, interpolated."""

from __future__ import annotations

import pytest
import torch

from avatarmav.avatar.model.baking import BAKE_CELLS, BakedMotion, bake_factor, needed_vertices, vertex_points
from avatarmav.avatar.model.occupancy import OccupancyGrid
from avatarmav.avatar.render import render_image
from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics

BOX_MIN, BOX_MAX = torch.tensor([-1.0, -1.5, -0.5]), torch.tensor([1.0, 0.5, 1.5])


class WarpOnly:
    """A field stub with an analytic motion ``offset_fn(points, expression)`` and no appearance."""

    bbox_min, bbox_max = BOX_MIN, BOX_MAX

    def __init__(self, offset_fn):
        self.offset_fn, self.warped = offset_fn, 0

    def warp(self, points_can, expression):
        self.warped += len(points_can)
        return self.offset_fn(points_can, expression)


def _affine(points, expression):
    """Different per axis and per output, so that swapped axes or outputs show."""
    x, y, z = points.unbind(-1)
    return torch.stack([0.1 * x + 0.02 * y, -0.05 * z + 0.3 * y, 0.07 * x - 0.2 * z], dim=-1) * expression[0]


def _points_in(occupied: torch.Tensor, count: int) -> torch.Tensor:
    """``(count, 3)`` random canonical points inside the occupied cells."""
    grid = OccupancyGrid(occupied.shape[0], BOX_MIN, BOX_MAX)
    points = BOX_MIN + torch.rand(20 * count, 3, generator=torch.Generator().manual_seed(0)) * (BOX_MAX - BOX_MIN)
    grid.occupied.copy_(occupied)
    return points[grid.query(points)][:count]


def test_the_needed_vertices_are_the_corners_of_the_occupied_cells():
    occupied = torch.zeros(5, 5, 5, dtype=torch.bool)
    occupied[1, 2, 3] = True  # (z, y, x)
    needed = needed_vertices(occupied)
    assert needed.shape == (6, 6, 6)
    assert set(map(tuple, needed.nonzero().tolist())) == {(z, y, x) for z in (1, 2) for y in (2, 3) for x in (3, 4)}


def test_vertex_points_are_in_grid_order_on_the_box_faces():
    points = vertex_points(4, BOX_MIN, BOX_MAX).view(5, 5, 5, 3)
    torch.testing.assert_close(points[0, 0, 0], BOX_MIN)
    torch.testing.assert_close(points[4, 4, 4], BOX_MAX)
    torch.testing.assert_close(points[1, 2, 3], BOX_MIN + torch.tensor([3.0, 2.0, 1.0]) / 4 * (BOX_MAX - BOX_MIN))


def test_baked_motion_is_exact_for_an_affine_motion_and_evaluates_only_the_needed_vertices():
    occupied = torch.zeros(8, 8, 8, dtype=torch.bool)
    occupied[2:6, 1:4, 3:8] = True
    field, theta = WarpOnly(_affine), torch.tensor([1.5])
    baked = BakedMotion(field, occupied, theta)
    f = bake_factor(8)  # the 8^3 cells split into 64^3
    assert f * 8 == BAKE_CELLS and baked.offsets.shape == (3, 65, 65, 65)
    assert field.warped == baked.baked_points == (4 * f + 1) * (3 * f + 1) * (5 * f + 1)
    points = _points_in(occupied, 500)
    assert len(points) == 500
    torch.testing.assert_close(baked.warp(points, theta), _affine(points, theta), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="another expression"):
        baked.warp(points, torch.tensor([0.5]))


def test_baked_motion_of_a_smooth_motion_is_within_the_trilinear_error_bound():
    amplitude, frequency = 0.1, 2.0

    def wave(points, expression):
        return amplitude * torch.sin(frequency * points + expression[0])

    occupied = torch.ones(64, 64, 64, dtype=torch.bool)
    theta = torch.tensor([0.3])
    baked = BakedMotion(WarpOnly(wave), occupied, theta)
    points = _points_in(occupied, 2000)
    error = (baked.warp(points, theta) - wave(points, theta)).abs().max()
    # Trilinear interpolation errs by at most h^2 / 8 * max |f''| per axis (here only along its own axis)
    bound = float(((BOX_MAX - BOX_MIN) / 64).max()) ** 2 / 8 * amplitude * frequency**2
    assert 0.1 * bound < error <= bound


def test_baking_needs_an_updated_grid_and_a_known_motion_path():
    field = WarpOnly(_affine)
    intr = Intrinsics(30.0, 30.0, 8.0, 8.0, 16, 16)
    pose = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, 4.0]), 1.0)
    theta = torch.tensor([1.0])
    with pytest.raises(ValueError, match="occupancy grid"):
        render_image(field, intr, pose, theta, 16, grid=OccupancyGrid(8, BOX_MIN, BOX_MAX), motion="baked")
    with pytest.raises(ValueError, match="unknown motion path"):
        render_image(field, intr, pose, theta, 16, motion="cached")
