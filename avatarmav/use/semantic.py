"""Driving an avatar through ARKit's 52 blendshapes, the one space every person shares (docs/arkit.md).

Two steps, each fitted on a person's own video:

1. **Calibration** (:class:`Calibration`): the same score means different things on different faces (one
   person's open eyes read eyeBlink 0.1, another's 0.4). Each person's *neutral* is the median of each score
   over their video and their *ranges* its spreads below and above it (to the :data:`SPREAD_PERCENTILES`),
   each floored at :data:`MIN_SPREAD` so that a score the video hardly moves is not blown up. A driver's score
   becomes the avatar's by its offset from the driver's neutral in units of the driver's range on that side,
   times the avatar's range on that side, from the avatar's neutral (:func:`retarget`).
2. **The avatar's map** (:class:`ScoreMap`): its expression coefficients as a linear function of its own
   scores and their square roots (:func:`features`), a ridge regression over its training frames that
   penalises the scores naming a motion outright (:data:`LEADING`) less than the others, so that a blink is the
   blink scores' and not the other scores' that move with it on this face; the head's pose is taken out of
   both first (:meth:`ScoreMap.fit`). What the scores leave unexplained (the part of the coefficients that
   follows the head's pose, docs/training.md) stays at its mean. Coefficients are clipped to the range of the
   avatar's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.arkit import NAMES

SPREAD_PERCENTILES = (2.0, 98.0)
MIN_SPREAD = 0.05  # of a score's [0, 1]: below it, a range on either side is taken as this (no blow-up of noise)
RIDGE = 0.1  # the map's ridge weight of a score's feature, relative to the mean variance of its features
LEADING_RIDGE = 0.01  # the same of the :data:`LEADING` scores' features
# Scores that take what they share with the others (:meth:`ScoreMap.fit`): a face's tracker reads other scores
# along with these (mt_duda's browDown rises from 0.4 to 0.7 at his blinks, retalking_face4's stays at 0.02), and
# a map that shares a blink among them half-closes the eyes of a driver whose face does not read the same
# (docs/arkit.md, "Blinks").
LEADING = ("eyeBlinkLeft", "eyeBlinkRight", "jawOpen")
LIVE_WINDOW = 1500  # frames a live driver's calibration remembers (a minute at 25 fps, :class:`LiveScores`)


@dataclass
class Calibration:
    """One person's ``neutral`` ``(52,)`` of each score over their video and its spreads ``below`` and ``above``
    it ``(52,)``.

    Two spreads, not one: a score is one-sided (a shape at rest reads near its floor and an expression drives it
    up), so what lies below the neutral is the rest's jitter and what lies above it the expression, and the two
    differ from person to person. A blink is the case: retalking_face4's eyeBlinkLeft lies 0.09 below its
    neutral and 0.62 above it, mt_duda's 0.03 and 0.60, and one spread of both sides made the one's blink the
    other's half-closed eye (docs/arkit.md)."""

    neutral: np.ndarray
    below: np.ndarray
    above: np.ndarray

    @staticmethod
    def of(scores: np.ndarray) -> "Calibration":
        """The calibration of ``(T, 52)`` scores of one person's video."""
        low, neutral, high = np.percentile(scores, (SPREAD_PERCENTILES[0], 50.0, SPREAD_PERCENTILES[1]), axis=0)
        return Calibration(neutral, np.maximum(neutral - low, MIN_SPREAD), np.maximum(high - neutral, MIN_SPREAD))

    @property
    def spread(self) -> np.ndarray:
        """``(52,)`` each score's whole range, below and above the neutral."""
        return self.below + self.above


def retarget(scores: np.ndarray, driver: Calibration, avatar: Calibration) -> np.ndarray:
    """``(N, 52)`` driver scores -> the avatar's: the same offset from the neutral in units of each one's
    spread on that side of it, kept in [0, 1]."""
    offset = scores - driver.neutral
    scaled = np.where(offset > 0, offset / driver.above * avatar.above, offset / driver.below * avatar.below)
    return np.clip(avatar.neutral + scaled, 0.0, 1.0)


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
    def fit(scores: np.ndarray, expressions: np.ndarray, head: np.ndarray | None = None) -> "ScoreMap":
        """The ridge regression of ``(T, E)`` coefficients on the features of ``(T, 52)`` scores of the same
        frames, the :data:`LEADING` scores' features penalised by :data:`LEADING_RIDGE`, the others' by
        :data:`RIDGE`: where a leading score and another move together, the leading one takes the motion, and
        where they do not, each keeps its own (one fit, not one after the other: a jaw that happened to open
        with a smile in this video does not smile wherever another face opens its jaw). With the frames'
        ``(T, 3)`` ``head`` angles (yaw, pitch, roll), what goes with them linearly is taken out of both first:
        a face's scores move with its pose (a look down reads as a half blink) and so do its coefficients
        (docs/training.md), and a map that learnt one from the other would play a pose's deformation wherever
        another face blinks; the map is the scores' own effect at the mean pose."""
        x, expressions = features(scores.astype(np.float64)), expressions.astype(np.float64)
        feature_mean, mean = x.mean(0), expressions.mean(0)
        x, y = x - feature_mean, expressions - mean
        if head is not None:
            x, y = _without(x, head), _without(y, head)
        gram = x.T @ x
        leading = features(np.isin(NAMES, LEADING)[None].astype(np.float64))[0] > 0  # their features
        ridge = np.where(leading, LEADING_RIDGE, RIDGE)
        ridge = ridge * max(float(np.trace(gram)) / len(gram), 1e-12)
        weights = np.linalg.solve(gram + np.diag(ridge), x.T @ y)
        return ScoreMap(feature_mean, weights, mean, expressions.min(0), expressions.max(0))

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """``(N, 52)`` scores -> ``(N, E)`` coefficients."""
        theta = self.mean + (features(scores.astype(np.float64)) - self.feature_mean) @ self.weights
        return np.clip(theta, self.low, self.high)


def _without(values: np.ndarray, covariates: np.ndarray) -> np.ndarray:
    """Centred ``(T, F)`` ``values`` less their least-squares fit on ``(T, K)`` ``covariates`` (and a constant)."""
    centred = covariates - covariates.mean(0)
    return values - centred @ np.linalg.lstsq(centred, values, rcond=None)[0]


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

