"""What a clip shows its avatar: how many seconds it learns from, how often the eyes close, how wide the mouth
opens, how far the head turns, whether the video's frame cuts the head off; and, where that is too little, what
to tell the person who recorded it.

An avatar does only what its training frames show: a clip without a blink gives an avatar that cannot close its
eyes, a clip where the mouth stays shut one that cannot open it, and a few seconds give too few frames for
either to be learnt well (docs/preprocessing.md, "What the clip shows"). Preprocessing writes this into its
report (``coverage``); ``preprocess``, ``run`` and the report say the advice.
"""

from __future__ import annotations

import numpy as np

from ..core.facemesh import closed_threshold, eye_openness, mouth_openness
from ..core.geometry import head_angles
from .preprocessreport import Coverage

MIN_SECONDS = 15.0  # of training frames; below, the avatar is softer and its mouth follows less
MIN_MOUTH_OPEN = 0.1  # the mouth's openness (inner-lip gap over width) that 5 % of the frames should exceed
MIN_TURN_DEGREES = 10.0  # the head's yaw between its 5th and 95th percentile
TURN_PERCENTILES = (5, 95)
CUT_SHARE = 0.1  # of the frames whose head reaches a side of the video's frame, from which the advice says it


def cut_off(alphas: np.ndarray, observed: tuple[int, int, int, int]) -> dict[str, float]:
    """The share of frames whose head (``(N, H, W)`` uint8 alpha at least half) reaches the video frame's top,
    left or right edge, for each of those edges that lies inside the head crop (``observed``: the crop's pixels
    within the frame, as slice bounds ``u0, v0, u1, v1``): there the head goes on beyond what the video saw. The
    bottom is left out: the neck is cut below the jaw whether the frame goes on or not."""
    u0, v0, u1, v1 = observed
    head = alphas >= 128
    edges = {"top": (v0 > 0, head[:, v0, u0:u1]), "left": (u0 > 0, head[:, v0:v1, u0]),
             "right": (u1 < alphas.shape[2], head[:, v0:v1, u1 - 1])}
    return {side: round(float(line.any(axis=1).mean()), 3) for side, (inside, line) in edges.items() if inside}


def clip_coverage(landmarks: np.ndarray, rotations: np.ndarray, fps: float,
                  cut: dict[str, float] | None = None) -> Coverage:
    """What the training frames show. ``landmarks``: ``(N, 478, 2+)`` face-mesh landmarks (any pixel scale);
    ``rotations``: ``(N, 3, 3)`` head rotations (canonical -> camera); ``fps``: the frames' rate; ``cut``: what
    :func:`cut_off` says of the frames, when known.

    Returns ``seconds``, ``closed_frames`` and ``blinks`` (runs of closed frames), ``mouth_open_p95``,
    ``yaw_range_deg`` and ``pitch_range_deg`` (5th to 95th percentile), ``cut_off`` (``cut``, when given), and
    ``advice``: one sentence per thing the clip shows too little of (empty when it shows enough)."""
    eyes = eye_openness(landmarks)
    closed = eyes < closed_threshold(eyes)
    blinks = int(closed[0]) + int(np.sum(closed[1:] & ~closed[:-1]))
    mouth = float(np.percentile(mouth_openness(landmarks), 95))
    yaw, pitch = (float(np.ptp(np.percentile(np.degrees(angle), TURN_PERCENTILES)))
                  for angle in head_angles(rotations)[:, :2].T)
    seconds = len(landmarks) / fps
    advice = []
    if seconds < MIN_SECONDS:
        advice.append(f"the clip gives {seconds:.1f} s to learn from (the last part is held out to score it): "
                      f"under {MIN_SECONDS:.0f} s the avatar is softer and its mouth follows less; 20-60 s work best")
    if not blinks:
        advice.append("the eyes never close in the frames learnt from: the avatar will not blink; blink a few times")
    if mouth < MIN_MOUTH_OPEN:
        advice.append(f"the mouth hardly opens (at most {mouth:.2f} of its width in 95 % of the frames): the "
                      "avatar will not open it wider; talk, or open the mouth now and then")
    if yaw < MIN_TURN_DEGREES:
        advice.append(f"the head turns by {yaw:.0f} degrees: views further to the side are guesses; turn the head "
                      "slowly left and right")
    sides = [f"{side} ({share:.0%} of the frames)" for side, share in (cut or {}).items() if share >= CUT_SHARE]
    if sides:
        advice.append(f"the video's frame cuts the head off at its {' and '.join(sides)}: the avatar learns the head "
                      "as the frame cuts it, with nothing beyond the edge; keep the whole head, hair included, in view")
    return {"seconds": round(seconds, 2), "closed_frames": int(closed.sum()), "blinks": blinks,
            "mouth_open_p95": round(mouth, 4), "yaw_range_deg": round(yaw, 1), "pitch_range_deg": round(pitch, 1),
            **({} if cut is None else {"cut_off": cut}), "advice": advice}
