"""Per-frame preprocessing: crop geometry, the head crop of real videos, matte, neck cut, padding, overlay.

The video tests read the shared test videos (outside the repository) and skip when they are absent.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from avatarmav.capture.config import PreprocessConfig
from avatarmav.capture.preprocess import (
    CropBox,
    FrameProcessor,
    FrameResult,
    detect_face,
    draw_overlay,
    find_head_crop,
    keep_head,
    make_face_detector,
    neck_cut,
    robust_union,
    square_around,
)
from avatarmav.core.errors import PreprocessError
from avatarmav.core.facemesh import CHIN, FOREHEAD
from avatarmav.core.video import read_frames

VIDEOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "videos"
SIZE = 256


def video(name: str) -> Path:
    path = VIDEOS / name
    if not path.is_file():
        pytest.skip(f"test video {path} is absent (the shared test videos live outside the repository)")
    return path


def gradient(height: int = 256, width: int = 256) -> np.ndarray:
    """A face-free ``(H, W, 3)`` uint8 image."""
    ramp = np.linspace(0, 255, width, dtype=np.float32)[None, :, None]
    return np.broadcast_to(ramp, (height, width, 3)).astype(np.uint8)


class Processed:
    """Both passes over the first frames of a video, kept for several tests."""

    def __init__(self, name: str, max_frames: int, size: int = SIZE):
        self.cfg = PreprocessConfig(size=size, max_frames=max_frames)
        self.frames = list(read_frames(video(name), max_frames=max_frames))
        self.height, self.width = self.frames[0][1].shape[:2]
        self.crop, self.found = find_head_crop(iter(self.frames), self.cfg, source=name)
        with FrameProcessor(self.cfg) as processor:
            self.results = [processor.process_source(rgb, self.crop) for _, rgb in self.frames]

    @property
    def usable(self) -> list[FrameResult]:
        return [r for r in self.results if isinstance(r, FrameResult)]


@pytest.fixture(scope="module")
def wojtek() -> Processed:
    return Processed("mt_wojtek.mp4", 30)


@pytest.fixture(scope="module")
def duda() -> Processed:
    return Processed("mt_duda.mp4", 24)


@pytest.fixture(scope="module")
def obama() -> Processed:
    return Processed("styletalk_Obama_clip1.mp4", 20)


def pixel(image: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The pixel under a continuous ``(x, y)`` point."""
    return image[int(np.floor(point[1])), int(np.floor(point[0]))]


# ---------------------------------------------------------------------------------------------- crop geometry


@pytest.mark.parametrize("box", [CropBox(25.3, 18.7, 24.0), CropBox(-5.5, 7.25, 300.0)], ids=["up", "down"])
def test_crop_puts_a_source_point_where_to_crop_says(box: CropBox):
    # A dark 6x6 blob centred on source point (40, 30); its centroid in the crop must land on to_crop of it.
    # "up" upsamples 24 -> 64 (plain warp), "down" downsamples 300 -> 64 (the area-resize path).
    size = 64
    rgb = np.full((100, 120, 3), 255, np.uint8)
    rgb[27:33, 37:43] = 0
    cropped = box.crop(rgb, size)
    darkness = 255.0 - cropped[..., 0]
    vs, us = np.mgrid[0:size, 0:size] + 0.5
    centroid = np.array([(darkness * us).sum(), (darkness * vs).sum()]) / darkness.sum()
    np.testing.assert_allclose(centroid, box.to_crop(np.array([40.0, 30.0]), size), atol=0.15)
    point = np.array([[40.0, 30.0, 2.0]])  # z is scaled like x
    assert box.to_crop(point, size)[0, 2] == pytest.approx(2.0 * size / box.side)
    np.testing.assert_allclose(box.to_source(box.to_crop(point, size), size), point, atol=1e-9)


def test_crop_pads_white_and_coverage_marks_the_frame():
    box = CropBox(-10.0, 0.0, 40.0)  # 10 source px left of the frame, 20 px below it (frame is 30 x 20)
    rgb = np.zeros((20, 30, 3), np.uint8)
    cropped, cov = box.crop(rgb, 40), box.coverage(30, 20, 40)
    assert (cropped[:, :10] == 255).all() and (cropped[20:] == 255).all() and (cropped[:20, 10:] == 0).all()
    assert (cov[:, :10] == 0).all() and (cov[20:] == 0).all() and (cov[:20, 10:] == 1).all()
    assert not box.inside(30, 20) and CropBox(1.0, 1.0, 10.0).inside(30, 20)
    half = CropBox(-0.5, 0.0, 4.0).coverage(30, 20, 4)  # frame edge through the middle of pixel column 0
    np.testing.assert_allclose(half[0], [0.5, 1.0, 1.0, 1.0])


def test_robust_union_ignores_a_rare_outlier_box():
    rng = np.random.default_rng(0)
    boxes = np.array([100.0, 100.0, 200.0, 220.0]) + rng.uniform(-5, 5, (100, 4))
    boxes[17] = [900.0, 900.0, 1000.0, 1000.0]  # one wrong detection
    union = robust_union(boxes, 2.0)
    assert union[2] < 210 and union[3] < 230 and union[0] > 90 and union[1] > 90
    square = square_around(union)
    assert square.side == pytest.approx(max(union[2] - union[0], union[3] - union[1]))
    assert square.x0 <= union[0] and square.y0 <= union[1]
    assert square.x0 + square.side >= union[2] - 1e-9 and square.y0 + square.side >= union[3] - 1e-9


def test_neck_cut_follows_the_lower_outline_and_the_jaw_angles_beyond():
    # Landmarks on a U from (30, 60) down to the chin (50, 80) and up to (70, 60), forehead at (50, 0), the jaw
    # angles at (35, 68.75) (on the U) and (65, 64) (inside it). No margin, a 4 px ramp.
    xs = np.linspace(30, 70, 478)
    landmarks = np.stack([xs, 80 - 0.05 * (xs - 50) ** 2, np.zeros(478)], axis=1).astype(np.float32)
    landmarks[FOREHEAD], landmarks[CHIN] = (50, 0, 0), (50, 80, 0)
    landmarks[58], landmarks[288] = (35, 68.75, 0), (65, 64, 0)
    keep = neck_cut(landmarks, 100, PreprocessConfig(neck_margin=0.0, cut_ramp=4 / 100))
    assert keep[77, 50] == 1 and keep[82, 50] == 0 and 0 < keep[79, 50] < 1
    assert keep[72, 40] == 1 and keep[78, 40] == 0  # on the U: y(40) = 75
    assert keep[66, 5] == 1 and keep[71, 5] == 0  # left of the face: at the left jaw angle's height
    # between the outline's side (x 30, y 60) and the jaw angle (x 35) the U rises above the jaw angle's height:
    # the cut stays at that height there, with no notch (a seam of background) beside the face
    assert keep[66, 31] == 1 and keep[66, 34] == 1 and keep[71, 31] == 0
    assert keep[61, 95] == 1 and keep[67, 95] == 0  # right: at the right one's
    # A margin lowers the outline by margin x face height (forehead to chin: 80 px), not the sides.
    lowered = neck_cut(landmarks, 100, PreprocessConfig(neck_margin=0.1, cut_ramp=4 / 100))
    assert lowered[85, 50] == 1 and lowered[90, 50] == 0
    assert lowered[66, 5] == 1 and lowered[71, 5] == 0


def test_keep_head_drops_the_matte_parts_not_joined_to_the_face_and_wide_soft_bands():
    v, u = np.mgrid[:100, :100] + 0.5
    head = (u - 40) ** 2 + (v - 50) ** 2 < 20 ** 2
    alpha = head.astype(np.float32)
    strand = np.zeros_like(head)
    strand[40:44, 57:60] = True
    strand &= ~head  # a soft strand at the head's edge
    alpha[strand] = 0.3
    alpha[10:20, 80:90] = 1.0  # an opaque blob of background, apart from the head
    alpha[70:80, 85:95] = 0.4  # a soft one
    alpha[49:52, 60:80] = 0.5  # a wide unsure band from the head's edge (column 59) outwards
    landmarks = np.stack([40 + 10 * np.cos(np.arange(478)), 50 + 10 * np.sin(np.arange(478)),
                          np.zeros(478)], axis=1).astype(np.float32)
    kept = keep_head(alpha, landmarks, PreprocessConfig(keep_radius=3 / 100))
    np.testing.assert_array_equal(kept[head], 1.0)
    assert strand.sum() >= 6 and (kept[strand] == 0.3).all()
    assert kept[10:20, 80:90].max() == 0 and kept[70:80, 85:95].max() == 0
    band = kept[50, 60:80]  # kept within 3 px of the head, faded out to 0 at 6 px
    assert (band[:3] == 0.5).all() and 0 < band[3] < 0.5 and (band[6:] == 0).all()
    assert (np.diff(band) <= 0).all()
    # With the face nowhere opaque nothing can be told apart: the matte stays as it was.
    np.testing.assert_array_equal(keep_head(alpha * 0.4, landmarks, PreprocessConfig()), alpha * 0.4)


# ---------------------------------------------------------------------------------------------- real videos


def test_wojtek_crop_holds_the_head_in_every_frame(wojtek: Processed):
    assert all(wojtek.found.values()) and len(wojtek.found) == 30
    assert len(wojtek.usable) == 30, [r for r in wojtek.results if isinstance(r, str)]
    points = np.stack([r.landmarks for r in wojtek.usable])
    assert points.shape == (30, 478, 3) and points.dtype == np.float32
    assert points[..., :2].min() > 0.15 * SIZE and points[..., :2].max() < 0.85 * SIZE
    for r in wojtek.usable:  # the matte (hair included) never touches the crop's edges
        alpha = r.rgba[..., 3]
        assert alpha[:2].max() == 0 and alpha[-2:].max() == 0 and alpha[:, :2].max() == 0
        assert alpha[:, -2:].max() == 0


def test_wojtek_background_is_white_and_the_face_opaque(wojtek: Processed):
    for r in wojtek.usable:
        for corner in (r.rgba[:12, :12], r.rgba[:12, -12:], r.rgba[-12:, :12], r.rgba[-12:, -12:]):
            assert (corner[..., :3] == 255).all() and (corner[..., 3] == 0).all()
        for k in (1, 168, 200):  # nose tip, between the eyes, above the chin: inside the face
            assert pixel(r.rgba, r.landmarks[k])[3] == 255
    # The source background (light blue-grey) is not white: the compositing made it so.
    assert wojtek.frames[0][1][:20, :20].mean(axis=(0, 1)).min() < 245


def test_wojtek_neck_cut_removes_the_neck(wojtek: Processed):
    cfg = wojtek.cfg
    with FrameProcessor(cfg) as processor:
        for (_, rgb), r in list(zip(wojtek.frames, wojtek.results))[::10]:
            chin, face_height = r.landmarks[CHIN], np.linalg.norm(r.landmarks[FOREHEAD] - r.landmarks[CHIN])
            below = chin[:2] + [0.0, (cfg.neck_margin + 0.12) * face_height]
            above = chin[:2] - [0.0, 0.08 * face_height]
            assert below[1] < SIZE - 4
            assert pixel(r.rgba, below)[3] == 0 and (pixel(r.rgba, below)[:3] == 255).all()
            assert pixel(r.rgba, above)[3] == 255
            # Not a tautology: the segmentation alone calls that neck pixel foreground.
            mask = processor.segmenter.process(wojtek.crop.crop(rgb, SIZE)).segmentation_mask
            assert pixel(mask, below) > 0.5


def test_the_largest_of_two_faces_is_kept(wojtek: Processed):
    # The first frame at full size on the left, at half size on the right.
    rgb = wojtek.frames[0][1]
    canvas = np.full((512, 1024, 3), 255, np.uint8)
    canvas[:, :512] = rgb
    canvas[128:384, 640:896] = cv2.resize(rgb, (256, 256), interpolation=cv2.INTER_AREA)
    cfg = PreprocessConfig(detect_width=1024)
    with make_face_detector(cfg) as detector:
        assert len(detector.process(canvas).detections) == 2  # both faces are seen
        box = detect_face(detector, canvas, cfg.detect_width)
    assert box[2] < 512 and box[2] - box[0] > 150


def test_padding_below_a_truncated_frame_stays_transparent(wojtek: Processed):
    # Cut the frame just below the chin, as in a tight source video: the crop now reaches below the frame, and
    # the segmenter reads the white padding under the chin as more person.
    r0 = wojtek.usable[0]
    chin = wojtek.crop.to_source(r0.landmarks[CHIN, :2], SIZE)
    rows = int(chin[1]) + 8
    truncated = np.ascontiguousarray(wojtek.frames[0][1][:rows])
    pad_row = int(np.ceil(wojtek.crop.to_crop(np.array([0.0, rows]), SIZE)[1])) + 1
    with FrameProcessor(wojtek.cfg) as processor:
        result = processor.process_source(truncated, wojtek.crop)
        unmasked = processor.process(wojtek.crop.crop(truncated, SIZE))
    assert isinstance(result, FrameResult) and isinstance(unmasked, FrameResult)
    assert result.rgba[pad_row:, :, 3].max() == 0 and (result.rgba[pad_row:, :, :3] == 255).all()
    assert unmasked.rgba[pad_row:, :, 3].max() > 0  # what the coverage prevents


def test_duda_wide_shot_gets_a_small_crop_around_the_face(duda: Processed):
    assert (duda.width, duda.height) == (1920, 1080)
    assert duda.crop.inside(duda.width, duda.height) and duda.crop.side < 0.25 * duda.width
    # FaceMesh on the full frame misses frames 0-15; on the crop it finds every one.
    assert len(duda.usable) == len(duda.frames) == 24
    points = np.stack([r.landmarks for r in duda.usable])
    assert points[..., :2].min() > 0.15 * SIZE and points[..., :2].max() < 0.85 * SIZE
    # Landmarks mapped back lie in the right part of the source frame (the man sits left of centre).
    src = duda.crop.to_source(points[..., :2], SIZE)
    assert 700 < src[..., 0].min() and src[..., 0].max() < 1200 and 100 < src[..., 1].min()


def test_obama_crop_extends_beyond_the_frame_with_white_padding(obama: Processed):
    assert not obama.crop.inside(256, 256) and obama.crop.y0 < 0
    cov = obama.crop.coverage(256, 256, SIZE)
    outside = cov == 0
    assert outside.mean() > 0.05
    assert len(obama.usable) == 20
    for r in obama.usable:
        assert (r.rgba[outside][:, :3] == 255).all() and (r.rgba[outside][:, 3] == 0).all()
        assert pixel(r.rgba, r.landmarks[1])[3] == 255
    # The source background is busy, not white; inside the frame, away from the head, it is removed.
    r = obama.usable[0]
    assert obama.frames[0][1][5:25, 5:25].mean() < 200
    corner = obama.crop.to_crop(np.array([15.0, 15.0]), SIZE)
    assert cov[int(corner[1]), int(corner[0])] == 1 and pixel(r.rgba, corner)[3] == 0


# ---------------------------------------------------------------------------------------------- no face


def test_a_frame_without_a_face_gives_a_reason():
    with FrameProcessor(PreprocessConfig(size=SIZE)) as processor:
        assert processor.process(gradient()) == "no face"


def test_no_face_in_the_video_is_an_error():
    frames = [(i, gradient(180, 320)) for i in range(3)]
    with pytest.raises(PreprocessError, match="no face found in clip.mp4"):
        find_head_crop(iter(frames), PreprocessConfig(), source="clip.mp4")


def test_too_few_frames_with_a_face_is_an_error(wojtek: Processed):
    frames = wojtek.frames[:4] + [(100 + i, gradient()) for i in range(8)]
    with pytest.raises(PreprocessError, match="only 4 of 12 frames"):
        find_head_crop(iter(frames), PreprocessConfig(min_face_frames=10))
    crop, found = find_head_crop(iter(frames), PreprocessConfig(min_face_frames=4))
    assert sum(found.values()) == 4 and not found[100] and found[0]


def test_overlay_marks_landmarks_and_extra_points(wojtek: Processed):
    r = wojtek.usable[0]

    def count(image: np.ndarray, colour: list[int]) -> int:
        return int((image == colour).all(axis=-1).sum())

    out = draw_overlay(r.rgba, r.landmarks, extra_points=r.landmarks[:, :2] + [3.0, 0.0])
    plain = draw_overlay(r.rgba, r.landmarks)
    assert out.shape == (SIZE, SIZE, 3) and out.dtype == np.uint8
    assert count(out, [0, 200, 255]) > 300 and count(out, [255, 140, 0]) > 300  # landmarks, extra points
    assert count(plain, [255, 140, 0]) == 0 and count(r.rgba[..., :3], [255, 0, 255]) == 0
    assert count(plain, [255, 0, 255]) > 200  # the matte edge
