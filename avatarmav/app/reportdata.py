"""What the report shows, gathered from the files the stages write (docs/): :func:`gather` reads a run's
``config.json``, ``metrics.jsonl``, ``eval/`` (by its schema, use/evalfiles.py), ``renders/`` (by
pipelinefolder.py's), its dataset (and the ``report.json`` of its preprocessing, capture/preprocessreport.py) and the
pipeline's stage timings, as plain data; a damaged file is named under ``problems``, never trusted. The page itself
is report.py's; its plots reportplots.py's."""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import numpy as np

from ..avatar.runfolder import (
    COMPARISON_FILE,
    EVAL_DIR,
    FRAMES_FILE,
    RENDER_INDEX,
    RENDERS_DIR,
    SIDE_BY_SIDE_FILE,
    SUMMARY_FILE,
    load_run_config,
    read_metrics,
    run_dataset_folder,
)
from ..capture.prepare import main_scores
from ..capture.preprocessreport import PreprocessReport
from ..core.dataset import (
    CONTACT_SHEET_FILE,
    OVERLAY_FILE,
    PREPROCESS_REPORT_FILE,
    TrackedDataset,
    load_arkit,
)
from ..core.errors import AvatarMavError
from ..core.fileio import file_sha256, open_regular, read_file
from ..core.resources import format_bytes
from ..core.validation import parse_json
from ..use.evalfiles import EvalSummary
from ..use.fidelity import FIELDS as FIDELITY_FIELDS
from .pipelinefolder import RenderEntry, stage_timings

# What the report reads of the stages' files, as core/validation.py's READS (more fields may be there): eval's
# summary and the dataset's report.json by their schemas (use/evalfiles.py, capture/preprocessreport.py), the
# renders' index by the pipeline's (pipelinefolder.py). A file that does not fit is shown as damaged, in place of its section.


MAX_EMBEDDED_BYTES = 1 << 28  # an image or a video the page embeds; beyond, it is listed as too large


def clip_advice(data_dir: Path) -> list[str]:
    """What the clip of the dataset in ``data_dir`` shows too little of: its ``report.json``'s coverage advice
    (capture/coverage.py); nothing when it has no such report, one from before the advice, or a damaged one (the
    report page names that), or when ``data_dir`` is a link or not a folder (read_part refuses a link, a pipe or a
    huge file as the report itself)."""
    data_dir = Path(data_dir)
    if data_dir.is_symlink() or not data_dir.is_dir():
        return []
    return advice_of(read_part(data_dir / PREPROCESS_REPORT_FILE, PreprocessReport, []))


def advice_of(preprocess: dict | None) -> list[str]:
    return (preprocess or {}).get("coverage", {}).get("advice", [])


def read_part(path: Path, kind, problems: list[str]):
    """The JSON in ``path`` once checked as ``kind``; None when it is absent, or damaged (then named in
    ``problems``)."""
    if not os.path.lexists(path):
        return None
    try:
        data = read_file(path, AvatarMavError, max_bytes=1 << 26)
        parse_json(kind, data, str(path), AvatarMavError)
    except AvatarMavError as exc:
        problems.append(str(exc))
        return None
    return json.loads(data)  # all of it, for the page's embedded data


def _embedded(path: Path | None, problems: list[str]) -> str | None:
    """``path`` as a string when it is there to embed (a regular file within MAX_EMBEDDED_BYTES); a problem
    named in ``problems`` otherwise (absent: nothing)."""
    if path is None or not os.path.lexists(path):
        return None
    try:
        with open_regular(path, AvatarMavError) as file:
            size = os.fstat(file.fileno()).st_size
    except AvatarMavError as exc:
        problems.append(f"not shown: {exc}")
        return None
    if size > MAX_EMBEDDED_BYTES:
        problems.append(f"not shown: {path} is larger than {format_bytes(MAX_EMBEDDED_BYTES)}")
        return None
    return str(path)


def _frame_columns(path: Path, problems: list[str]) -> dict[str, list[float | None]]:
    """The numeric columns of ``eval/frames.csv``: ``psnr`` (every frame) and the fidelity measures (None
    where a frame lacks one); {} when the file is absent or damaged (then named in ``problems``)."""
    if not os.path.lexists(path):
        return {}
    try:
        rows = list(csv.DictReader(io.StringIO(read_file(path, AvatarMavError, max_bytes=1 << 26).decode("utf-8"))))
        columns = {"psnr": [float(row["psnr"]) for row in rows]}
        for name in FIDELITY_FIELDS:
            columns[name] = [float(row[name]) if row.get(name) else None for row in rows]
    except AvatarMavError as exc:
        problems.append(str(exc))
        return {}
    except (KeyError, TypeError, ValueError, UnicodeDecodeError, csv.Error):
        problems.append(f"{path} is damaged: its columns cannot be read as numbers")
        return {}
    if not all(np.isfinite([v for values in columns.values() for v in values if v is not None])):
        problems.append(f"{path} holds a value that is not a finite number")
        return {}
    return columns


def source_stills(dataset: TrackedDataset, picks: list[int]) -> list[np.ndarray]:
    """The original video frames behind dataset frames ``picks``, or [] when the video is not readable, or not
    the one that made the dataset: ``dataset.json`` names it by a path, which only the SHA-256 it records of the
    video's content binds to that video."""
    from ..core.video import read_frames

    source = dataset.extra.get("source")
    if not isinstance(source, dict):
        return []
    frames, video, digest = source.get("frames"), source.get("video"), source.get("sha256")
    if not (source.get("kind") == "video" and isinstance(video, str) and isinstance(digest, str)
            and isinstance(frames, list) and len(frames) == dataset.num_frames
            and all(isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in frames)):
        return []
    try:
        if file_sha256(Path(video), follow=True) != digest:
            return []
        wanted = {frames[i] for i in picks}
        return [rgb for index, rgb in read_frames(Path(video), 0, max(wanted) + 1) if index in wanted]
    except AvatarMavError:  # missing, not a file, not a readable video
        return []


def gather(run_dir: Path) -> dict:
    """Everything the report shows, as plain data (paths as strings). Raises RunError for a non-run folder or
    a damaged config or metrics file; other damaged files are listed under ``problems``."""
    run_dir = Path(run_dir)
    config = load_run_config(run_dir)
    metrics = read_metrics(run_dir)
    eval_dir = run_dir / EVAL_DIR
    renders = run_dir / RENDERS_DIR
    problems: list[str] = []
    try:
        data_dir = run_dataset_folder(run_dir, config)
    except AvatarMavError as exc:
        data_dir = None
        problems.append(str(exc))
    index = read_part(renders / RENDER_INDEX, dict[str, RenderEntry], problems) or {}
    videos = [{"file": file, "caption": index.get(p.name, {}).get("caption", p.stem),
               "ms_per_frame": index.get(p.name, {}).get("ms_per_frame"),
               "fidelity": index.get(p.name, {}).get("fidelity")}
              for p in sorted(renders.glob("*.mp4")) if (file := _embedded(p, problems))]
    try:
        stages = stage_timings(run_dir)
    except AvatarMavError as exc:
        stages = None
        problems.append(str(exc))

    def dataset_file(name: str) -> Path | None:
        return None if data_dir is None else data_dir / name

    return {
        "run": str(run_dir.resolve()),
        "dataset": config.dataset if data_dir is None else str(data_dir),
        "dataset_bound": data_dir is not None,
        "config": config.to_json(),
        "training": {
            "steps": metrics[-1]["step"] if metrics else 0,
            "seconds": metrics[-1]["time_s"] if metrics else 0.0,
            "curve": [{"time_s": m["time_s"], "step": m["step"], "psnr": m["psnr"]} for m in metrics],
            "held_out": [{"time_s": m["time_s"], "step": m["step"], "psnr": m["eval_psnr"]}
                         for m in metrics if "eval_psnr" in m],
        },
        "eval": read_part(eval_dir / SUMMARY_FILE, EvalSummary, problems),
        "eval_frames": _frame_columns(eval_dir / FRAMES_FILE, problems),
        "comparison": _embedded(eval_dir / COMPARISON_FILE, problems),
        "side_by_side": _embedded(eval_dir / SIDE_BY_SIDE_FILE, problems),
        "preprocess": data_dir and read_part(data_dir / PREPROCESS_REPORT_FILE, PreprocessReport, problems),
        "contact_sheet": _embedded(dataset_file(CONTACT_SHEET_FILE), problems),
        "overlay": _embedded(dataset_file(OVERLAY_FILE), problems),
        "arkit": _arkit_scores(data_dir, problems),
        "videos": videos,
        "stages": stages,
        "problems": problems,
    }


def _arkit_scores(data_dir: Path | None, problems: list[str]) -> dict | None:
    """The dataset's main ARKit scores over time (prepare.main_scores), or None without them."""
    if data_dir is None:
        return None
    try:
        take = load_arkit(data_dir)  # the frames are counted where the run loads its dataset
    except AvatarMavError as exc:
        problems.append(str(exc))
        return None
    return None if take is None else main_scores(take)
