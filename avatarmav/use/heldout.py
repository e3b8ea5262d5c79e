"""How far a held-out frame lies from the frames its avatar learnt from, in expression and in head pose.

The held-out frames are the end of the clip (docs/conventions.md): where the person looks or moves there as they
did nowhere before, the avatar draws what it never saw, and its PSNR there says how it extrapolates, not how it
fits. On the shared clips a held-out frame's PSNR falls with its distance from the training frames (correlation
-0.3 to -0.9), and the frames within what the training frames show score 0.9 to 2.7 dB above the others
(docs/training.md, "Where the held-out PSNR goes"). ``avatarmav eval`` says how many lie within, so that a
score can be read (``summary.json``'s ``within_training``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..core.dataset import TrackedDataset
from .transfer import own_distribution

WITHIN_QUANTILE = 0.95  # of the training frames' own expression distances: a held-out frame as close is within
WITHIN_DEGREES = 2.0  # a held-out head rotation this close to a training frame's is within


def expression_distance(coefficients: np.ndarray, training: np.ndarray) -> np.ndarray:
    """``(N,)`` Mahalanobis distances of ``(N, E)`` expression coefficients to the distribution of ``(T, E)``
    training coefficients (its covariance floored as the transfer's prior floors it: a short clip has few frames
    per coefficient)."""
    mean, precision = own_distribution(training)
    offset = np.asarray(coefficients, np.float64) - mean
    return np.sqrt(np.einsum("ne,ef,nf->n", offset, precision, offset))


def within_distance(training: np.ndarray) -> float:
    """The expression distance up to which a frame counts as within ``(T, E)`` training coefficients: their own
    distances' :data:`WITHIN_QUANTILE`."""
    return float(np.quantile(expression_distance(training, training), WITHIN_QUANTILE))


def pose_gap(rotations: np.ndarray, training: np.ndarray) -> np.ndarray:
    """``(N,)`` degrees from each of ``(N, 3, 3)`` head rotations to the nearest of ``(T, 3, 3)`` training ones."""
    train = Rotation.from_matrix(np.asarray(training, np.float64))
    return np.degrees([(Rotation.from_matrix(r).inv() * train).magnitude().min()
                       for r in np.asarray(rotations, np.float64)])


def distances(dataset: TrackedDataset, frames: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For ``frames`` (indices into ``dataset``, ``M`` of them): their expression distances ``(M,)``, their pose
    gaps ``(M,)`` in degrees, and whether each lies within both (``(M,)`` bool: an expression distance at most
    :func:`within_distance`'s, a pose within :data:`WITHIN_DEGREES` of a training frame's)."""
    train = dataset.train_indices
    coefficients = dataset.expressions.double().numpy()
    rotations = dataset.rotations.double().numpy()
    expression = expression_distance(coefficients[frames], coefficients[train])
    pose = pose_gap(rotations[frames], rotations[train])
    return expression, pose, (expression <= within_distance(coefficients[train])) & (pose <= WITHIN_DEGREES)


def within_training(dataset: TrackedDataset, frames: list[int], psnr: list[float]) -> dict:
    """``summary.json``'s ``within_training`` for held-out ``frames`` scored ``psnr`` (one each): how many lie
    within what the training frames show (:func:`distances`), their mean PSNR and the others' (None for none)."""
    inside = distances(dataset, frames)[2]
    values = np.asarray(psnr, np.float64)

    def mean(part: np.ndarray) -> float | None:
        return float(part.mean()) if part.size else None

    return {"frames": int(inside.sum()), "psnr": mean(values[inside]), "rest_psnr": mean(values[~inside])}
