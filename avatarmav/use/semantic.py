"""Driving an avatar through ARKit's 52 blendshapes, the one space every person shares (docs/arkit.md).

Two steps, each fitted on a person's own video:

1. **Calibration** (:class:`Calibration`): the same score means different things on different faces (one
   person's open eyes read eyeBlink 0.1, another's 0.4). Each person's *neutral* is the median of each score
   over their video and their *range* its spread (:data:`SPREAD_PERCENTILES`), floored at :data:`MIN_SPREAD`
   so that a score the video hardly moves is not blown up. A driver's score becomes the avatar's by its
   offset from the driver's neutral in units of the driver's range, times the avatar's range, from the
   avatar's neutral (:func:`retarget`).
2. **The avatar's map** (:class:`ScoreMap`): its expression coefficients as a linear function of its own
   scores and their square roots (:func:`features`), a ridge regression over its training frames; what the
   scores leave unexplained (the part of the coefficients that follows the head's pose, docs/training.md) stays
   at its mean. Coefficients are clipped to the range of the avatar's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPREAD_PERCENTILES = (2.0, 98.0)
MIN_SPREAD = 0.05  # of a score's [0, 1]: below it, a score's range is taken as this (no blow-up of noise)
RIDGE = 0.1  # the map's ridge weight, relative to the mean variance of its features
LIVE_WINDOW = 1500  # frames a live driver's calibration remembers (a minute at 25 fps, :class:`LiveScores`)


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


def features(scores: np.ndarray) -> np.ndarray:
    """``(N, 52)`` scores -> ``(N, 104)``: the scores and their square roots. Most scores of a talking face are
    small (a jawOpen of 0.05 to 0.2), where the square root spreads them out: on the held-out frames of mt_wojtek
    and mt_duda the mouth's coefficient followed at 0.86 and 0.81 correlation with them, 0.72 and 0.78 without."""
    return np.concatenate([scores, np.sqrt(np.clip(scores, 0.0, None))], axis=-1)


@dataclass
class ScoreMap:
    """An avatar's coefficients from its scores: ``theta = mean + (features(scores) - feature_mean) @ weights``,
    clipped to ``[low, high]``, the range of its own. ``weights`` is ``(104, E)`` (:func:`features`)."""

    feature_mean: np.ndarray
    weights: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @staticmethod
    def fit(scores: np.ndarray, expressions: np.ndarray) -> "ScoreMap":
        """The ridge regression (:data:`RIDGE`) of ``(T, E)`` coefficients on the features of ``(T, 52)`` scores
        of the same frames."""
        x, expressions = features(scores.astype(np.float64)), expressions.astype(np.float64)
        feature_mean, mean = x.mean(0), expressions.mean(0)
        x, y = x - feature_mean, expressions - mean
        gram = x.T @ x
        ridge = RIDGE * max(float(np.trace(gram)) / len(gram), 1e-12)
        weights = np.linalg.solve(gram + ridge * np.eye(len(gram)), x.T @ y)
        return ScoreMap(feature_mean, weights, mean, expressions.min(0), expressions.max(0))

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """``(N, 52)`` scores -> ``(N, E)`` coefficients."""
        theta = self.mean + (features(scores.astype(np.float64)) - self.feature_mean) @ self.weights
        return np.clip(theta, self.low, self.high)


class LiveScores:
    """A webcam's scores, one frame at a time, into the avatar's coefficients: each frame calibrated by the frames
    seen since the start or the last :meth:`reset` (the last :data:`LIVE_WINDOW`), as ``render --drive``
    calibrates a driver by their whole video. The page does the same (use/web/live.js); this is its reference."""

    def __init__(self, score_map: ScoreMap, calibration: Calibration):
        self.score_map, self.calibration = score_map, calibration
        self.reset()

    def reset(self) -> None:
        self.seen: list[np.ndarray] = []

    def step(self, scores: np.ndarray) -> np.ndarray:
        """``(52,)`` scores -> ``(E,)`` coefficients."""
        self.seen = [*self.seen[-(LIVE_WINDOW - 1):], np.asarray(scores, np.float64)]
        driver = Calibration.of(np.stack(self.seen))
        return self.score_map(retarget(np.asarray(scores, np.float64)[None], driver, self.calibration))[0]

