"""What a clip shows its avatar (capture/coverage.py): blinks, mouth, head turn and length counted on faces whose
lids, lips and pose are set by hand, and the advice that follows."""

import numpy as np
import pytest

from avatarmav.capture.coverage import MIN_MOUTH_OPEN, clip_coverage, cut_off
from avatarmav.capture.talking import still_landmarks
from avatarmav.core.facemesh import INNER_LIP_PAIRS, LID_PAIRS, MOUTH_CORNERS, mouth_openness
from avatarmav.core.geometry import head_rotations

FPS = 25.0


def faces(frames: int, closed: list[int] = (), open_mouth: dict[int, float] | None = None) -> np.ndarray:
    """``(frames, 478, 3)``: the still's landmarks with both eyes shut in ``closed`` frames and the inner lips
    apart by ``share`` of the mouth's width in ``open_mouth``'s frames, together in the others (the astronaut
    smiles with her mouth open)."""
    still = still_landmarks().astype(np.float64)
    points = np.repeat(still[None], frames, axis=0)
    for frame in closed:
        for pairs in LID_PAIRS:
            for upper, lower in pairs:
                points[frame, upper] = points[frame, lower]
    width = np.linalg.norm(still[MOUTH_CORNERS[0], :2] - still[MOUTH_CORNERS[1], :2])
    for frame in range(frames):
        share = (open_mouth or {}).get(frame, 0.0)
        gap = mouth_openness(points[frame]) * width
        for upper, lower in INNER_LIP_PAIRS:
            points[frame, lower, 1] += share * width - gap
    return points


def turning(frames: int, degrees: float) -> np.ndarray:
    """``(frames, 3, 3)`` head rotations whose yaw goes evenly from ``-degrees / 2`` to ``+degrees / 2``."""
    yaw = np.radians(np.linspace(-degrees / 2, degrees / 2, frames))
    return head_rotations(np.stack([yaw, np.zeros(frames), np.zeros(frames)], 1))


def test_a_clip_that_shows_enough_gets_no_advice():
    frames = int(16 * FPS)
    mouth = {i: 0.3 for i in range(0, frames, 5)}  # open in a fifth of the frames
    shown = clip_coverage(faces(frames, closed=[10, 11, 12, 100, 101], open_mouth=mouth), turning(frames, 40), FPS)
    assert shown["seconds"] == 16.0 and shown["blinks"] == 2 and shown["closed_frames"] == 5
    assert shown["mouth_open_p95"] == pytest.approx(0.3, abs=1e-3)  # the lips part in y; the gap is in x and y
    assert shown["yaw_range_deg"] == pytest.approx(36.0, abs=0.2)  # 5th to 95th percentile of 40 degrees
    assert shown["pitch_range_deg"] == pytest.approx(0.0, abs=1e-6)
    assert shown["advice"] == []


def test_a_short_still_clip_is_told_what_it_lacks():
    frames = int(6 * FPS)
    shown = clip_coverage(faces(frames, open_mouth={3: 0.4}), turning(frames, 4), FPS)  # one frame: not 5 %
    assert shown["blinks"] == 0 and shown["mouth_open_p95"] < MIN_MOUTH_OPEN
    short, blinks, mouth, turn = shown["advice"]
    assert "6.0 s to learn from" in short and "under 15 s" in short
    assert "will not blink" in blinks
    assert "hardly opens" in mouth and "will not open it wider" in mouth
    assert "turns by 4 degrees" in turn  # 3.6, rounded


def test_a_blink_at_the_first_frame_counts():
    frames = int(20 * FPS)
    shown = clip_coverage(faces(frames, closed=[0, 1], open_mouth={i: 0.2 for i in range(0, frames, 2)}),
                          turning(frames, 30), FPS)
    assert shown["blinks"] == 1 and shown["advice"] == []


def test_a_head_the_video_cuts_off_at_its_top_is_said():
    """A head crop padded above and to the left of the video's frame (its pixels within the frame: rows 10 on,
    columns 5 on); the head reaches the frame's top in 30 of 100 frames and its left edge in 5: the top is said,
    the left (5 %) is not, and the right and the bottom, which the crop does not pass, are not measured."""
    alphas = np.zeros((100, 40, 40), np.uint8)
    alphas[:, 14:36, 8:30] = 255  # the head, within the frame
    alphas[:30, 10:14, 12:20] = 255  # hair up to the frame's top
    alphas[:5, 20:24, 5:8] = 200  # an ear at its left edge
    alphas[:, 0:10, :] = 0  # the padding
    cut = cut_off(alphas, (5, 10, 40, 40))
    assert cut == {"top": 0.3, "left": 0.05}
    frames = int(20 * FPS)
    shown = clip_coverage(faces(frames, closed=[0, 1], open_mouth={i: 0.2 for i in range(0, frames, 2)}),
                          turning(frames, 30), FPS, cut)
    assert shown["cut_off"] == cut and len(shown["advice"]) == 1
    assert "cuts the head off at its top (30% of the frames)" in shown["advice"][0]
    assert cut_off(alphas, (0, 0, 40, 40)) == {}  # a crop within the frame: nothing cut by the video
