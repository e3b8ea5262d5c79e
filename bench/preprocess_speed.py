"""Frames per second of every preprocessing stage on a real video.

    python bench/preprocess_speed.py [VIDEO ...] [--size 512] [--json bench/results/preprocess_speed.json]

Default video: ../shared/data/videos/mt_wojtek.mp4 (400 frames; target: under 60 s in all on 2 CPU cores).
Runs the whole ``avatarmav preprocess`` into a temporary folder and prints, per stage, seconds and frames per
second (frames in for decoding-bound passes, frames kept for the rest), plus the total and the reprojection
error. Writes a JSON list with one record per video.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from avatarmav.capture.config import PrepareConfig, PreprocessConfig
from avatarmav.capture.prepare import prepare_dataset

DEFAULT_VIDEO = Path(__file__).resolve().parents[2] / "shared" / "data" / "videos" / "mt_wojtek.mp4"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("videos", nargs="*", type=Path, default=[DEFAULT_VIDEO])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--json", type=Path, default=Path("bench/results/preprocess_speed.json"))
    args = parser.parse_args()
    records = []
    for video in args.videos:
        if not video.exists():
            raise SystemExit(f"{video} not found (the shared test videos live in ../shared/data/videos)")
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            report = prepare_dataset(video, Path(tmp) / "data", PrepareConfig(image=PreprocessConfig(size=args.size)),
                                     progress=False)
            wall = time.perf_counter() - start
        seconds = report["seconds"]
        frames = report["frames_in"]
        record = {
            "video": video.name, "size": args.size, "frames_in": frames, "frames_kept": report["frames_kept"],
            "wall_seconds": round(wall, 2), "seconds": seconds,
            "fps": {stage: round(frames / s, 1) for stage, s in seconds.items() if s > 0},
            "reprojection_px_median": round(report["reprojection_px"]["median"], 3),
        }
        records.append(record)
        print(f"\n{video.name}: {frames} frames at {args.size} px, {wall:.1f} s wall clock")
        print(f"{'stage':>10} {'seconds':>8} {'frames/s':>9}")
        for stage, s in seconds.items():
            print(f"{stage:>10} {s:>8.2f} {record['fps'].get(stage, float('inf')):>9.1f}")
        print(f"median reprojection error {record['reprojection_px_median']} px")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
