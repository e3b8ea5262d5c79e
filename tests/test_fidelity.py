"""The expression fidelity measures (fidelity.py): openness from landmarks, the sequence measures, and the whole
measure on frames of the built-in talking clip whose blinks and mouth openings are known."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from avatarmav.capture.config import TalkingConfig
from avatarmav.capture.talking import talking_frames, talking_motion
from avatarmav.core.facemesh import (
    EYE_CORNERS,
    INNER_LIP_PAIRS,
    LEFT_SIDE,
    LID_PAIRS,
    MOUTH_CORNERS,
    RIGHT_SIDE,
    eye_openness,
    gaze,
    mouth_openness,
)
from avatarmav.use.fidelity import FrameFidelity, compare, fidelity_meter, landmark_error_pct, summarise


def face(eye_gap: float, mouth_gap: float) -> np.ndarray:
    """``(478, 3)`` landmarks: eyes 10 px wide with lids ``eye_gap`` apart, a 40 px mouth open by ``mouth_gap``."""
    points = np.zeros((478, 3))
    for eye, x0 in ((0, 20.0), (1, 70.0)):
        (a, b) = EYE_CORNERS[eye]
        points[a, :2], points[b, :2] = (x0, 50.0), (x0 + 10.0, 50.0)
        for i, (upper, lower) in enumerate(LID_PAIRS[eye]):
            x = x0 + 2.5 * (i + 1)
            points[upper, :2], points[lower, :2] = (x, 50.0 - eye_gap / 2), (x, 50.0 + eye_gap / 2)
        points[468 + 5 * eye, :2] = (x0 + 5.0, 50.0)
    points[MOUTH_CORNERS[0], :2], points[MOUTH_CORNERS[1], :2] = (30.0, 90.0), (70.0, 90.0)
    for i, (upper, lower) in enumerate(INNER_LIP_PAIRS):
        x = 45.0 + 5 * i
        points[upper, :2], points[lower, :2] = (x, 90.0 - mouth_gap / 2), (x, 90.0 + mouth_gap / 2)
    points[RIGHT_SIDE, :2], points[LEFT_SIDE, :2] = (0.0, 50.0), (100.0, 50.0)
    return points


def test_openness_is_the_gap_over_the_width():
    points = face(eye_gap=3.0, mouth_gap=8.0)
    assert eye_openness(points) == pytest.approx(0.3)
    assert eye_openness(points, 0) == eye_openness(points, 1) == pytest.approx(0.3)
    assert mouth_openness(points) == pytest.approx(0.2)
    assert gaze(points) == pytest.approx([0.0, 0.0])
    points[[468, 473], 0] += 2.0  # both irises look 2 px to the image's right: a fifth of the eye's width
    assert gaze(points) == pytest.approx([0.2, 0.0])
    batch = np.stack([face(1.0, 0.0), face(2.0, 4.0)])
    assert eye_openness(batch) == pytest.approx([0.1, 0.2]) and mouth_openness(batch) == pytest.approx([0.0, 0.1])


def test_landmark_error_ignores_a_common_offset_and_scales_with_the_face_width():
    reference = face(3.0, 8.0)
    assert landmark_error_pct(reference + [5.0, -3.0, 0.0], reference) == pytest.approx(0.0, abs=1e-9)
    moved = reference.copy()
    moved[::2, 0] += 1.0  # half the points 1 px right, half not: 0.5 px from the mean offset each
    assert landmark_error_pct(moved, reference) == pytest.approx(0.5, rel=0.01)  # of a 100 px face


def sequence(eye_gt, eye_render, mouth_gt=None, mouth_render=None) -> list[FrameFidelity]:
    mouth_gt = mouth_gt if mouth_gt is not None else np.linspace(0.0, 0.3, len(eye_gt))
    mouth_render = mouth_render if mouth_render is not None else mouth_gt
    return [FrameFidelity(e, m, r, mr, None if r is None else 0.5)
            for e, r, m, mr in zip(eye_gt, eye_render, mouth_gt, mouth_render)]


def test_a_faithful_render_scores_full_marks():
    eye = np.array([0.3, 0.31, 0.05, 0.29, 0.3, 0.04, 0.32, 0.3])
    s = summarise(sequence(eye, eye))
    assert s["eye_corr"] == pytest.approx(1.0) and s["eye_amplitude"] == pytest.approx(1.0)
    assert s["blink_recall"] == 1.0 and s["closed_frames"] == 2
    assert s["mouth_corr"] == pytest.approx(1.0) and s["mouth_amplitude"] == pytest.approx(1.0)
    assert s["landmark_error_pct"] == 0.5 and s["face_missed"] == 0 and s["fidelity_frames"] == 8


def test_eyes_that_stay_open_or_half_close_are_caught():
    eye = np.array([0.3, 0.31, 0.05, 0.29, 0.3, 0.04, 0.32, 0.3])
    still = summarise(sequence(eye, np.full(8, 0.3)))
    assert still["eye_corr"] == 0.0 and still["eye_amplitude"] == 0.0 and still["blink_recall"] == 0.0
    half = summarise(sequence(eye, 0.3 - 0.5 * (0.3 - eye)))  # closes halfway: in step, half the range
    assert half["eye_corr"] == pytest.approx(1.0) and half["eye_amplitude"] == pytest.approx(0.5, abs=0.02)
    assert half["blink_recall"] == 0.0  # 0.17 is above half the median (0.15): not closed
    one = summarise(sequence(eye, np.where(np.arange(8) == 2, 0.05, 0.3)))
    assert one["blink_recall"] == 0.5


def test_another_persons_face_closes_its_eyes_by_its_own_openness():
    driver = np.array([0.22, 0.21, 0.05, 0.23, 0.22, 0.04, 0.22, 0.21])  # closed under 0.11
    render = np.array([0.34, 0.33, 0.15, 0.35, 0.34, 0.24, 0.34, 0.33])  # a wider eye: closed under 0.17
    assert summarise(sequence(driver, render))["blink_recall"] == 0.0  # by the driver's eye: 0.15 is open
    assert summarise(sequence(driver, render), own_eyes=True)["blink_recall"] == 0.5  # 0.24 is not closed


def test_a_render_without_a_face_is_a_miss_not_a_skip():
    eye = np.array([0.3, 0.31, 0.05, 0.29, 0.3, 0.04, 0.32, 0.3])
    render = [0.3, 0.31, None, 0.29, 0.3, 0.04, 0.32, None]
    s = summarise(sequence(eye, render, mouth_render=[None if r is None else m
                                                       for r, m in zip(render, np.linspace(0.0, 0.3, 8))]))
    assert s["face_missed"] == 2
    assert s["blink_recall"] == 0.5  # the missed closed frame is not caught
    assert s["eye_corr"] < 0.9 and s["mouth_corr"] < 0.9  # skipping the misses would have scored about 1
    assert s["eye_amplitude"] <= 1.0 + 1e-9  # a miss never adds range
    assert s["landmark_error_pct"] == 0.5  # over the frames with a face
    assert compare(None, face(3.0, 8.0)).eye_render is None


def test_no_reference_variation_or_no_frames_gives_no_score():
    flat = summarise(sequence(np.full(5, 0.3), np.full(5, 0.3), np.full(5, 0.1), np.full(5, 0.1)))
    assert flat["eye_corr"] is None and flat["eye_amplitude"] is None and flat["blink_recall"] is None
    empty = summarise([])
    assert empty["eye_corr"] is None and empty["landmark_error_pct"] is None and empty["fidelity_frames"] == 0


# ---------------------------------------------------------------------------------------------- on images

CLIP = TalkingConfig(seconds=3.0)  # its first blink starts between 0.3 and 2.3 s, its first phrase by 0.4 s


@pytest.fixture(scope="module")
def clip_frames() -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The talking clip's frames, and the same clip with the blinks taken out (everything else equal)."""
    return list(talking_frames(CLIP)), list(talking_frames(replace(CLIP, blink_closure=0.0)))


def measure(renders, references) -> list[FrameFidelity]:
    with fidelity_meter() as measure_pair:
        return [measure_pair(r, g) for r, g in zip(renders, references)]


def test_the_measure_follows_the_clips_known_blinks_and_mouth(clip_frames):
    frames, _ = clip_frames
    motion = talking_motion(CLIP)
    measured = measure(frames, frames)
    assert all(m is not None for m in measured)
    eye = np.array([m.eye_gt for m in measured])
    mouth = np.array([m.mouth_gt for m in measured])
    assert np.corrcoef(eye, -motion.blink)[0, 1] > 0.7
    assert np.corrcoef(mouth, motion.mouth)[0, 1] > 0.8
    s = summarise(measured)  # a render identical to its ground truth
    assert s["eye_corr"] == pytest.approx(1.0) and s["landmark_error_pct"] == pytest.approx(0.0, abs=1e-6)
    # mediapipe reads the warped lids of the clip's blinks as at most half closed: no frame counts as closed
    # (closed frames are tested on landmark sequences above)


def test_a_render_that_does_not_blink_scores_low_on_the_eyes_only(clip_frames):
    frames, no_blinks = clip_frames
    s = summarise(measure(no_blinks, frames))
    assert s["eye_amplitude"] < 0.4 and s["eye_corr"] < 0.6  # what is left is the head's motion
    assert s["mouth_corr"] > 0.9
    assert s["landmark_error_pct"] < 1.0  # the same face otherwise


def test_a_blank_render_is_a_miss(clip_frames):
    frames, _ = clip_frames
    blank = np.full_like(frames[0], 255)
    s = summarise(measure([blank] * 4 + frames[4:], frames))
    assert s["face_missed"] == 4 and s["fidelity_frames"] == len(frames)
