"""Issue 17's table: `avatarmav run` with its defaults on every shared clip, and what eval measures of each.

    python bench/fidelity.py OUT [--clips mt_wojtek lp_d10 ...] [--max-frames N] [--json OUT/fidelity.json]

Each clip (``../shared/data/videos/NAME.mp4``; default: all of them) goes through ``avatarmav run`` into
``OUT/NAME`` with the defaults a user gets (``--max-frames`` only to make a quick check), one clip after the
other: never two trainings at once on a small machine. A clip whose OUT is complete is not run again, and one
that was stopped continues (the pipeline's own rule), so the command can be repeated until the table is full.
Prints one row per clip (held-out PSNR, SSIM and the expression fidelity of docs/evaluation.md, and the minutes
the run took) and their mean, as a Markdown table, and writes them as JSON after each clip.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatarmav.app.config import PipelineConfig
from avatarmav.app.pipeline import run_pipeline
from avatarmav.app.pipelinefolder import STATE_FILE  # noqa: E402
from avatarmav.core.errors import AvatarMavError  # noqa: E402
from avatarmav.core.fileio import write_json  # noqa: E402
from avatarmav.use.fidelity import FidelitySummary  # noqa: E402

VIDEOS = ROOT.parent / "shared" / "data" / "videos"
# eval/summary.json's PSNR, SSIM and fidelity (use/evalfiles.py), the frames scored and the pipeline's minutes
COLUMNS = ("psnr", "ssim", *(name for name in FidelitySummary.__annotations__ if name != "fidelity_frames"), "frames",
           "minutes")


def run_clip(video: Path, out: Path, cfg: PipelineConfig) -> dict:
    """The eval summary of ``avatarmav run VIDEO OUT`` (run or continued here), with the pipeline's minutes."""
    start = time.perf_counter()
    summary = run_pipeline(video, out, cfg)
    stages = json.loads((out / STATE_FILE).read_text())["stages"]
    minutes = sum(stage["seconds"] for stage in stages.values()) / 60
    return {**summary, "minutes": minutes, "minutes_this_call": (time.perf_counter() - start) / 60}


def cell(value) -> str:
    if value is None:
        return "n/a"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def table(rows: dict[str, dict]) -> str:
    lines = ["| clip | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
    for name, row in rows.items():
        lines.append(f"| {name} | " + " | ".join(cell(row.get(c)) for c in COLUMNS) + " |")
    means = {c: [r[c] for r in rows.values() if isinstance(r.get(c), (int, float))] for c in COLUMNS}
    lines.append("| mean | " + " | ".join(cell(float(np.mean(v))) if v else "n/a" for v in means.values()) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="folder for one avatar folder per clip")
    parser.add_argument("--clips", nargs="+", help="names of shared clips, without .mp4 (default: all)")
    parser.add_argument("--max-frames", type=int, help="use at most this many frames of each clip")
    parser.add_argument("--json", type=Path, help="where to write the table (default: OUT/fidelity.json)")
    args = parser.parse_args()
    if not VIDEOS.is_dir():
        print(f"the shared clips are not here ({VIDEOS})", file=sys.stderr)
        return 2
    names = args.clips or sorted(p.stem for p in VIDEOS.glob("*.mp4"))
    cfg = replace(PipelineConfig(), max_frames=args.max_frames)
    rows: dict[str, dict] = {}
    for name in names:
        try:
            summary = run_clip(VIDEOS / f"{name}.mp4", args.out / name, cfg)
        except AvatarMavError as exc:
            print(f"{name}: {exc}", file=sys.stderr)
            rows[name] = {"error": str(exc)}
            continue
        rows[name] = {c: summary.get(c) for c in COLUMNS}
        write_json(args.json or args.out / "fidelity.json", rows)
        print(table({name: rows[name]}).splitlines()[-2], flush=True)
    print(table({k: v for k, v in rows.items() if "error" not in v}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
