"""bench/register.py's geometry: the move it reads from two silhouettes and the pose correction it makes of it
(image axes and camera space of docs/conventions.md)."""

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from avatarmav.core.geometry import FRONTAL_ROTATION, HeadPose, Intrinsics, project

_spec = importlib.util.spec_from_file_location("register_bench", Path(__file__).parents[1] / "bench" / "register.py")
register = sys.modules["register_bench"] = importlib.util.module_from_spec(_spec)  # dataclasses look it up
_spec.loader.exec_module(register)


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
    intr = Intrinsics(500.0, 500.0, 128.0, 128.0, 256, 256)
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
