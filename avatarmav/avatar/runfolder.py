"""The run folder: every name in it, and reading and writing what it holds (docs/training.md, "The run folder").

    .avatarmav          marker: avatarmav made this run folder (fileio.py, ownership)
    config.json         RunConfig (config.py), written when training starts (train.py)
    checkpoint.pt       the last saved training state (train.py)
    metrics.jsonl       one JSON line per logged step (train.py)
    previews/           step_NNNNNN.png, ground truth | render (train.py)
    eval/               frames.csv, summary.json, comparison.png, side_by_side.png (evaluate.py)
    renders/            *.mp4 and index.json, videos a pipeline rendered (pipeline.py, read by report.py)
    report.html         the report (report.py)

Here, once: the config (config.py) written and read back, the checkpoint saved and read back, the metrics
appended and read back, and the loading of a trained avatar with its dataset. Everything read back is checked
first (docs/safety.md): the config's types and ranges, the checkpoint tensors-only and bound to the config (the
same settings, run id and dataset fingerprint), every metrics line, and the dataset against the fingerprint
the run was made with. Training writes a run folder through this module; eval, render and the report read it
through it, without training's code.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from pydantic import with_config
from typing_extensions import NotRequired, TypedDict

from ..core.dataset import DATASET_FILE, TrackedDataset, fingerprint, load_dataset
from ..core.datasetformat import MAX_DATASET_FILE_BYTES
from ..core.errors import DatasetError, RunError
from ..core.fileio import (
    FolderKind,
    append_line,
    atomic_path,
    check_tree,
    load_tensors,
    mark_folder,
    one_line,
    read_file,
    write_json,
)
from ..core.validation import STRICT, NonNegativeFloat, PositiveInt, differences, parse_json
from .config import RunConfig
from .model import AvatarField
from .model.occupancy import OccupancyGrid

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
METRICS_FILE = "metrics.jsonl"
PREVIEWS_DIR = "previews"
EVAL_DIR = "eval"
FRAMES_FILE = "frames.csv"
SUMMARY_FILE = "summary.json"
COMPARISON_FILE = "comparison.png"
SIDE_BY_SIDE_FILE = "side_by_side.png"
RENDERS_DIR = "renders"
RENDER_INDEX = "index.json"  # in renders/: caption and timing of each video, read by the report
REPORT_FILE = "report.html"

RUN_FOLDER = FolderKind("run", (
    CONFIG_FILE, CHECKPOINT_FILE, METRICS_FILE, f"{PREVIEWS_DIR}/step_*.png",
    *(f"{EVAL_DIR}/{name}" for name in (FRAMES_FILE, SUMMARY_FILE, COMPARISON_FILE, SIDE_BY_SIDE_FILE)),
    f"{RENDERS_DIR}/*.mp4", f"{RENDERS_DIR}/{RENDER_INDEX}", REPORT_FILE,
))


# ---------------------------------------------------------------------------------------------- writing


def create_run_folder(run_dir: Path, config: RunConfig) -> None:
    """Make the folder of a new run: its config first (a folder with one is a run, to resume), an empty
    metrics file and the ownership marker."""
    run_dir.mkdir(parents=True, exist_ok=True)
    write_run_config(run_dir, config)
    (run_dir / METRICS_FILE).write_text("")
    mark_folder(run_dir, RUN_FOLDER)


def write_run_config(run_dir: Path, config: RunConfig) -> None:
    write_json(Path(run_dir) / CONFIG_FILE, config.to_json())


def save_checkpoint(run_dir: Path, state: dict) -> None:
    """Write a training state (the fields of :data:`CHECKPOINT_FIELDS`, and the occupancy grid's tensors as
    ``occupancy``) atomically: a crash keeps the last."""
    with atomic_path(Path(run_dir) / CHECKPOINT_FILE) as tmp:
        torch.save(state, tmp)


def append_metrics(run_dir: Path, record: dict) -> None:
    """Add one :class:`MetricsRecord` line to ``metrics.jsonl``."""
    append_line(Path(run_dir) / METRICS_FILE, json.dumps(record))


def rewrite_metrics(run_dir: Path, records: list[dict]) -> None:
    """Replace ``metrics.jsonl`` by ``records`` (atomically)."""
    with atomic_path(Path(run_dir) / METRICS_FILE) as tmp:
        tmp.write_text("".join(json.dumps(r) + "\n" for r in records))


# ---------------------------------------------------------------------------------------------- reading


@with_config(STRICT)
class MetricsRecord(TypedDict):
    """One line of ``metrics.jsonl`` (docs/training.md)."""

    step: PositiveInt
    time_s: NonNegativeFloat
    loss: float
    psnr: float
    lr_grid: NonNegativeFloat
    lr_mlp: NonNegativeFloat
    resolution: PositiveInt
    eval_psnr: NotRequired[float]


def read_metrics(run_dir: Path) -> list[dict]:
    """The records of ``metrics.jsonl`` in order, each checked; none when the file is absent.

    Only a last line without its newline (cut short by a crash while it was written) is skipped; any other
    line that is not a record, or a step that does not follow the one before, is a RunError.
    """
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    *lines, _cut_short = read_file(path, RunError).split(b"\n")
    records = []
    for number, line in enumerate(lines, 1):
        record = parse_json(MetricsRecord, line, f"{path} line {number}", RunError)
        if records and record["step"] <= records[-1]["step"]:
            raise RunError(f"{path} line {number}: step {record['step']} does not follow step {records[-1]['step']}")
        records.append(dict(record))
    return records


def load_run_config(run_dir: Path) -> RunConfig:
    """The checked ``config.json`` of a run folder; RunError when there is none or it is not valid."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise RunError(f"run folder {run_dir} does not exist")
    if not run_dir.is_dir():
        raise RunError(f"{run_dir} is a file, not a run folder")
    path = run_dir / CONFIG_FILE
    if not path.exists():
        raise RunError(f"{run_dir} is not a run folder ({CONFIG_FILE} is missing)")
    check_tree(run_dir, RunError)  # a shared run folder: nothing in it leads outside it
    return RunConfig.from_json(read_file(path, RunError, max_bytes=1 << 20), str(path))


# What a checkpoint must hold, and of which type (float: any JSON number).
CHECKPOINT_FIELDS = {"step": int, "train_seconds": float, "model": dict, "optimizer": dict, "scheduler": dict,
                     "generator": torch.Tensor, "torch_rng": torch.Tensor, "config": dict}


def _check_checkpoint(state, path: Path) -> None:
    """The checkpoint's structure: its fields and their types, a plausible step, finite model tensors."""
    if not isinstance(state, dict):
        raise RunError(f"{path} is not an avatarmav checkpoint (it holds a {type(state).__name__})")
    for key, kind in CHECKPOINT_FIELDS.items():
        value = state.get(key)
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not (number if kind is float else isinstance(value, kind) and not isinstance(value, bool)):
            raise RunError(f"{path} is not an avatarmav checkpoint: '{key}' is missing or not a {kind.__name__}")
    if state["step"] < 0 or not 0 <= state["train_seconds"] < math.inf:
        raise RunError(f"{path} holds step {state['step']} after {state['train_seconds']} s")
    for name in ("bbox_min", "bbox_max"):
        if not (isinstance(state["model"].get(name), torch.Tensor) and state["model"][name].shape == (3,)):
            raise RunError(f"{path}: the model's {name} is missing or not 3 numbers")
    grid = state.get("occupancy", {})
    if not isinstance(grid, dict):
        raise RunError(f"{path}: 'occupancy' is not the occupancy grid's tensors")
    for name, tensor in (*state["model"].items(), *(("occupancy." + k, v) for k, v in grid.items())):
        if not isinstance(tensor, torch.Tensor) or (tensor.is_floating_point() and not torch.isfinite(tensor).all()):
            raise RunError(f"{path}: the model's {name} is not a tensor of finite numbers")
    pending = state.get("pending_log")
    if pending is not None and not (isinstance(pending, dict) and {"loss", "psnr", "resolution"} <= set(pending)):
        raise RunError(f"{path}: 'pending_log' is not a step's statistics")


def _settings(config: RunConfig) -> dict:
    """What binds a checkpoint to its run: the config without the iterations (``--resume`` may change them)."""
    data = config.to_json()
    data["train"].pop("iterations")
    return data


def _saved_config(saved: dict, what: str) -> RunConfig:
    try:
        text = json.dumps(saved)
    except (TypeError, ValueError):
        raise RunError(f"{what} is not a run configuration") from None
    return RunConfig.from_json(text, what)


def load_checkpoint(run_dir: Path, device: torch.device, config: RunConfig) -> dict:
    """The run's checkpoint, read tensors-only (nothing in it can run code), checked, and bound to ``config``:
    saved with the same settings, run id and dataset fingerprint (the iterations aside), within its steps."""
    path = Path(run_dir) / CHECKPOINT_FILE
    if not path.exists():
        raise RunError(f"{run_dir} has no checkpoint yet ({CHECKPOINT_FILE} is missing)")
    state = load_tensors(path, device, RunError)
    _check_checkpoint(state, path)
    changed = differences(_settings(_saved_config(state["config"], f"the config inside {path}")), _settings(config))
    if changed:
        raise RunError(f"{path} belongs to another run: it was saved with other settings than {CONFIG_FILE} "
                       f"({', '.join(changed[:4])}); a checkpoint cannot be moved between runs")
    if state["step"] > config.train.iterations:
        raise RunError(f"{path} is at step {state['step']}, beyond the run's {config.train.iterations} iterations")
    return state


def load_model_state(model: AvatarField, grid: OccupancyGrid, state: dict) -> None:
    """Load a checkpoint's field and occupancy grid. The grid's tensors are its ``occupancy`` entry, or in
    checkpoints written before the grid left the field (issue 18) the model's ``occupancy.*`` entries; they
    may be missing or of an older layout: a grid never written stays inactive, and missing parts keep their
    conservative defaults (nothing skipped)."""
    field_state = {k: v for k, v in state["model"].items() if not k.startswith("occupancy.")}
    grid_state = state.get("occupancy") or {k.removeprefix("occupancy."): v for k, v in state["model"].items()
                                            if k.startswith("occupancy.")}
    try:
        result = model.load_state_dict(field_state, strict=False)
        known = grid.state_dict().keys()
        grid.load_state_dict({k: v for k, v in grid_state.items() if k in known}, strict=False)
    except RuntimeError as exc:  # shapes that do not fit: PyTorch names them on the lines after the first
        detail = next((line.strip() for line in str(exc).splitlines() if "mismatch" in line), one_line(exc))
        raise RunError(f"the checkpoint does not fit the model: {detail[:200]}") from None
    if result.missing_keys or result.unexpected_keys:
        raise RunError(f"the checkpoint does not fit the model: missing {result.missing_keys}, unexpected "
                       f"{result.unexpected_keys}")


def _named_dataset(run_dir: Path, config: RunConfig) -> Path:
    """The folder ``config.json`` names as the run's dataset, when the run recorded its fingerprint and it is
    there. A run names its dataset by a path outside the run folder, which a shared ``config.json`` could point
    anywhere: only the fingerprint binds it to the very dataset the run was trained on."""
    path, config_file = Path(config.dataset), Path(run_dir) / CONFIG_FILE
    if config.dataset_fingerprint is None:
        raise RunError(f"{config_file} names its dataset without the fingerprint runs record since 2026-12-15: a run "
                       "folder made before could name any folder as its dataset; train it again")
    if not path.is_dir():
        raise RunError(f"the run's dataset {path} is missing (moved or deleted?): {config_file} names it")
    return path


def _changed(path: Path, run_dir: Path) -> RunError:
    return RunError(f"the dataset {path} has changed since run {run_dir} was made on it (its {path.name}/"
                    f"{DATASET_FILE} differs), or is not the run's: train a new run on it")


def run_dataset_folder(run_dir: Path, config: RunConfig) -> Path:
    """The folder of the dataset a run was made from (:func:`_named_dataset`), once it holds no link
    (fileio.check_tree) and its ``dataset.json`` has the run's fingerprint, without loading its frames."""
    path = _named_dataset(run_dir, config)
    check_tree(path, RunError)
    meta = read_file(path / DATASET_FILE, RunError, max_bytes=MAX_DATASET_FILE_BYTES)
    if fingerprint(meta) != config.dataset_fingerprint:
        raise _changed(path, run_dir)
    return path


def load_run_dataset(run_dir: Path, config: RunConfig, progress: bool = True) -> TrackedDataset:
    """The dataset a run was made from (:func:`_named_dataset`, checked by its loader), bound to the run: its
    fingerprint and expression size."""
    path = _named_dataset(run_dir, config)
    try:
        dataset = load_dataset(path, progress=progress)
    except DatasetError as exc:
        raise RunError(f"cannot load the dataset of run {run_dir}: {exc}") from None
    if dataset.fingerprint != config.dataset_fingerprint:
        raise _changed(path, run_dir)
    check_expression_dim(dataset, config)
    return dataset


def check_expression_dim(dataset: TrackedDataset, config: RunConfig) -> None:
    if dataset.expression_dim != config.model.expression_dim:
        raise RunError(f"the dataset has {dataset.expression_dim} expression coefficients, the model expects "
                       f"{config.model.expression_dim} (train --expression-dim)")


@dataclass
class TrainedAvatar:
    """A run's trained field (in eval mode) and its occupancy grid, with the run's config and checkpoint step."""

    config: RunConfig
    field: AvatarField
    grid: OccupancyGrid
    step: int


def load_avatar(run_dir: Path, device: torch.device) -> TrainedAvatar:
    """The trained avatar of a run, everything checked."""
    config = load_run_config(run_dir)
    state = load_checkpoint(run_dir, device, config)
    read_metrics(run_dir)  # a damaged run folder is refused as a whole
    bbox_min, bbox_max = state["model"]["bbox_min"], state["model"]["bbox_max"]
    model = AvatarField(config.model, bbox_min, bbox_max).to(device)
    grid = OccupancyGrid(config.model.occupancy_resolution, bbox_min, bbox_max).to(device)
    load_model_state(model, grid, state)
    return TrainedAvatar(config, model.eval(), grid, int(state["step"]))


def load_run(run_dir: Path, device: torch.device, progress: bool = True) -> tuple[TrainedAvatar, TrackedDataset]:
    """:func:`load_avatar` and the run's dataset (:func:`load_run_dataset`): what eval and render use."""
    avatar = load_avatar(run_dir, device)
    return avatar, load_run_dataset(run_dir, avatar.config, progress)
