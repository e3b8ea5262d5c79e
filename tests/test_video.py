"""Video I/O: probe, frame selection, writing (odd sizes), display rotation, and every file error."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from avatarmav.core.errors import VideoError
from avatarmav.core.video import (
    VideoInfo,
    apply_rotation,
    normalize_rotation,
    probe_video,
    read_frames,
    write_video,
)

# Non-square, so that width/height mix-ups show.
WIDTH, HEIGHT, N_FRAMES, FPS = 32, 24, 12, 12.5
SHARED_VIDEOS = Path(__file__).resolve().parents[2] / "shared" / "data" / "videos"


def level(i: int) -> int:
    """Grey level of test frame ``i``: 20 apart, far more than H.264's error on flat frames."""
    return 10 + 20 * i


def make_frames(n: int = N_FRAMES, width: int = WIDTH, height: int = HEIGHT) -> list[np.ndarray]:
    return [np.full((height, width, 3), level(i), np.uint8) for i in range(n)]


def frame_number(rgb: np.ndarray) -> int:
    """Recover the test frame number from the mean grey level."""
    return round((float(rgb.mean()) - 10) / 20)


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    assert write_video(path, make_frames(), FPS) == N_FRAMES
    return path


def write_raw(path: Path, frames: list[np.ndarray], rotation: int | None = None, faststart: bool = False) -> None:
    """Write an mp4 with PyAV directly: the index at the end (PyAV's default) and optional display rotation."""
    options = {"movflags": "+faststart"} if faststart else {}
    with av.open(str(path), "w", format="mp4", options=options) as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        if rotation is not None:
            stream.set_display_rotation(rotation)
        for i, rgb in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


# ---------------------------------------------------------------------------------------------- probe / read


def test_probe(video):
    info = probe_video(video)
    assert info == VideoInfo(path=str(video), width=WIDTH, height=HEIGHT, fps=FPS, frame_count=N_FRAMES,
                             rotation=0, duration_s=pytest.approx(N_FRAMES / FPS))


def test_read_all_frames_in_order(video):
    frames = list(read_frames(video))
    assert [i for i, _ in frames] == list(range(N_FRAMES))
    for i, rgb in frames:
        assert rgb.shape == (HEIGHT, WIDTH, 3) and rgb.dtype == np.uint8 and rgb.flags.c_contiguous
        assert frame_number(rgb) == i
        assert np.abs(rgb.astype(int) - level(i)).max() <= 4


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        ({"start": 3}, list(range(3, 12))),
        ({"stop": 4}, [0, 1, 2, 3]),
        ({"start": 2, "stop": 9, "stride": 3}, [2, 5, 8]),
        ({"start": 2, "stop": 8, "stride": 3}, [2, 5]),
        ({"stride": 5}, [0, 5, 10]),
        ({"start": 1, "stride": 4, "max_frames": 2}, [1, 5]),
        ({"max_frames": 20}, list(range(12))),
        ({"max_frames": 0}, []),
        ({"start": 5, "stop": 5}, []),
        ({"start": 30}, []),
        ({"start": 10, "stop": 99}, [10, 11]),
    ],
)
def test_frame_selection(video, kwargs, expected):
    frames = list(read_frames(video, **kwargs))
    assert [i for i, _ in frames] == expected
    assert [frame_number(rgb) for _, rgb in frames] == expected


@pytest.mark.parametrize(
    "kwargs", [{"start": -1}, {"stride": 0}, {"start": 5, "stop": 4}, {"max_frames": -1}]
)
def test_bad_arguments_raise_value_error_at_call(video, kwargs):
    with pytest.raises(ValueError):
        read_frames(video, **kwargs)


def test_iterator_can_be_closed_early(video):
    frames = read_frames(video)
    assert next(frames)[0] == 0
    frames.close()  # closes the container; must not raise


def test_stops_decoding_after_last_wanted_frame(tmp_path):
    """Frames before a corrupt tail read fine when ``stop`` ends before it: nothing past ``stop`` is decoded."""
    good = tmp_path / "good.mp4"
    # Noise, so that the frames (not the index) make up most of the file.
    noise = np.random.default_rng(0).integers(0, 256, (N_FRAMES, HEIGHT, WIDTH, 3), dtype=np.uint8)
    write_video(good, noise, FPS)
    data = good.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.8)])  # faststart: the index survives, the last frames do not
    decoded = []
    with pytest.raises(VideoError, match=r"decoding failed at frame \d+"):
        for i, _ in read_frames(cut):
            decoded.append(i)
    assert len(decoded) >= 2
    assert [i for i, _ in read_frames(cut, stop=len(decoded))] == decoded


# ---------------------------------------------------------------------------------------------- writing


@pytest.mark.parametrize("width, height", [(33, 24), (32, 25), (31, 23)])
def test_odd_sizes_are_padded(tmp_path, width, height):
    path = tmp_path / "odd.mp4"
    assert write_video(path, make_frames(3, width, height), 10) == 3
    info = probe_video(path)
    assert (info.width, info.height) == (width + width % 2, height + height % 2)
    frames = list(read_frames(path))
    assert [frame_number(rgb) for _, rgb in frames] == [0, 1, 2]
    # The padding repeats the edge, so it has the frame's colour rather than black.
    assert abs(int(frames[2][1][-1, -1].mean()) - level(2)) <= 4


def test_write_is_atomic_and_accepts_a_generator(tmp_path):
    path = tmp_path / "sub" / "gen.mp4"
    assert write_video(path, (f for f in make_frames(4)), 25) == 4
    assert sorted(p.name for p in path.parent.iterdir()) == ["gen.mp4"]  # no temporary left behind
    assert probe_video(path).fps == 25


def test_write_errors(tmp_path):
    path = tmp_path / "bad.mp4"
    with pytest.raises(ValueError, match="at least one frame"):
        write_video(path, [], 25)
    with pytest.raises(ValueError, match="uint8"):
        write_video(path, [np.zeros((8, 8, 3), np.float32)], 25)
    with pytest.raises(ValueError, match="size of the first"):
        write_video(path, [np.zeros((8, 8, 3), np.uint8), np.zeros((8, 10, 3), np.uint8)], 25)
    assert list(tmp_path.iterdir()) == []  # a failed write leaves nothing


# ---------------------------------------------------------------------------------------------- rotation


def test_rotation_helpers():
    assert [normalize_rotation(d) for d in (0, 90, -90, 180, -180, 270, 360, 89)] == [0, 90, 270, 180, 180, 270, 0, 90]
    a = np.arange(6).reshape(2, 3)
    # Counter-clockwise: the top row's right end becomes the top-left corner.
    assert apply_rotation(a, 90).tolist() == [[2, 5], [1, 4], [0, 3]]
    assert apply_rotation(a, 270).tolist() == [[3, 0], [4, 1], [5, 2]]
    assert apply_rotation(a, 180).tolist() == [[5, 4, 3], [2, 1, 0]]
    assert apply_rotation(a, -90).flags.c_contiguous


def marked_frames(n: int = 2, width: int = 32, height: int = 16) -> list[np.ndarray]:
    """Black frames with a white block in the top-left corner of the coded image."""
    frames = [np.zeros((height, width, 3), np.uint8) for _ in range(n)]
    for f in frames:
        f[:8, :8] = 255
    return frames


def bright_corner(rgb: np.ndarray) -> str:
    h, w = rgb.shape[:2]
    corners = {
        "top-left": rgb[:4, :4], "top-right": rgb[:4, w - 4:],
        "bottom-left": rgb[h - 4:, :4], "bottom-right": rgb[h - 4:, w - 4:],
    }
    return max(corners, key=lambda k: corners[k].mean())


@pytest.mark.skipif(not hasattr(av.video.stream.VideoStream, "set_display_rotation"),
                    reason="this PyAV cannot write a display matrix")
@pytest.mark.parametrize(
    "written, rotation, shape, corner",
    [
        (0, 0, (16, 32, 3), "top-left"),
        (90, 90, (32, 16, 3), "bottom-left"),  # a quarter turn counter-clockwise
        (-90, 270, (32, 16, 3), "top-right"),  # a quarter turn clockwise: a phone's "rotate=90"
        (180, 180, (16, 32, 3), "bottom-right"),
    ],
)
def test_display_rotation_is_applied(tmp_path, written, rotation, shape, corner):
    path = tmp_path / "rot.mp4"
    write_raw(path, marked_frames(), rotation=written)
    info = probe_video(path)
    assert (info.rotation, info.height, info.width) == (rotation, shape[0], shape[1])
    frames = list(read_frames(path))
    assert len(frames) == 2
    for _, rgb in frames:
        assert rgb.shape == shape and rgb.flags.c_contiguous
        assert bright_corner(rgb) == corner

    # Cross-check the direction against an independent reader: OpenCV's own FFmpeg auto-rotation.
    cv2 = pytest.importorskip("cv2")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1):
            pytest.skip("this OpenCV cannot auto-rotate videos")
        ok, bgr = cap.read()
    finally:
        cap.release()
    assert ok and bgr.shape == shape
    assert np.abs(bgr[..., ::-1].astype(int) - frames[0][1].astype(int)).max() <= 2


# ---------------------------------------------------------------------------------------------- file errors


def test_missing_file(tmp_path):
    with pytest.raises(VideoError, match="does not exist"):
        probe_video(tmp_path / "nope.mp4")
    with pytest.raises(VideoError, match="does not exist"):
        read_frames(tmp_path / "nope.mp4")


def test_folder(tmp_path):
    with pytest.raises(VideoError, match="is a folder"):
        probe_video(tmp_path)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.mp4"
    path.touch()
    with pytest.raises(VideoError, match="empty"):
        probe_video(path)


def test_text_file(tmp_path):
    path = tmp_path / "notes.mp4"
    path.write_text("this is not a video\n" * 20)
    with pytest.raises(VideoError, match="not a readable video"):
        probe_video(path)
    with pytest.raises(VideoError, match="not a readable video"):
        list(read_frames(path))


def test_still_image(tmp_path):
    from PIL import Image

    path = tmp_path / "face.png"
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(path)
    with pytest.raises(VideoError, match="still image"):
        probe_video(path)


def test_audio_only(tmp_path):
    path = tmp_path / "voice.m4a"
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream("aac", rate=16000)
        for i in range(3):
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            frame.sample_rate, frame.pts = 16000, i * 1024
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    with pytest.raises(VideoError, match="no video stream"):
        probe_video(path)


@pytest.mark.parametrize("faststart", [False, True])
def test_truncated_file(tmp_path, faststart):
    """The first half of an mp4: with the index last it has no streams, with it first the frames run out."""
    good = tmp_path / "good.mp4"
    write_raw(good, make_frames(), faststart=faststart)
    path = tmp_path / "half.mp4"
    data = good.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoError):
        probe_video(path)
        list(read_frames(path))


# ---------------------------------------------------------------------------------------------- real data


def test_shared_video():
    path = SHARED_VIDEOS / "mt_wojtek.mp4"
    if not path.exists():
        pytest.skip(f"{path.name}: ../shared/data/videos not present")
    info = probe_video(path)
    assert (info.width, info.height, info.fps, info.frame_count, info.rotation) == (512, 512, 25.0, 400, 0)
    frames = list(read_frames(path, stop=10, stride=5))
    assert [i for i, _ in frames] == [0, 5]
    assert all(rgb.shape == (512, 512, 3) and rgb.dtype == np.uint8 for _, rgb in frames)
