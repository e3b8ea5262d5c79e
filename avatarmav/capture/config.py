"""The capture stage's settings, one config per command part (as docs/preprocessing.md describes them), saved in
the dataset's ``report.json``. Without torch or the image libraries: the command line derives its flags from them
and checks a value in an instant (app/cli.py)."""

from __future__ import annotations

from dataclasses import field
from typing import Annotated, Literal

from pydantic import Field

from ..core.datasetformat import DEFAULT_EVAL_FRACTION, DEFAULT_EXPRESSION_DIM
from ..core.validation import (FieldOfView, Flag, Fraction, ImageSide, NonNegativeFloat, NonNegativeInt,
                               PositiveFloat, PositiveInt, Probability, Seed, config)

FaceShare = Annotated[float, Field(ge=0, le=0.5)]  # of the face's height
Turn = Annotated[float, Field(ge=0, le=30)]  # degrees: farther, the warp of a photograph tears


@config
class TalkingConfig:
    """Settings of the built-in clip. Amplitudes are in face heights (forehead to chin) or degrees."""

    seed: Seed = 0  # motion seed: the same seed gives the same clip
    seconds: Annotated[float, Field(gt=0, le=600)] = 8.0  # length, seconds (at most 10 minutes: a portrait clip)
    fps: Annotated[float, Field(gt=0, le=120)] = 25.0  # frame rate of the clip
    jaw_drop: FaceShare = 0.12  # at a fully open mouth
    brow_lift: FaceShare = 0.06  # at fully raised brows
    smile_width: FaceShare = 0.05  # of each mouth corner at a full smile
    # share of the lid gap closed at the bottom of a blink (1 would fold the warp)
    blink_closure: Annotated[float, Field(ge=0, lt=1)] = 0.85
    yaw_degrees: Turn = 8.0  # amplitude of the head's turns
    pitch_degrees: Turn = 5.0  # of its nods
    roll_degrees: Turn = 3.0  # of its tilts
    grid_step: PositiveInt = 4  # the warp is evaluated every grid_step pixels and interpolated between


Growth = Annotated[float, Field(ge=0, le=10)]  # of a face's height or width
Share = Annotated[float, Field(ge=0, le=1)]  # of the crop side, or of the matte's range


@config
class PreprocessConfig:
    """Settings of the image part of preprocessing.

    Frame selection (applied by the caller's frame reader): ``start``, ``stop`` (exclusive), ``stride``,
    ``max_frames``; ``max_fps`` multiplies the stride for a fast clip (:func:`frame_stride`).

    Crop (pass 1). The head box of a frame is the face detector's box grown by ``head_top`` face heights
    upwards (hair), ``head_bottom`` downwards (chin, neck cut and its ramp, mouth opening) and ``head_side``
    face widths to each side (ears, hair). The crop is the square around the robust union of the head boxes
    (per side, the ``outlier_percentile``-th most extreme value, which ignores a few wrong detections).

    Matte (pass 2). The segmentation mask is smoothed edge-aware (guided filter on the grey image, radius
    ``matte_radius`` times ``size``) and ramped linearly from ``matte_low`` (-> alpha 0) to ``matte_high``
    (-> alpha 1), so the background is exactly 0, the interior exactly 1 and only the edges stay soft.

    Matte parts not joined to the face are dropped: alpha is kept within ``keep_radius`` times ``size`` of the
    head's opaque part and faded out to twice that (see :func:`keep_head`).

    Neck cut. Alpha is zeroed below the jaw line shifted down by ``neck_margin`` face heights (forehead to
    chin), which continues to the image sides at the height of the jaw angles (see :func:`neck_cut`), with
    a linear ramp ``cut_ramp`` times ``size`` tall.

    ``min_face_frames``: fewer frames with a face than this is an error.
    """

    size: ImageSide = 512  # side of the square head crop, px
    start: NonNegativeInt = 0  # first frame to use
    stop: PositiveInt | None = None  # frame to stop before; None: the end
    stride: PositiveInt = 1  # use every N-th frame
    # frames per second to read at most, about: a clip of 1.5 times this rate or more is read every n-th frame (n
    # its rate over this, rounded: a 60 fps phone clip every second frame), so that its seconds cost what a 30 fps
    # clip's do; blinks (100-150 ms) still span 3 frames or more; None: every frame
    max_fps: PositiveFloat | None = 30.0
    max_frames: PositiveInt | None = None  # use at most this many frames
    detect_width: Annotated[int, Field(ge=64, le=4096)] = 640  # frames are scaled to this width for the face detector
    min_detection_confidence: Probability = 0.5  # of the face detector
    head_top: Growth = 0.6  # the head box above the face, face heights (hair)
    head_bottom: Growth = 0.4  # below it (chin, neck cut, open mouth)
    head_side: Growth = 0.35  # to each side, face widths (ears, hair)
    # per side, head boxes beyond this percentile are ignored
    outlier_percentile: Annotated[float, Field(ge=0, lt=50)] = 2.0
    min_tracking_confidence: Probability = 0.5  # of the face mesh between frames
    matte_radius: Share = 1 / 128  # the matte's edge-aware smoothing radius, of the crop side
    matte_eps: Annotated[float, Field(gt=0, le=1)] = 1e-3  # its regulariser (the guided filter's epsilon)
    matte_low: Share = 0.2  # segmentation score below which alpha is 0
    matte_high: Share = 0.8  # and above which it is 1
    keep_radius: Share = 1 / 64  # matte kept within this distance of the head, of the crop side
    neck_margin: Growth = 0.1  # the neck cut below the jaw line, face heights
    cut_ramp: Share = 1 / 128  # height of its ramp, of the crop side
    min_face_frames: PositiveInt = 10  # fewer frames with a face is an error

    def __post_init__(self) -> None:
        if self.stop is not None and self.stop <= self.start:
            raise ValueError(f"the stop frame ({self.stop}) must come after the start frame ({self.start})")
        if self.matte_low >= self.matte_high:
            raise ValueError(f"matte_low ({self.matte_low}) must be below matte_high ({self.matte_high})")

    def frame_stride(self, fps: float) -> int:
        """The stride a clip of ``fps`` frames per second is read at: ``stride`` times its rate after ``stride``
        over ``max_fps``, rounded, at least 1 (a 30.02 fps clip reads every frame, 50 and 60 fps every second
        one). Its own result as ``stride`` gives the same stride."""
        if self.max_fps is None:
            return self.stride
        return self.stride * max(1, round(fps / (self.stride * self.max_fps)))


@config
class TrackingConfig:
    """Settings of the tracker; ``fov_degrees`` is the horizontal field of view of the square crop."""

    expression_dim: Annotated[int, Field(ge=1, le=256)] = DEFAULT_EXPRESSION_DIM  # expression coefficients per frame
    # horizontal field of view of the head crop, degrees, 1 to 90 (20: a portrait lens)
    fov_degrees: Annotated[FieldOfView, Flag("--fov")] = 20.0
    iterations: NonNegativeInt = 300  # steps of the joint refinement
    learning_rate: Annotated[float, Field(gt=0, le=1)] = 0.01  # its Adam learning rate
    smoothness: NonNegativeFloat = 1.0  # scales the temporal second-difference penalties below
    basis_regulariser: NonNegativeFloat = 10.0  # keeps the refined basis and neutral close to their PCA start
    huber_px: PositiveFloat = 2.0  # robust loss: errors beyond this many pixels count linearly
    # weight of mediapipe's own 3D mesh (rigidly aligned) as a target of the model's shapes, per pixel of error
    # relative to the 2D reprojection's: it fixes what 2D landmarks leave free (depth; head pitch against the
    # mouth's and the eyes' opening)
    mesh_weight: NonNegativeFloat = 0.05
    # the final decomposition: eyes, mouth and gaze first (targeted_basis), or one PCA of the face (pca_basis)
    basis: Literal["targeted", "pca"] = "targeted"


@config
class PrepareConfig:
    """All settings of ``avatarmav preprocess``; saved in ``report.json``."""

    image: PreprocessConfig = field(default_factory=PreprocessConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    eval_fraction: Fraction = DEFAULT_EVAL_FRACTION  # share of frames at the end held out for evaluation
    overlay_video: bool = True  # write overlay.mp4 (landmarks and model fit on every frame)
    contact_sheet_frames: Annotated[int, Field(ge=1, le=64)] = 12  # frames on contact_sheet.png
