"""Head poses for rendering an avatar (docs/conventions.md): the mean of a sequence's poses, another person's head
motion relative to their own mean and applied about the avatar's (:func:`driven_poses`), and the free and orbiting
views about the canonical origin (:func:`view_pose`, :func:`orbit_angles`)."""

from __future__ import annotations

import math

import torch

from ..core.dataset import TrackedDataset
from ..core.geometry import HeadPose, axis_angle_to_matrix


def mean_pose(rotations: torch.Tensor, translations: torch.Tensor, scales: torch.Tensor) -> HeadPose:
    """The average of ``(N, 3, 3)`` rotations, ``(N, 3)`` translations and ``(N,)`` scales.

    The mean rotation is :func:`mean_rotation`.
    """
    return HeadPose(mean_rotation(rotations), translations.mean(0), float(scales.mean()))


def mean_rotation(rotations: torch.Tensor) -> torch.Tensor:
    """The ``(3, 3)`` rotation nearest (Frobenius norm) to the mean of ``(N, 3, 3)`` rotations: its SVD
    projection."""
    u, _, vh = torch.linalg.svd(rotations.double().mean(0))
    fix = torch.ones(3, dtype=torch.float64)
    fix[2] = torch.linalg.det(u @ vh).sign()  # a reflection would have determinant -1
    return (u * fix @ vh).float()


def dataset_mean_pose(dataset: TrackedDataset, indices: list[int]) -> HeadPose:
    return mean_pose(dataset.rotations[indices], dataset.translations[indices], dataset.scales[indices])


def driven_poses(avatar_mean: HeadPose, driver: TrackedDataset, indices: list[int]) -> list[HeadPose]:
    """The driver's head motion relative to its mean pose, applied on top of the avatar's mean pose.

    The relative rotation ``R_rel = R_i R_mean^T`` acts in camera space, so the avatar's head turns the same
    way on screen as the driver's; translation offsets are scaled by the ratio of the mean depths (the same
    apparent motion at another distance) and scales by the driver's relative scale.
    """
    drv = dataset_mean_pose(driver, list(range(driver.num_frames)))
    depth_ratio = float(avatar_mean.translation[2] / drv.translation[2])
    rotations = relative_rotations(avatar_mean, driver.rotations[indices], drv.rotation)
    return [
        HeadPose(
            rotation,
            avatar_mean.translation + (driver.translations[i] - drv.translation) * depth_ratio,
            avatar_mean.scale * float(driver.scales[i]) / drv.scale,
        )
        for i, rotation in zip(indices, rotations)
    ]


def relative_rotations(avatar_mean: HeadPose, rotations: torch.Tensor, driver_mean: torch.Tensor) -> torch.Tensor:
    """``(N, 3, 3)`` driver rotations turned relative to the driver's mean rotation ``(3, 3)`` and applied on
    the avatar's mean: ``R_i R_mean^T R_avatar`` (:func:`driven_poses`)."""
    return rotations @ (driver_mean.T @ avatar_mean.rotation)


def view_pose(mean: HeadPose, yaw_degrees: float, pitch_degrees: float) -> HeadPose:
    """The pose seen by a camera orbiting the canonical origin, relative to ``mean``.

    The orbit is about the head's own axes: yaw about canonical ``y`` (up), pitch about canonical ``x``.
    Positive yaw moves the camera towards the head's left (canonical ``+x``), so the head's left side comes
    into view and the nose moves towards the image's left; positive pitch moves the camera up, so the head is
    seen from above and the nose moves down in the image. Yaw 0, pitch 0 is ``mean`` itself.
    Moving the camera by ``Q = R_y(yaw) R_x(-pitch)`` (canonical space) is turning the head by ``Q^T``.
    """
    yaw, pitch = math.radians(yaw_degrees), math.radians(pitch_degrees)
    camera_orbit = axis_angle_to_matrix(torch.tensor([0.0, yaw, 0.0])) @ axis_angle_to_matrix(
        torch.tensor([-pitch, 0.0, 0.0])
    )
    rotation = mean.rotation @ camera_orbit.to(mean.rotation).T
    return HeadPose(rotation, mean.translation, mean.scale)


def orbit_angles(frames: int, yaw_degrees: float, pitch_degrees: float) -> list[tuple[float, float]]:
    """``(yaw, pitch)`` per frame of a seamless loop that starts at the mean pose: yaw sweeps 0 -> +yaw ->
    -yaw -> 0 once, pitch nods twice as fast with its own (smaller) amplitude."""
    phases = [2 * math.pi * i / frames for i in range(frames)]
    return [(yaw_degrees * math.sin(p), pitch_degrees * math.sin(2 * p)) for p in phases]
