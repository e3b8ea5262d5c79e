"""The conventions of docs/conventions.md, one test per statement."""

import math

import pytest
import torch

from avatarmav.core.geometry import (
    FRONTAL_ROTATION,
    HeadPose,
    Intrinsics,
    axis_angle_to_matrix,
    camera_rays,
    pixel_grid,
    project,
    ray_box_intersect,
)

INTR = Intrinsics(fx=200.0, fy=210.0, cx=64.0, cy=60.0, width=128, height=120)


def frontal_pose(distance=4.0, scale=1.0):
    return HeadPose(torch.tensor(FRONTAL_ROTATION), torch.tensor([0.0, 0.0, distance]), scale)


def test_pixel_grid_is_row_major_pixel_centres():
    uv = pixel_grid(3, 4)
    assert uv.shape == (12, 2)
    v, u = 2, 1
    assert uv[v * 4 + u].tolist() == [u + 0.5, v + 0.5]


def test_projection_formula_and_principal_point():
    assert project(INTR, torch.tensor([0.0, 0.0, 5.0])).tolist() == [INTR.cx, INTR.cy]
    uv = project(INTR, torch.tensor([1.0, -0.5, 4.0]))
    assert uv.tolist() == pytest.approx([200 * 1 / 4 + 64, 210 * -0.5 / 4 + 60])


def test_camera_rays_pass_through_their_pixels():
    uv = torch.tensor([[10.5, 20.5], [100.0, 3.25]])
    dirs = camera_rays(INTR, uv)
    assert torch.allclose(dirs.norm(dim=-1), torch.ones(2))
    assert torch.allclose(project(INTR, dirs * 7.0), uv, atol=1e-4)


def test_scaled_intrinsics_keep_the_field_of_view():
    half = INTR.scaled_to(64, 60)
    point = torch.tensor([0.3, 0.2, 3.0])
    assert torch.allclose(project(half, point), project(INTR, point) / 2)


def test_frontal_head_faces_the_camera_upright():
    pose = frontal_pose()
    centre = project(INTR, pose.to_camera(torch.zeros(3)))
    up = project(INTR, pose.to_camera(torch.tensor([0.0, 0.5, 0.0])))
    head_left = project(INTR, pose.to_camera(torch.tensor([0.5, 0.0, 0.0])))
    assert up[1] < centre[1] and abs(up[0] - centre[0]) < 1e-4  # canonical y up -> image up
    assert head_left[0] > centre[0]  # the head's left is the viewer's right
    nose = pose.to_camera(torch.tensor([0.0, 0.0, 1.0]))
    assert nose[2] < pose.translation[2]  # canonical +z (out of the face) comes towards the camera


def test_canonical_point_projects_to_expected_pixel():
    rot = torch.tensor(FRONTAL_ROTATION) @ axis_angle_to_matrix(torch.tensor([0.0, math.radians(30), 0.0]))
    pose = HeadPose(rot, torch.tensor([0.1, -0.2, 5.0]), 0.8)
    point = torch.tensor([0.0, 0.0, 1.0])  # the tip of the nose direction, canonical
    # By hand: yaw 30 deg about canonical y sends (0,0,1) to (sin30, 0, cos30); frontal flips y and z.
    cam = 0.8 * torch.tensor([0.5, 0.0, -math.cos(math.radians(30))]) + torch.tensor([0.1, -0.2, 5.0])
    expected = [float(200 * cam[0] / cam[2] + 64), float(210 * cam[1] / cam[2] + 60)]
    assert project(INTR, pose.to_camera(point)).tolist() == pytest.approx(expected, abs=1e-4)


def test_to_canonical_inverts_to_camera():
    rot = axis_angle_to_matrix(torch.tensor([0.3, -0.7, 0.2]))
    pose = HeadPose(rot, torch.tensor([0.5, 0.1, 3.0]), 1.7)
    points = torch.randn(10, 3)
    assert torch.allclose(pose.to_canonical(pose.to_camera(points)), points, atol=1e-5)


def test_rays_to_canonical_follow_the_camera_ray():
    pose = HeadPose(axis_angle_to_matrix(torch.tensor([0.2, 0.4, -0.1])), torch.tensor([0.2, 0.0, 4.0]), 1.5)
    dirs_cam = camera_rays(INTR, torch.tensor([[30.5, 40.5], [90.5, 70.5]]))
    origin_can, dirs_can = pose.rays_to_canonical(dirs_cam)
    assert torch.allclose(dirs_can.norm(dim=-1), torch.ones(2))
    t_can = 2.0
    # A canonical distance t_can is t_can * scale along the camera ray.
    expected = pose.to_canonical(dirs_cam * t_can * pose.scale)
    assert torch.allclose(origin_can + t_can * dirs_can, expected, atol=1e-5)


def test_axis_angle_matches_known_rotations():
    rz = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert torch.allclose(rz @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
    batch = axis_angle_to_matrix(torch.randn(5, 3))
    assert torch.allclose(batch @ batch.transpose(1, 2), torch.eye(3).expand(5, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(batch), torch.ones(5), atol=1e-5)
    assert torch.allclose(axis_angle_to_matrix(torch.zeros(3)), torch.eye(3))


def test_ray_box_intersection():
    lo, hi = torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0])
    origins = torch.tensor([[0.0, 0.0, -5.0], [0.0, 3.0, -5.0], [0.0, 0.0, 0.0], [0.5, 0.5, -5.0], [0.0, 0.0, 5.0]])
    dirs = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    near, far, hit = ray_box_intersect(origins, dirs, lo, hi)
    assert hit.tolist() == [True, False, True, True, False]
    assert near[0] == pytest.approx(4.0) and far[0] == pytest.approx(6.0)  # through the middle
    assert near[2] == 0.0 and far[2] == pytest.approx(1.0)  # starts inside the box
    assert near[3] == pytest.approx(4.0) and far[3] == pytest.approx(6.0)  # axis-parallel, off-centre
    assert near[4] == far[4]  # box behind the ray: no interval
    oblique = torch.nn.functional.normalize(torch.tensor([[1.0, 1.0, 1.0]]), dim=-1)
    n, f, h = ray_box_intersect(torch.tensor([-3.0, -3.0, -3.0]), oblique, lo, hi)
    assert h.item() and (f - n).item() == pytest.approx(2 * math.sqrt(3), rel=1e-5)
