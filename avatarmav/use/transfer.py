"""Another person's expressions as an avatar's, through the two face models (docs/rendering.md): each driver frame's
face shape, relative to the driver's neutral, refitted with the avatar's basis (:func:`transfer_shapes`), its eyes'
and mouth's openness and gaze matched, the fit held near the avatar's own expressions. Used by render --drive
(reenact.py), live driving (live.py) and the export (what the page needs to do it, export.py)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ..capture.tracking import FaceModel, expression_signals
from ..core.dataset import FACE_MODEL_FILE


# Weight of the prior that keeps a transferred expression among the avatar's own (transfer_shapes),
# relative to the mean squared norm of the avatar's basis vectors.
TRANSFER_PRIOR = 0.1
COVARIANCE_FLOOR = 1e-2  # of the mean variance, added to the own coefficients' covariance (components never seen)
# How much more a unit of eye or mouth openness or gaze weighs than the landmark motion a unit coefficient makes
# (transfer_shapes): the openness is what a viewer compares, the rest of the face's motion follows it.
SIGNAL_WEIGHT = 10.0
SIGNAL_STEP = 1e-3  # coefficient step of the openness's finite differences
TRANSFER_STEPS = 3  # Gauss-Newton steps from the avatar's mean expression
TRANSFER_CHUNK = 128  # driver frames fitted together: each holds E_a stepped shapes (5 MB at 32 coefficients)


def _face_size(neutral: np.ndarray) -> float:
    """RMS distance of the ``(478, 3)`` neutral landmarks from their centroid."""
    return float(np.sqrt(np.square(neutral - neutral.mean(0)).sum(-1).mean()))


@dataclass
class TransferTarget:
    """The avatar's side of an expression transfer (:func:`transfer_shapes`), worked out once per avatar: its
    face model; the prior's mean ``(E,)`` and weight ``(E, E)``; the weight of the openness signals; the
    signals ``(5,)`` of its neutral and the range of its own video's signals ``(5,)`` and coefficients ``(E,)``.
    What an export carries for live driving in the page (docs/export-format.md)."""

    model: FaceModel
    mean: np.ndarray
    prior: np.ndarray
    signal_weight: float
    neutral_signals: np.ndarray
    signal_low: np.ndarray
    signal_high: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @cached_property
    def basis(self) -> np.ndarray:
        """The face model's basis, ``(E, 478 * 3)`` float64: every frame's fit reads it."""
        return _flat_basis(self.model)

    @cached_property
    def gram(self) -> np.ndarray:
        """``(E, E)`` Gram matrix of :attr:`basis`, worked out once, not per frame."""
        return self.basis @ self.basis.T

    @staticmethod
    def of(avatar: FaceModel, own: np.ndarray) -> "TransferTarget":
        """The target of an avatar whose own coefficients over its video are ``own`` ``(T, E)``."""
        basis = _flat_basis(avatar)
        gram = basis @ basis.T
        neutral_signals, jac = _signals_and_jacobian(avatar, np.zeros((1, len(basis))))  # at the neutral
        own_signals = expression_signals(avatar.shape(own.astype(np.float64)))
        mean, precision = own_distribution(own)
        return TransferTarget(
            model=avatar, mean=mean, prior=TRANSFER_PRIOR * max(np.trace(gram) / len(gram), 1e-12) * precision,
            signal_weight=SIGNAL_WEIGHT * np.trace(gram) / max(float(np.square(jac).sum()), 1e-12),
            neutral_signals=neutral_signals[0], signal_low=own_signals.min(0), signal_high=own_signals.max(0),
            low=own.min(0).astype(np.float64), high=own.max(0).astype(np.float64),
        )


def _flat_basis(model: FaceModel) -> np.ndarray:
    return model.basis.reshape(model.basis.shape[0], -1).astype(np.float64)  # (E, 478 * 3)


def transfer_expressions(driver: FaceModel, avatar: FaceModel, expressions: np.ndarray,
                         own: np.ndarray) -> np.ndarray:
    """Map ``(N, E_d)`` coefficients of the driver's face model to ``(N, E_a)`` of the avatar's, whose own
    coefficients over its video are ``own`` ``(T, E_a)``: :func:`transfer_shapes` of the driver model's shapes."""
    return transfer_shapes(TransferTarget.of(avatar, own), driver.neutral, driver.shape(expressions.astype(np.float64)))


def transfer_shapes(target: TransferTarget, driver_neutral: np.ndarray, driver_shapes: np.ndarray) -> np.ndarray:
    """The avatar's ``(N, E_a)`` coefficients for ``(N, 478, 3)`` canonical landmark shapes of a driver whose
    neutral shape is ``driver_neutral`` ``(478, 3)``.

    One least-squares fit of three terms. (1) Each frame's landmark deformation from the driver's neutral,
    ``d = shape - driver_neutral``, scaled by the ratio of the face sizes (about 1: both are in head units
    normalised by the face width): ``||B^T theta_a - d||^2`` with the avatar's basis ``B`` ``(E_a, 478 * 3)``.
    (2) The eyes' and the mouth's openness and the gaze
    (:func:`~avatarmav.capture.tracking.expression_signals`, ratios that compare across faces): the driver's change
    from its neutral is added to the avatar's neutral's, kept within the range the avatar's own video shows,
    and matched with the weight :data:`SIGNAL_WEIGHT` (relative to the landmark motion of a unit coefficient,
    at the avatar's neutral), by :data:`TRANSFER_STEPS` Gauss-Newton steps (:func:`_fit_frames`).
    (3) A Gaussian prior from the avatar's own coefficients, ``TRANSFER_PRIOR`` times the mean squared norm of
    the basis vectors times the squared Mahalanobis distance to their mean: the avatar renders well only the
    combinations of coefficients its video showed (a least-squares fit alone gave combinations 3x farther out
    than any training frame, and blurred, squinting renders), and a component the video never moved stays at
    its mean. Each coefficient is then clipped to the range of the avatar's own: further out is far from
    anything the avatar was trained on.
    """
    driver_neutral = driver_neutral.astype(np.float64)
    shapes = driver_shapes.astype(np.float64)
    scale = _face_size(target.model.neutral) / _face_size(driver_neutral)
    deform = (scale * (shapes - driver_neutral)).reshape(len(shapes), -1)
    driven = expression_signals(shapes) - expression_signals(driver_neutral[None])[0]
    wanted = np.clip(target.neutral_signals + driven, target.signal_low, target.signal_high)  # (N, 5)
    theta = np.concatenate([
        _fit_frames(target, deform[part], wanted[part])
        for part in np.array_split(np.arange(len(shapes)), max(1, -(-len(shapes) // TRANSFER_CHUNK)))
    ])
    return np.clip(theta, target.low, target.high)


def own_distribution(own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(E,)`` and inverse covariance ``(E, E)`` of ``(T, E)`` coefficients, the covariance floored by
    :data:`COVARIANCE_FLOOR` (a short video has fewer frames than coefficients)."""
    own = own.astype(np.float64)
    cov = np.cov(own.T, bias=True).reshape(own.shape[1], own.shape[1])
    floor = COVARIANCE_FLOOR * max(float(np.trace(cov)) / len(cov), 1e-12)
    return own.mean(0), np.linalg.inv(cov + floor * np.eye(len(cov)))


def _fit_frames(target: TransferTarget, deform: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Gauss-Newton steps of :func:`transfer_shapes`' fit for ``(N, 478 * 3)`` deformations and ``(N, 5)``
    wanted signals: the openness is a ratio, linear only near a shape."""
    basis, gram = target.basis, target.gram
    theta = np.tile(target.mean, (len(deform), 1))
    for _ in range(TRANSFER_STEPS):
        signals, jac = _signals_and_jacobian(target.model, theta)  # (N, 5), (N, E_a, 5)
        normal = gram + target.prior + target.signal_weight * jac @ jac.transpose(0, 2, 1)
        rhs = (deform - theta @ basis) @ basis.T + target.signal_weight * np.einsum("nes,ns->ne", jac, wanted - signals)
        step = rhs - (theta - target.mean) @ target.prior
        theta = theta + np.linalg.solve(normal, step[..., None])[..., 0]
    return theta


def _signals_and_jacobian(model: FaceModel, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~avatarmav.capture.tracking.expression_signals` of ``model.shape(theta)`` for ``(N, E)`` coefficients,
    ``(N, S)``, and their derivatives by each coefficient, ``(N, E, S)`` (forward differences)."""
    shapes = model.shape(theta)  # (N, 478, 3)
    signals = expression_signals(shapes)
    stepped = shapes[:, None] + SIGNAL_STEP * model.basis.astype(np.float64)[None]  # (N, E, 478, 3)
    moved = expression_signals(stepped.reshape(-1, *shapes.shape[1:])).reshape(*stepped.shape[:2], -1)
    return signals, (moved - signals[:, None]) / SIGNAL_STEP


def dataset_face_model(dataset_dir: Path) -> FaceModel | None:
    """The face model of the preprocessed dataset in ``dataset_dir``; None for one without (a synthetic one)."""
    path = Path(dataset_dir) / FACE_MODEL_FILE
    return FaceModel.load(path) if path.exists() else None
