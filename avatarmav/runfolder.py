"""The layout of a run folder: every name in it, written once (docs/training.md, "The run folder").

    .avatarmav          marker: avatarmav made this run folder (fileio.py, ownership)
    config.json         RunConfig (train.py)
    checkpoint.pt       the last saved training state (train.py)
    metrics.jsonl       one JSON line per logged step (train.py)
    previews/           step_NNNNNN.png, ground truth | render (train.py)
    eval/               frames.csv, summary.json, comparison.png (evaluate.py)
    renders/            *.mp4 and index.json, videos a pipeline rendered (pipeline.py, read by report.py)
    report.html         the report (report.py)
"""

from __future__ import annotations

from .fileio import FolderKind

CONFIG_FILE = "config.json"
CHECKPOINT_FILE = "checkpoint.pt"
METRICS_FILE = "metrics.jsonl"
PREVIEWS_DIR = "previews"
EVAL_DIR = "eval"
FRAMES_FILE = "frames.csv"
SUMMARY_FILE = "summary.json"
COMPARISON_FILE = "comparison.png"
RENDERS_DIR = "renders"
RENDER_INDEX = "index.json"  # in renders/: caption and timing of each video, read by the report
REPORT_FILE = "report.html"

RUN_FOLDER = FolderKind("run", (
    CONFIG_FILE, CHECKPOINT_FILE, METRICS_FILE, f"{PREVIEWS_DIR}/step_*.png",
    *(f"{EVAL_DIR}/{name}" for name in (FRAMES_FILE, SUMMARY_FILE, COMPARISON_FILE)),
    f"{RENDERS_DIR}/*.mp4", f"{RENDERS_DIR}/{RENDER_INDEX}", REPORT_FILE,
))
