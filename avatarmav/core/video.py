"""Video I/O with PyAV: probe a file, stream its frames as RGB arrays, write an mp4.

Reading is streamed: one decoded frame is held at a time, whatever the length of the video. Every problem
with a file (missing, not a video, undecodable) raises :class:`VideoError` with a one-line message; bad
arguments from the calling code raise ``ValueError``.

Rotation: phones store portrait videos as landscape frames plus a display matrix. PyAV reports its
rotation as ``frame.rotation``, the angle in degrees by which the frame must be rotated **counter-clockwise**
to be displayed upright (``av_display_rotation_get``; -90 for a classic ``rotate=90`` phone tag, which means
a clockwise quarter turn). We normalise it to 0/90/180/270 and apply it with ``np.rot90(rgb, rotation // 90)``,
numpy's counter-clockwise rotation. This matches what ``ffmpeg`` itself inserts when auto-rotating
(``transpose=cclock`` for 90, ``transpose=clock`` for 270) and OpenCV's auto-rotation; tests/test_video.py
checks it on files with a display matrix. Mirroring flips in the display matrix are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Iterator

import av
import numpy as np

from .errors import VideoError
from .fileio import atomic_path, require_utf8_name

# Codecs tried in order for writing: H.264 when this PyAV build has it, else the always-built-in MPEG-4 part 2.
_WRITE_CODECS = ("libx264", "mpeg4")
# what a folder of videos is taken to hold (avatarmav batch FOLDER): the containers phones, webcams and cameras write
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".mkv", ".webm", ".avi", ".mts", ".3gp", ".mpg", ".mpeg", ".wmv")
# Demuxers that open a single still image as a one-frame "video".
_IMAGE_FORMATS = ("image2", "image2pipe")
# Errors PyAV raises for unreadable or corrupt files (InvalidDataError, EOFError, ... derive from FFmpegError).
_AV_ERRORS = (av.FFmpegError, OSError)


@dataclass(frozen=True)
class VideoInfo:
    """What :func:`probe_video` learns about a video.

    Attributes:
        path: the file.
        width, height: display size in pixels, i.e. after ``rotation`` is applied.
        fps: average frame rate.
        frame_count: number of frames stated by the container header, None when it states none.
        rotation: counter-clockwise display rotation in degrees, one of 0, 90, 180, 270.
        duration_s: duration in seconds from the header, None when unknown.
    """

    path: str
    width: int
    height: int
    fps: float
    frame_count: int | None
    rotation: int
    duration_s: float | None


# ---------------------------------------------------------------------------------------------- rotation


def normalize_rotation(degrees: float) -> int:
    """Map a display rotation in degrees (PyAV gives [-180, 180]) to 0, 90, 180 or 270.

    Odd angles snap to the nearest quarter turn; frames can only be rotated by quarter turns.
    """
    return int(round(degrees / 90.0)) % 4 * 90


def apply_rotation(rgb: np.ndarray, rotation: int) -> np.ndarray:
    """Rotate a coded ``H x W x C`` frame counter-clockwise by ``rotation`` degrees (0/90/180/270).

    Returns a C-contiguous array, ``W x H x C`` for 90 and 270.
    """
    k = normalize_rotation(rotation) // 90
    return np.ascontiguousarray(np.rot90(rgb, k) if k else rgb)


# ---------------------------------------------------------------------------------------------- reading


def check_video_file(path: Path) -> None:
    """Reject what cannot be a video before handing it to FFmpeg, whose messages are cryptic: a name that is not
    UTF-8 (it goes into JSON and HTML), a missing file, a folder, a pipe or device, an empty file."""
    require_utf8_name(path, VideoError)
    if not path.exists():
        raise VideoError(f"video {path} does not exist")
    if path.is_dir():
        raise VideoError(f"{path} is a folder, not a video file")
    if not path.is_file():
        raise VideoError(f"{path} is not a regular file (a pipe or a device): give the video file itself")
    if path.stat().st_size == 0:
        raise VideoError(f"video {path} is empty (0 bytes)")


def _is_still_image(container: av.container.InputContainer) -> bool:
    """True for a single picture (PNG, JPEG, ...), which FFmpeg opens as a one-frame stream."""
    name = container.format.name
    return name in _IMAGE_FORMATS or name.endswith("_pipe")


def _open(path: Path) -> av.container.InputContainer:
    """Open ``path`` for reading; the caller must close the container (use it as a context manager)."""
    check_video_file(path)
    try:
        container = av.open(str(path), mode="r")
    except _AV_ERRORS as exc:
        raise VideoError(f"{path} is not a readable video ({_reason(exc)})") from None
    if _is_still_image(container):
        container.close()
        raise VideoError(f"{path} is a still image, not a video")
    if not container.streams.video:
        # An mp4 cut before its index (the moov atom, written last) opens with no or only a data stream.
        hint = " (audio only)" if container.streams.audio else " (it may be truncated, or not a video)"
        container.close()
        raise VideoError(f"{path} holds no video stream{hint}")
    return container


def _reason(exc: BaseException) -> str:
    """FFmpeg's message without the file name PyAV appends, kept to one line."""
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return " ".join(str(text).split())


def _fps(stream: av.video.stream.VideoStream) -> float | None:
    rate = stream.average_rate or stream.guessed_rate or stream.base_rate
    return float(rate) if rate else None


def _duration_s(container: av.container.InputContainer, stream: av.video.stream.VideoStream) -> float | None:
    if stream.duration and stream.time_base:
        return float(stream.duration * stream.time_base)
    if container.duration:
        return container.duration / av.time_base
    return None


def probe_video(path: str | Path) -> VideoInfo:
    """Read a video's header and decode its first frame (to learn the rotation and prove it decodes)."""
    path = Path(path)
    with _open(path) as container:
        stream = container.streams.video[0]
        try:
            first = next(container.decode(stream), None)
        except _AV_ERRORS as exc:
            raise VideoError(f"{path}: cannot decode the first video frame ({_reason(exc)})") from None
        if first is None:
            raise VideoError(f"{path} holds no decodable video frames")
        fps = _fps(stream)
        if fps is None:
            raise VideoError(f"{path}: the video stream states no frame rate")
        rotation = normalize_rotation(first.rotation)
        width, height = first.width, first.height
        if rotation in (90, 270):
            width, height = height, width
        return VideoInfo(
            path=str(path),
            width=width,
            height=height,
            fps=fps,
            frame_count=stream.frames or None,
            rotation=rotation,
            duration_s=_duration_s(container, stream),
        )


def _check_range(start: int, stop: int | None, stride: int, max_frames: int | None) -> None:
    if start < 0:
        raise ValueError(f"start must be >= 0, got {start}")
    if stop is not None and stop < start:
        raise ValueError(f"stop ({stop}) must be >= start ({start})")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if max_frames is not None and max_frames < 0:
        raise ValueError(f"max_frames must be >= 0, got {max_frames}")


def _last_index(start: int, stop: int | None, stride: int, max_frames: int | None) -> int | None:
    """Index of the last frame that can be yielded (-1: none can), None when only the end of the file bounds it."""
    last = None
    if stop is not None:
        last = stop - 1 - (stop - 1 - start) % stride if stop > start else -1
    if max_frames is not None:
        capped = start + (max_frames - 1) * stride if max_frames > 0 else -1
        last = capped if last is None else min(last, capped)
    return last


def read_frames(
    path: str | Path,
    start: int = 0,
    stop: int | None = None,
    stride: int = 1,
    max_frames: int | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Stream the frames ``start <= index < stop`` with ``(index - start) % stride == 0``, at most ``max_frames``.

    Yields ``(index, rgb)``: ``index`` is the 0-based position of the frame in the order the decoder returns
    frames (presentation order), ``rgb`` an ``H x W x 3`` uint8 C-contiguous array, already rotated for
    display (see the module docstring). Frames in between are decoded (inter-coded video needs them) but
    not converted; decoding stops after the last frame that can be yielded.

    Arguments (``ValueError``) and the path (:class:`VideoError`) are checked at the call; the file is opened
    at the first ``next()`` and closed when the iterator ends or is closed. Iterating raises
    :class:`VideoError` when the file cannot be read, fails to decode part-way, or holds no frame at all.
    """
    _check_range(start, stop, stride, max_frames)
    path = Path(path)
    check_video_file(path)
    return _decode(path, start, stride, _last_index(start, stop, stride, max_frames))


def _decode(path: Path, start: int, stride: int, last: int | None) -> Iterator[tuple[int, np.ndarray]]:
    """The generator behind :func:`read_frames`; ``last`` as returned by :func:`_last_index`."""
    if last is not None and last < start:
        return
    with _open(path) as container:
        frames = container.decode(container.streams.video[0])
        index = -1
        while last is None or index < last:
            try:
                frame = next(frames, None)
            except _AV_ERRORS as exc:
                raise VideoError(f"{path}: decoding failed at frame {index + 1} ({_reason(exc)})") from None
            if frame is None:
                break
            index += 1
            if index >= start and (index - start) % stride == 0:
                rgb = frame.to_ndarray(format="rgb24")
                yield index, apply_rotation(rgb, frame.rotation)
        if index < 0:
            raise VideoError(f"{path} holds no decodable video frames")


# ---------------------------------------------------------------------------------------------- writing


@lru_cache(maxsize=1)
def _write_codec() -> str:
    """The first codec of ``_WRITE_CODECS`` this PyAV build can encode with."""
    for name in _WRITE_CODECS:
        try:
            av.codec.Codec(name, "w")
            return name
        except _AV_ERRORS + (ValueError,):
            continue
    raise VideoError(f"this PyAV build has none of the video encoders {', '.join(_WRITE_CODECS)}")


def _even_frame(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Check one ``H x W x 3`` uint8 frame against the first frame's size ``(H, W)``; pad odd sides by one.

    yuv420p halves the chroma resolution, so width and height must be even; the extra row/column repeats
    the last one rather than adding a black line.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"frames must be H x W x 3 uint8 arrays, got shape {rgb.shape} dtype {rgb.dtype}")
    if rgb.shape[:2] != size:
        raise ValueError(f"all frames must have the size of the first, {size}, got {rgb.shape[:2]}")
    pad_h, pad_w = rgb.shape[0] % 2, rgb.shape[1] % 2
    if pad_h or pad_w:
        rgb = np.pad(rgb, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(rgb)


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Encode ``H x W x 3`` uint8 RGB frames into an mp4 (H.264 if available, else MPEG-4), atomically.

    Odd widths/heights are padded by one pixel. Returns the number of frames written; raises ``ValueError``
    when ``frames`` is empty (no file is created) or frames are malformed.
    """
    # faststart moves the index to the front, so players can start before the whole file is there.
    return _encode(Path(path), frames, fps, "mp4", _write_codec(), {"movflags": "+faststart"})


def write_y4m(path: str | Path, frames: Iterable[np.ndarray], fps: float) -> int:
    """Write frames as uncompressed YUV4MPEG2 (4:2:0), what Chromium's fake camera plays
    (``--use-file-for-fake-video-capture``); otherwise as :func:`write_video`."""
    return _encode(Path(path), frames, fps, "yuv4mpegpipe", "wrapped_avframe", {})


def _encode(path: Path, frames: Iterable[np.ndarray], fps: float, container_format: str, codec: str,
            options: dict) -> int:
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        raise ValueError("writing a video needs at least one frame")
    first = np.asarray(first)
    size = first.shape[:2]
    padded = _even_frame(first, size)
    # atomic_path's temporary name ends in .tmp, so the container format must be named.
    with atomic_path(path) as tmp, av.open(str(tmp), "w", format=container_format, options=options) as container:
        # Small denominators keep the time base valid for MPEG-4 (<= 65535) while 29.97 stays exact.
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1001))
        stream.height, stream.width = padded.shape[:2]
        stream.pix_fmt = "yuv420p"
        count = 0
        rgb = padded
        while rgb is not None:
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = count
            container.mux(stream.encode(frame))
            count += 1
            nxt = next(frames, None)
            rgb = None if nxt is None else _even_frame(np.asarray(nxt), size)
        container.mux(stream.encode(None))
    return count
