"""Cross-identity fidelity (docs/arkit.md, "Measured"): avatars driven by other people's videos, through each way
their expressions can take.

    python bench/cross.py OUT/mt_wojtek/run OUT/mt_duda/data [RUN DATASET ...] [--through arkit face-models]
                          [--frames 120] [--json cross.json]

Each (RUN, DATASET) pair is ``avatarmav render RUN --drive DATASET --fidelity`` at the avatar's mean pose for the
first ``--frames`` frames of the driver, once per ``--through``; prints one Markdown row per pair and way (eye and
mouth correlation and amplitude, blinks caught) and writes them as JSON. The runs and datasets come from
``bench/fidelity.py OUT`` (``avatarmav run`` with its defaults).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from avatarmav.core.errors import AvatarMavError  # noqa: E402
from avatarmav.core.fileio import write_json  # noqa: E402
from avatarmav.core.resources import keep_freed_memory  # noqa: E402
from avatarmav.use.config import DriveConfig
from avatarmav.use.reenact import render_driven

COLUMNS = ("eye_corr", "eye_amplitude", "blink_recall", "closed_frames", "mouth_corr", "mouth_amplitude")


def cell(value) -> str:
    return "n/a" if value is None else f"{value:.2f}" if isinstance(value, float) else str(value)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pairs", nargs="+", type=Path, help="RUN DATASET [RUN DATASET ...]")
    parser.add_argument("--through", nargs="+", default=["arkit", "face-models"], choices=["arkit", "face-models"])
    parser.add_argument("--frames", type=int, default=120, help="frames of each driver (default: 120)")
    parser.add_argument("--json", type=Path, default=Path("cross.json"), help="where to write the rows")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give RUN DATASET pairs")
    keep_freed_memory()
    print("| avatar | driver | through | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 3) + "|")
    rows = []
    for run, dataset in zip(args.pairs[::2], args.pairs[1::2]):
        for through in args.through:
            with tempfile.TemporaryDirectory() as tmp:
                cfg = DriveConfig(through=through, head_motion=False, max_frames=args.frames, fidelity=True,
                                  progress=False)
                try:
                    fidelity = render_driven(run, dataset, Path(tmp) / "cross.mp4", cfg)["fidelity"]
                except AvatarMavError as exc:  # a refused folder or setting: said in one line, the other pairs run
                    print(f"{run} driven by {dataset}: {exc}", file=sys.stderr)
                    continue
            row = {"avatar": str(run), "driver": str(dataset), "through": through,
                   **{c: fidelity.get(c) for c in COLUMNS}}
            rows.append(row)
            write_json(args.json, rows)
            print(f"| {run} | {dataset} | {through} | " + " | ".join(cell(row[c]) for c in COLUMNS) + " |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
