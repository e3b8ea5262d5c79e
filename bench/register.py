"""What the held-out frames' tracked poses cost (issue 36): held-out PSNR with the tracked poses, and with each
pose registered to the frame's matte by the avatar's own silhouette (avatarmav/use/register.py).

    python bench/register.py RUN [RUN ...] [--motion translation|scale] [--rounds 1] [--every 1]

`avatarmav eval` scores 20 held-out frames so (summary.json's ``registered``); this bench scores every
``--every``-th held-out frame, and lets the registration change only the shift (``--motion translation``) or
refit the alpha more than once (``--rounds``), to say what each part is worth. Prints a Markdown row per run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))  # its neighbour runs.py, however this script is started

from avatarmav.avatar.render import render_image  # noqa: E402
from avatarmav.core.geometry import HeadPose  # noqa: E402
from avatarmav.core.metrics import mse, psnr  # noqa: E402
from avatarmav.use.register import score_registered  # noqa: E402
from runs import load_at_eval_width, print_table  # noqa: E402

HEADER = ("| run | held-out frames | motion | PSNR: tracked / registered | frames better | median shift, px | "
          "median scale change |\n|---|---|---|---|---|---|---|")


def row(run: Path, motion: str, rounds: int, every: int) -> str:
    """The Markdown row of one run: every ``every``-th held-out frame at its tracked and its registered pose."""
    avatar, dataset, intr, images = load_at_eval_width(run)
    samples = avatar.config.train.samples_per_ray
    tracked, registered, shifts, scales = [], [], [], []
    for frame in dataset.eval_indices[::every]:
        expression, truth = dataset.expressions[frame], images[frame].float() / 255.0

        def render(pose: HeadPose) -> dict:
            return render_image(avatar.field, intr, pose, expression, samples, grid=avatar.grid)

        pose = dataset.pose(frame)
        at_tracked = render(pose)
        moved = score_registered(render, pose, at_tracked["alpha"], truth, intr, rounds, motion)
        tracked.append(psnr(mse(at_tracked["rgb"], truth[..., :3])))
        registered.append(moved["psnr"])
        shifts.append(moved["shift_px"])
        scales.append(abs(moved["scale_change"]))
    better = int(np.sum(np.array(registered) > np.array(tracked)))
    return (f"| {run} | {len(tracked)} | {motion} | {np.mean(tracked):.2f} / {np.mean(registered):.2f} | {better} | "
            f"{np.median(shifts):.2f} | {np.median(scales):.4f} |")


def positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of at least 1")
    return int(text)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="trained run folders")
    parser.add_argument("--motion", choices=("translation", "scale"), default="scale",
                        help="what the registration may change: the shift, or the shift and the scale")
    parser.add_argument("--rounds", type=positive, default=1, help="renders of the alpha per frame")
    parser.add_argument("--every", type=positive, default=1, help="every n-th held-out frame")
    args = parser.parse_args()
    return print_table("bench/register.py", HEADER, args.runs, lambda run: row(run, args.motion, args.rounds, args.every))


if __name__ == "__main__":
    sys.exit(main())
