"""Cameras, head poses, rays and boxes. Conventions: docs/conventions.md.

Tensor names say which space a quantity lives in: ``*_cam`` (camera space), ``*_can`` (canonical head space).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

# A frontal, upright head: canonical y up -> camera -y, canonical z (out of the face) -> camera -z.
FRONTAL_ROTATION = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))


ROTATION_TOLERANCE = 1e-4  # of R R^T against the identity: what float32 poses keep after a round trip


def is_rotation(matrix: np.ndarray) -> bool:
    """Whether a ``(3, 3)`` matrix is a rotation: orthonormal (within :data:`ROTATION_TOLERANCE`), determinant
    +1."""
    matrix = np.asarray(matrix, dtype=np.float64)
    return (matrix.shape == (3, 3) and bool(np.isfinite(matrix).all())
            and np.allclose(matrix @ matrix.T, np.eye(3), atol=ROTATION_TOLERANCE) and np.linalg.det(matrix) > 0)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels at resolution ``width x height`` (OpenCV convention)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def scaled_to(self, width: int, height: int) -> "Intrinsics":
        """The same field of view at another resolution."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)


def pixel_grid(height: int, width: int, device=None) -> torch.Tensor:
    """Pixel centres of an image, row-major.

    Returns:
        ``(height * width, 2)`` float tensor of ``(u + 0.5, v + 0.5)``; entry ``v * width + u`` is pixel (u, v).
    """
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=torch.float32),
        torch.arange(width, device=device, dtype=torch.float32),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1) + 0.5


def camera_rays(intr: Intrinsics, pixels_uv: torch.Tensor) -> torch.Tensor:
    """Unit ray directions in camera space through the given pixel positions.

    Args:
        pixels_uv: ``(R, 2)`` pixel positions (a pixel centre is ``(u + 0.5, v + 0.5)``).
    Returns:
        ``(R, 3)`` unit directions; every ray starts at the camera centre (the origin).
    """
    x = (pixels_uv[:, 0] - intr.cx) / intr.fx
    y = (pixels_uv[:, 1] - intr.cy) / intr.fy
    dirs = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    return dirs / dirs.norm(dim=-1, keepdim=True)


def project(intr: Intrinsics, points_cam: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` camera-space points -> ``(..., 2)`` pixel positions ``(u, v)``."""
    z = points_cam[..., 2]
    return torch.stack(
        [intr.fx * points_cam[..., 0] / z + intr.cx, intr.fy * points_cam[..., 1] / z + intr.cy], dim=-1
    )


@dataclass(frozen=True)
class HeadPose:
    """Similarity from canonical head space to camera space: ``X_cam = scale * R @ X_can + t``.

    ``rotation`` is ``(3, 3)``, ``translation`` ``(3,)``, ``scale`` a python float.
    """

    rotation: torch.Tensor
    translation: torch.Tensor
    scale: float

    def to_camera(self, points_can: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` canonical points -> camera space."""
        return self.scale * points_can @ self.rotation.T + self.translation

    def to_canonical(self, points_cam: torch.Tensor) -> torch.Tensor:
        """``(..., 3)`` camera points -> canonical space (the inverse of :meth:`to_camera`)."""
        return (points_cam - self.translation) @ self.rotation / self.scale

    def rays_to_canonical(self, dirs_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map camera rays (origin at the camera centre, unit ``(R, 3)`` directions) into canonical space.

        Returns ``origin_can`` ``(3,)`` and unit ``dirs_can`` ``(R, 3)``. A canonical distance ``t_can`` along
        the canonical ray is ``t_can * scale`` in camera units, since rotations keep lengths.
        """
        origin_can = self.to_canonical(torch.zeros(3, dtype=dirs_cam.dtype, device=dirs_cam.device))
        return origin_can, dirs_cam @ self.rotation


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: ``(..., 3)`` rotation vectors (radians) -> ``(..., 3, 3)`` rotation matrices."""
    angle = axis_angle.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = axis_angle / angle
    kx, ky, kz = k.unbind(-1)
    zero = torch.zeros_like(kx)
    skew = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], dim=-1).reshape(*k.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(skew)
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    return eye + s * skew + (1 - c) * (skew @ skew)


def head_angles(rotations: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` head rotations (canonical -> camera) -> ``(N, 3)`` yaw, pitch, roll in radians of the head
    relative to the frontal, upright pose, about the head's own axes: ``R = FRONTAL @ R_y(yaw) R_x(pitch)
    R_z(roll)`` (docs/conventions.md, "Head angles")."""
    relative = np.asarray(FRONTAL_ROTATION).T @ np.asarray(rotations, dtype=np.float64)
    return Rotation.from_matrix(relative).as_euler("YXZ")


def head_rotations(angles: np.ndarray) -> np.ndarray:
    """The inverse of :func:`head_angles`: ``(N, 3)`` yaw, pitch, roll (radians) -> ``(N, 3, 3)`` rotations."""
    return np.asarray(FRONTAL_ROTATION) @ Rotation.from_euler("YXZ", np.asarray(angles, np.float64)).as_matrix()


def ray_box_intersect(
    origin: torch.Tensor, dirs: torch.Tensor, box_min: torch.Tensor, box_max: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test of rays against an axis-aligned box.

    Args:
        origin: ``(3,)`` or ``(R, 3)`` ray origins; dirs: ``(R, 3)`` directions; box_min, box_max: ``(3,)``.
    Returns:
        ``near, far`` ``(R,)`` distances along ``dirs`` (``near >= 0``: a ray starting inside the box enters
        at 0) and ``hit`` ``(R,)`` bool, true where the ray crosses the box in front of its origin.
    """
    # Directions parallel to an axis divide to +-inf, which the min/max below handle correctly.
    inv = 1.0 / torch.where(dirs == 0, torch.full_like(dirs, 1e-12), dirs)
    t0 = (box_min - origin) * inv
    t1 = (box_max - origin) * inv
    near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(dim=-1)
    hit = far > near
    return near, torch.where(hit, far, near), hit
