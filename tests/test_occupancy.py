"""Empty-space skipping and early ray termination: the grid, its correctness under motion, exact renders."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from avatarmav.avatar.config import ModelConfig, OccupancyConfig, RunConfig, SynthConfig, TrainConfig
from avatarmav.avatar.model import AvatarField
from avatarmav.avatar.model.baking import vertex_points
from avatarmav.avatar.model.occupancy import OccupancyGrid, _grow, cell_points
from avatarmav.avatar.render import _query_samples, frame_rays, render_image, render_rays, render_rays_early_stop
from avatarmav.avatar.synth import write_synthetic_dataset
from avatarmav.avatar.train import Trainer
from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics, pixel_grid
from avatarmav.core.metrics import mse, psnr

BOX_MIN, BOX_MAX = torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0])


def test_query_finds_the_cell_of_a_point():
    grid = OccupancyGrid(4, BOX_MIN, BOX_MAX)
    grid.occupied.zero_()
    grid.occupied[2, 1, 3] = True  # (z, y, x): the cell x in [0.5, 1], y in [-0.5, 0], z in [0, 0.5]
    points = torch.tensor([[0.7, -0.2, 0.3], [0.7, -0.2, -0.3], [0.2, -0.2, 0.3], [1.2, -0.2, 0.3],
                           [0.999, -0.001, 0.001]])
    assert grid.query(points).tolist() == [True, False, False, False, True]
    assert grid.query(points.view(5, 1, 3)).shape == (5, 1)


def test_cell_points_are_the_centres_in_grid_order():
    points = cell_points(4, BOX_MIN, BOX_MAX)
    grid = OccupancyGrid(4, BOX_MIN, BOX_MAX)
    grid.occupied.zero_()
    grid.occupied.view(-1)[37] = True
    assert grid.query(points).nonzero().squeeze(-1).tolist() == [37]
    jittered = cell_points(4, BOX_MIN, BOX_MAX, jitter=torch.Generator().manual_seed(0))
    assert ((jittered - points).abs() <= 0.25).all() and not torch.allclose(jittered, points)
    some = torch.tensor([37, 0, 63])  # only these cells (a refresh measures a subset)
    assert torch.equal(cell_points(4, BOX_MIN, BOX_MAX, cells=some), points[some])
    jittered = cell_points(4, BOX_MIN, BOX_MAX, jitter=torch.Generator().manual_seed(0), cells=some)
    assert jittered.shape == (3, 3) and ((jittered - points[some]).abs() <= 0.25).all()


@pytest.mark.parametrize("dtype", [torch.bool, torch.float32])
def test_growing_is_the_maximum_over_the_26_neighbours(dtype):
    values = torch.rand(7, 6, 5, generator=torch.Generator().manual_seed(0))
    values = values > 0.9 if dtype == torch.bool else values
    reference = torch.nn.functional.max_pool3d(values.float()[None, None], 3, stride=1, padding=1)[0, 0]
    assert torch.equal(_grow(values), reference.to(dtype))


@pytest.mark.parametrize("offset,reach", [(0.0, 1), (0.1, 2), (0.25, 3)])
def test_update_reaches_as_far_as_the_offsets(offset, reach):
    grid = OccupancyGrid(16, BOX_MIN, BOX_MAX)  # cells of 0.125
    density = torch.zeros(16, 16, 16)
    density[8, 8, 8] = 100.0
    assert not grid.active
    grid.update(density.view(-1), torch.full((16, 16, 16), offset), OccupancyConfig())
    assert grid.active
    occupied = grid.occupied.nonzero()
    assert (occupied - 8).abs().max() == reach  # ceil(offset / cell) + 1 cells around the dense cell
    assert occupied.shape[0] == (2 * reach + 1) ** 3


def test_the_reach_is_per_cell():
    grid = OccupancyGrid(16, BOX_MIN, BOX_MAX)
    density = torch.zeros(16, 16, 16)
    density[8, 8, 8] = 100.0
    offset = torch.zeros(16, 16, 16)
    offset[8, 8, 12] = 0.45  # a point 4 cells along +x moves into the dense cell: 4 cells of reach there
    grid.update(density.view(-1), offset, OccupancyConfig())
    assert grid.occupied[8, 8, 12] and not grid.occupied[8, 8, 4]  # the mirror cell does not move
    assert grid.occupied.sum() == 27 + 1  # the grown dense cell, and the moving one


def test_update_keeps_a_decaying_maximum():
    grid, cfg = OccupancyGrid(4, BOX_MIN, BOX_MAX), OccupancyConfig(decay=0.5)
    first = torch.zeros(64)
    first[5] = 8.0
    still = torch.zeros(4, 4, 4)
    grid.update(first, still, cfg)
    grid.update(torch.zeros(64), still, cfg)
    assert grid.density.view(-1)[5] == 4.0 and grid.occupied.view(-1)[5]


def _shifting_field(shift: float) -> AvatarField:
    """A field whose appearance is a dense ball (radius 0.3 at the origin) and whose motion (the ``direct``
    variant) moves every point by ``-shift * theta_0`` along x: the ball appears at ``x = shift * theta_0``."""
    cfg = ModelConfig(motion="direct", expression_dim=2, appearance_resolution=16, motion_resolution=4,
                      occupancy_resolution=32)
    field = AvatarField(cfg, BOX_MIN, BOX_MAX)
    with torch.no_grad():
        n = field.appearance.shape[-1]
        axis = torch.linspace(-1, 1, n)
        z, y, x = torch.meshgrid(axis, axis, axis, indexing="ij")
        inside = (x**2 + y**2 + z**2) < 0.3**2
        field.appearance.zero_()
        field.f_a.layers[-1].weight.zero_()
        field.f_a.layers[-1].bias.fill_(-20.0)  # empty everywhere, except where the grid is dense:
        field.appearance[0][inside] = 1.0
        first = field.f_a.layers[0]
        first.weight.zero_()
        first.weight[0, 0] = 1.0  # hidden unit 0 = the first grid channel (raw, the PE's identity part)
        field.f_a.layers[-1].weight[3, 0] = 60.0
        field.motion.basis.zero_()
        field.motion.basis[0, 0] = -shift  # x offset per unit of theta_0
    return field


def _refreshed(field: AvatarField, thetas: torch.Tensor, cfg: OccupancyConfig = OccupancyConfig(),
               generator: torch.Generator | None = None, grid: OccupancyGrid | None = None) -> OccupancyGrid:
    """``grid`` (default: a new one, the field's resolution) refreshed once from the field's two functions."""
    grid = grid or OccupancyGrid(field.cfg.occupancy_resolution, field.bbox_min, field.bbox_max)
    grid.refresh(field.appearance_density, field.motion_offsets, thetas, cfg,
                 generator or torch.Generator().manual_seed(0))
    return grid


def _density(field: AvatarField, points: torch.Tensor, dirs: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """``(P,)`` density of the field at ``(P, 3)`` sample points, each its own ray, motion applied."""
    return field.shade(points, field.warp(points, theta), dirs, theta, ray_index=torch.arange(len(points)))[1]


def test_the_grid_holds_every_dense_point_of_every_training_expression():
    field = _shifting_field(shift=0.15)  # a mouth-sized motion: the ball's radius is 0.3, a cell 0.0625
    thetas = torch.tensor([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.3]])
    grid = _refreshed(field, thetas)
    assert grid.offset.max() == pytest.approx(0.15, rel=0.05)
    assert 0.05 < grid.occupied_fraction() < 0.6  # something is skipped, nothing dense is
    points = torch.rand(20000, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.ones(20000, 3), dim=-1)
    for theta in thetas:
        dense = _density(field, points, dirs, theta) > 0.05
        assert dense.sum() > 100
        assert grid.query(points[dense]).all()


def test_later_updates_measure_the_cells_that_could_change_and_the_rest_in_turn():
    cfg = OccupancyConfig(full_updates=2, explore_every=4)
    grid, full = OccupancyGrid(8, BOX_MIN, BOX_MAX), OccupancyGrid(8, BOX_MIN, BOX_MAX)
    threshold = -math.log(1.0 - cfg.min_opacity) / float(grid.cell_size.min())
    density = torch.zeros(8, 8, 8)
    density[3:6, 3:6, 3:6] = 100.0 * threshold  # a dense block: its centre stays dense, with its neighbours
    density[1, 1, 1] = 1.1 * threshold  # would fall below the threshold before its turn
    centre, marginal = 4 * 64 + 4 * 8 + 4, 1 * 64 + 1 * 8 + 1
    for _ in range(2):
        assert grid.cells_to_measure(cfg).all()
        grid.update(density.view(-1), torch.zeros(8, 8, 8), cfg)
    full.load_state_dict(grid.state_dict())
    seen, turns = torch.zeros(8**3, dtype=torch.bool), 0
    for _ in range(3 * cfg.explore_every):
        measured = grid.cells_to_measure(cfg)
        assert measured[grid.appearance.view(-1)].sum() == grid.appearance.sum() - int(not measured[centre])
        assert measured[marginal] and measured[~grid.appearance.view(-1)].float().mean() < 0.3  # in turn
        seen |= measured
        turns += int(measured[centre])
        grid.update(density.view(-1) * measured, torch.zeros(8, 8, 8), cfg)
        full.update(density.view(-1), torch.zeros(8, 8, 8), cfg)
        assert torch.equal(grid.appearance, full.appearance)
    assert seen.all() and turns == 3  # the centre only in its turn; every other appearance cell every time


def test_a_partial_refresh_finds_density_that_appears_outside_the_grid():
    field = _shifting_field(shift=0.0)
    cfg = OccupancyConfig(full_updates=1, explore_every=3)
    theta, generator = torch.tensor([[0.0, 0.0]]), torch.Generator().manual_seed(0)
    grid = _refreshed(field, theta, cfg, generator)
    measured = []

    def density_fn(points, *args):  # the field's function, counting the points measured
        measured.append(len(points))
        return field.appearance_density(points, *args)

    with torch.no_grad():
        field.appearance[0] = field.appearance[0].roll(5, dims=-1)  # the ball moves 0.6 along x
    points = torch.rand(20000, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    dense = _density(field, points, torch.ones(20000, 3) / 3**0.5, theta[0]) > 0.05
    assert not grid.query(points[dense]).all()
    for _ in range(cfg.explore_every):
        grid.refresh(density_fn, field.motion_offsets, theta, cfg, generator)
    assert grid.query(points[dense]).all()
    assert sum(measured) < 0.6 * cfg.explore_every * grid.resolution**3


def test_samples_warped_into_empty_appearance_are_not_shaded_and_the_rest_are_exact():
    """The renderer's two skips: samples in unoccupied cells are neither warped nor shaded, warped samples in
    empty appearance are not shaded; the rest are what the field gives every sample."""
    field = _shifting_field(shift=0.15)
    theta = torch.tensor([1.0, 0.0])
    grid = _refreshed(field, theta[None])
    points = torch.rand(500, 10, 3, generator=torch.Generator().manual_seed(2)) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.ones(500, 3), dim=-1)
    full = field(points, dirs, theta)
    calls = []

    class Counted:  # the field's two stages, counting the samples each is given
        bbox_min, bbox_max = field.bbox_min, field.bbox_max

        def warp(self, points_can, expression):
            calls.append(("warp", len(points_can)))
            return field.warp(points_can, expression)

        def shade(self, points_can, *args, **kwargs):
            calls.append(("shade", len(points_can)))
            return field.shade(points_can, *args, **kwargs)

    rgb, density, offset_lengths = _query_samples(Counted(), points, dirs, theta, grid)
    flat = points.reshape(-1, 3)
    occupied = grid.query(flat)
    shaded = occupied & grid.query_appearance(flat + full.offsets)
    assert calls == [("warp", int(occupied.sum())), ("shade", int(shaded.sum()))]
    assert 0.01 < shaded.float().mean() < 0.2 and occupied.float().mean() < 0.6  # the ball and cells around it
    torch.testing.assert_close(density.reshape(-1)[shaded], full.density[shaded])
    torch.testing.assert_close(rgb.reshape(-1, 3)[shaded], full.rgb[shaded])
    torch.testing.assert_close(offset_lengths.reshape(-1)[occupied], full.offsets.norm(dim=-1)[occupied])
    assert (density.reshape(-1)[~shaded] == 0).all() and full.density[~shaded].max() < 0.05


def _frontal_rays(from_behind: bool = False):
    """The rays of a 32 px frontal view of the box (4 units away) that cross it, or of a view of its back."""
    intr = Intrinsics(60.0, 60.0, 16.0, 16.0, 32, 32)
    rotation = torch.tensor(FRONTAL_ROTATION)
    if from_behind:  # the head turned half round its vertical axis
        rotation = rotation @ torch.diag(torch.tensor([-1.0, 1.0, -1.0]))
    pose = HeadPose(rotation, torch.tensor([0.0, 0.0, 4.0]), 1.0)
    rays, hit = frame_rays(intr, pose, pixel_grid(32, 32), BOX_MIN, BOX_MAX)
    return rays[hit.nonzero().squeeze(-1)]


def test_training_skips_the_cells_no_training_ray_sees_until_a_ray_sees_them():
    torch.manual_seed(0)  # the field's untouched biases
    field = _shifting_field(shift=0.0)  # a dense ball of radius 0.3 at the centre, still
    theta, cfg = torch.tensor([0.0, 0.0]), OccupancyConfig()
    grid = _refreshed(field, theta[None], cfg)
    centres = grid.cell_centres()

    def train_on(rays, updates):  # what training does: render seen cells, observe every sample, update
        for _ in range(updates):
            out = render_rays(field, rays, theta, 48, grid=grid, seen_only=True)
            grid.observe(out.sample_points, out.sample_transmittance)
            grid.fold_offset(grid.offset.clone(), cfg)  # an update with the same offsets

    front = _frontal_rays()
    train_on(front, 13)
    assert torch.equal(grid.seen, grid.occupied)  # the prior of every cell seen has not decayed yet
    train_on(front, 2)
    occupied, seen = grid.occupied.reshape(-1), grid.seen.reshape(-1)
    towards_camera = centres @ torch.nn.functional.normalize(front.origins[0], dim=0)
    hidden = occupied & ~seen
    assert hidden.sum() > 0.1 * occupied.sum()
    # Only inside and behind the ball: its surface is 0.3 from the centre, and the rays' transmittance falls
    # to 1e-4 in 0.16 of it (a density of 59)
    assert (towards_camera[hidden] < 0.2).all()
    assert seen[occupied & (towards_camera > 0.2)].all()
    # Training views render as if nothing were skipped; renders keep every occupied cell
    cut = render_rays(field, front, theta, 48, grid=grid, seen_only=True)
    full = render_rays(field, front, theta, 48, grid=grid)
    assert full.alpha.max() > 0.99
    torch.testing.assert_close(cut.rgb, full.rgb, atol=1e-3, rtol=0)
    assert torch.equal(grid.query(centres), occupied)
    # Rays from behind see the far side: its cells are seen again at the next update
    train_on(_frontal_rays(from_behind=True), 1)
    assert grid.seen.reshape(-1)[hidden].float().mean() > 0.9


def test_skipped_samples_composite_like_empty_ones():
    field = _shifting_field(shift=0.15)
    grid = _refreshed(field, torch.tensor([[1.0, 0.0]]))
    rays = _frontal_rays()
    theta = torch.tensor([1.0, 0.0])
    plain = render_rays(field, rays, theta, 48)
    skipped = render_rays(field, rays, theta, 48, grid=grid)
    assert plain.alpha.max() > 0.9
    torch.testing.assert_close(skipped.rgb, plain.rgb, atol=2e-3, rtol=0)
    torch.testing.assert_close(skipped.alpha, plain.alpha, atol=2e-3, rtol=0)


def test_early_termination_differs_by_at_most_the_transmittance_threshold():
    field = _shifting_field(shift=0.5)
    rays = _frontal_rays()
    theta = torch.tensor([1.0, 0.0])
    reference = render_rays(field, rays, theta, 64)
    for threshold in (1e-3, 1e-2):
        early = render_rays_early_stop(field, rays, theta, 64, min_transmittance=threshold, segment=8)
        assert (early.rgb - reference.rgb).abs().max() <= threshold + 1e-5
        assert (early.alpha - reference.alpha).abs().max() <= threshold + 1e-5
        hit_rays = reference.alpha > 0.99
        assert (early.depth[hit_rays] - reference.depth[hit_rays]).abs().max() < 0.05


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A synthetic head trained 300 iterations with the grid refreshed from step 100, and its plain twin."""
    root = tmp_path_factory.mktemp("occupancy")
    write_synthetic_dataset(SynthConfig(frames=30, size=32, samples=48), root / "data", progress=False)
    train = TrainConfig(iterations=300, rays_per_batch=256, samples_per_ray=32, resolution_schedule=((0, 32),),
                        log_every=50, eval_every=300, eval_frames=3, preview_every=1000, checkpoint_every=1000,
                        occupancy=OccupancyConfig(warmup=100, update_every=10))
    model = ModelConfig(motion="sum", appearance_resolution=32, occupancy_resolution=32)
    runs = {}
    for name, cfg in (("fast", train), ("plain", replace(train, occupancy=None))):
        config = RunConfig(dataset=str(root / "data"), preset="cpu", model=model, train=cfg)
        trainer = Trainer.create(root / "data", root / name, config, torch.device("cpu"))
        trainer.train(progress=False)
        runs[name] = trainer
    return runs


def test_training_with_skipping_learns_as_well_as_without(trained):
    fast, plain = trained["fast"], trained["plain"]
    assert fast.grid.active and not plain.grid.active
    assert fast.grid.occupied_fraction() < 0.95  # the synthetic head fills most of its box
    width = 32
    assert fast.monitor.evaluate(width) > 20.0
    assert fast.monitor.evaluate(width) > plain.monitor.evaluate(width) - 1.0


def test_a_fast_render_matches_the_reference_render(trained):
    model = trained["fast"].model.eval()
    ds = trained["fast"].dataset
    frame = ds.eval_indices[0]
    intr = ds.intrinsics_at(32)
    args = (model, intr, ds.pose(frame), ds.expressions[frame], 32)
    fast, reference = render_image(*args, fast=True, grid=trained["fast"].grid), render_image(*args, fast=False)
    diff = (fast["rgb"] - reference["rgb"]).abs()
    assert diff.mean() < 2e-3 and diff.max() < 0.05
    # On the head the opacity agrees; off it, the reference also gathers a thin fog of cells below the
    # threshold (white over white: invisible in the colour), which training never rendered.
    head = reference["alpha"] > 0.5
    assert head.float().mean() > 0.2
    assert (fast["alpha"] - reference["alpha"])[head].abs().max() < 0.01


def test_a_render_with_baked_motion_matches_the_exact_render(trained):
    model, grid = trained["fast"].model.eval(), trained["fast"].grid
    ds = trained["fast"].dataset
    intr = ds.intrinsics_at(32)
    vertices = vertex_points(grid.resolution, grid.bbox_min, grid.bbox_max)
    for frame in ds.eval_indices[:2]:
        theta = ds.expressions[frame]
        assert model.warp(vertices, theta).norm(dim=-1).max() > 0.02  # the trained motion moves things
        args = (model, intr, ds.pose(frame), theta, 32)
        baked, exact = render_image(*args, grid=grid, motion="baked"), render_image(*args, grid=grid, motion="exact")
        assert psnr(mse(baked["rgb"], exact["rgb"])) > 40.0
        # a few pixels at the silhouette differ by up to 0.05 in opacity on this 32^3 grid
        assert (baked["alpha"] - exact["alpha"]).abs().mean() < 5e-3


def test_checkpoints_of_older_grid_layouts_load_conservatively():
    from avatarmav.avatar.runfolder import load_model_state
    from avatarmav.core.errors import RunError

    field = _shifting_field(shift=0.15)
    grid = _refreshed(field, torch.tensor([[1.0, 0.0]]))
    state = {"model": field.state_dict(), "occupancy": grid.state_dict()}
    inside_field = {**state["model"], **{f"occupancy.{k}": v for k, v in state["occupancy"].items()}}
    older = {k: v for k, v in inside_field.items() if k not in ("occupancy.offset", "occupancy.appearance")}
    older["occupancy.max_offset"] = torch.tensor(0.15)  # the layout with one global offset
    for saved, all_cells in (({"model": inside_field}, False), (state, False), ({"model": older}, True)):
        loaded = _shifting_field(shift=0.15)
        loaded_grid = OccupancyGrid(32, BOX_MIN, BOX_MAX)
        load_model_state(loaded, loaded_grid, saved)  # the grid in the field (before issue 18), beside it, older
        assert loaded_grid.active and torch.equal(loaded_grid.occupied, grid.occupied)
        assert torch.equal(loaded.appearance, field.appearance)
        # an older grid has no appearance cells: nothing is skipped after the warp until the next refresh
        assert loaded_grid.appearance.all() if all_cells else torch.equal(loaded_grid.appearance, grid.appearance)
    fresh, fresh_grid = _shifting_field(shift=0.15), OccupancyGrid(32, BOX_MIN, BOX_MAX)
    load_model_state(fresh, fresh_grid, {"model": state["model"]})
    assert not fresh_grid.active
    with pytest.raises(RunError, match="does not fit"):
        load_model_state(fresh, fresh_grid, {"model": {k: v for k, v in state["model"].items() if k != "appearance"}})
