"""A pose registered to a matte by a silhouette (use/register.py): the move read from two silhouettes, the pose
correction made of it (image axes and camera space of docs/conventions.md), and the two together."""

import math

import cv2
import numpy as np
import pytest
import torch

from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics, project
from avatarmav.use import register

INTR = Intrinsics(500.0, 500.0, 128.0, 128.0, 256, 256)


def disc(centre: tuple[float, float], radius: float, size: int = 256) -> np.ndarray:
    """A soft-edged disc, float32 in [0, 1]: a silhouette with a sub-pixel position."""
    v, u = np.mgrid[:size, :size].astype(np.float32)
    return np.clip(radius - np.hypot(u - centre[0], v - centre[1]) + 0.5, 0, 1).astype(np.float32)


@pytest.mark.parametrize("motion", ["translation", "scale"])
def test_the_move_takes_the_render_onto_the_matte(motion):
    scale = 1.0 if motion == "translation" else 1.02
    alpha, matte = disc((120.0, 130.0), 40.0), disc((121.5, 129.2), 40.0 * scale)
    move = register.silhouette_move(alpha, matte, (120.0, 130.0), motion)
    assert move.shift == pytest.approx((1.5, -0.8), abs=0.05)
    assert move.scale == pytest.approx(scale, abs=0.003)
    # the render moved by it lies on the matte
    m = np.array([[move.scale, 0, 120 * (1 - move.scale) + move.shift[0]],
                  [0, move.scale, 130 * (1 - move.scale) + move.shift[1]]], dtype=np.float32)
    moved = cv2.warpAffine(alpha, m, alpha.shape[::-1])
    assert np.abs(moved - matte).mean() < 0.2 * np.abs(alpha - matte).mean()


def test_the_corrected_pose_moves_the_image_by_the_move():
    intr = INTR
    pose = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.1, -0.05, 5.0]), 0.9)
    move = register.Move(1.01, (2.0, -1.5))
    moved = register.moved_pose(pose, intr, move)
    before, after = register.origin_pixel(pose, intr), register.origin_pixel(moved, intr)
    assert np.subtract(after, before) == pytest.approx(move.shift, abs=1e-4)
    # a point of the head beside its origin moves about it by the scale (to within the head's depth against its
    # distance), as the move says
    point = torch.tensor([[0.5, 0.3, 0.0]])
    uv0, uv1 = (project(intr, p.to_camera(point))[0].numpy() for p in (pose, moved))
    expected = np.array(before) + move.scale * (uv0 - np.array(before)) + np.array(move.shift)
    assert uv1 == pytest.approx(expected, abs=0.01)
    assert moved.scale == pytest.approx(0.9 * 1.01)
    assert torch.equal(moved.rotation, pose.rotation)


def sphere_alpha(pose: HeadPose, radius: float = 1.0) -> np.ndarray:
    """The silhouette of a sphere of ``radius`` (head units) about the head's origin, as a pinhole sees it: a
    disc at the origin's projection, ``f * scale * radius / depth`` pixels wide (depth large against it)."""
    centre = register.origin_pixel(pose, INTR)
    return disc(centre, INTR.fx * pose.scale * radius / float(pose.translation[2]))


def test_register_finds_the_pose_whose_silhouette_is_the_matte():
    truth = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.12, -0.03, 10.0]), 1.0)
    tracked = HeadPose(truth.rotation, torch.tensor([0.1, -0.05, 10.0]), 0.98)  # 1 px off in x and y, 2 % small
    matte = sphere_alpha(truth)
    found = register.register(tracked, sphere_alpha(tracked), matte, INTR, sphere_alpha, rounds=2)
    assert register.origin_pixel(found.pose, INTR) == pytest.approx(register.origin_pixel(truth, INTR), abs=0.05)
    assert found.pose.scale == pytest.approx(1.0, abs=0.003)
    assert found.shift_px == pytest.approx(math.hypot(1.0, 1.0), abs=0.05)
    assert found.scale_change == pytest.approx(1 / 0.98 - 1, abs=0.003)
    # a shift alone leaves the scale; a matte nothing like the render (no overlap) keeps the tracked pose
    shifted = register.register(tracked, sphere_alpha(tracked), matte, INTR, sphere_alpha, motion="translation")
    assert shifted.pose.scale == tracked.scale and shifted.shift_px == pytest.approx(found.shift_px, abs=0.1)
    lost = register.register(tracked, sphere_alpha(tracked), np.zeros_like(matte), INTR, sphere_alpha)
    assert lost.shift_px == 0 and lost.scale_change == 0 and torch.equal(lost.pose.translation, tracked.translation)


def test_further_rounds_render_the_alpha_at_the_pose_found_so_far():
    truth = HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, 10.0]), 1.0)
    tracked = HeadPose(truth.rotation, torch.tensor([0.05, 0.0, 10.0]), 1.0)
    seen = []

    def render_alpha(pose):
        seen.append(register.origin_pixel(pose, INTR))
        return sphere_alpha(pose)

    register.register(tracked, sphere_alpha(tracked), sphere_alpha(truth), INTR, render_alpha, rounds=1)
    assert seen == []  # one round uses the alpha it is given
    register.register(tracked, sphere_alpha(tracked), sphere_alpha(truth), INTR, render_alpha, rounds=3)
    assert len(seen) == 2 and seen[0] == pytest.approx(register.origin_pixel(truth, INTR), abs=0.05)
