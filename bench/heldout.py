"""How far each held-out frame lies from the frames its avatar learnt from, and what its PSNR does with it
(issue 36: where the held-out PSNR is lost).

    python bench/heldout.py RUN [RUN ...]

For every held-out frame that ``avatarmav eval`` scored (``RUN/eval/frames.csv``), its two distances from the
run's training frames (avatarmav/use/heldout.py): the Mahalanobis distance of its expression coefficients to
theirs, and the angle from its head rotation to the nearest of theirs. Prints a Markdown row per run: the
correlation of the frames' PSNR with each distance, the held-out frames' median distances (the expression's
beside the training frames' own quantile that counts as within), and the mean PSNR of the held-out frames within
both against the rest's (what ``summary.json``'s ``within_training`` says since 2026-12-25).
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatarmav.avatar.runfolder import EVAL_DIR, FRAMES_FILE, load_run_config, load_run_dataset  # noqa: E402
from avatarmav.core.errors import RunError  # noqa: E402
from avatarmav.core.fileio import check_tree, read_file  # noqa: E402
from avatarmav.use.heldout import distances, within_distance  # noqa: E402
from runs import print_table  # noqa: E402  (bench/)

HEADER = ("| run | held-out frames | PSNR | corr with expression distance | corr with pose gap | expression distance:"
          " held-out median (training quantile) | pose gap, median | within both: frames, PSNR | the rest: PSNR |\n"
          "|---|---|---|---|---|---|---|---|---|")


def held_out_psnr(run: Path) -> tuple[np.ndarray, np.ndarray]:
    """The dataset frame indices ``(M,)`` and PSNR ``(M,)`` of the run's eval: a run folder someone else may have
    made, so nothing in it may be a link or a pipe (``check_tree``) and the file is read as a regular file of at
    most 64 MiB (``read_file``)."""
    check_tree(run, RunError)
    text = read_file(run / EVAL_DIR / FRAMES_FILE, RunError, max_bytes=1 << 26).decode("utf-8")
    rows = list(csv.DictReader(io.StringIO(text)))
    return np.array([int(r["frame"]) for r in rows]), np.array([float(r["psnr"]) for r in rows])


def row(run: Path) -> str:
    dataset = load_run_dataset(run, load_run_config(run), progress=False)
    frames, psnr = held_out_psnr(run)
    expression, pose, inside = distances(dataset, list(frames))
    own = within_distance(dataset.expressions[dataset.train_indices].double().numpy())

    def mean(values: np.ndarray) -> str:
        return f"{values.mean():.2f}" if len(values) else "-"

    def corr(values: np.ndarray) -> str:
        return f"{np.corrcoef(values, psnr)[0, 1]:+.2f}" if len(psnr) > 2 and values.std() > 0 else "-"

    return (f"| {run} | {len(frames)} | {psnr.mean():.2f} | {corr(expression)} | {corr(pose)} | "
            f"{np.median(expression):.1f} ({own:.1f}) | {np.median(pose):.1f} deg | {inside.sum()}, "
            f"{mean(psnr[inside])} | {mean(psnr[~inside])} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders that `avatarmav eval` has scored")
    args = parser.parse_args()
    return print_table("bench/heldout.py", HEADER, args.runs, row)


if __name__ == "__main__":
    sys.exit(main())
