"""The layout of a pipeline's OUT folder (``avatarmav run`` and ``demo``, docs/pipeline.md) and its stage records.

    .avatarmav     marker: avatarmav made this folder (fileio.py, ownership)
    input.mp4      demo only: the built-in talking-astronaut clip (talking.py)
    driver.mp4     demo only, when no video of ../shared/data/videos is found: a second synthetic motion
    data/          the tracked dataset of the video
    driver/        the tracked dataset of the driving video (when there is one)
    run/           the training run, with eval/ and renders/ (self.mp4, orbit.mp4, driven.mp4, index.json)
    pipeline.json  the settings, and per finished stage its seconds and result (:func:`read_state`)
    report.html    the report (report.py), with the stage timings from pipeline.json

Both the pipeline (which writes the records) and the report (which shows the stage timings) read it here.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import with_config
from typing_extensions import NotRequired, TypedDict

from ..avatar.runfolder import REPORT_FILE, RUN_FOLDER
from ..core.dataset import DATASET_FOLDER
from ..core.errors import AvatarMavError
from ..core.fileio import FolderKind, folder_kind, read_file
from ..core.validation import READS, STRICT, NonNegativeFloat, parse_json
from ..use.fidelity import SequenceFidelity
from .config import RENAMED_FIELDS

STATE_FILE = "pipeline.json"
MAX_STATE_BYTES = 1 << 24  # of pipeline.json, batch.json and renders/index.json: a record per stage, subject or video
INPUT_VIDEO, DRIVER_VIDEO = "input.mp4", "driver.mp4"  # the demo's clips
RUN_DIR, DATA_DIR, DRIVER_DIR = "run", "data", "driver"
PIPELINE_FOLDER = (
    FolderKind("pipeline", (STATE_FILE, INPUT_VIDEO, DRIVER_VIDEO, REPORT_FILE))
    .with_folder(DATA_DIR, DATASET_FOLDER).with_folder(DRIVER_DIR, DATASET_FOLDER).with_folder(RUN_DIR, RUN_FOLDER)
)


class StageRecord(TypedDict):
    seconds: NonNegativeFloat
    result: dict


@with_config(READS)
class RenderEntry(TypedDict):
    """A rendered video in ``RUN/renders/index.json`` (:func:`~avatarmav.app.pipeline.run_stages` writes it, the
    report reads it), under its file's name."""

    caption: str
    frames: int
    ms_per_frame: float | None
    fidelity: NotRequired[SequenceFidelity]  # how the render's eyes and mouth follow the driver's


@with_config(STRICT)
class PipelineState(TypedDict):
    """``pipeline.json``: the settings, and per finished stage its seconds and result."""

    settings: dict
    stages: dict[str, StageRecord]


def read_state(path: Path) -> dict:
    """The checked content of a ``pipeline.json``; AvatarMavError with one line when it is damaged."""
    data = read_file(path, AvatarMavError, max_bytes=MAX_STATE_BYTES)
    return current_names(dict(parse_json(PipelineState, data, str(path), AvatarMavError)))


def current_names(state: dict) -> dict:
    """A pipeline.json or batch.json of an earlier version with each PipelineConfig in it (a dict under
    ``"pipeline"``) under today's field names (:data:`~avatarmav.app.config.RENAMED_FIELDS`), so that an
    unfinished OUT of that version continues."""
    def renamed(key: str, value):
        if not isinstance(value, dict):
            return value
        if key == "pipeline":
            value = {RENAMED_FIELDS.get(name, name): inner for name, inner in value.items()}
        return {name: renamed(name, inner) for name, inner in value.items()}

    return renamed("", state)


def stage_timings(run_dir: Path) -> dict[str, float] | None:
    """Seconds per stage of the pipeline that made ``run_dir``, or None when no pipeline did (the folder above
    it holds no pipeline's marker)."""
    out = Path(run_dir).resolve().parent
    if Path(run_dir).name != RUN_DIR or folder_kind(out) != PIPELINE_FOLDER.name or not (out / STATE_FILE).exists():
        return None
    path = out / STATE_FILE
    return {name: record["seconds"] for name, record in read_state(path)["stages"].items()}
