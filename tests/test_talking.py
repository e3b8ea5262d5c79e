"""The built-in talking-astronaut clip: motion curves, landmark animation, the warp, determinism, faces."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from avatarmav.capture.config import TalkingConfig
from avatarmav.capture.talking import (
    FaceFrame,
    TalkingMotion,
    animate_landmarks,
    astronaut,
    paint_mouth,
    still_landmarks,
    talking_frames,
    talking_motion,
    warp_frame,
    write_talking_video,
)
from avatarmav.core.errors import AvatarMavError
from avatarmav.core.facemesh import CHIN, EYES, IRIS_START, LOWER_INNER_LIP, UPPER_INNER_LIP
from avatarmav.core.video import probe_video, read_frames

STILL = TalkingMotion(*([np.zeros(1)] * 7))  # one frame, every curve at rest


def only(**curves) -> TalkingMotion:
    """A one-frame motion with the given curves set and the rest at zero."""
    return TalkingMotion(**{name: np.array([curves.get(name, 0.0)]) for name in TalkingMotion.__dataclass_fields__})


# ---------------------------------------------------------------------------------------------- motion


def test_motion_is_deterministic_per_seed_and_differs_between_seeds():
    a, b, c = (talking_motion(TalkingConfig(seed=s)) for s in (3, 3, 4))
    for name in TalkingMotion.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.allclose(a.mouth, c.mouth)


def test_motion_curves_have_speech_blinks_and_bounded_head_motion():
    cfg = TalkingConfig(seed=0, seconds=10.0)
    m = talking_motion(cfg)
    assert len(m) == 250
    for curve in (m.mouth, m.blink, m.brow, m.smile):
        assert curve.min() >= 0.0 and curve.max() <= 1.0 and curve.max() > 0.5
    # syllables: local maxima of the mouth opening, 2-6 a second over the talking time
    peaks = np.sum((m.mouth[1:-1] > m.mouth[:-2]) & (m.mouth[1:-1] >= m.mouth[2:]) & (m.mouth[1:-1] > 0.2))
    assert 2 * cfg.seconds <= peaks <= 6 * cfg.seconds
    assert np.mean(m.mouth < 0.05) > 0.1  # pauses between phrases
    blinks = np.sum((m.blink[1:] > 0.9) & (m.blink[:-1] <= 0.9))
    assert 2 <= blinks <= 6
    for angles, limit in ((m.yaw, cfg.yaw_degrees), (m.pitch, cfg.pitch_degrees), (m.roll, cfg.roll_degrees)):
        assert np.abs(angles).max() <= 1.6 * limit and np.ptp(angles) > 0.5 * limit
        assert np.abs(np.diff(angles)).max() < 1.0  # degrees per frame: smooth head motion


# ---------------------------------------------------------------------------------------------- landmarks


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    return still_landmarks()


def test_still_landmarks_lie_on_the_face_of_the_photograph(points):
    assert points.shape == (478, 3)
    face = FaceFrame.of(points)
    assert 80 < face.height < 140  # the face of the 512 px photograph is about 106 px tall
    assert 170 < face.centre[0] < 280 and 80 < face.centre[1] < 160


def _animate(points, motion, cfg=TalkingConfig()):
    return animate_landmarks(points, cfg, motion, 0, astronaut().shape[0])


def test_a_still_motion_moves_no_control_point(points):
    source, target = _animate(points, STILL)
    np.testing.assert_allclose(target, source, atol=1e-9)


def test_mouth_opening_drops_the_jaw_and_leaves_the_eyes(points):
    cfg = TalkingConfig()
    source, target = _animate(points, only(mouth=1.0), cfg)
    drop = target[:, 1] - source[:, 1]
    face = FaceFrame.of(points)
    assert drop[CHIN] == pytest.approx(cfg.jaw_drop * face.height, rel=0.1)
    assert np.all(drop[list(LOWER_INNER_LIP[1:-1])] > 0.8 * cfg.jaw_drop * face.height)
    assert np.all(np.abs(drop[list(UPPER_INNER_LIP)]) < 1e-9)
    eyes = [i for upper, lower in EYES for i in upper + lower]
    assert np.abs(target[eyes] - source[eyes]).max() < 1e-9


def test_a_blink_closes_the_lid_gap_by_the_configured_share(points):
    cfg = TalkingConfig()
    source, target = _animate(points, only(blink=1.0), cfg)
    for upper, lower in EYES:
        mid_upper, mid_lower = upper[len(upper) // 2], lower[len(lower) // 2]
        before = source[mid_lower, 1] - source[mid_upper, 1]
        after = target[mid_lower, 1] - target[mid_upper, 1]
        assert after == pytest.approx((1 - cfg.blink_closure) * before, abs=0.3)


def test_yaw_turns_the_face_sideways_and_the_far_ring_stays(points):
    source, target = _animate(points, only(yaw=8.0))
    face_shift = (target[:IRIS_START] - source[:IRIS_START]).mean(axis=0)
    assert face_shift[0] < -2.0 and abs(face_shift[1]) < 1.0  # positive yaw: towards the image's left
    np.testing.assert_allclose(target[-40:], source[-40:])  # image border and far ring: fixed


# ---------------------------------------------------------------------------------------------- warping


def test_warp_with_unmoved_control_points_is_the_identity():
    image = astronaut()
    source = np.array([[0, 0], [511, 0], [0, 511], [511, 511], [256, 200], [100, 300]], float)
    out = warp_frame(image, source, source.copy())
    assert np.abs(out.astype(int) - image.astype(int)).max() <= 1


def test_warp_puts_the_content_of_a_source_point_at_its_target():
    image = astronaut()
    source = np.array([[0, 0], [511, 0], [0, 511], [511, 511], [256, 256], [120, 380]], float)
    shift = np.array([6.0, -4.0])  # a translation of every control point: the whole picture moves by it
    out = warp_frame(image, source, source + shift)
    inner = (slice(20, 490), slice(20, 490))
    moved = np.roll(image, (-4, 6), axis=(0, 1))
    assert np.abs(out[inner].astype(int) - moved[inner].astype(int)).mean() < 1.0
    assert np.abs(out[inner].astype(int) - image[inner].astype(int)).mean() > 5.0


def test_paint_mouth_darkens_only_the_opening(points):
    cfg = TalkingConfig()
    _, opened = _animate(points, only(mouth=1.0), cfg)
    _, closed = _animate(points, STILL, cfg)
    frame = np.full((512, 512, 3), 230, np.uint8)
    painted = paint_mouth(frame, opened[:IRIS_START], closed[:IRIS_START])
    dark = painted.mean(axis=2) < 150
    assert dark.sum() > 50
    rows, cols = np.nonzero(dark)
    lip_box = np.concatenate([opened[list(UPPER_INNER_LIP + LOWER_INNER_LIP)]])
    assert cols.min() >= lip_box[:, 0].min() - 1 and cols.max() <= lip_box[:, 0].max() + 1
    assert rows.min() >= closed[list(UPPER_INNER_LIP), 1].min() - 1
    assert rows.max() <= opened[list(LOWER_INNER_LIP), 1].max() + 1


# ---------------------------------------------------------------------------------------------- the clip


def test_the_clip_is_deterministic_for_a_seed():
    cfg = TalkingConfig(seed=2, seconds=0.4)
    a, b = list(talking_frames(cfg)), list(talking_frames(cfg))
    c = list(talking_frames(replace(cfg, seed=3)))
    assert len(a) == 10 and a[0].shape == (512, 512, 3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert any(np.abs(x.astype(int) - z.astype(int)).mean() > 0.5 for x, z in zip(a, c))


def test_write_talking_video_refuses_an_empty_clip(tmp_path):
    with pytest.raises(AvatarMavError, match="at least one frame"):
        write_talking_video(tmp_path / "x.mp4", TalkingConfig(seconds=0.01))
    assert not (tmp_path / "x.mp4").exists()


def test_a_face_is_detected_in_every_frame_of_the_default_clip(tmp_path):
    """The demo's clip as written (mp4, 8 s): mediapipe's face detector and FaceMesh find the face in each frame."""
    from avatarmav.capture.preprocess import FrameProcessor, detect_face, make_face_detector
    from avatarmav.capture.config import PreprocessConfig

    path = tmp_path / "clip.mp4"
    frames = write_talking_video(path, TalkingConfig(), progress=False)
    info = probe_video(path)
    assert frames == 200 and info.frame_count == 200 and (info.width, info.height) == (512, 512)
    cfg = PreprocessConfig(size=512)
    detected, meshed = 0, 0
    with make_face_detector(cfg) as detector, FrameProcessor(cfg) as processor:
        for _, rgb in read_frames(path):
            detected += detect_face(detector, rgb, cfg.detect_width) is not None
            meshed += not isinstance(processor.process(rgb), str)
    assert detected == meshed == frames
