"""Baked frames (model/baking.py): the offsets of one expression at the occupied cells' vertices, and its colour
and density at the appearance cells' vertices, interpolated."""

from __future__ import annotations

import pytest
import torch

from avatarmav.avatar.model.baking import (
    BAKE_CELLS,
    BakedAppearance,
    BakedMotion,
    bake_factor,
    needed_vertices,
    vertex_points,
)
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


class ShadeOnly:
    """A field stub with an analytic appearance: colour and density affine in the warped point and the
    expression, the colour also in the view direction (to show which direction was baked)."""

    bbox_min, bbox_max = BOX_MIN, BOX_MAX

    def __init__(self):
        self.shaded = 0

    def shade(self, points_can, offsets, dirs_can, expression, ray_index=None):
        self.shaded += len(points_can)
        dirs = dirs_can[ray_index] if ray_index is not None else dirs_can.repeat_interleave(
            len(points_can) // len(dirs_can), dim=0)
        return 0.5 + 0.2 * _affine(points_can + offsets, expression) + 0.1 * dirs, 2.0 + (points_can + offsets) @ \
            torch.tensor([0.3, -0.2, 0.1]) * expression[0]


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


def test_baked_appearance_is_exact_for_an_affine_appearance_seen_along_the_baked_direction():
    appearance = torch.zeros(8, 8, 8, dtype=torch.bool)
    appearance[1:5, 2:7, 0:3] = True
    field, theta, direction = ShadeOnly(), torch.tensor([1.5]), torch.tensor([0.0, 0.6, 0.8])
    baked = BakedAppearance(field, appearance, theta, direction)
    f = bake_factor(8)
    assert baked.values.shape == (4, 65, 65, 65)
    assert field.shaded == baked.baked_points == (4 * f + 1) * (5 * f + 1) * (3 * f + 1)
    warped = _points_in(appearance, 400)
    offsets = torch.tensor([0.2, -0.1, 0.3]).expand_as(warped)  # samples that the motion carries into the cells
    other = torch.tensor([[1.0, 0.0, 0.0]])  # every ray's own direction is replaced by the baked one
    rgb, density = baked.shade(warped - offsets, offsets, other, theta, torch.zeros(len(warped), dtype=torch.long))
    want_rgb, want_density = field.shade(warped, torch.zeros_like(warped), direction[None], theta)
    torch.testing.assert_close(rgb, want_rgb, atol=1e-5, rtol=0)
    torch.testing.assert_close(density, want_density, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="another expression"):
        baked.shade(warped, offsets, other, torch.tensor([0.5]))


class ShadeStep:
    """A field stub whose appearance steps from thin grey fog to an opaque red wall across the plane x = 0.1."""

    bbox_min, bbox_max = BOX_MIN, BOX_MAX

    def shade(self, points_can, offsets, dirs_can, expression, ray_index=None):
        wall = (points_can + offsets)[:, 0] > 0.1
        rgb = torch.where(wall[:, None], torch.tensor([0.9, 0.1, 0.1]), torch.tensor([0.5, 0.5, 0.5]))
        return rgb, torch.where(wall, 200.0, 0.1)


def test_baked_appearance_shades_the_cells_across_an_edge_exactly():
    appearance = torch.ones(8, 8, 8, dtype=torch.bool)
    field, theta = ShadeStep(), torch.tensor([1.0])
    baked = BakedAppearance(field, appearance, theta, torch.tensor([0.0, 0.0, 1.0]))
    # x = 0.1 lies in bake cell 35 of 64 along x (the box spans -1..1): only that slab is an edge
    assert baked.edges.shape == (64, 64, 64)
    assert baked.edges.any(dim=(0, 1)).nonzero().flatten().tolist() == [35]
    assert baked.edges[:, :, 35].all()
    points = BOX_MIN + torch.rand(5000, 3, generator=torch.Generator().manual_seed(1)) * (BOX_MAX - BOX_MIN)
    rgb, density = baked.shade(points, torch.zeros_like(points), torch.tensor([[0.0, 0.0, 1.0]]), theta)
    want_rgb, want_density = field.shade(points, torch.zeros_like(points), None, theta)
    # exact everywhere: in the edge slab by shading, elsewhere the stub is constant on each side
    torch.testing.assert_close(rgb, want_rgb, atol=1e-5, rtol=0)
    torch.testing.assert_close(density, want_density, rtol=1e-5, atol=1e-4)
    # without the exact edge cells, the interpolated wall would blur: the check above is not trivially met
    near = (points[:, 0] - 0.1).abs() < 0.01
    blurred = baked.lookup(baked.values, points[near])
    assert (blurred[:, 3] - want_density[near]).abs().max() > 10.0


def test_baking_needs_an_updated_grid_and_a_known_motion_path():
    field = WarpOnly(_affine)
    intr = Intrinsics(30.0, 30.0, 8.0, 8.0, 16, 16)
    pose = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, 4.0]), 1.0)
    theta = torch.tensor([1.0])
    with pytest.raises(ValueError, match="occupancy grid"):
        render_image(field, intr, pose, theta, 16, grid=OccupancyGrid(8, BOX_MIN, BOX_MAX), motion="baked")
    with pytest.raises(ValueError, match="unknown motion path"):
        render_image(field, intr, pose, theta, 16, motion="cached")
    with pytest.raises(ValueError, match="baked appearance needs an occupancy grid"):
        render_image(field, intr, pose, theta, 16, grid=OccupancyGrid(8, BOX_MIN, BOX_MAX), motion="exact",
                     appearance="baked")
    with pytest.raises(ValueError, match="unknown appearance path"):
        render_image(field, intr, pose, theta, 16, appearance="cached")
