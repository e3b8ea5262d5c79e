"""The settings of using an avatar: eval, the renders (self reenactment, another person's video, an ARKit take, a
view, an orbit) and the export. Without torch: the command line derives its flags from them and checks a value in
an instant (app/cli.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field

from ..avatar.config import RENDER_CHUNK
from ..core.resources import AUTO_DEVICE
from ..core.validation import NO_FLAG, Flag, NonNegativeInt, PositiveInt, config

DriverFrames = Literal["eval", "all"]  # a driving dataset's frames that play: its held-out ones or all


@config
class EvalConfig:
    """Settings of ``avatarmav eval``; ``None`` means "as the run was trained"."""

    resolution: PositiveInt | None = None  # image width in pixels; None: the run's final training width
    samples: PositiveInt | None = None  # samples per ray; None: the run's
    device: str = AUTO_DEVICE  # cpu, cuda, cuda:N or auto (a GPU when present)
    # held-out frames scored at most, spread over them (first and last included); None: every one
    max_frames: PositiveInt | None = None
    grid_frames: PositiveInt = 4  # rows of comparison.png
    chunk: PositiveInt = RENDER_CHUNK  # rays per rendering pass
    # the expression fidelity measures: eyes, mouth and landmarks by mediapipe's face mesh on each render and
    # its ground truth (fidelity.py)
    fidelity: bool = True
    # held-out frames, spread over them, also scored at their poses registered to their mattes by the avatar's
    # silhouette (register.py: what the tracked poses cost; a render and an ECC more each); 0: none
    registered_frames: NonNegativeInt = 20


@config
class ExportConfig:
    """Settings of ``avatarmav export``."""

    # bits per voxel grid value: 8 (a quarter of float32) or 16 (half, for a check of what 8 bits cost)
    grid_bits: Literal[8, 16] = 8
    single_file: bool = False  # one self-contained HTML file that works opened from disk, instead of a folder
    # a tracked dataset the page plays: the run's own (its held-out frames with their poses and expressions) or
    # another person's (its motion transferred as render --drive does)
    drive: Path | None = None
    # the driver's held-out frames or all of them; None: eval for the run's own dataset, all for another
    frames: Annotated[DriverFrames | None, Flag("--drive-frames")] = None
    # play the driver's head motion; None: yes for the run's own dataset, no (the mean pose) for another
    head_motion: Annotated[bool | None, Flag("--drive-head-motion")] = None
    device: str = AUTO_DEVICE  # cpu, cuda, cuda:N or auto (a GPU when present)


@config
class RenderConfig:
    """Settings shared by every render: output size, quality, device, extra PNGs."""

    resolution: PositiveInt | None = None  # image width in pixels; None: the run's final training width
    samples: PositiveInt | None = None  # samples per ray; None: the run's
    device: str = AUTO_DEVICE  # cpu, cuda, cuda:N or auto (a GPU when present)
    png_dir: Path | None = None  # also write every frame as a PNG into this folder
    progress: Annotated[bool, NO_FLAG] = True  # progress bars (off where a caller draws its own)


@config
class DriveConfig(RenderConfig):
    """Settings of :func:`~avatarmav.use.reenact.render_driven`."""

    # the driver's held-out frames or all of them; None: eval for self reenactment, all for another driver
    frames: DriverFrames | None = None
    # how another person's expressions become the avatar's: their ARKit blendshapes (docs/arkit.md), the two
    # face models (docs/rendering.md), or auto: the blendshapes where both datasets have them (they follow the
    # eyes and the mouth more closely, docs/arkit.md "Measured"), else the face models
    through: Literal["auto", "arkit", "face-models"] = "auto"
    # apply the driver's head motion; None: yes for self reenactment, no (the avatar's mean pose) for another
    head_motion: bool | None = None
    side_by_side: bool = False  # the driver's frame on the left, resized to the render's size
    # self reenactment only: each frame's tracked pose registered to the frame's matte by the avatar's silhouette
    # (register.py), so that the render lies on the video (a render and an ECC more per frame)
    register: bool = False
    max_frames: PositiveInt | None = None  # render only the first this many of the selected frames
    # measure how the render's eyes and mouth follow the driver's (docs/evaluation.md, "Expression fidelity")
    fidelity: bool = False


@config
class ArkitDriveConfig(RenderConfig):
    """Settings of :func:`~avatarmav.use.reenact.render_arkit`."""

    head_motion: bool = True  # turn the head as the take's head angles do (relative to their mean), when it has them
    max_frames: PositiveInt | None = None  # render only the first this many of the take's frames
    fps: Annotated[float, Field(gt=0, le=1000)] | None = None  # the take's frame rate; None: the file's own clock


Angle = Annotated[float, Field(ge=-180, le=180)]  # degrees: beyond a half turn the views repeat
Pitch = Annotated[float, Field(ge=-90, le=90)]  # degrees: beyond, the camera passes over the head
# an expression: 'neutral' (all coefficients zero) or a frame index of the avatar's dataset
ExpressionName = Annotated[str, Field(pattern=r"^(neutral|[0-9]+)$")]


@config
class ViewConfig(RenderConfig):
    """Settings of :func:`~avatarmav.use.reenact.render_view`: one image from a free camera about the canonical
    origin, relative to the avatar's mean pose (poses.view_pose)."""

    yaw_degrees: Annotated[Angle, Flag("--yaw")] = 0.0  # yaw, degrees; positive shows the head's left side
    pitch_degrees: Annotated[Pitch, Flag("--pitch")] = 0.0  # pitch, degrees; positive looks from above
    expression: ExpressionName = "neutral"  # 'neutral' or a frame index of the avatar's dataset


@config
class OrbitConfig(ViewConfig):
    """Settings of :func:`~avatarmav.use.reenact.render_orbit`: a loop of views sweeping around the head at one
    expression (poses.orbit_angles)."""

    yaw_degrees: Annotated[Angle, Flag("--yaw")] = 30.0  # yaw amplitude of the sweep, degrees
    pitch_degrees: Annotated[Pitch, Flag("--pitch")] = 10.0  # pitch amplitude of the nod, degrees
    views: PositiveInt = 60  # frames of the loop
