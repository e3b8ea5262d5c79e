"""Sampling and compositing against slow references; full-image rendering in chunks."""

import math

import pytest
import torch

from avatarmav.avatar.config import ModelConfig
from avatarmav.avatar.model import AvatarField
from avatarmav.avatar.render import composite, distortion, frame_rays, render_image, render_rays, sample_along_rays
from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics


def reference_composite(rgb, density, deltas, background):
    """Front-to-back loop over samples, one ray at a time."""
    colours, alphas = [], []
    for r in range(rgb.shape[0]):
        transmittance, colour = 1.0, torch.zeros(3, dtype=torch.float64)
        for s in range(rgb.shape[1]):
            a = 1.0 - math.exp(-density[r, s].item() * deltas[r, s].item())
            colour += transmittance * a * rgb[r, s].double()
            transmittance *= 1.0 - a
        colours.append(colour + transmittance * background)
        alphas.append(1.0 - transmittance)
    return torch.stack(colours), torch.tensor(alphas, dtype=torch.float64)


def test_composite_matches_slow_loop():
    torch.manual_seed(0)
    rgb, density, deltas = torch.rand(5, 7, 3), torch.rand(5, 7) * 3, torch.rand(5, 7) * 0.3
    colour, alpha, weights = composite(rgb, density, deltas, background=1.0)
    ref_colour, ref_alpha = reference_composite(rgb, density, deltas, 1.0)
    assert torch.allclose(colour.double(), ref_colour, atol=1e-5)
    assert torch.allclose(alpha.double(), ref_alpha, atol=1e-5)
    assert torch.allclose(weights.sum(-1), alpha)
    assert (weights >= 0).all() and (alpha <= 1).all()


def test_empty_space_is_white_and_opaque_surface_shows_its_colour():
    rgb = torch.tensor([[[0.2, 0.4, 0.6], [0.9, 0.9, 0.1]]]).expand(2, 2, 3).clone()
    density = torch.tensor([[0.0, 0.0], [1e4, 1e4]])
    colour, alpha, _ = composite(rgb, density, torch.full((2, 2), 0.1))
    assert torch.allclose(colour[0], torch.ones(3)) and alpha[0] == 0  # nothing: the white background
    assert torch.allclose(colour[1], rgb[1, 0], atol=1e-5) and alpha[1] == pytest.approx(1.0)  # first sample wins


def test_samples_stay_in_their_bins():
    near, far = torch.tensor([1.0, 2.0]), torch.tensor([3.0, 2.5])
    t, deltas = sample_along_rays(near, far, 4, stratified=False)
    assert torch.allclose(t[0], torch.tensor([1.25, 1.75, 2.25, 2.75]))
    assert torch.allclose(deltas[1], torch.full((4,), 0.125))
    gen = torch.Generator().manual_seed(0)
    jittered, _ = sample_along_rays(near, far, 4, stratified=True, generator=gen)
    bins = near[:, None] + torch.arange(4) * (far - near)[:, None] / 4
    assert ((jittered >= bins) & (jittered <= bins + (far - near)[:, None] / 4)).all()
    assert not torch.allclose(jittered, t)


def _field_and_camera():
    torch.manual_seed(1)
    cfg = ModelConfig(motion="sum", appearance_resolution=8, motion_resolution=4, expression_dim=3)
    field = AvatarField(cfg, torch.tensor([-1.0] * 3), torch.tensor([1.0] * 3))
    for p in field.parameters():
        torch.nn.init.normal_(p, std=0.5)
    intr = Intrinsics(40.0, 40.0, 20.0, 20.0, 40, 40)
    pose = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, 4.0]), 1.0)
    return field, intr, pose


def test_render_image_is_independent_of_chunk_size_and_white_off_the_box():
    field, intr, pose = _field_and_camera()
    theta = torch.randn(3)
    small = render_image(field, intr, pose, theta, n_samples=16, chunk=7)
    large = render_image(field, intr, pose, theta, n_samples=16, chunk=100_000)
    for key in ("rgb", "alpha", "depth"):
        assert small[key].shape[:2] == (40, 40)
        assert torch.allclose(small[key], large[key], atol=1e-5)
    # The corner ray leaves x = -1.46 at the box's front (camera z = 3): it misses the box.
    assert torch.equal(small["rgb"][0, 0], torch.ones(3)) and small["alpha"][0, 0] == 0
    assert small["alpha"][20, 20] > 0


def test_depth_is_camera_distance_of_an_opaque_wall():
    """A field that is opaque everywhere: the surface is the box's front face, 3 units from the camera."""
    field, intr, pose = _field_and_camera()
    with torch.no_grad():
        field.motion.f_d.layers[-1].weight.zero_()  # no motion: the box stays where it is
        field.motion.f_d.layers[-1].bias.zero_()
        field.f_a.layers[-1].weight[3] = 0.0
        field.f_a.layers[-1].bias[3] = 1e4  # huge density everywhere in the box
    for scale in (1.0, 2.0):
        pose_s = HeadPose(pose.rotation, pose.translation, scale)
        pixel = torch.tensor([[20.0, 20.0]])
        rays, hit = frame_rays(intr, pose_s, pixel, field.bbox_min, field.bbox_max)
        out = render_rays(field, rays, torch.zeros(3), n_samples=256)
        assert hit.item()
        assert out.depth.item() == pytest.approx(4.0 - scale, abs=0.02 * scale)


def test_the_distortion_loss_is_mip_nerf_360s_double_sum_and_small_for_a_surface():
    generator = torch.Generator().manual_seed(0)
    near, far = torch.tensor([1.0, 2.0, 0.5]), torch.tensor([3.0, 2.5, 4.0])
    t, _ = sample_along_rays(near, far, 16, stratified=True, generator=generator)
    weights = torch.rand(3, 16, generator=generator) / 16
    s = (t - near[:, None]) / (far - near)[:, None]
    pairs = (weights[:, :, None] * weights[:, None, :] * (s[:, :, None] - s[:, None, :]).abs()).sum((1, 2))
    torch.testing.assert_close(distortion(weights, t, near, far), pairs + weights.square().sum(-1) / (3 * 16))
    # The same opacity in one sample, or spread over the ray
    surface, spread = torch.zeros(1, 16), torch.full((1, 16), 0.9 / 16)
    surface[0, 5] = 0.9
    assert distortion(surface, t[:1], near[:1], far[:1]) < 0.2 * distortion(spread, t[:1], near[:1], far[:1])
