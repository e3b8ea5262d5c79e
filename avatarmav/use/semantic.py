"""Driving an avatar through ARKit's 52 blendshapes, the one space every person shares (docs/arkit.md).

Two steps, each fitted on a person's own video:

1. **Calibration** (:class:`Calibration`): the same score means different things on different faces (one
   person's open eyes read eyeBlink 0.1, another's 0.4). Each person's *neutral* is the median of each score
   over their video and their *range* its spread (:data:`SPREAD_PERCENTILES`), floored at :data:`MIN_SPREAD`
   so that a score the video hardly moves is not blown up. A driver's score becomes the avatar's by its
   offset from the driver's neutral in units of the driver's range, times the avatar's range, from the
   avatar's neutral (:func:`retarget`).
2. **The avatar's map** (:class:`ScoreMap`): its expression coefficients as a linear function of its own
   scores, a ridge regression over its training frames; what the scores leave unexplained (the part of the
   coefficients that follows the head's pose, docs/training.md) stays at its mean. Coefficients are clipped to
   the range of the avatar's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPREAD_PERCENTILES = (2.0, 98.0)
MIN_SPREAD = 0.05  # of a score's [0, 1]: below it, a score's range is taken as this (no blow-up of noise)
RIDGE = 1e-2  # the map's ridge weight, relative to the mean variance of the scores


@dataclass
class Calibration:
    """One person's ``neutral`` ``(52,)`` and ``spread`` ``(52,)`` of each score over their video."""

    neutral: np.ndarray
    spread: np.ndarray

    @staticmethod
    def of(scores: np.ndarray) -> "Calibration":
        """The calibration of ``(T, 52)`` scores of one person's video."""
        low, high = np.percentile(scores, SPREAD_PERCENTILES, axis=0)
        return Calibration(np.median(scores, 0), np.maximum(high - low, MIN_SPREAD))


def retarget(scores: np.ndarray, driver: Calibration, avatar: Calibration) -> np.ndarray:
    """``(N, 52)`` driver scores -> the avatar's: the same offset from the neutral in units of each one's
    spread, kept in [0, 1]."""
    return np.clip(avatar.neutral + (scores - driver.neutral) / driver.spread * avatar.spread, 0.0, 1.0)


@dataclass
class ScoreMap:
    """An avatar's coefficients from its scores: ``theta = mean + (scores - score_mean) @ weights``, clipped
    to ``[low, high]``, the range of its own. ``weights`` is ``(52, E)``."""

    score_mean: np.ndarray
    weights: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @staticmethod
    def fit(scores: np.ndarray, expressions: np.ndarray) -> "ScoreMap":
        """The ridge regression (:data:`RIDGE`) of ``(T, E)`` coefficients on ``(T, 52)`` scores of the same
        frames."""
        scores, expressions = scores.astype(np.float64), expressions.astype(np.float64)
        score_mean, mean = scores.mean(0), expressions.mean(0)
        x, y = scores - score_mean, expressions - mean
        gram = x.T @ x
        ridge = RIDGE * max(float(np.trace(gram)) / len(gram), 1e-12)
        weights = np.linalg.solve(gram + ridge * np.eye(len(gram)), x.T @ y)
        return ScoreMap(score_mean, weights, mean, expressions.min(0), expressions.max(0))

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """``(N, 52)`` scores -> ``(N, E)`` coefficients."""
        theta = self.mean + (scores.astype(np.float64) - self.score_mean) @ self.weights
        return np.clip(theta, self.low, self.high)

