"""A dataset's ``report.json`` (docs/preprocessing.md), as ``avatarmav preprocess`` writes it (prepare.py) and its
readers (the report, ``run``'s last lines) take it: :class:`PreprocessReport`. Without torch or the image
libraries: a reader checks the file by it without preprocessing's code."""

from __future__ import annotations

from pydantic import with_config
from typing_extensions import NotRequired, TypedDict

from ..core.validation import READS


@with_config(READS)
class Dropped(TypedDict):
    frame: int  # the frame's index in the video
    reason: str


@with_config(READS)
class Reprojection(TypedDict):
    """The face model's landmark reprojection error, pixels of the crop."""

    median: float
    p95: float
    per_frame: list[float]


@with_config(READS)
class Coverage(TypedDict):
    """What the training frames show (capture/coverage.py)."""

    seconds: float
    closed_frames: int
    blinks: int
    mouth_open_p95: float
    yaw_range_deg: float
    pitch_range_deg: float
    cut_off: NotRequired[dict[str, float]]  # the share of frames whose head reaches each side of the video's frame
    advice: list[str]  # a sentence per thing the clip shows too little of


@with_config(READS)
class Crop(TypedDict):
    """The fixed square head crop in the video's pixels."""

    x0: float
    y0: float
    side: float


@with_config(READS)
class PreprocessReport(TypedDict):
    video: dict  # core/video.py's VideoInfo, its fields
    frames_in: int
    frames_kept: int
    dropped: list[Dropped]
    # frames whose ARKit scores were taken from the nearest frame with a face (datasets since 2026-12-20)
    arkit_missing: NotRequired[int]
    reprojection_px: Reprojection
    coverage: NotRequired[Coverage]  # datasets since 2026-12-22
    camera: dict  # the crop's camera: fov_degrees and core/geometry.py's Intrinsics, their fields
    crop: Crop
    bbox_min: list[float]
    bbox_max: list[float]
    config: dict  # PrepareConfig's fields (config.py)
    seconds: dict[str, float]  # per stage of preprocessing, and "total"
