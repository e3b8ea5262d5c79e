"""The app's settings: ``avatarmav run`` (:class:`PipelineConfig`), ``demo`` and ``batch``. Without torch: the
command line derives its flags from them and checks a value in an instant (cli.py)."""

from __future__ import annotations

from dataclasses import field
from typing import Annotated

from pydantic import Field

from ..avatar.config import MotionKind, Preset
from ..capture.config import PreprocessConfig, TalkingConfig
from ..core.resources import AUTO_DEVICE
from ..core.validation import (Flag, ImageSide, NonNegativeFloat, NonNegativeInt, PositiveFloat, PositiveInt, Seed,
                               config)

CPU_RENDER_WIDTH = 128  # default width of the rendered videos on a CPU: a frame costs seconds there
# PipelineConfig's fields renamed since pipeline.json and batch.json first held them (earlier name -> today's,
# the stage's own): such a file of an earlier version is read with today's names (pipelinefolder.py).
RENAMED_FIELDS = {"rays": "rays_per_batch"}


@config
class PipelineConfig:
    """Settings of ``avatarmav run``; None means the stage's own default."""

    size: ImageSide = PreprocessConfig.size  # side of the head crop, px (preprocess --size)
    max_frames: PositiveInt | None = None  # use at most this many frames of the video
    # frames per second read at most, about (preprocess --max-fps: a 60 fps clip every second frame); None: all
    max_fps: PositiveFloat | None = PreprocessConfig.max_fps
    preset: Preset | None = None  # training recipe; None: cpu on a CPU, paper on a GPU
    motion: MotionKind | None = None  # motion model; None: the preset's
    iterations: PositiveInt | None = None  # training iterations; None: the preset's
    # rays per training iteration; None: the preset's
    rays_per_batch: Annotated[PositiveInt | None, Flag("--rays")] = None
    max_minutes: PositiveFloat | None = None  # training budget, minutes
    # width of the rendered videos, px; None: CPU_RENDER_WIDTH on a CPU, the training width on a GPU
    render_resolution: PositiveInt | None = None
    samples: PositiveInt | None = None  # samples per ray when rendering; None: the run's
    # held-out frames eval scores at most, spread over them (a long clip's 15 % held out costs a second each);
    # None: all
    eval_frames: PositiveInt | None = 150
    self_frames: PositiveInt | None = 150  # held-out frames the self reenactment re-renders at most, the first; None: all
    orbit_views: PositiveInt = 48  # frames of the yaw sweep
    orbit_yaw: Annotated[float, Field(ge=0, le=180)] = 20.0  # the clips turn less than 10 degrees: farther views blur
    # also render the avatar driven by this video's expressions
    drive_video: Annotated[str | None, Flag("--drive")] = None
    drive_frames: PositiveInt = 75  # frames of the driving video used
    device: str = AUTO_DEVICE  # cpu, cuda, cuda:N or auto (a GPU when present)


@config
class DemoConfig:
    """Settings of ``avatarmav demo``: the built-in clip and the pipeline run on it."""

    seed: Seed = TalkingConfig.seed  # motion seed of the clip
    seconds: Annotated[float, Field(gt=0, le=600)] = TalkingConfig.seconds  # length of the clip, seconds
    pipeline: PipelineConfig = field(default_factory=lambda: PipelineConfig(size=256, max_minutes=8.0))


@config
class BatchConfig:
    """Settings of ``avatarmav batch``: the pipeline of ``avatarmav run`` for every video, and where it runs."""

    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    address: str | None = None  # Ray cluster to join (HOST:PORT, or auto); None: a local Ray on this machine
    prepare_cpus: PositiveFloat = 1.0  # CPUs a video's preprocessing reserves
    # CPUs a training (then its eval and renders) reserves; its torch threads follow the cores left free; None: a
    # node's CPUs less one preprocessing, or 2 beside a GPU
    train_cpus: PositiveFloat | None = None
    # GPUs a training reserves (0.25 packs four on a GPU); None: 1 where the cluster has GPUs, else 0
    train_gpus: Annotated[NonNegativeFloat, Field(le=64)] | None = None
    retries: Annotated[NonNegativeInt, Field(le=20)] = 2  # retries of a task whose worker died
    dashboard: bool = True  # start Ray's dashboard with a local Ray (its address is printed)
