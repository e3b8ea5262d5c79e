"""Live driving, one frame at a time: a webcam frame's face-mesh landmarks turned into the avatar's head pose and
expression coefficients the way ``render --drive`` transfers another person's motion (use/reenact.py).

The page does this in ``use/web/live.js`` on every webcam frame; :class:`LiveDriver` is its reference, in the
package and held to it by the tests (tests/test_live.py). Per frame, with ``landmarks`` ``(478, 3)`` in pixels of
the camera image (core/facemesh.py's convention):

1. **Rigid alignment**: the similarity (:func:`~avatarmav.capture.tracking.umeyama`) that takes the frame's
   stable landmarks (tracking.STABLE_LANDMARKS) onto the avatar's neutral shape, in canonical head units. The
   aligned shape is the driver's face in canonical space; the similarity is its head pose.
2. **The driver's neutral and mean pose**: what ``render --drive`` takes from the driver's whole video (its
   face model's neutral, its mean pose) is here the running mean over the frames seen since the start or the
   last :meth:`LiveDriver.reset`: the shape's mean, the mean rotation (the quaternions' principal direction),
   the mean image position and size of the head.
3. **Projection onto the avatar's face model and clipping**: :func:`~avatarmav.use.transfer.transfer_shapes`, the
   function ``render --drive`` uses, with the :class:`~avatarmav.use.transfer.TransferTarget` the export carries.
4. **Head motion**: the driver's rotation relative to its mean, applied in camera space on top of the avatar's
   mean pose (as :func:`~avatarmav.use.poses.driven_poses`); its image motion, in face units, moves the
   avatar by as many head units, and its apparent size changes the avatar's depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..capture.tracking import STABLE_LANDMARKS, umeyama
from ..core.geometry import HeadPose
from .transfer import TransferTarget, transfer_shapes


@dataclass
class LiveFrame:
    """One frame's result: the avatar's ``pose`` and ``(E,)`` coefficients ``theta``, and the driver's
    ``aligned`` ``(478, 3)`` canonical shape."""

    pose: HeadPose
    theta: np.ndarray
    aligned: np.ndarray


def quaternion(rotation: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation -> ``(4,)`` unit quaternion ``(w, x, y, z)``, ``w >= 0``."""
    r = rotation
    q = np.array([1.0 + r[0, 0] + r[1, 1] + r[2, 2], 1.0 + r[0, 0] - r[1, 1] - r[2, 2],
                  1.0 - r[0, 0] + r[1, 1] - r[2, 2], 1.0 - r[0, 0] - r[1, 1] + r[2, 2]])
    k = int(np.argmax(q))  # the largest component, computed from the diagonal, is the best conditioned
    pairs = {0: (r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]),
             1: (r[2, 1] - r[1, 2], r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]),
             2: (r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], r[1, 2] + r[2, 1]),
             3: (r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1])}
    out = np.empty(4)
    out[k] = q[k]
    out[[i for i in range(4) if i != k]] = pairs[k]
    out /= np.linalg.norm(out)
    return out if out[0] >= 0 else -out


def rotation_of(q: np.ndarray) -> np.ndarray:
    """``(4,)`` unit quaternion ``(w, x, y, z)`` -> ``(3, 3)`` rotation."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class LiveDriver:
    """Frames in, the avatar's pose and expression out (module docstring), for an avatar whose transfer target
    is ``target`` and whose mean pose is ``mean_pose``."""

    def __init__(self, target: TransferTarget, mean_pose: HeadPose):
        self.target, self.mean_pose = target, mean_pose
        self.reset()

    def reset(self) -> None:
        """Forget the running means: the next frames define the driver's neutral and mean pose afresh."""
        self.count = 0
        self.shape_sum = np.zeros_like(self.target.model.neutral, dtype=np.float64)
        self.quaternion_moment = np.zeros((4, 4))  # sum of q q^T: its principal direction is the mean rotation
        self.centre_sum = np.zeros(2)  # image position of the canonical origin, pixels
        self.size_sum = 0.0  # pixels per head unit

    def step(self, landmarks: np.ndarray) -> LiveFrame:
        """One frame's ``(478, 3)`` landmarks in camera-image pixels -> :class:`LiveFrame`."""
        stable = list(STABLE_LANDMARKS)
        points = landmarks.astype(np.float64)
        scale, rotation, shift = umeyama(points[stable], self.target.model.neutral[stable].astype(np.float64))
        aligned = scale * points @ rotation.T + shift
        head_rotation = rotation.T  # canonical -> camera (image axes: x right, y down, z away)
        centre, size = (-(rotation.T @ shift) / scale)[:2], 1.0 / scale
        q = quaternion(head_rotation)
        self.count += 1
        self.shape_sum += aligned
        self.quaternion_moment += np.outer(q, q)
        self.centre_sum += centre
        self.size_sum += size
        theta = transfer_shapes(self.target, self.shape_sum / self.count, aligned[None])[0]
        return LiveFrame(self._pose(head_rotation, centre, size), theta, aligned)

    def _pose(self, head_rotation: np.ndarray, centre: np.ndarray, size: float) -> HeadPose:
        mean_rotation = rotation_of(np.linalg.eigh(self.quaternion_moment)[1][:, -1])
        mean_size = self.size_sum / self.count
        avatar = self.mean_pose
        rotation = head_rotation @ mean_rotation.T @ avatar.rotation.double().numpy()
        translation = avatar.translation.double().numpy().copy()
        translation[:2] += (centre - self.centre_sum / self.count) / mean_size * avatar.scale
        translation[2] *= mean_size / size  # a larger face is a nearer one
        return HeadPose(torch.from_numpy(rotation).float(), torch.from_numpy(translation).float(), avatar.scale)
